"""predictor: resizing with intrinsics, the setup (camera, warnings, refusals, field of view),
the RGB IPM and which IPM each variant gets, batch preparation.

No model here (numpy and one small jitted gather), so these run in a few seconds.
"""
import dataclasses
import math
import os

import fakes
import numpy as np
import pytest

from sbevnet_jax import geometry
from sbevnet_jax.data import authors_format, synthetic
from sbevnet_jax.predict import cameras, predictor, runner

tiny_config = fakes.tiny_config


# ----------------------------------------------------------------------------- resizing


def test_resize_scales_intrinsics_like_the_image():
  """A ground point drawn into a 2x image lands, after resizing, where the scaled camera
  projects it (continuous pixel convention: u' = u / 2)."""
  r = cameras.Resize.plan(128, 64, 64, 32)
  assert not r.cropped and r.scale == (0.5, 0.5)
  cam = geometry.Camera(44.8, 64.0, 32.0, 0.2)
  small = r.camera(cam)
  assert small == geometry.Camera(22.4, 32.0, 16.0, 0.2)
  grid = geometry.BEVGrid(1, 39, -19, 19, 16, 0.9, -0.1)
  u, v, _, d = cameras.project_ground(cam, grid, 6.0, 1.3, 1.5)
  u2, v2, _, d2 = cameras.project_ground(small, grid, 6.0, 1.3, 1.5)
  assert (u2, v2, d2) == pytest.approx((u / 2, v / 2, d / 2))
  img = np.zeros((64, 128, 3), np.uint8)
  img[int(v) - 2:int(v) + 2, int(u) - 2:int(u) + 2] = 255      # a 4x4 blob around (u, v)
  out = r.image(img).astype(float).sum(-1)
  rows, cols = np.nonzero(out > out.max() / 2)
  assert abs(rows.mean() + 0.5 - v2) < 1.0 and abs(cols.mean() + 0.5 - u2) < 1.0


def test_resize_crops_to_the_aspect_ratio_and_shifts_the_principal_point():
  r = cameras.Resize.plan(100, 32, 64, 32)                 # too wide: 64 of 100 columns
  assert (r.x0, r.y0, r.crop_w, r.crop_h) == (18, 0, 64, 32) and r.scale == (1.0, 1.0)
  cam = r.camera(geometry.Camera(22.4, 50.0, 16.0, 0.2))
  assert cam == geometry.Camera(22.4, 32.0, 16.0, 0.2)
  img = np.zeros((32, 100, 3), np.uint8)
  img[10, 60] = 255
  assert np.argwhere(r.image(img)[..., 0] == 255).tolist() == [[10, 42]]
  tall = cameras.Resize.plan(64, 64, 64, 32)               # too tall: centre 32 rows
  assert (tall.x0, tall.y0, tall.crop_w, tall.crop_h) == (0, 16, 64, 32)
  assert tall.camera(geometry.Camera(22.4, 32.0, 32.0, 0.2)).cy == 16.0


def test_stretch_scales_fx_and_fy_apart_and_the_ipm_follows_fy():
  c = tiny_config()
  r = cameras.Resize.plan(64, 64, 64, 32, "stretch")
  assert not r.cropped and r.scale == (1.0, 0.5)
  cam = geometry.Camera(22.4, 32.0, 32.0, 0.2)
  assert r.camera(cam) == geometry.Camera(22.4, 32.0, 16.0, 0.2) and r.fy(cam) == 11.2
  spec = cameras.CameraSpec(cam, None, 1.5)
  s = predictor.make_setup(c, spec, 64, 64, "stretch")
  assert s.fy == 11.2 and s.camera.f == 22.4
  # the homography maps the stretched image's projection (v with fy) of each cell to its pixel
  x, y = geometry.bev_cell_points(s.grid)
  u, v, _, _ = cameras.project_ground(s.camera, s.grid, x, y, 1.5, 0.0, fy=11.2)
  _, v_true, _, _ = cameras.project_ground(cam, s.grid, x, y, 1.5)
  np.testing.assert_allclose(v, v_true * 0.5)                 # a point moves with the stretch
  m = geometry.homography_from_ipm_m(s.ipm_m)[0]
  q = np.einsum("ij,jyx->iyx", m, np.stack([u, v, np.ones_like(u)]))
  np.testing.assert_allclose(q[1] / q[2], np.broadcast_to(np.arange(16), (16, 16)), atol=1e-3)
  assert "fy=11.200: images stretched" in predictor.describe_setup(s)
  crop = predictor.make_setup(c, spec, 64, 64)               # default: crop, square pixels
  assert crop.fy == crop.camera.f and crop.resize.cropped


