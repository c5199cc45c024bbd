"""Measures input-pipeline throughput (decoded samples per second) with 0 and N workers.

usage:
  python bench/pipeline.py --dataset_json=PATH [--batch_size 4 --batches 60 --workers 0 2]
                           [--size WxH] [--out OUT.json]

Reads the training split with the data package's reader and grain pipeline
(`data.pipeline.train_dataset`). The first batch (worker start-up) is excluded from the timing
and reported separately; in-process (0 workers) the CPU seconds per sample are reported too.
Prints one JSON line, with the commit, CPU and date of `bench/common.py`'s provenance; --out
also writes it to a file. `bench/speed.py --what=pipeline` runs the same loop on a config's
data. Results: docs/data.md.
"""
import dataclasses
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# bench/ is not a package: its scripts find the repository and each other through sys.path.
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import common as bc  # noqa: E402  (bench/common.py)
import speed  # noqa: E402  (bench/speed.py: time_pipeline)
from absl import app, flags  # noqa: E402

from sbevnet_jax import cli  # noqa: E402
from sbevnet_jax.data import authors_format as af  # noqa: E402

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
cli.DEFINE_dataset_json("dataset.json whose training split is read (required)", FLAGS)
flags.DEFINE_integer("batch_size", 4, "samples per batch", **_F)
flags.DEFINE_integer("batches", 60, "timed batches per worker count", **_F)
flags.DEFINE_list("workers", ["0", "2"], "grain worker counts to time", **_F)
flags.DEFINE_string("size", None, "decoded WxH (default: the files' size)", **_F)
flags.DEFINE_string("out", None, "also write the record here (default: not written)", **_F)


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if not FLAGS.dataset_json:
    raise app.UsageError("--dataset_json is required (e.g. data/synthetic/dataset.json)")
  dataset_json = FLAGS.dataset_json
  spec = af.spec_from_files(dataset_json)
  if FLAGS.size:
    w, h = (int(v) for v in FLAGS.size.lower().split("x"))
    spec = dataclasses.replace(spec, image_w=w, image_h=h)
  src = af.AuthorsDataset(dataset_json, "train", spec)
  rows = [speed.time_pipeline(src, FLAGS.batch_size, int(w), FLAGS.batches)
          for w in FLAGS.workers]
  rec = dict(bench="pipeline", dataset=dataset_json, image=f"{spec.image_w}x{spec.image_h}",
             n_hmap=spec.n_hmap, batch_size=FLAGS.batch_size, batches=FLAGS.batches, runs=rows,
             cpus=os.cpu_count(), load_avg_1m=round(os.getloadavg()[0], 2))
  rec = (bc.write_record(FLAGS.out, rec, on_device=False) if FLAGS.out
         else bc.with_provenance(rec, on_device=False))
  print(json.dumps(rec))
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
