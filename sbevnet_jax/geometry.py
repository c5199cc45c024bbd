"""Camera, BEV-grid and warp geometry (pure numpy; table builders also accept `xnp=jnp`).

Frames and conventions (fixed once here; every other module inherits them):

* Vehicle/BEV frame: x forward (m), y lateral, positive to the right as seen in the image,
  z up. The left camera sits at (ext_x, ext_y), `height` metres above a flat ground, looks
  along +x with no pitch or roll; the right camera is `tx` metres to its right (+y).
* Image coordinates are continuous: pixel (column i, row j) covers [i, i+1) x [j, j+1) and its
  centre is (i + 0.5, j + 0.5) (the convention of `align_corners=False` sampling).
  A point (x, y, z) projects to  u = cx + f (y - ext_y) / (x - ext_x),
  v = cy + f (height - z) / (x - ext_x), disparity d = f tx / (x - ext_x).
* A BEV array is indexed [..., Y, X] (network order): axis -2 (rows, Y) is lateral, row 0 at
  y = ymin (far left); axis -1 (columns, X) is depth, column 0 at x = xmin (nearest). Cell
  (Y, X) stands for its lower-edge point x = xmin + X dx, y = ymin + Y dy (dx = (xmax-xmin)/n).
  The authors' stored PNGs are the transpose (file rows = depth, row 0 nearest).
* The authors' IPM homography M maps a full-resolution image point (u, v) to the pixel
  (q, r) = (n-1-Y, X) of the n x n picture `warp_perspective` writes; it is stored with 2 more
  values as the 11-vector `top_ipm_m` = [M row-major (M[2,2] = 1), image height, image width].

* Feature maps (stride 4) are sampled where the backbone computes them: its stride-2 layers
  (3x3 convs with padding 1, 1x1 shortcuts) compute output o from input index 2o, so feature
  index o is centred on image pixel 4o, i.e. on the continuous point 4o + 0.5
  (`feature_index`). The stereo-BEV map [W, max_disp] is the x4 `align_corners=True`
  upsample of the [W/4, max_disp/4] (column, disparity level) plane; level l is disparity 4l.
  With `exact=True` the tables below follow these conventions exactly; the default reproduces
  the reference's two slips (docs/geometry.md).

A *sampling table* is `(idx, w)`: `idx` int32 [P, 4] flat indices into a source image of
shape [rows, cols] (row-major), `w` float32 [P, 4] bilinear weights, taps outside the source
carrying weight 0 (and a clamped, harmless index). `sampling.apply_table` applies it.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np


@dataclasses.dataclass(frozen=True)
class Camera:
  """Rectified stereo pinhole camera: focal length and principal point in pixels, baseline in m."""
  f: float
  cx: float
  cy: float
  tx: float

  @classmethod
  def from_config(cls, g: Any) -> Camera:
    return cls(float(g.f), float(g.cx), float(g.cy), float(g.tx))

  @classmethod
  def from_array(cls, a) -> Camera:
    a = np.asarray(a, np.float64).reshape(-1)
    if a.shape != (4,):
      raise ValueError(f"a camera is 4 values [f, cx, cy, tx], got shape {a.shape}")
    return cls(*map(float, a))

  def as_array(self) -> np.ndarray:
    return np.array([self.f, self.cx, self.cy, self.tx], np.float32)

  def scaled(self, sx: float, sy: float) -> Camera:
    """The camera of the image resized by (sx, sy) (continuous pixel convention)."""
    if abs(sx - sy) > 1e-3 * max(sx, sy):
      raise ValueError(f"resize changes the aspect ratio (sx={sx:.5f}, sy={sy:.5f}); fx=fy=f "
                       "would no longer hold")
    return Camera(self.f * sx, self.cx * sx, self.cy * sy, self.tx)


@dataclasses.dataclass(frozen=True)
class BEVGrid:
  """n x n BEV grid over depth [xmin, xmax) and lateral [ymin, ymax); camera at (ext_x, ext_y)."""
  xmin: float
  xmax: float
  ymin: float
  ymax: float
  n: int
  ext_x: float = 0.0
  ext_y: float = 0.0

  def __post_init__(self):
    if self.n < 1:
      raise ValueError(f"BEV grid: n_hmap must be positive, got {self.n}")
    if not (self.xmax > self.xmin and self.ymax > self.ymin):
      raise ValueError(f"BEV grid: empty range x [{self.xmin}, {self.xmax}), "
                       f"y [{self.ymin}, {self.ymax})")
    if self.xmin <= self.ext_x:
      raise ValueError(f"BEV grid: xmin={self.xmin} m is not in front of the camera at "
                       f"camera_ext_x={self.ext_x} m; the stereo and IPM warps need depth > 0")

  @classmethod
  def from_config(cls, g: Any) -> BEVGrid:
    return cls(float(g.xmin), float(g.xmax), float(g.ymin), float(g.ymax), int(g.n_hmap),
               float(g.camera_ext_x), float(g.camera_ext_y))

  @property
  def dx(self) -> float:
    return (self.xmax - self.xmin) / self.n

  @property
  def dy(self) -> float:
    return (self.ymax - self.ymin) / self.n

  def cell_of(self, x, y):
    """(Y, X) integer cell containing the metric point(s) (x, y); may fall outside [0, n)."""
    return (np.floor((np.asarray(y) - self.ymin) / self.dy).astype(np.int64),
            np.floor((np.asarray(x) - self.xmin) / self.dx).astype(np.int64))


# CARLA's rig as the authors render it (their README's training command): the camera at
# 512 x 288 px, the BEV grid and the left camera's place in it, its height above the ground.
# The one place these numbers are written; configs, the renderer and the model read them here.
CARLA_IMAGE_SIZE = (512, 288)
CARLA_CAMERA = Camera(179.2531, 256.0, 144.0, 0.2)
CARLA_GRID = BEVGrid(1.0, 39.0, -19.0, 19.0, 100, 0.9, -0.1)
CARLA_CAMERA_HEIGHT = 1.5


def bev_cell_points(grid: BEVGrid):
  """Lower-edge metric points of every cell.

  Returns:
    (x, y): float64 [n, n] arrays indexed [Y, X]; x depth, y lateral (m, vehicle frame).
  """
  idx = np.arange(grid.n, dtype=np.float64)
  x = grid.xmin + (grid.xmax - grid.xmin) * idx / grid.n
  y = grid.ymin + (grid.ymax - grid.ymin) * idx / grid.n
  shape = (grid.n, grid.n)
  return np.broadcast_to(x[None, :], shape), np.broadcast_to(y[:, None], shape)


def depth_to_disparity(depth, f, tx):
  """Disparity (px) of a point at `depth` metres in front of the camera: d = f tx / z."""
  return f * tx / depth


def disparity_to_depth(disp, f, tx):
  """Depth (m) of disparity `disp` (px): z = f tx / d."""
  return f * tx / disp


def project_points(cam: Camera, grid: BEVGrid, x, y, z=0.0, height: float = 1.5):
  """Projects vehicle-frame points into the left image.

  Args:
    x, y, z: float arrays (broadcastable), metres, vehicle frame (z up, ground at z = 0).
    height: camera height above the ground (m).
  Returns:
    (u, v, d): continuous image column, row (px) and disparity (px).
  """
  depth = np.asarray(x, np.float64) - grid.ext_x
  u = cam.cx + cam.f * (np.asarray(y, np.float64) - grid.ext_y) / depth
  v = cam.cy + cam.f * (height - np.asarray(z, np.float64)) / depth
  return u, v, depth_to_disparity(depth, cam.f, cam.tx)


# --------------------------------------------------------------------------- bilinear tables


def bilinear_table(rows, cols, n_rows: int, n_cols: int, xnp=np):
  """Bilinear taps for reading a [n_rows, n_cols] source at index positions (rows, cols).

  Index position p means: integer p is the centre of source element p (so a continuous pixel
  coordinate c reads at p = c - 0.5). Taps outside the source get weight 0 (zero padding, the
  semantics of `grid_sample(padding_mode='zeros')`).

  Args:
    rows, cols: float32 [P] index positions along the source's row / column axis.
  Returns:
    idx: int32 [P, 4] flat indices r * n_cols + c of taps (r0c0, r0c1, r1c0, r1c1).
    w: float32 [P, 4] weights.
  """
  rows = xnp.asarray(rows, xnp.float32)
  cols = xnp.asarray(cols, xnp.float32)
  r0f, c0f = xnp.floor(rows), xnp.floor(cols)
  fr, fc = rows - r0f, cols - c0f
  r0, c0 = r0f.astype(xnp.int32), c0f.astype(xnp.int32)
  taps_idx, taps_w = [], []
  for dr, wr in ((0, 1 - fr), (1, fr)):
    for dc, wc in ((0, 1 - fc), (1, fc)):
      r, c = r0 + dr, c0 + dc
      inside = (r >= 0) & (r < n_rows) & (c >= 0) & (c < n_cols)
      taps_idx.append(xnp.where(inside, r * n_cols + c, 0))
      taps_w.append(xnp.where(inside, wr * wc, 0.0).astype(xnp.float32))
  return (xnp.stack(taps_idx, -1).astype(xnp.int32), xnp.stack(taps_w, -1).astype(xnp.float32))


def _grid_sample_pos(g, size: int, xnp=np):
  """torch grid_sample (align_corners=False) index position of normalised coordinate g, float32."""
  g = xnp.asarray(g, xnp.float32)
  return ((g + xnp.float32(1)) * xnp.float32(size) - xnp.float32(1)) / xnp.float32(2)


# --------------------------------------------------------------------------- exact positions


FEATURE_STRIDE = 4   # the backbone's output stride (feature map = image / 4)


def feature_index(p, stride: int = FEATURE_STRIDE):
  """Index position, in a stride-`stride` feature map, of the continuous image coordinate p.

  The backbone's stride-2 layers compute output o from input index 2o (3x3 kernels with
  padding 1 are centred on it, the 1x1 stride-2 shortcuts read it), so feature index o is
  centred on image pixel stride*o, whose centre is the continuous point stride*o + 0.5:
  position (p - 0.5) / stride. With stride 1 this is the image's own convention p - 0.5.
  (Reading the feature pixel as the stride x stride block [4o, 4o+4) would put it at 4o + 2,
  1.5 image pixels off what the layers compute; docs/geometry.md.)
  """
  return (p - 0.5) / stride


def align_corners_index(pos, n_in: int, n_out: int):
  """Index position in the `align_corners=True` resize n_in -> n_out of input position pos.

  Output index o holds input position o (n_in - 1) / (n_out - 1); inverted.
  """
  if n_in < 2 or n_out < 2:
    raise ValueError(f"align_corners resize {n_in} -> {n_out}: both sizes must be >= 2")
  return pos * ((n_out - 1) / (n_in - 1))


def exact_stereo_positions(d, u, image_w: int, max_disp: int):
  """Index positions (column, disparity) in the stereo-BEV map [W, max_disp] of the scene
  point seen at continuous left-image column u with disparity d (px).

  The map is the x4 align_corners=True upsample of the (column/4, level) plane: quarter
  column c is centred on image column 4c + 0.5 (`feature_index`), level l compares F_L(c)
  with F_R(c - l), i.e. disparity 4l full-resolution pixels.
  """
  w4, levels = image_w // FEATURE_STRIDE, max_disp // FEATURE_STRIDE
  col = align_corners_index(feature_index(u), w4, image_w)
  disp = align_corners_index(d / FEATURE_STRIDE, levels, max_disp)
  return col, disp


# --------------------------------------------------------------------------- stereo table


def stereo_grid(cam: Camera, grid: BEVGrid, image_w: int, max_disp: int) -> np.ndarray:
  """The reference's normalised stereo-BEV grid (float64 maths rounded to float32).

  For cell (Y, X) with depth z = x - ext_x: d = f tx / z (the paper's y' = f Tx / d read
  backwards), u = cx + d (y - ext_y) / tx (the paper's x' = (u - cx) Tx / d), and
  grid[Y, X] = (d / (max_disp/2) - 1, u / (W/2) - 1).

  Returns: float32 [n, n, 2]; [..., 0] disparity coordinate, [..., 1] image-column coordinate.
  """
  x, y = bev_cell_points(grid)
  return _normalised_grid(cam.f, cam.cx, cam.tx, x - grid.ext_x, y - grid.ext_y, image_w,
                          max_disp, np).astype(np.float32)


def _normalised_grid(f, cx, tx, depth, lat, image_w: int, max_disp: int, xnp):
  """The stereo-BEV grid's maths, in the precision of its inputs (`stereo_grid`: float64
  numpy, rounded after; `stereo_grid_xnp`: float32 in the graph): d = f / (depth / tx),
  u = d (lat / tx) + cx, normalised to [-1, 1] by max_disp / 2 and image_w / 2."""
  d = f / (depth / tx)
  u = d * (lat / tx) + cx
  return xnp.stack([d / (max_disp / 2) - 1, u / (image_w / 2) - 1], -1)


def stereo_table_from_grid(g, image_w: int, max_disp: int, xnp=np):
  """Sampling table into the stereo-BEV volume [W (image column), max_disp (disparity)].

  Args:
    g: float32 [..., n, n, 2] grid from `stereo_grid` (or its in-graph twin).
  Returns:
    (idx, w): [..., n*n, 4]; flat index = column * max_disp + disparity.
  """
  lead = g.shape[:-1]
  disp_pos = _grid_sample_pos(g[..., 0], max_disp, xnp).reshape(-1)
  col_pos = _grid_sample_pos(g[..., 1], image_w, xnp).reshape(-1)
  idx, w = bilinear_table(col_pos, disp_pos, image_w, max_disp, xnp)
  n_cells = lead[-2] * lead[-1]
  return idx.reshape(lead[:-2] + (n_cells, 4)), w.reshape(lead[:-2] + (n_cells, 4))


@functools.lru_cache(maxsize=64)
def stereo_table(cam: Camera, grid: BEVGrid, image_w: int, max_disp: int, exact: bool = False):
  """Cached numpy stereo table for one camera. Keyed on everything it depends on (unlike the
  reference's cache, which is keyed on the camera alone). Returns (idx [n*n,4], w [n*n,4]).

  exact=False: the reference's grid (bitwise). exact=True: each cell's ground point (depth
  z = x - ext_x, disparity d = f tx / z, column u = cx + f (y - ext_y) / z, float64) read
  where the upsampled map holds it (`exact_stereo_positions`).
  """
  if not exact:
    return stereo_table_from_grid(stereo_grid(cam, grid, image_w, max_disp), image_w, max_disp)
  x, y = bev_cell_points(grid)
  z = x - grid.ext_x
  d = depth_to_disparity(z, cam.f, cam.tx)
  u = cam.cx + cam.f * (y - grid.ext_y) / z
  col, disp = exact_stereo_positions(d, u, image_w, max_disp)
  return bilinear_table(col.reshape(-1), disp.reshape(-1), image_w, max_disp)


def stereo_grid_xnp(cams, grid: BEVGrid, image_w: int, max_disp: int, xnp):
  """`stereo_grid` for a batch of cameras inside jit (float32 maths).

  Args:
    cams: float32 [B, 4] (f, cx, cy, tx).
  Returns: float32 [B, n, n, 2].
  """
  x, y = bev_cell_points(grid)
  depth = xnp.asarray((x - grid.ext_x).astype(np.float32))[None]
  lat = xnp.asarray((y - grid.ext_y).astype(np.float32))[None]
  f, cx, tx = (cams[:, i, None, None] for i in (0, 1, 3))
  return _normalised_grid(f, cx, tx, depth, lat, image_w, max_disp, xnp)


def stereo_table_xnp(cams, grid: BEVGrid, image_w: int, max_disp: int, xnp, exact: bool = False):
  """Per-sample stereo tables inside jit: `stereo_table` for a batch of cameras [B, 4].

  Returns (idx, w): [B, n*n, 4]. exact=False is the reference's float32 grid path.
  """
  if not exact:
    g = stereo_grid_xnp(cams, grid, image_w, max_disp, xnp)
    return stereo_table_from_grid(g, image_w, max_disp, xnp=xnp)
  x, y = bev_cell_points(grid)
  depth = xnp.asarray((x - grid.ext_x).astype(np.float32))[None]
  lat = xnp.asarray((y - grid.ext_y).astype(np.float32))[None]
  f, cx, tx = (cams[:, i, None, None] for i in (0, 1, 3))
  col, disp = exact_stereo_positions(depth_to_disparity(depth, f, tx), cx + f * lat / depth,
                                     image_w, max_disp)
  b = cams.shape[0]
  idx, w = bilinear_table(col.reshape(-1), disp.reshape(-1), image_w, max_disp, xnp)
  return idx.reshape(b, -1, 4), w.reshape(b, -1, 4)


# --------------------------------------------------------------------------- IPM


def ground_homography(cam: Camera, grid: BEVGrid, height: float = 1.5, plane=None,
                      pitch_deg: float = 0.0, fy: float | None = None) -> np.ndarray:
  """The authors' IPM homography M: image point (u, v) -> warp pixel (q, r) = (n-1-Y, X).

  Args:
    height: camera height above a flat ground (m); used when `plane` is None.
    plane: optional (a, b, c): ground z = a x + b y + c in camera-centred vehicle axes (x
      forward from the camera, y right, z up); flat ground is (0, 0, -height).
    pitch_deg: the camera tilted down by this angle (degrees, + = down) about its lateral
      axis; the BEV cells stay on the ground of the (level) vehicle frame. 0 (the default):
      the level camera of the module docstring, the matrix the datasets and the model use.
    fy: vertical focal length (px) of an image resized with another vertical factor than
      its horizontal one; None: f (square pixels).
  Returns: float64 (3, 3), normalised so that M[2, 2] = 1.
  """
  a, b, c = (0.0, 0.0, -float(height)) if plane is None else map(float, plane)
  fy = cam.f if fy is None else float(fy)
  # ground point (x, y) relative to the camera -> homogeneous image point (u x, v x, x) of
  # the level camera
  g2i = np.array([[cam.cx, cam.f, 0.0],
                  [cam.cy - fy * a, -fy * b, -fy * c],
                  [1.0, 0.0, 0.0]])
  if pitch_deg:
    # A pitched camera sees the level camera's image through K R K^-1, R the rotation about
    # the camera's x (right) axis: depth' = depth cos t + down sin t, down' = down cos t -
    # depth sin t (camera axes right, down, forward).
    t = np.radians(float(pitch_deg))
    k = np.array([[cam.f, 0.0, cam.cx], [0.0, fy, cam.cy], [0.0, 0.0, 1.0]])
    r = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(t), -np.sin(t)], [0.0, np.sin(t), np.cos(t)]])
    g2i = k @ r @ np.linalg.inv(k) @ g2i
  # warp pixel (q, r) -> ground point: x = b0 + r dx, y = a0 - q dy
  b0 = grid.xmin - grid.ext_x
  a0 = grid.ymin - grid.ext_y + grid.dy * (grid.n - 1)
  w2g = np.array([[0.0, grid.dx, b0], [-grid.dy, 0.0, a0], [0.0, 0.0, 1.0]])
  m = np.linalg.inv(g2i @ w2g)
  return m / m[2, 2]


def ipm_m_vector(m: np.ndarray, image_h: int, image_w: int) -> np.ndarray:
  """The authors' 11-value `top_ipm_m`: [M row-major, image height, image width] float32."""
  m = np.asarray(m, np.float64)
  return np.concatenate([(m / m[2, 2]).reshape(9), [image_h, image_w]]).astype(np.float32)


def homography_from_ipm_m(vec):
  """Inverse of `ipm_m_vector`: returns (M float64 (3,3), image_h, image_w)."""
  vec = np.asarray(vec, np.float64).reshape(-1)
  if vec.shape != (11,):
    raise ValueError("top_ipm_m must hold 11 values (3x3 homography, height, width), got "
                     f"{vec.size}")
  return vec[:9].reshape(3, 3), int(round(vec[9])), int(round(vec[10]))


def ipm_table(ipm_m, n: int, src_h: int, src_w: int, xnp=np, *, exact: bool = False,
              stride: int = 1):
  """Sampling table of the IPM warp of a [src_h, src_w] source (image or features).

  exact=False, the reference (torchgeometry 0.1.2 `warp_perspective`): it rescales M to the
  source size (first two columns times s = ipm_m[10] / src_w), warps into an n x n picture
  and flips/transposes it to [Y, X]. Warp pixel (q, r) reads the source at
  p = M_s^-1 (q, r, 1) (dehomogenised); torchgeometry normalises with 2/(size-1) but samples
  with align_corners=False, so the index position read is p * size / (size - 1) - 0.5 per
  axis: up to one source pixel right of / below p.

  exact=True: warp pixel (q, r) = cell (Y, X)'s lower-edge ground point, p = M^-1 (q, r, 1)
  in the image M was made for (width ipm_m[10]), rescaled to the network image
  (width src_w * stride), is read at `feature_index(p, stride)` = (p - 0.5) / stride: the
  image convention for the image itself (stride 1; what the synthetic `top_ipm` files and
  the predictor's RGB IPM use), the backbone's sample positions for its features (stride 4).
  As in the reference, nothing tests for cells behind the camera (M fixes p only up to
  sign; a level camera sees every cell of the grid ahead of it).

  Args:
    ipm_m: float [..., 11] authors' vectors (a leading batch axis is allowed).
    src_h, src_w: size of the sampled image (full-resolution image or quarter-res features).
    stride: exact only: network-image pixels per source pixel (1 image, 4 features).
  Returns:
    (idx, w): [..., n*n, 4] tables into the flattened [src_h, src_w] source, cells in [Y, X]
    order.
  """
  ipm_m = xnp.asarray(ipm_m)
  lead = ipm_m.shape[:-1]
  m = ipm_m[..., :9].reshape(lead + (3, 3))
  if exact:
    return _exact_ipm_table(ipm_m, m, n, src_h, src_w, stride, xnp)
  s = ipm_m[..., 10] / src_w
  col_scale = xnp.stack([s, s, xnp.ones_like(s)], -1)[..., None, :]
  m_inv = xnp.linalg.inv(m * col_scale)                    # [..., 3, 3]
  yy, xx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")   # cell (Y, X)
  pts = np.stack([n - 1 - yy, xx, np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float64)
  if xnp is not np:
    pts = xnp.asarray(pts, m_inv.dtype)
  p = xnp.einsum("...ij,pj->...pi", m_inv, pts)            # [..., n*n, 3]
  px, py = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
  cols = px * (src_w / (src_w - 1)) - 0.5
  rows = py * (src_h / (src_h - 1)) - 0.5
  idx, w = bilinear_table(rows.reshape(-1), cols.reshape(-1), src_h, src_w, xnp)
  return idx.reshape(lead + (n * n, 4)), w.reshape(lead + (n * n, 4))


def _exact_ipm_table(ipm_m, m, n, src_h, src_w, stride, xnp):
  lead = ipm_m.shape[:-1]
  m_inv = xnp.linalg.inv(m)                                 # [..., 3, 3]
  yy, xx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")   # cell (Y, X)
  pts = np.stack([n - 1 - yy, xx, np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float64)
  if xnp is not np:
    pts = xnp.asarray(pts, m_inv.dtype)
  p = xnp.einsum("...ij,pj->...pi", m_inv, pts)            # [..., n*n, 3]
  scale = (src_w * stride / ipm_m[..., 10])[..., None]     # M's image -> network image
  cols = feature_index(p[..., 0] / p[..., 2] * scale, stride)
  rows = feature_index(p[..., 1] / p[..., 2] * scale, stride)
  idx, w = bilinear_table(rows.reshape(-1), cols.reshape(-1), src_h, src_w, xnp)
  return idx.reshape(lead + (n * n, 4)), w.reshape(lead + (n * n, 4))


def rgb_ipm_table(m: np.ndarray, n: int, image_h: int, image_w: int, valid=None):
  """Sampling table of the RGB IPM picture, as the datasets' `top_ipm` files are made.

  Warp pixel (q, r) = (n-1-Y, X) reads the left image at the continuous point M^-1 (q, r, 1),
  bilinearly at index position (u - 0.5, v - 0.5), black outside: what
  `cv2.warpPerspective(left, M @ translate(0.5, 0.5), (n, n))` computes (the synthetic writer's
  `ipm_picture`): `ipm_table(..., exact=True, stride=1)` plus `valid`, whatever
  `model.exact_geometry` says. The default `ipm_table` reproduces torchgeometry's
  normalisation quirk of the network's *feature* warp, which the stored IPM pictures do not have.

  Args:
    m: float64 (3, 3) homography for an image of size image_w x image_h.
    valid: optional bool [n, n] ([Y, X]); cells outside it read nothing (behind the camera).
  Returns: (idx int32 [n*n, 4], w float32 [n*n, 4]) into the flattened [image_h, image_w] image.
  """
  yy, xx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")          # cell (Y, X)
  pts = np.stack([n - 1 - yy, xx, np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float64)
  p = pts @ np.linalg.inv(np.asarray(m, np.float64)).T
  with np.errstate(divide="ignore", invalid="ignore"):
    u, v = p[:, 0] / p[:, 2] - 0.5, p[:, 1] / p[:, 2] - 0.5
  ok = np.isfinite(u) & np.isfinite(v)
  if valid is not None:
    ok &= np.asarray(valid, bool).reshape(-1)
  u, v = np.where(ok, u, -10.0), np.where(ok, v, -10.0)                    # outside: weight 0
  return bilinear_table(v, u, image_h, image_w)


def cell_disparities(cam: Camera, grid: BEVGrid, image_w: int):
  """(d float64 [n, n], in_columns bool [n, n]): each cell's disparity f tx / depth (px) and
  whether its image column u = cx + f (y - ext_y) / depth lies inside [0, image_w)."""
  x, y = bev_cell_points(grid)
  depth = x - grid.ext_x
  with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
    d = depth_to_disparity(depth, cam.f, cam.tx)
    u = cam.cx + cam.f * (y - grid.ext_y) / depth
  return d, np.isfinite(u) & (u >= 0) & (u < image_w)


def check_geometry(cam: Camera, grid: BEVGrid, image_w: int, image_h: int, max_disp: int,
                   exact: bool = False, in_view=None) -> None:
  """Raises ValueError naming the values when the stereo path cannot use the camera: no BEV
  cell inside the image, every cell's disparity beyond `max_disp` (an empty stereo table; the
  one place that refusal is made), or every cell's disparity below one disparity level
  (`FEATURE_STRIDE` px: the cost volume's max_disp/4 levels are that far apart, so no depth
  is resolved); with `exact`, also when the x4 align_corners upsample has fewer than 2
  samples per axis. `in_view` (bool [n, n], default every cell): the cells the camera sees
  (a tilted or raised camera sees fewer); the table is empty when none of them is usable. The
  message gives the disparity range over the cells inside the image."""
  if not (cam.f > 0 and cam.tx > 0):
    raise ValueError(f"camera: f={cam.f} and tx={cam.tx} must be positive")
  if exact:
    for name, v in (("geometry.max_disp", max_disp), ("geometry.image_w", image_w)):
      if v // FEATURE_STRIDE < 2:
        raise ValueError(f"{name}={v}: model.exact_geometry needs at least 2 quarter-resolution "
                         f"samples ({name} >= 8) to place the upsampled stereo-BEV axis")
  where = f"BEV cell of x [{grid.xmin}, {grid.xmax}) y [{grid.ymin}, {grid.ymax})"
  cam_txt = f"camera f={cam.f}, cx={cam.cx}, tx={cam.tx}"
  d, in_cols = cell_disparities(cam, grid, image_w)
  seen = in_cols if in_view is None else in_cols & np.asarray(in_view, bool)
  if not seen.any():
    raise ValueError(f"{cam_txt}: no {where} falls inside the {image_w}-px-wide image; the "
                     "stereo table would be empty")
  lo, hi = float(d[seen].min()), float(d[seen].max())
  _, w = stereo_table(cam, grid, image_w, max_disp, exact)
  if not np.any((w.sum(-1) > 0).reshape(d.shape) & seen):
    raise ValueError(
        f"{cam_txt}: no {where} falls inside the {image_w}-px-wide image with disparity "
        f"<= max_disp={max_disp} (the {int(seen.sum())} cells inside the image have "
        f"disparities {lo:.3g}..{hi:.3g} px); the stereo table would be empty")
  lo, hi = float(d[in_cols].min()), float(d[in_cols].max())
  if hi < FEATURE_STRIDE:
    raise ValueError(
        f"{cam_txt}: the cells of the BEV grid inside the image have disparities "
        f"{lo:.3g}..{hi:.3g} px, all below one disparity level ({FEATURE_STRIDE} px: the cost "
        f"volume's max_disp/{FEATURE_STRIDE} levels are {FEATURE_STRIDE} px apart), so the "
        "stereo path cannot resolve depth; it needs f x tx / (xmin - camera_ext_x) >= "
        f"{FEATURE_STRIDE} px (a longer focal length or baseline, or a nearer BEV range)")


def homography_problem(m) -> str | None:
  """Why the 3x3 IPM homography `m` is unusable (not finite, singular), or None."""
  m = np.asarray(m, np.float64)
  if m.shape != (3, 3):
    return f"has shape {m.shape}, not (3, 3)"
  if not np.all(np.isfinite(m)):
    return f"is not finite ({np.round(m, 4).tolist()})"
  cond = np.linalg.cond(m)
  if not np.isfinite(cond) or cond > 1e12:
    return f"is singular (condition number {cond:.3g}): the ground plane maps to a line"
  return None