def test_setup_scales_the_checkpoint_camera_with_the_image():
  c = tiny_config()
  same = predictor.make_setup(c, None, 128, 64)               # the training camera, 2x images
  assert same.camera == geometry.Camera.from_config(c.geometry) and not same.warnings
  given = cameras.CameraSpec(geometry.Camera(44.8126, 64.0, 32.0, 0.2), None, 1.5)
  s = predictor.make_setup(c, given, 128, 64)                 # --camera at the 2x size
  assert s.camera.f == pytest.approx(22.4063) and (s.camera.cx, s.camera.cy) == (32.0, 16.0)
  assert s.config.geometry.f == pytest.approx(22.4063)
  with pytest.raises(cameras.CameraError, match="another aspect ratio"):
    predictor.make_setup(c, None, 100, 32)                    # config camera, other aspect


# ----------------------------------------------------------------------------- IPM


@pytest.fixture(scope="module")
def synthetic_sample(tmp_path_factory):
  c = tiny_config()
  root = tmp_path_factory.mktemp("pl")
  dj = synthetic.generate(str(root / "data"), num_train=0, num_test=1, geometry=c.geometry,
                          workers=0, progress=False, supersample=1)
  return c, os.path.join(os.path.dirname(dj), "test")


def test_computed_ipm_reproduces_the_stored_top_ipm(synthetic_sample):
  c, split = synthetic_sample
  left = runner.load_rgb(os.path.join(split, "rgb_left", "000000.png"))
  setup = predictor.make_setup(c, None, left.shape[1], left.shape[0])
  stored = authors_format.decode_ipm(os.path.join(split, "top_ipm", "000000.png"))
  stored_m = authors_format.decode_ipm_m(os.path.join(split, "top_ipm_m", "000000.npy"))
  np.testing.assert_allclose(setup.ipm_m, stored_m, rtol=1e-6)
  ours = predictor.compute_ipm_rgb(left, setup.ipm_table, 16)
  levels = np.abs(authors_format.denormalize_rgb(ours).astype(int)
                  - authors_format.denormalize_rgb(stored).astype(int))
  assert levels.max() <= 1 and (levels == 0).mean() > 0.99
  black = authors_format.normalize_rgb(np.zeros(3, np.uint8))
  outside = np.all(stored == black, -1)
  assert outside.any() and not outside.all()                   # the test has both kinds of cell
  # the transposed (wrong) orientation would not match
  flipped = np.abs(authors_format.denormalize_rgb(ours.transpose(1, 0, 2)).astype(int)
                   - authors_format.denormalize_rgb(stored).astype(int))
  assert flipped.mean() > 10 * max(levels.mean(), 0.1)


# ----------------------------------------------------------------------------- camera checks


def test_matching_camera_has_no_warning_and_a_mismatched_one_says_by_how_much():
  c = tiny_config()
  base = cameras.spec_from_config(c)
  near = dataclasses.replace(base, camera=dataclasses.replace(base.camera, f=base.camera.f * 1.05))
  assert predictor.make_setup(c, near, 64, 32).warnings == []
  far = dataclasses.replace(base, camera=dataclasses.replace(base.camera, f=base.camera.f * 1.3,
                                                             tx=0.25), height=2.0)
  (msg,) = predictor.make_setup(c, far, 64, 32).warnings
  assert "focal length 29.13 px vs 22.41 px (+30.0%, tolerance ±10%)" in msg
  assert "baseline 0.250 m vs 0.200 m (+25.0%" in msg and "height 2.00 m vs 1.50 m (+33.3%" in msg
  pitched = predictor.make_setup(c, dataclasses.replace(base, pitch_deg=3.0), 64, 32)
  assert any("pitch +3.0 deg vs 0 deg" in w for w in pitched.warnings)
  assert any("assumes a level camera" in w for w in pitched.warnings)


