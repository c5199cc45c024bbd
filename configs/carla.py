"""CARLA, the authors' settings (the README training command of
divamgupta/sbevnet-stereo-layout-estimation).

Run:    python train.py --config=configs/carla.py [--config.seed=3 --config.model.variant=cmd]
Smoke:  python train.py --config=configs/carla.py:smoke   (tiny widths, 2 steps, synthetic data
        in the CARLA geometry; finishes in well under a minute on a laptop CPU)
Data:   put the authors' CARLA data so that `datasets/carla/dataset.json` exists (or pass
        --config.data.dataset_json=...). Paper: SBEVNet mIoU 47.92 (8-seed ensemble), single models
        about 44 +- 2.5; 20 epochs of 4000 samples at batch 3.
"""
import ml_collections

from sbevnet_jax import config_lib as common


def get_config(arg=None) -> ml_collections.ConfigDict:
  c = common.base_config()
  c.name = "carla"
  # Data
  c.data.dataset_json = "datasets/carla/dataset.json"
  # Geometry: the base config is CARLA's.
  c.geometry.fixed_cam = True
  # Model: reference widths (base config).
  # Optim
  c.optim.num_epochs = 20
  c.optim.batch_size = 3
  # Eval
  c.eval.class_ids = dict(common.CARLA_CLASSES)
  if arg == "smoke":
    common.make_smoke(c)
  return c
