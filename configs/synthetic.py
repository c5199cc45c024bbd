"""Synthetic towns, the embedded default: trains on a laptop CPU, no download.

Run:    python train.py                      (= --config=configs/synthetic.py)
Smoke:  python train.py --config=configs/synthetic.py:smoke   (tiny model, 12 samples at 96x56,
        4 steps; well under a minute plus a few seconds of rendering)
Data:   rendered by `sbevnet_jax.data.synthetic` into `data/synthetic/` the first time the config
        runs (CARLA's field of view at 192x112, max_disp 32, 48x48 BEV cells over CARLA's range
        and label ids; 600 train / 100 test samples); later runs reuse it.
Rig:    a 0.8 m stereo baseline, and no depth label: the cost volume is trained on the
        disparity of a classical matcher's confident pixels (`loss.disparity_key =
        "proxy_disparity"`, written once beside the images by
        `sbevnet_jax.data.proxy_disparity`) and the photometric loss (right image warped onto
        the left). At CARLA's 0.2 m and without a depth signal the trained network ignores
        the right image at this scale (the stereo gain, mIoU with parallax minus with
        right = left, is about 0); measured in `python reproduce.py --study=parallax` and
        `--study=self_supervised` (README, docs/studies.md). Ground-truth depth instead:
        --config.loss.disparity_key=disparity --config.loss.photometric_weight=0. Paper-faithful
        training (no depth loss): --config.loss.disparity_weight=0
        --config.loss.photometric_weight=0.
Model:  the SBEVNet architecture ("full": stereo + RGB IPM + feature IPM) at reduced widths,
        between `config_lib.tiny_model` and the reference (~1.8M parameters instead of ~36M).
Result: 3 epochs (600 steps of batch 3); the README's results table has the seeds and times.
"""
import ml_collections

from sbevnet_jax import config_lib as common
from sbevnet_jax import geometry


def small_model(c: ml_collections.ConfigDict) -> None:
  """Reduced widths and depths that train in minutes on a CPU."""
  m = c.model
  m.backbone_widths = (16, 16, 32, 48, 48)
  m.backbone_blocks = (1, 3, 1, 1)
  m.spp_channels = 8
  m.lastconv_channels = 48
  m.feat_channels = 16
  m.refine_channels = 16
  m.refine_blocks = 2
  m.bev_channels = 64
  m.unet_widths = (32, 48, 64, 96, 96)
  m.head_res_blocks = 1
  m.cmd_k = 8


def get_config(arg=None) -> ml_collections.ConfigDict:
  c = common.base_config()
  c.name = "synthetic"
  # Data
  c.data.dataset_json = "data/synthetic/dataset.json"
  c.data.generate_if_missing = True
  c.data.synthetic = ml_collections.ConfigDict(dict(num_train=600, num_test=100, seed=0,
                                                    texture=1.0, pitch_jitter=0.0,
                                                    height_jitter=0.0))
  # Geometry: CARLA's camera and BEV range, images scaled by 192/512 (cy: 112/288).
  g = c.geometry
  g.image_w, g.image_h = 192, 112
  g.f = geometry.CARLA_CAMERA.f * 192 / geometry.CARLA_IMAGE_SIZE[0]
  g.cx, g.cy = 96.0, 56.0
  g.max_disp = 32
  g.n_hmap = 48
  g.tx = 0.8                        # a wide-baseline rig (CARLA's is 0.2 m; see the docstring)
  # Model
  small_model(c)
  # Loss: depth from the pair alone, the matcher's proxy disparity and the photometric loss
  # (the paper: neither; the label: disparity_key="disparity", photometric_weight=0)
  c.loss.disparity_weight = 1.0
  c.loss.disparity_key = "proxy_disparity"
  c.loss.photometric_weight = 1.0
  # Optim: the authors' Adam, batch 3.
  c.optim.batch_size = 3
  c.optim.num_epochs = 3
  # Train
  c.train.log_every = 10
  c.train.checkpoint_every = 100
  c.train.check_degenerate = True
  c.train.collapse_samples = 30     # the authors use 100; fewer keeps the check cheap here
  c.train.collapse_threshold = 0.85
  c.train.max_collapse_restarts = 3
  c.train.log_images = 3
  c.train.xla_opt_level = -1        # XLA's default. Level 0 compiles ~2x faster but gave NaN
                                    # U-Net gradients (jaxlib 0.10.2 CPU): keep the default
  # Eval
  c.eval.class_ids = dict(common.CARLA_CLASSES)
  c.eval.max_samples = 0            # 0 = the whole test split
  if arg == "smoke":
    smoke(c)
  elif arg:
    raise ValueError(f"configs/synthetic.py: unknown variant {arg!r} (known: smoke)")
  return c


def smoke(c: ml_collections.ConfigDict) -> None:
  """Tiny model, 12 tiny samples (96x56) in their own folder, one epoch of 4 steps."""
  common.make_smoke(c, scale=0.5)
  c.train.log_every = 1
  c.train.log_images = 1
