"""cameras: calibration parsing, the --camera text, the pitched ground projection (against
geometry's level one and the pitched homography), validation. Numpy only, no model."""
import math

import numpy as np
import pytest

from sbevnet_jax import config_lib, geometry
from sbevnet_jax.predict import cameras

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

CAM = geometry.Camera(22.4, 32.0, 16.0, 0.2)
GRID = geometry.BEVGrid(1, 39, -19, 19, 16, 0.9, -0.1)


def write(tmp_path, name, text):
  p = tmp_path / name
  p.write_text(text)
  return str(p)


# ----------------------------------------------------------------------------- calibration


def test_kitti_object_calibration_known_values(tmp_path):
  cam = cameras.read_kitti_calib(write(tmp_path, "000000.txt", KITTI_OBJECT_CALIB))
  assert cam.f == pytest.approx(721.5377)
  assert cam.cx == pytest.approx(609.5593)
  assert cam.cy == pytest.approx(172.854)
  # x offsets (P[0,3] - cx P[2,3]) / f: 0.0598493 m (P2) and -0.4728627 m (P3), by hand
  assert cam.tx == pytest.approx(0.0598493 + 0.4728627, abs=2e-6)


def test_raw_calibration_keys_and_plain_offsets(tmp_path):
  cam = cameras.read_kitti_calib(write(tmp_path, "calib_cam_to_cam.txt", RAW_CALIB))
  assert (cam.f, cam.cx, cam.cy) == (700.0, 600.0, 180.0)
  assert cam.tx == pytest.approx((70.0 + 280.0) / 700.0)          # 0.5 m


def test_calibration_errors_name_file_and_field(tmp_path):
  no_p3 = write(tmp_path, "a.txt", KITTI_OBJECT_CALIB.replace("P3:", "Q3:"))
  with pytest.raises(ValueError, match=r"a\.txt: no P3 / P_rect_03 line"):
    cameras.read_kitti_calib(no_p3)
  swapped = write(tmp_path, "b.txt", RAW_CALIB.replace("70.0", "-999.0"))
  with pytest.raises(ValueError, match=r"b\.txt: P3 is not to the right of P2"):
    cameras.read_kitti_calib(swapped)
  short = write(tmp_path, "c.txt", "P2: 1 2 3\nP3: 1 2 3\n")
  with pytest.raises(ValueError, match=r"c\.txt: P2 has 3 values"):
    cameras.read_kitti_calib(short)
  with pytest.raises(FileNotFoundError, match="missing.txt"):
    cameras.read_kitti_calib(str(tmp_path / "missing.txt"))


def test_parse_camera():
  assert cameras.parse_camera("700, 600,180,0.5") == geometry.Camera(700, 600, 180, 0.5)
  with pytest.raises(ValueError, match="four numbers"):
    cameras.parse_camera("700,600,180")
  with pytest.raises(ValueError, match="four numbers"):
    cameras.parse_camera("700,600,180,x")


def test_spec_from_args_picks_the_camera_and_keeps_the_checkpoint_height(tmp_path):
  c = config_lib.base_config()
  base = cameras.spec_from_args(c)
  assert base.source == "checkpoint config" and base.size == (512, 288) and base.height == 1.5
  given = cameras.spec_from_args(c, camera="700,600,180,0.5", pitch_deg=2.0)
  assert given.camera == geometry.Camera(700, 600, 180, 0.5) and given.size is None
  assert (given.height, given.pitch_deg, given.source) == (1.5, 2.0, "--camera")
  calib = cameras.spec_from_args(c, calib=write(tmp_path, "k.txt", RAW_CALIB), camera_height=1.65)
  assert calib.height == 1.65 and calib.source.startswith("calib ") and calib.camera.f == 700.0
  with pytest.raises(ValueError, match="not both"):
    cameras.spec_from_args(c, camera="1,2,3,4", calib="k.txt")


def test_validate_spec_names_the_value():
  ok = cameras.CameraSpec(CAM)
  cameras.validate_spec(ok)
  for kw, match in ((dict(height=-1.5), "height -1.5 m must be positive"),
                    (dict(pitch_deg=50.0), r"pitch 50.0 deg is outside \(-45, 45\)"),
                    (dict(camera=geometry.Camera(-3.0, 32, 16, 0.2)), "f=-3.0 px .* positive"),
                    (dict(camera=geometry.Camera(22.4, math.nan, 16, 0.2)), "cx not finite")):
    with pytest.raises(cameras.CameraError, match=match):
      cameras.validate_spec(cameras.CameraSpec(**(dict(camera=CAM) | kw)))


def test_camera_at_input_scales_with_the_image_and_refuses_another_aspect():
  spec = cameras.CameraSpec(CAM, (64, 32), source="checkpoint config")
  assert cameras.camera_at_input(spec, 128, 64) == geometry.Camera(44.8, 64.0, 32.0, 0.2)
  assert cameras.camera_at_input(cameras.CameraSpec(CAM), 100, 20) is CAM   # no size: as given
  with pytest.raises(cameras.CameraError, match="stated for 64x32, another aspect ratio"):
    cameras.camera_at_input(spec, 100, 32)


# ----------------------------------------------------------------------------- ground geometry


