"""Trains SBEVNet: `python train.py --config=configs/synthetic.py [--workdir=DIR]`.

  python train.py --config=configs/carla.py --config.seed=3 --config.model.variant=cmd
  python train.py --config=configs/synthetic.py:smoke

The default workdir is `<config.workdir_root>/<config.name>/ckpt_<config.seed>`; running the same
command again resumes from its latest checkpoint. See docs/training.md.
"""
from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

from sbevnet_jax import sharding, train_lib

_CONFIG = config_flags.DEFINE_config_file("config", "configs/synthetic.py",
                                          "Training config file.", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Run directory (default: derived from the "
                               "config name and seed).")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  sharding.maybe_initialize_distributed()   # before anything touches a device
  logging.set_verbosity(logging.INFO)
  # Orbax logs every save at INFO; keep its warnings only.
  logging.get_absl_handler().addFilter(
      lambda r: r.levelno >= logging.converter.STANDARD_WARNING or "orbax" not in r.pathname)
  result = train_lib.train_and_evaluate(_CONFIG.value, _WORKDIR.value)
  summary = " ".join(f"{k}={v:.4f}" for k, v in result.items()
                     if k.startswith(("miou", "iou/")))
  print(f"done: step {result['step']} in {result['wall_s']:.0f} s, {summary}; "
        f"checkpoint in {result['run_dir']}")


if __name__ == "__main__":
  app.run(main)
