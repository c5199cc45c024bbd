"""predict_lib: calibration parsing, resizing with intrinsics, IPM, camera warnings/refusals.

No model here (numpy and one small jitted gather), so these run in a few seconds.
"""
import dataclasses
import math
import os

import numpy as np
import pytest
from PIL import Image

from sbevnet_jax import config_lib as common
from sbevnet_jax import geometry, predict_lib
from sbevnet_jax.data import authors_format, synthetic

KITTI_OBJECT_CALIB = """\
P0: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P1: 7.215377e+02 0.000000e+00 6.095593e+02 -3.875744e+02 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P3: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
R0_rect: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
Tr_velo_to_cam: 7.533745e-03 -9.999714e-01 -6.166020e-04 -4.069766e-03 1.480249e-02 7.280733e-04 -9.998902e-01 -7.631618e-02 9.998621e-01 7.523790e-03 1.480755e-02 -2.717806e-01
"""

# A raw-data style file (calib_cam_to_cam.txt): P_rect_0X keys, a non-numeric line.
RAW_CALIB = """\
calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
P_rect_02: 700.0 0.0 600.0 70.0 0.0 700.0 180.0 0.0 0.0 0.0 1.0 0.0
P_rect_03: 700.0 0.0 600.0 -280.0 0.0 700.0 180.0 0.0 0.0 0.0 1.0 0.0
"""


def tiny_config():
  c = common.base_config()
  common.tiny_model(c)
  g = c.geometry
  g.image_w, g.image_h, g.max_disp, g.n_hmap = 64, 32, 16, 16
  g.f, g.cx, g.cy = 179.2531 / 8, 32.0, 16.0
  return c


def write(tmp_path, name, text):
  p = tmp_path / name
  p.write_text(text)
  return str(p)


# ----------------------------------------------------------------------------- calibration


def test_kitti_object_calibration_known_values(tmp_path):
  cam = predict_lib.read_kitti_calib(write(tmp_path, "000000.txt", KITTI_OBJECT_CALIB))
  assert cam.f == pytest.approx(721.5377)
  assert cam.cx == pytest.approx(609.5593)
  assert cam.cy == pytest.approx(172.854)
  # x offsets (P[0,3] - cx P[2,3]) / f: 0.0598493 m (P2) and -0.4728627 m (P3), by hand
  assert cam.tx == pytest.approx(0.0598493 + 0.4728627, abs=2e-6)


def test_raw_calibration_keys_and_plain_offsets(tmp_path):
  cam = predict_lib.read_kitti_calib(write(tmp_path, "calib_cam_to_cam.txt", RAW_CALIB))
  assert (cam.f, cam.cx, cam.cy) == (700.0, 600.0, 180.0)
  assert cam.tx == pytest.approx((70.0 + 280.0) / 700.0)          # 0.5 m


def test_calibration_errors_name_file_and_field(tmp_path):
  no_p3 = write(tmp_path, "a.txt", KITTI_OBJECT_CALIB.replace("P3:", "Q3:"))
  with pytest.raises(ValueError, match=r"a\.txt: no P3 / P_rect_03 line"):
    predict_lib.read_kitti_calib(no_p3)
  swapped = write(tmp_path, "b.txt", RAW_CALIB.replace("70.0", "-999.0"))
  with pytest.raises(ValueError, match=r"b\.txt: P3 is not to the right of P2"):
    predict_lib.read_kitti_calib(swapped)
  short = write(tmp_path, "c.txt", "P2: 1 2 3\nP3: 1 2 3\n")
  with pytest.raises(ValueError, match=r"c\.txt: P2 has 3 values"):
    predict_lib.read_kitti_calib(short)
  with pytest.raises(FileNotFoundError, match="missing.txt"):
    predict_lib.read_kitti_calib(str(tmp_path / "missing.txt"))


def test_parse_camera():
  assert predict_lib.parse_camera("700, 600,180,0.5") == geometry.Camera(700, 600, 180, 0.5)
  with pytest.raises(ValueError, match="four numbers"):
    predict_lib.parse_camera("700,600,180")
  with pytest.raises(ValueError, match="four numbers"):
    predict_lib.parse_camera("700,600,180,x")


