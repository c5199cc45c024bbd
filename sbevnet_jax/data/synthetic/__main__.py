"""Renders the synthetic stereo street-scene dataset in the authors' layout.

usage:
  python -m sbevnet_jax.data.synthetic --out DIR [--num_train N --num_test M --size WxH ...]

Writes DIR/dataset.json and the train (towns 01-04) and test (town 05) splits; prints one JSON
line (dataset.json's path, seconds, sample counts). See docs/data.md.
"""
import json
import time

from absl import app, flags

from sbevnet_jax import cli
from sbevnet_jax.data.synthetic import writer

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("out", None, "output folder (dataset.json goes there); required", **_F)
flags.DEFINE_integer("num_train", 600, "training samples", **_F)
flags.DEFINE_integer("num_test", 100, "test samples", **_F)
flags.DEFINE_string("size", None, "image WxH (default: 192x112; the CARLA camera is scaled to "
                    "it)", **_F)
flags.DEFINE_integer("n_hmap", None, "BEV cells per side (default: 48)", **_F)
flags.DEFINE_integer("seed", 0, "dataset seed (a sample depends only on seed, split, index)", **_F)
flags.DEFINE_boolean("jitter_camera", False, "per-sample cameras (written as confs)", **_F)
flags.DEFINE_integer("supersample", 2, "rays per pixel side (anti-aliasing)", **_F)
flags.DEFINE_float("noise_std", 1.0, "image noise (grey levels)", **_F)
flags.DEFINE_integer("workers", None, "processes (default: all cores; 0 or 1: this one)", **_F)
flags.DEFINE_boolean("carla", False, "CARLA's full geometry (512x288, n_hmap 100) unless --size "
                     "or --n_hmap say otherwise", **_F)
flags.DEFINE_boolean("overwrite", False, "render into a folder that has a dataset", **_F)
flags.DEFINE_boolean("progress", True, "progress bar", **_F)


def _size(text: str) -> tuple[int, int]:
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise app.UsageError(f"--size={text!r}: expected WxH, e.g. 192x112") from None
  return w, h


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not FLAGS.out:
    raise app.UsageError("--out DIR is required")
  w, h = _size(FLAGS.size) if FLAGS.size else (None, None)
  t0 = time.time()
  path = writer.generate(FLAGS.out, num_train=FLAGS.num_train, num_test=FLAGS.num_test,
                         image_w=w, image_h=h, n_hmap=FLAGS.n_hmap, seed=FLAGS.seed,
                         jitter_camera=FLAGS.jitter_camera, supersample=FLAGS.supersample,
                         noise_std=FLAGS.noise_std,
                         geometry=writer.CARLA_GEOMETRY if FLAGS.carla else None,
                         workers=FLAGS.workers, progress=FLAGS.progress,
                         overwrite=FLAGS.overwrite)
  print(json.dumps({"dataset_json": path, "seconds": round(time.time() - t0, 1),
                    "num_train": FLAGS.num_train, "num_test": FLAGS.num_test}))
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
