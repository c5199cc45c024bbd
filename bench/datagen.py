"""Benchmark: time to render the synthetic dataset (default: the embedded default, 600 + 100).

  python bench/datagen.py [--out DIR] [--num-train 600 --num-test 100 --size 192x112
                           --n-hmap 48 --workers N] [--json OUT.json]

Prints one JSON line (seconds, samples per second, sizes, workers, CPU count); --json also
writes it to a file.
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
  t0 = time.time()
  writer.generate(out, num_train=a.num_train, num_test=a.num_test, image_w=w, image_h=h,
                  n_hmap=a.n_hmap, workers=a.workers, overwrite=True)
  dt = time.time() - t0
  n = a.num_train + a.num_test
  rec = dict(bench="datagen", samples=n, seconds=round(dt, 1), samples_per_s=round(n / dt, 2),
             size=a.size, n_hmap=a.n_hmap, workers=a.workers or len(os.sched_getaffinity(0)),
             cpus=os.cpu_count(), load_avg_1m=round(os.getloadavg()[0], 2))
  if a.out is None:
    shutil.rmtree(out)
  print(json.dumps(rec))
  if a.json:
    with open(a.json, "w") as fh:
      json.dump(rec, fh, indent=1)


if __name__ == "__main__":
  main()
