"""Benchmark: time to render the synthetic dataset (default: the embedded default, 600 + 100).

  python bench/datagen.py [--out DIR] [--num-train 600 --num-test 100 --size 192x112
                           --n-hmap 48 --workers N] [--json OUT.json]

Prints one JSON line (wall seconds, samples per second, CPU seconds of the process and its
workers, the wall time that CPU work takes on an otherwise idle machine, sizes, workers, load
average); --json also writes it to a file. On a shared machine the wall time includes other
jobs' load; the CPU seconds do not.
"""
import argparse
import json
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sbevnet_jax.data.synthetic import writer  # noqa: E402


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--out", default=None, help="output folder (default: a temporary one, removed)")
  p.add_argument("--num-train", type=int, default=600)
  p.add_argument("--num-test", type=int, default=100)
  p.add_argument("--size", default="192x112")
  p.add_argument("--n-hmap", type=int, default=48)
  p.add_argument("--workers", type=int, default=None)
  p.add_argument("--json", default=None)
  a = p.parse_args()
  w, h = (int(v) for v in a.size.split("x"))
  out = a.out or tempfile.mkdtemp(prefix="datagen_")
  c0 = os.times()
  t0 = time.time()
  writer.generate(out, num_train=a.num_train, num_test=a.num_test, image_w=w, image_h=h,
                  n_hmap=a.n_hmap, workers=a.workers, overwrite=True)
  dt = time.time() - t0
  c1 = os.times()
  # CPU seconds of this process and its (joined) workers: what the run costs on an idle
  # machine, independent of other load; / workers = the wall time it would take there.
  cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + (
      c1.children_system - c0.children_system)
  n = a.num_train + a.num_test
  workers = a.workers or len(os.sched_getaffinity(0))
  rec = dict(bench="datagen", samples=n, seconds=round(dt, 1), samples_per_s=round(n / dt, 2),
             cpu_seconds=round(cpu, 1), cpu_seconds_per_sample=round(cpu / n, 3),
             idle_machine_estimate_s=round(cpu / max(1, workers), 1),
             size=a.size, n_hmap=a.n_hmap, workers=workers,
             cpus=os.cpu_count(), load_avg_1m=round(os.getloadavg()[0], 2))
  if a.out is None:
    shutil.rmtree(out)
  print(json.dumps(rec))
  if a.json:
    with open(a.json, "w") as fh:
      json.dump(rec, fh, indent=1)


if __name__ == "__main__":
  main()
