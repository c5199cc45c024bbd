"""Closed-form checks of the camera, BEV-grid, stereo-table and IPM conventions."""
import os

import numpy as np
import pytest

from sbevnet_jax import geometry as G
from sbevnet_jax.predict import cameras

CAM = G.CARLA_CAMERA
GRID = G.BEVGrid(1.0, 39.0, -19.0, 19.0, 100, 0.9, -0.1)
W, H, MAXD, HEIGHT = 512, 288, 64, 1.5
FIXTURE = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "parity", "carla")


def test_depth_disparity_round_trip():
  z = np.array([1.0, 2.5, 10.0, 40.0])
  d = G.depth_to_disparity(z, CAM.f, CAM.tx)
  np.testing.assert_allclose(d, CAM.f * CAM.tx / z)
  np.testing.assert_allclose(G.disparity_to_depth(d, CAM.f, CAM.tx), z)


def test_cell_points_lower_edges_and_cell_of_round_trip():
  x, y = G.bev_cell_points(GRID)
  assert x.shape == y.shape == (100, 100)
  assert x[0, 0] == 1.0 and y[0, 0] == -19.0                 # row 0 far left, col 0 nearest
  np.testing.assert_allclose(x[0, 1] - x[0, 0], 0.38)        # columns step in depth
  np.testing.assert_allclose(y[1, 0] - y[0, 0], 0.38)        # rows step laterally
  yy, xx = GRID.cell_of(x + 0.19, y + 0.19)                  # cell centres fall in their cell
  np.testing.assert_array_equal(yy, np.arange(100)[:, None] + 0 * xx)
  np.testing.assert_array_equal(xx, np.arange(100)[None, :] + 0 * yy)


def test_grid_rejects_range_behind_camera():
  with pytest.raises(ValueError, match="xmin=0.5"):
    G.BEVGrid(0.5, 39.0, -19.0, 19.0, 100, 0.9, -0.1)


def test_camera_scaling_keeps_projection():
  small = CAM.scaled(0.5, 0.5)
  x, y = 12.0, 3.0
  u, v, d = G.project_points(CAM, GRID, x, y, 0.0, HEIGHT)
  us, vs, ds = G.project_points(small, GRID, x, y, 0.0, HEIGHT)
  np.testing.assert_allclose([us, vs, ds], [u / 2, v / 2, d / 2])
  with pytest.raises(ValueError, match="aspect"):
    CAM.scaled(0.5, 0.4)


def _table_read_positions(idx, w, n_cols):
  """Recovers the (row, col) index position a bilinear table reads from its first tap."""
  r0, c0 = idx[:, 0] // n_cols, idx[:, 0] % n_cols
  tot = np.maximum(w.sum(-1), 1e-12)
  fr = (w[:, 2] + w[:, 3]) / tot
  fc = (w[:, 1] + w[:, 3]) / tot
  return r0 + fr, c0 + fc


def test_stereo_table_reproduces_paper_equations():
  idx, w = G.stereo_table(CAM, GRID, W, MAXD)
  full = np.isclose(w.sum(-1), 1.0, atol=1e-6)               # all four taps inside
  assert full.mean() > 0.5
  col_pos, disp_pos = _table_read_positions(idx, w, MAXD)
  u, d = col_pos + 0.5, disp_pos + 0.5                        # index c stands for column c + 0.5
  # paper: lateral x' = (u - cx) Tx / d, depth y' = f Tx / d (from the camera)
  lat = (u - CAM.cx) * CAM.tx / d + GRID.ext_y
  dep = CAM.f * CAM.tx / d + GRID.ext_x
  x, y = G.bev_cell_points(GRID)
  np.testing.assert_allclose(dep[full], x.reshape(-1)[full], rtol=2e-4)
  np.testing.assert_allclose(lat[full], y.reshape(-1)[full], atol=2e-3)


def test_stereo_table_puts_a_point_in_its_cell():
  """A feature at the (column, disparity) of a 3-D point lands in the point's BEV cell."""
  yi, xi = 37, 61                                             # the cell's lower-edge point
  x, y = G.bev_cell_points(GRID)
  u, _, d = G.project_points(CAM, GRID, x[yi, xi], y[yi, xi], 0.7, HEIGHT)   # height irrelevant
  vol = np.zeros((W, MAXD), np.float32)
  u0, d0 = int(np.floor(u - 0.5)), int(np.floor(d - 0.5))
  vol[u0:u0 + 2, d0:d0 + 2] = 1
  idx, w = G.stereo_table(CAM, GRID, W, MAXD)
  bev = (vol.reshape(-1)[idx] * w).sum(-1).reshape(100, 100)
  assert bev[yi, xi] == pytest.approx(1.0, abs=1e-5)
  # every other cell that reads the block lies on the camera ray through the point
  rows, cols = np.nonzero(bev)
  ray_y = (u - CAM.cx) / CAM.f * (x[rows, cols] - GRID.ext_x) + GRID.ext_y
  assert np.abs(ray_y - y[rows, cols]).max() < 3 * GRID.dy
  d_cells = CAM.f * CAM.tx / (x[rows, cols] - GRID.ext_x)     # and within the block's disparities
  i0 = np.floor(d - 0.5)
  assert d_cells.min() > i0 - 0.5 and d_cells.max() < i0 + 2.5