# ----------------------------------------------------------------------------- resizing


def test_resize_scales_intrinsics_like_the_image():
  """A ground point drawn into a 2x image lands, after resizing, where the scaled camera
  projects it (continuous pixel convention: u' = u / 2)."""
  r = predict_lib.Resize.plan(128, 64, 64, 32)
  assert not r.cropped and r.scale == (0.5, 0.5)
  cam = geometry.Camera(44.8, 64.0, 32.0, 0.2)
  small = r.camera(cam)
  assert small == geometry.Camera(22.4, 32.0, 16.0, 0.2)
  grid = geometry.BEVGrid(1, 39, -19, 19, 16, 0.9, -0.1)
  u, v, _, d = predict_lib.project_ground(cam, grid, 6.0, 1.3, 1.5)
  u2, v2, _, d2 = predict_lib.project_ground(small, grid, 6.0, 1.3, 1.5)
  assert (u2, v2, d2) == pytest.approx((u / 2, v / 2, d / 2))
  img = np.zeros((64, 128, 3), np.uint8)
  img[int(v) - 2:int(v) + 2, int(u) - 2:int(u) + 2] = 255      # a 4x4 blob around (u, v)
  out = r.image(img).astype(float).sum(-1)
  rows, cols = np.nonzero(out > out.max() / 2)
  assert abs(rows.mean() + 0.5 - v2) < 1.0 and abs(cols.mean() + 0.5 - u2) < 1.0


def test_resize_crops_to_the_aspect_ratio_and_shifts_the_principal_point():
  r = predict_lib.Resize.plan(100, 32, 64, 32)                 # too wide: 64 of 100 columns
  assert (r.x0, r.y0, r.crop_w, r.crop_h) == (18, 0, 64, 32) and r.scale == (1.0, 1.0)
  cam = r.camera(geometry.Camera(22.4, 50.0, 16.0, 0.2))
  assert cam == geometry.Camera(22.4, 32.0, 16.0, 0.2)
  img = np.zeros((32, 100, 3), np.uint8)
  img[10, 60] = 255
  assert np.argwhere(r.image(img)[..., 0] == 255).tolist() == [[10, 42]]
  tall = predict_lib.Resize.plan(64, 64, 64, 32)               # too tall: centre 32 rows
  assert (tall.x0, tall.y0, tall.crop_w, tall.crop_h) == (0, 16, 64, 32)
  assert tall.camera(geometry.Camera(22.4, 32.0, 32.0, 0.2)).cy == 16.0


def test_stretch_scales_fx_and_fy_apart_and_the_ipm_follows_fy():
  c = tiny_config()
  r = predict_lib.Resize.plan(64, 64, 64, 32, "stretch")
  assert not r.cropped and r.scale == (1.0, 0.5)
  cam = geometry.Camera(22.4, 32.0, 32.0, 0.2)
  assert r.camera(cam) == geometry.Camera(22.4, 32.0, 16.0, 0.2) and r.fy(cam) == 11.2
  spec = predict_lib.CameraSpec(cam, None, 1.5)
  s = predict_lib.make_setup(c, spec, 64, 64, "stretch")
  assert s.fy == 11.2 and s.camera.f == 22.4
  # the homography maps the stretched image's projection (v with fy) of each cell to its pixel
  x, y = geometry.bev_cell_points(s.grid)
  u, v, _, _ = predict_lib.project_ground(s.camera, s.grid, x, y, 1.5, 0.0, fy=11.2)
  _, v_true, _, _ = predict_lib.project_ground(cam, s.grid, x, y, 1.5)
  np.testing.assert_allclose(v, v_true * 0.5)                 # a point moves with the stretch
  m = geometry.homography_from_ipm_m(s.ipm_m)[0]
  q = np.einsum("ij,jyx->iyx", m, np.stack([u, v, np.ones_like(u)]))
  np.testing.assert_allclose(q[1] / q[2], np.broadcast_to(np.arange(16), (16, 16)), atol=1e-3)
  assert "fy=11.200: images stretched" in predict_lib.describe_setup(s)
  crop = predict_lib.make_setup(c, spec, 64, 64)               # default: crop, square pixels
  assert crop.fy == crop.camera.f and crop.resize.cropped