def test_level_projection_is_geometry_project_points():
  x, y = geometry.bev_cell_points(GRID)
  u, v, depth, d = cameras.project_ground(CAM, GRID, x, y, 1.5)
  u0, v0, d0 = geometry.project_points(CAM, GRID, x, y, 0.0, 1.5)
  np.testing.assert_allclose(np.stack([u, v, d]), np.stack([u0, v0, d0]), rtol=1e-12)
  np.testing.assert_allclose(depth, x - GRID.ext_x)
  # fy only moves rows, about cy
  _, v_fy, _, _ = cameras.project_ground(CAM, GRID, x, y, 1.5, fy=11.2)
  np.testing.assert_allclose(v_fy - CAM.cy, (v0 - CAM.cy) * 0.5, rtol=1e-12)


def test_pitched_projection_closed_form():
  """A camera pitched down by t sees the ground point straight ahead at distance h / tan(t)
  on its optical axis (v = cy), and the ground rises in the image (smaller v) as t grows."""
  t = 10.0
  x_axis = GRID.ext_x + 1.5 / math.tan(math.radians(t))
  u, v, depth, d = cameras.project_ground(CAM, GRID, x_axis, GRID.ext_y, 1.5, t)
  assert (u, v) == pytest.approx((CAM.cx, CAM.cy))
  assert depth == pytest.approx(math.hypot(x_axis - GRID.ext_x, 1.5))
  assert d == pytest.approx(CAM.f * CAM.tx / depth)
  x, y = geometry.bev_cell_points(GRID)
  assert (cameras.project_ground(CAM, GRID, x, y, 1.5, 4.0)[1]
          < cameras.project_ground(CAM, GRID, x, y, 1.5, 0.0)[1]).all()


@pytest.mark.parametrize("pitch, fy", [(0.0, None), (4.0, None), (-3.0, 15.0), (6.0, 30.0)])
def test_ground_homography_maps_each_projected_cell_to_its_warp_pixel(pitch, fy):
  """geometry.ground_homography (the one ground geometry) agrees with the pitched projection:
  the image point of cell (Y, X) maps to warp pixel (n-1-Y, X)."""
  m = geometry.ground_homography(CAM, GRID, 1.5, pitch_deg=pitch, fy=fy)
  x, y = geometry.bev_cell_points(GRID)
  u, v, depth, _ = cameras.project_ground(CAM, GRID, x, y, 1.5, pitch, fy)
  assert (depth > 0).all()
  q = np.einsum("ij,jyx->iyx", m, np.stack([u, v, np.ones_like(u)]))
  yy, xx = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
  np.testing.assert_allclose(q[0] / q[2], 15 - yy, atol=1e-6)
  np.testing.assert_allclose(q[1] / q[2], xx, atol=1e-6)


def test_level_homography_keeps_its_values_bit_for_bit():
  """pitch 0 and fy None are today's matrix exactly (the datasets' top_ipm_m and the model's
  parity depend on it): the formula written out here, compared byte for byte."""
  rng = np.random.default_rng(0)
  for _ in range(20):
    cam = geometry.Camera(*rng.uniform([10, 5, 5, 0.05], [800, 600, 300, 1.0]))
    grid = geometry.BEVGrid(1 + rng.uniform(0, 3), 40, -19, 19, int(rng.integers(8, 129)),
                            rng.uniform(0, 1), rng.uniform(-1, 1))
    h = rng.uniform(0.5, 3.0)
    g2i = np.array([[cam.cx, cam.f, 0.0], [cam.cy - cam.f * 0.0, -cam.f * 0.0, -cam.f * -h],
                    [1.0, 0.0, 0.0]])
    a0 = grid.ymin - grid.ext_y + grid.dy * (grid.n - 1)
    w2g = np.array([[0.0, grid.dx, grid.xmin - grid.ext_x], [-grid.dy, 0.0, a0], [0, 0, 1.0]])
    want = np.linalg.inv(g2i @ w2g)
    want = want / want[2, 2]
    assert geometry.ground_homography(cam, grid, h).tobytes() == want.tobytes()
    assert geometry.ground_homography(cam, grid, h, pitch_deg=0.0, fy=None).tobytes() == want.tobytes()


def test_field_of_view_and_grid_outline():
  in_view, disp = cameras.field_of_view(CAM, GRID, 64, 32, 1.5)
  x, y = geometry.bev_cell_points(GRID)
  u, v, d = geometry.project_points(CAM, GRID, x, y, 0.0, 1.5)
  np.testing.assert_array_equal(in_view, (u >= 0) & (u < 64) & (v >= 0) & (v < 32))
  np.testing.assert_allclose(disp, d)
  # tilted up by 30 degrees, the near cells fall behind the horizon: out of view
  up, _ = cameras.field_of_view(CAM, GRID, 64, 32, 1.5, -30.0)
  assert up.sum() < in_view.sum()
  lines = cameras.grid_outline_points(CAM, GRID, 1.5)
  assert len(lines) == 4              # every edge in front of the camera: nothing cut
  near = lines[-1]                    # the near edge x = xmin, lateral ymax -> ymin
  _, v_near, _ = geometry.project_points(CAM, GRID, GRID.xmin, 0.0, 0.0, 1.5)
  assert all(abs(v - v_near) < 1e-6 for _, v in near)
  assert near[0][0] > near[-1][0]     # right to left in the image
