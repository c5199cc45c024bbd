"""viz: palette, top-view orientation, authors' PNG orientation, legend and panel."""
import numpy as np
import pytest
from PIL import Image

from sbevnet_jax import config_lib as common
from sbevnet_jax import viz


def test_palette_named_colours_at_carla_ids_and_distinct():
  assert viz.PALETTE.shape == (256, 3) and viz.PALETTE.dtype == np.uint8
  assert viz.CARLA_CLASS_IDS == common.CARLA_CLASSES
  for name, cid in common.CARLA_CLASSES.items():
    assert tuple(viz.PALETTE[cid]) == viz.NAMED_COLOURS[name]
  assert tuple(viz.PALETTE[0]) == (0, 0, 0)
  first = {tuple(c) for c in viz.PALETTE[:viz.N_PALETTE_CLASSES]}
  assert len(first) == viz.N_PALETTE_CLASSES          # every raw id 0..24 has its own colour


def test_palette_for_kitti_moves_named_colours():
  pal = viz.palette_for(common.KITTI_CLASSES)
  assert tuple(pal[2]) == viz.NAMED_COLOURS["road"]
  assert tuple(pal[5]) == viz.NAMED_COLOURS["car"]
  assert tuple(pal[7]) == viz.NAMED_COLOURS["sidewalk"]   # id 7 is road in CARLA, sidewalk here
  assert tuple(viz.PALETTE[7]) == viz.NAMED_COLOURS["road"]
  with pytest.raises(ValueError, match="'car' has id 300"):
    viz.palette_for({"car": 300})


def test_colorize_top_view_orientation():
  n = 6
  label = np.zeros((n, n), np.int32)
  label[0, n - 1] = 7      # far left  (Y = 0 lateral min, X = n-1 farthest) -> picture top left
  label[n - 1, 0] = 10     # near right -> picture bottom right
  label[2, 1] = 8
  pic = viz.colorize(label)
  assert pic.shape == (n, n, 3) and pic.dtype == np.uint8
  assert tuple(pic[0, 0]) == viz.NAMED_COLOURS["road"]
  assert tuple(pic[n - 1, n - 1]) == viz.NAMED_COLOURS["car"]
  assert tuple(pic[n - 1 - 1, 2]) == viz.NAMED_COLOURS["sidewalk"]   # row n-1-X, column Y
  assert (pic.reshape(-1, 3) == 0).all(-1).sum() == n * n - 3


def test_authors_png_is_transpose_and_round_trips(tmp_path):
  rng = np.random.default_rng(0)
  label = rng.integers(0, 25, size=(5, 7))
  stored = viz.to_authors_png(label)
  assert stored.shape == (7, 5) and stored[3, 1] == label[1, 3]    # file rows = depth X
  viz.save_png(tmp_path / "x.png", stored)
  back = np.asarray(Image.open(tmp_path / "x.png")).T               # the authors' loader: .T
  np.testing.assert_array_equal(back, label)
  with pytest.raises(ValueError, match="uint8"):
    viz.to_authors_png(np.full((2, 2), 300))


def test_error_map_and_panel():
  n = 8
  label = np.full((n, n), 7)
  pred = label.copy()
  pred[1, 2] = 10                                   # one wrong cell inside the mask
  pred[5, 5] = 10                                   # wrong but outside the mask
  mask = np.ones((n, n), bool)
  mask[5, 5] = False
  err = viz.error_map(label, pred, mask)
  assert tuple(err[n - 1 - 2, 1]) == (220, 30, 30)
  assert tuple(err[n - 1 - 5, 5]) == (0, 0, 0)
  assert (err == 255).all(-1).sum() == n * n - 2
  left = np.zeros((16, 32, 3), np.float32)          # normalised zero = the ImageNet mean
  np.testing.assert_array_equal(viz.denormalize(left)[0, 0], [124, 116, 104])
  pic = viz.panel(left, np.zeros((n, n, 3), np.float32), label, pred, mask, common.CARLA_CLASSES,
                  height=48)
  assert pic.dtype == np.uint8 and pic.ndim == 3 and pic.shape[0] >= 48 + 18
  assert pic.shape[1] > 32 * 3 + 4 * 48             # left image + 4 square BEV pictures + legend
  leg = viz.legend(common.CARLA_CLASSES)
  assert leg.shape[0] >= 6 * 20                     # unlabelled + five classes, one row each
