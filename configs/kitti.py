"""KITTI, the authors' settings (README training command).

Run:    python train.py --config=configs/kitti.py
Smoke:  python train.py --config=configs/kitti.py:smoke
Data:   the authors' KITTI data at `datasets/kitti/dataset.json`; per-sample cameras come from
        each sample's `confs` .npy ([f, cx, cy, tx]). Paper: SBEVNet ensemble mIoU 53.85.
"""
import ml_collections

from sbevnet_jax import config_lib as common


def get_config(arg=None) -> ml_collections.ConfigDict:
  c = common.base_config()
  c.name = "kitti"
  # Data
  c.data.dataset_json = "datasets/kitti/dataset.json"
  # Geometry
  c.geometry.image_w = 640
  c.geometry.image_h = 256
  c.geometry.max_disp = 64
  c.geometry.n_hmap = 128
  c.geometry.xmin = 5.72
  c.geometry.xmax = 43.73
  c.geometry.ymin = -19.0
  c.geometry.ymax = 19.0
  c.geometry.camera_ext_x = 0.0
  c.geometry.camera_ext_y = 0.0
  c.geometry.fixed_cam = False     # cameras from `confs`; these values are only the fallback
  c.geometry.f = 721.5377 * 640 / 1242
  c.geometry.cx = 609.5593 * 640 / 1242
  c.geometry.cy = 172.854 * 256 / 375
  c.geometry.tx = 0.54
  c.geometry.camera_height = 1.65
  # Optim
  c.optim.num_epochs = 40
  c.optim.batch_size = 3
  # Eval
  c.eval.class_ids = dict(common.KITTI_CLASSES)
  if arg == "smoke":
    common.make_smoke(c)
  return c