def test_impossible_cameras_are_refused():
  c = tiny_config()
  base = cameras.spec_from_config(c)

  def refuse(match, **kw):
    cam_kw = {k: kw.pop(k) for k in ("f", "cx", "cy", "tx") if k in kw}
    spec = dataclasses.replace(base, camera=dataclasses.replace(base.camera, **cam_kw), **kw)
    with pytest.raises(cameras.CameraError, match=match):
      predictor.make_setup(c, spec, 64, 32)

  refuse("max_disp=16", tx=40.0)            # every disparity beyond max_disp: empty stereo table
  refuse("outside the image", cy=-500.0)    # the ground is above the image
  refuse("height -1.5 m must be positive", height=-1.5)
  refuse("must be positive", f=-3.0)
  refuse("not finite", cx=math.nan)


def test_fov_counts_cells_in_view_and_within_max_disp():
  c = tiny_config()
  s = predictor.make_setup(c, None, 64, 32)
  in_view, disp = cameras.field_of_view(s.camera, s.grid, 64, 32, 1.5)
  want = in_view & (disp <= 16)
  np.testing.assert_array_equal(s.fov, want)
  assert 0.2 < s.fov.mean() < 1.0




# ----------------------------------------------------------------------------- IPM by variant


@pytest.mark.parametrize("variant, ipm_rgb, ipm_m", [
    ("stereo", False, False), ("cmd", False, False), ("stereo+rgb_ipm", True, False),
    ("stereo+feat_ipm", False, True), ("full", True, True), ("ipm_unet", True, False)])
def test_the_ipm_is_built_only_for_the_variants_that_read_it(variant, ipm_rgb, ipm_m):
  """SBEVNet-CMD predicts from the stereo branch alone (no IPM at inference), as `stereo`."""
  c = tiny_config(variant)
  s = predictor.make_setup(c, None, 64, 32)
  assert (s.ipm_table is not None, s.ipm_m is not None) == (ipm_rgb, ipm_m)
  left = np.random.default_rng(0).integers(0, 256, (32, 64, 3), dtype=np.uint8)
  batch, left_net = predictor.prepare_batch(s, left, left)
  assert set(batch) == set(s.input_keys)
  assert ("ipm_rgb" in batch, "ipm_m" in batch) == (ipm_rgb, ipm_m)
  assert ("right" in batch) == (variant != "ipm_unet")
  np.testing.assert_array_equal(left_net, left)                # already at the network size
  for key, value in batch.items():
    assert value.dtype == np.float32 and value.shape[0] == 1, key
  if ipm_m:
    want = geometry.ipm_m_vector(geometry.ground_homography(s.camera, s.grid, 1.5), 32, 64)
    np.testing.assert_array_equal(batch["ipm_m"][0], want)


def test_prepare_batch_uses_a_precomputed_ipm_and_checks_its_size():
  s = predictor.make_setup(tiny_config("full"), None, 64, 32)
  left = np.zeros((32, 64, 3), np.uint8)
  ipm = np.full((16, 16, 3), 0.5, np.float32)
  m = np.arange(11, dtype=np.float32)
  batch, _ = predictor.prepare_batch(s, left, left, ipm_rgb=ipm, ipm_m=m)
  np.testing.assert_array_equal(batch["ipm_rgb"][0], ipm)
  np.testing.assert_array_equal(batch["ipm_m"][0], m)
  with pytest.raises(ValueError, match=r"precomputed IPM has shape \(8, 8, 3\).*n_hmap=16"):
    predictor.prepare_batch(s, left, left, ipm_rgb=np.zeros((8, 8, 3)))
  with pytest.raises(ValueError, match="left image is 64x32, right image is 32x16"):
    predictor.prepare_batch(s, left, np.zeros((16, 32, 3), np.uint8))
