"""Synthetic towns, the embedded default: trains on a laptop CPU, no download.

Run:    python train.py                      (= --config=configs/synthetic.py)
Smoke:  python train.py --config=configs/synthetic.py:smoke   (tiny model, 12 samples at 96x56,
        4 steps; well under a minute plus a few seconds of rendering)
Data:   rendered by `sbevnet_jax.data.synthetic.generate` into `data/synthetic/` (CARLA's camera
        scaled to 192x112, max_disp 32, 48x48 BEV cells over CARLA's range and label ids; 600
        train / 100 test samples) the first time the config runs; later runs reuse it.
Model:  the SBEVNet architecture ("full": stereo + RGB IPM + feature IPM) at reduced widths,
        between `common.tiny_model` and the reference (~1.8M parameters instead of ~36M).
Result: 3 epochs (600 steps of batch 3): test mIoU 0.49 (road 0.71, sidewalk 0.44, car 0.52,
        building 0.56, vegetation 0.23); 24.7 min wall on a 2-core CPU shared with other jobs
        (about half of that uncontended); details in docs/training.md.
"""
import ml_collections

from sbevnet_jax import config_lib as common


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
  c.data.synthetic = ml_collections.ConfigDict(dict(num_train=600, num_test=100, seed=0))
  # Geometry: CARLA's camera and BEV range, images scaled by 192/512 (cy: 112/288).
  g = c.geometry
  g.image_w, g.image_h = 192, 112
  g.f = 179.2531 * 192 / 512
  g.cx, g.cy = 96.0, 56.0
  g.max_disp = 32
  g.n_hmap = 48
  # Model
  small_model(c)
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
