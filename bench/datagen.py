"""Times the rendering of the synthetic dataset (default: the embedded default, 600 + 100).

usage:
  python bench/datagen.py [--dataset_dir DIR] [--num_train 600 --num_test 100 --size 192x112
                           --n_hmap 48 --workers N] [--out OUT.json]

Prints one JSON line (wall seconds, samples per second, CPU seconds of the process and its
workers, the wall time that CPU work takes on an otherwise idle machine, sizes, workers, load
average, and the commit, CPU and date of `bench/common.py`'s provenance); --out also writes
it to a file. On a shared machine the wall time includes other jobs' load; the CPU seconds do
not. Results: docs/data.md.
"""
import json
import os
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# bench/ is not a package: its scripts find the repository and each other through sys.path.
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import common as bc  # noqa: E402  (bench/common.py)
from absl import flags  # noqa: E402

from sbevnet_jax import cli  # noqa: E402
from sbevnet_jax.data.synthetic import writer  # noqa: E402

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("dataset_dir", None, "where the dataset is rendered (default: a temporary "
                    "folder, removed)", **_F)
flags.DEFINE_integer("num_train", 600, "training samples", **_F)
flags.DEFINE_integer("num_test", 100, "test samples", **_F)
flags.DEFINE_string("size", "192x112", "image WxH", **_F)
flags.DEFINE_integer("n_hmap", 48, "BEV cells per side", **_F)
flags.DEFINE_integer("workers", None, "render processes (default: all cores)", **_F)
flags.DEFINE_string("out", None, "also write the record here (default: not written)", **_F)


def render(out: str, num_train: int, num_test: int, size: str, n_hmap: int,
           workers: int | None) -> dict:
  """Renders the dataset into `out` and returns the timing record."""
  w, h = (int(v) for v in size.lower().split("x"))
  c0 = os.times()
  t0 = time.time()
  writer.generate(out, num_train=num_train, num_test=num_test, image_w=w, image_h=h,
                  n_hmap=n_hmap, workers=workers, overwrite=True, progress=False)
  dt = time.time() - t0
  c1 = os.times()
  # CPU seconds of this process and its (joined) workers: what the run costs on an idle
  # machine, independent of other load; / workers = the wall time it would take there.
  cpu = (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + (
      c1.children_system - c0.children_system)
  n = num_train + num_test
  n_workers = workers or len(os.sched_getaffinity(0))
  return dict(bench="datagen", samples=n, seconds=round(dt, 1), samples_per_s=round(n / dt, 2),
              cpu_seconds=round(cpu, 1), cpu_seconds_per_sample=round(cpu / n, 3),
              idle_machine_estimate_s=round(cpu / max(1, n_workers), 1),
              size=size, n_hmap=n_hmap, workers=n_workers,
              cpus=os.cpu_count(), load_avg_1m=round(os.getloadavg()[0], 2))


def main(argv) -> int:
  if len(argv) > 1:
    print(f"unexpected arguments {argv[1:]} (see --help)", file=sys.stderr)
    return 2
  out = FLAGS.dataset_dir or tempfile.mkdtemp(prefix="datagen_")
  rec = render(out, FLAGS.num_train, FLAGS.num_test, FLAGS.size, FLAGS.n_hmap, FLAGS.workers)
  if FLAGS.dataset_dir is None:
    shutil.rmtree(out)
  rec = (bc.write_record(FLAGS.out, rec, on_device=False) if FLAGS.out
         else bc.with_provenance(rec, on_device=False))
  print(json.dumps(rec))
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