def test_setup_scales_the_checkpoint_camera_with_the_image():
  c = tiny_config()
  same = predict_lib.make_setup(c, None, 128, 64)               # the training camera, 2x images
  assert same.camera == geometry.Camera.from_config(c.geometry) and not same.warnings
  given = predict_lib.CameraSpec(geometry.Camera(44.8126, 64.0, 32.0, 0.2), None, 1.5)
  s = predict_lib.make_setup(c, given, 128, 64)                 # --camera at the 2x size
  assert s.camera.f == pytest.approx(22.4063) and (s.camera.cx, s.camera.cy) == (32.0, 16.0)
  assert s.config.geometry.f == pytest.approx(22.4063)
  with pytest.raises(predict_lib.CameraError, match="another aspect ratio"):
    predict_lib.make_setup(c, None, 100, 32)                    # config camera, other aspect


# ----------------------------------------------------------------------------- IPM


def test_level_homography_is_the_geometry_one_and_pitch_maps_cells_to_warp_pixels():
  cam = geometry.Camera(22.4, 32.0, 16.0, 0.2)
  grid = geometry.BEVGrid(1, 39, -19, 19, 16, 0.9, -0.1)
  np.testing.assert_array_equal(predict_lib.ground_homography(cam, grid, 1.5),
                                geometry.ground_homography(cam, grid, 1.5))
  m = predict_lib.ground_homography(cam, grid, 1.5, pitch_deg=4.0)
  x, y = geometry.bev_cell_points(grid)
  u, v, depth, _ = predict_lib.project_ground(cam, grid, x, y, 1.5, 4.0)
  assert (depth > 0).all()
  q = np.einsum("ij,jyx->iyx", m, np.stack([u, v, np.ones_like(u)]))
  yy, xx = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
  np.testing.assert_allclose(q[0] / q[2], 15 - yy, atol=1e-6)
  np.testing.assert_allclose(q[1] / q[2], xx, atol=1e-6)
  # tilted down, the camera sees the ground higher up in the image (the horizon rises)
  assert (v < predict_lib.project_ground(cam, grid, x, y, 1.5, 0.0)[1]).all()


@pytest.fixture(scope="module")
def synthetic_sample(tmp_path_factory):
  c = tiny_config()
  root = tmp_path_factory.mktemp("pl")
  dj = synthetic.generate(str(root / "data"), num_train=0, num_test=1, geometry=c.geometry,
                          workers=0, progress=False, supersample=1)
  return c, os.path.join(os.path.dirname(dj), "test")


def test_computed_ipm_reproduces_the_stored_top_ipm(synthetic_sample):
  c, split = synthetic_sample
  left = predict_lib.load_rgb(os.path.join(split, "rgb_left", "000000.png"))
  setup = predict_lib.make_setup(c, None, left.shape[1], left.shape[0])
  stored = authors_format.decode_ipm(os.path.join(split, "top_ipm", "000000.png"))
  stored_m = authors_format.decode_ipm_m(os.path.join(split, "top_ipm_m", "000000.npy"))
  np.testing.assert_allclose(setup.ipm_m, stored_m, rtol=1e-6)
  ours = predict_lib.compute_ipm_rgb(left, setup.ipm_table, 16)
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


def test_precomputed_ipm_found_next_to_authors_layout(synthetic_sample, tmp_path):
  _, split = synthetic_sample
  found = predict_lib.precomputed_ipm(os.path.join(split, "rgb_left", "000000.png"))
  assert found is not None and found[0].shape == (16, 16, 3) and found[1].shape == (11,)
  img = tmp_path / "000000.png"
  Image.new("RGB", (64, 32)).save(img)
  assert predict_lib.precomputed_ipm(str(img)) is None


# ----------------------------------------------------------------------------- camera checks