def test_stereo_table_zero_where_disparity_exceeds_max():
  idx, w = G.stereo_table(CAM, GRID, W, MAXD)
  x, _ = G.bev_cell_points(GRID)
  d = CAM.f * CAM.tx / (x - GRID.ext_x)
  far_too_near = (d > MAXD + 0.5).reshape(-1)
  assert far_too_near.any()
  np.testing.assert_array_equal(w[far_too_near], 0)


def test_ground_homography_matches_closed_form_inverse():
  m = G.ground_homography(CAM, GRID, HEIGHT)
  dx, dy = GRID.dx, GRID.dy
  b0, a0 = GRID.xmin - GRID.ext_x, GRID.ymin - GRID.ext_y + dy * (GRID.n - 1)
  m_inv = np.array([[-CAM.f * dy, CAM.cx * dx, CAM.f * a0 + CAM.cx * b0],
                    [0, CAM.cy * dx, CAM.f * HEIGHT + CAM.cy * b0],
                    [0, dx, b0]])
  np.testing.assert_allclose(np.linalg.inv(m_inv) / np.linalg.inv(m_inv)[2, 2], m, rtol=1e-12,
                             atol=1e-15)
  vec = G.ipm_m_vector(m, H, W)
  m2, h2, w2 = G.homography_from_ipm_m(vec)
  assert (h2, w2) == (H, W)
  np.testing.assert_allclose(m2, m, rtol=1e-6, atol=1e-7)


def test_homography_maps_ground_point_to_warp_pixel():
  x, y = G.bev_cell_points(GRID)
  m = G.ground_homography(CAM, GRID, HEIGHT)
  for yi, xi in [(10, 20), (50, 50), (80, 5)]:
    u, v, _ = G.project_points(CAM, GRID, x[yi, xi], y[yi, xi], 0.0, HEIGHT)
    q = m @ np.array([u, v, 1.0])
    np.testing.assert_allclose(q[:2] / q[2], [GRID.n - 1 - yi, xi], atol=1e-9)


def test_ipm_table_reads_the_projected_ground_point():
  """With the reference's normalisation quirk: index = p * size / (size - 1) - 0.5."""
  vec = G.ipm_m_vector(G.ground_homography(CAM, GRID, HEIGHT), H, W)
  idx, w = G.ipm_table(vec.astype(np.float64), GRID.n, H, W)
  rows, cols = _table_read_positions(idx, w, W)
  x, y = G.bev_cell_points(GRID)
  u, v, _ = G.project_points(CAM, GRID, x, y, 0.0, HEIGHT)
  uf, vf = u.reshape(-1), v.reshape(-1)
  inside = (w.sum(-1) > 0.999) & (uf > 2) & (uf < W - 2) & (vf < H - 2)
  assert inside.sum() > 3000
  np.testing.assert_allclose(((cols + 0.5) * (W - 1) / W)[inside], u.reshape(-1)[inside], atol=3e-4)
  np.testing.assert_allclose(((rows + 0.5) * (H - 1) / H)[inside], v.reshape(-1)[inside], atol=3e-4)


def _render_ground_texture(cam, grid, w, h, height, tex):
  """Left image of a textured ground plane (sky = 0): texture of the ray's ground point."""
  cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
  below = rows > cam.cy + 1e-6
  depth = np.where(below, cam.f * height / np.maximum(rows - cam.cy, 1e-6), 0)
  x = depth + grid.ext_x
  y = (cols - cam.cx) * depth / cam.f + grid.ext_y
  return np.where(below, tex(x, y), 0.0)


def test_ipm_of_ground_texture_matches_its_bev_picture():
  tex = lambda x, y: np.sin(x * 0.9) + np.cos(y * 0.7) + 0.5 * np.sin(0.3 * x + 0.5 * y)
  img = _render_ground_texture(CAM, GRID, W, H, HEIGHT, tex).astype(np.float32)
  vec = G.ipm_m_vector(G.ground_homography(CAM, GRID, HEIGHT), H, W)
  idx, w = G.ipm_table(vec.astype(np.float64), GRID.n, H, W)
  bev = (img.reshape(-1)[idx] * w).sum(-1).reshape(GRID.n, GRID.n)
  x, y = G.bev_cell_points(GRID)
  truth = tex(x, y)
  near = (w.sum(-1).reshape(GRID.n, GRID.n) > 0.999) & (x < 15)
  corr = np.corrcoef(bev[near], truth[near])[0, 1]
  wrong = np.corrcoef(bev[near], truth.T[near])[0, 1]       # transposed layout: no agreement
  assert corr > 0.95 and abs(wrong) < 0.3, (corr, wrong)


def test_field_of_view_and_check_geometry():
  in_view, disp = cameras.field_of_view(CAM, GRID, W, H, HEIGHT)
  m = in_view & (disp <= MAXD)
  assert m[50, 50] and not m[0, 5] and not m[50, 0]          # far left near: outside the image
  G.check_geometry(CAM, GRID, W, H, MAXD)
  with pytest.raises(ValueError, match="stereo table would be empty"):
    G.check_geometry(G.Camera(179.0, 256.0, 144.0, 50.0), GRID, W, H, MAXD)


@pytest.mark.skipif(not os.path.exists(os.path.join(FIXTURE, "fixture.npz")),
                    reason="parity fixture not beside the checkout")
def test_stereo_grid_bitwise_equal_to_reference():
  ref = np.load(os.path.join(FIXTURE, "fixture.npz"))["aux_stereo_grid"][0]
  np.testing.assert_array_equal(G.stereo_grid(CAM, GRID, W, MAXD), ref)
