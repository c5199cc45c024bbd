"""Renders the synthetic stereo street-scene dataset in the authors' layout.

usage:
  python -m sbevnet_jax.data.synthetic --out DIR [--config=configs/synthetic.py]
                                       [--num_train N --num_test M --size WxH ...]

Renders what `--config` trains (default configs/synthetic.py: its geometry, baseline included,
and its `data.synthetic` options: sample counts, seed, texture, ...); a flag given on the
command line replaces the config's value. Writes DIR/dataset.json and the train (towns 01-04)
and test (town 05) splits; prints one JSON line (dataset.json's path, seconds, sample counts).
Train on it with `--config.data.dataset_json=DIR/dataset.json`. See docs/data.md.
"""
import json
import time

from absl import app, flags

from sbevnet_jax import cli
from sbevnet_jax.data.synthetic import writer

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("out", None, "output folder (dataset.json goes there); required", **_F)
_CONFIG = cli.DEFINE_config("config", "configs/synthetic.py", "the config whose geometry and "
                            "data.synthetic options are rendered", flag_values=FLAGS)
flags.DEFINE_integer("num_train", 600, "training samples (default: the config's)", **_F)
flags.DEFINE_integer("num_test", 100, "test samples (default: the config's)", **_F)
flags.DEFINE_string("size", None, "image WxH (default: the config's; the camera is scaled to "
                    "it)", **_F)
flags.DEFINE_integer("n_hmap", None, "BEV cells per side (default: the config's)", **_F)
flags.DEFINE_integer("seed", 0, "dataset seed (a sample depends only on seed, split, index; "
                     "default: the config's)", **_F)
flags.DEFINE_boolean("jitter_camera", False, "per-sample cameras (written as confs)", **_F)
flags.DEFINE_integer("supersample", 2, "rays per pixel side (anti-aliasing)", **_F)
flags.DEFINE_float("noise_std", 1.0, "image noise (grey levels)", **_F)
flags.DEFINE_integer("workers", None, "processes (default: all cores; 0 or 1: this one)", **_F)
flags.DEFINE_boolean("carla", False, "CARLA's full geometry (512x288, n_hmap 100, 0.2 m "
                     "baseline) in place of the config's, unless --size or --n_hmap say "
                     "otherwise", **_F)
flags.DEFINE_boolean("overwrite", False, "render into a folder that has a dataset", **_F)
flags.DEFINE_boolean("progress", True, "progress bar", **_F)


def _size(text: str) -> tuple[int, int]:
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise app.UsageError(f"--size={text!r}: expected WxH, e.g. 192x112") from None
  return w, h


def options(config, flag_values) -> dict:
  """`writer.generate`'s keyword arguments: the config's geometry and `data.synthetic`
  options, each flag given on the command line in place of the config's value."""
  opts = dict(config.data.get("synthetic", {}) or {})
  opts.pop("out_dir", None)
  for name in ("num_train", "num_test", "seed", "jitter_camera", "supersample", "noise_std"):
    if flag_values[name].present or name not in opts:
      opts[name] = flag_values[name].value
  w, h = _size(flag_values.size) if flag_values.size else (None, None)
  opts.update(image_w=w, image_h=h, n_hmap=flag_values.n_hmap,
              geometry=writer.CARLA_GEOMETRY if flag_values.carla else config.geometry)
  return opts


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not FLAGS.out:
    raise app.UsageError("--out DIR is required")
  opts = options(_CONFIG.value, FLAGS)
  t0 = time.time()
  path = writer.generate(FLAGS.out, workers=FLAGS.workers, progress=FLAGS.progress,
                         overwrite=FLAGS.overwrite, **opts)
  print(json.dumps({"dataset_json": path, "seconds": round(time.time() - t0, 1),
                    "num_train": opts["num_train"], "num_test": opts["num_test"]}))
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