def test_matching_camera_has_no_warning_and_a_mismatched_one_says_by_how_much():
  c = tiny_config()
  base = predict_lib.spec_from_config(c)
  near = dataclasses.replace(base, camera=dataclasses.replace(base.camera, f=base.camera.f * 1.05))
  assert predict_lib.make_setup(c, near, 64, 32).warnings == []
  far = dataclasses.replace(base, camera=dataclasses.replace(base.camera, f=base.camera.f * 1.3,
                                                             tx=0.25), height=2.0)
  (msg,) = predict_lib.make_setup(c, far, 64, 32).warnings
  assert "focal length 29.13 px vs 22.41 px (+30.0%, tolerance ±10%)" in msg
  assert "baseline 0.250 m vs 0.200 m (+25.0%" in msg and "height 2.00 m vs 1.50 m (+33.3%" in msg
  pitched = predict_lib.make_setup(c, dataclasses.replace(base, pitch_deg=3.0), 64, 32)
  assert any("pitch +3.0 deg vs 0 deg" in w for w in pitched.warnings)
  assert any("assumes a level camera" in w for w in pitched.warnings)


def test_impossible_cameras_are_refused():
  c = tiny_config()
  base = predict_lib.spec_from_config(c)

  def refuse(match, **kw):
    cam_kw = {k: kw.pop(k) for k in ("f", "cx", "cy", "tx") if k in kw}
    spec = dataclasses.replace(base, camera=dataclasses.replace(base.camera, **cam_kw), **kw)
    with pytest.raises(predict_lib.CameraError, match=match):
      predict_lib.make_setup(c, spec, 64, 32)

  refuse("max_disp=16", tx=40.0)            # every disparity beyond max_disp: empty stereo table
  refuse("outside the image", cy=-500.0)    # the ground is above the image
  refuse("height -1.5 m must be positive", height=-1.5)
  refuse("must be positive", f=-3.0)
  refuse("not finite", cx=math.nan)


def test_fov_counts_cells_in_view_and_within_max_disp():
  c = tiny_config()
  s = predict_lib.make_setup(c, None, 64, 32)
  want = geometry.fov_mask(s.camera, s.grid, 64, 32, 16, 1.5)
  np.testing.assert_array_equal(s.fov, want)
  assert 0.2 < s.fov.mean() < 1.0


# ----------------------------------------------------------------------------- small helpers


def test_outline_and_layout_picture():
  m = np.zeros((5, 5), bool)
  m[1:4, 1:4] = True
  expected = m.copy()
  expected[2, 2] = False
  np.testing.assert_array_equal(predict_lib.outline(m), expected)
  label = np.full((4, 4), 7)
  fov = np.zeros((4, 4), bool)
  fov[:, :2] = True                         # the near half (depth columns 0, 1)
  pic = predict_lib.layout_picture(label, fov, scale=2)
  assert pic.shape == (8, 8, 3)
  assert tuple(pic[0, 3]) == tuple((np.array([128, 128, 128]) * 0.45).astype(np.uint8))  # far: dim
  assert tuple(pic[6, 3]) == (128, 128, 128) and tuple(pic[7, 3]) == (255, 220, 0)


def test_pair_folders(tmp_path):
  for side, names in (("l", ["b.png", "a.png", "notes.txt"]), ("r", ["y.png", "x.png"])):
    (tmp_path / side).mkdir()
    for n in names:
      (tmp_path / side / n).write_bytes(b"")
  pairs = predict_lib.pair_folders(str(tmp_path / "l"), str(tmp_path / "r"))
  assert [(os.path.basename(a), os.path.basename(b)) for a, b in pairs] == [
      ("a.png", "x.png"), ("b.png", "y.png")]
  (tmp_path / "r" / "z.png").write_bytes(b"")
  with pytest.raises(ValueError, match="has 2 images but --right-dir .* has 3"):
    predict_lib.pair_folders(str(tmp_path / "l"), str(tmp_path / "r"))


def test_normalise_argv():
  assert predict_lib.normalise_argv(["p", "--left-dir", "a-b", "--camera-height=1.5"]) == [
      "p", "--left_dir", "a-b", "--camera_height=1.5"]
