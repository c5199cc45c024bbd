"""Benchmark: input-pipeline throughput (decoded samples per second) with 0 and N workers.

  python bench/pipeline.py DATASET_JSON [--batch-size 4 --batches 60 --workers 0 2]
                           [--size WxH --n-hmap N] [--json OUT.json]

The first batch (worker start-up) is excluded from the timing and reported separately.
"""
import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sbevnet_jax.data import authors_format as af  # noqa: E402
from sbevnet_jax.data import pipeline as pl  # noqa: E402


def run(src, batch_size, batches, workers):
  ds = pl.train_dataset(src, batch_size=batch_size, seed=0, num_workers=workers, prefetch=4,
                        shard_index=0, shard_count=1)
  t0 = time.time()
  it = iter(ds)
  next(it)
  t1 = time.time()
  for _ in range(batches):
    next(it)
  t2 = time.time()
  it.close()
  return dict(workers=workers, startup_s=round(t1 - t0, 2),
              samples_per_s=round(batches * batch_size / (t2 - t1), 1))


def main():
  p = argparse.ArgumentParser()
  p.add_argument("dataset_json")
  p.add_argument("--batch-size", type=int, default=4)
  p.add_argument("--batches", type=int, default=60)
  p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
  p.add_argument("--size", default=None, help="decoded WxH (default: the files' size)")
  p.add_argument("--json", default=None)
  a = p.parse_args()
  spec = af.spec_from_files(a.dataset_json)
  if a.size:
    w, h = (int(v) for v in a.size.split("x"))
    spec = af.ReaderSpec(w, h, spec.n_hmap, spec.n_classes)
  src = af.AuthorsDataset(a.dataset_json, "train", spec)
  rows = [run(src, a.batch_size, a.batches, w) for w in a.workers]
  rec = dict(bench="pipeline", dataset=a.dataset_json, image=f"{spec.image_w}x{spec.image_h}",
             n_hmap=spec.n_hmap, batch_size=a.batch_size, batches=a.batches, runs=rows,
             cpus=os.cpu_count(), load_avg_1m=round(os.getloadavg()[0], 2))
  print(json.dumps(rec))
  if a.json:
    with open(a.json, "w") as fh:
      json.dump(rec, fh, indent=1)


if __name__ == "__main__":
  main()
