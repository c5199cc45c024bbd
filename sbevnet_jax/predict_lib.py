"""Prediction on your own stereo pairs: cameras, KITTI calibration, resizing, RGB IPM, checks.

The network's geometry is camera-explicit: the stereo table (BEV cell -> image column and
disparity) and the IPM homography are computed from (f, cx, cy, tx), the camera height (and
pitch) and the BEV grid, so a new camera is a new table, not a new model. This module turns
"two images and a camera" into the batch the model reads (`Setup` + `prepare_batch`), says how
far the camera is from the one the checkpoint was trained with (`camera_warnings`), refuses a
camera that cannot see the BEV grid (`CameraError`), and draws the pictures `predict.py` writes.

Cameras.
* `CameraSpec(camera, size, height, pitch_deg, source)`: intrinsics in the pixels of `size`
  (W, H), or of the input images themselves when `size` is None (`--camera`, `--calib`).
* The checkpoint's camera (`spec_from_config`) is given at the network's input size
  (`geometry.image_w x image_h`) with `geometry.camera_height`, level (pitch 0).
* `read_kitti_calib`: f, cx, cy from P2; the baseline from the P2/P3 translations.

Images of another size: centre-cropped to the network's aspect ratio (only when it differs),
then resized to the network size with PIL's default filter (bicubic, as the dataset reader);
the intrinsics follow (`Resize.camera`: cx, cy shift by the crop, then f, cx scale by
sx = out_w / crop_w and cy by sy = out_h / crop_h, continuous pixel convention).

Pitch (camera tilted down by `pitch_deg` about its lateral axis, over a flat ground): enters
the IPM homography and the field of view exactly; the network's stereo table assumes a level
camera (`geometry.stereo_grid`), so a pitched camera gets a warning that says how far off it is.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import os
import re
from typing import Any, Sequence

import jax
import ml_collections
import numpy as np
from PIL import Image, ImageDraw

from sbevnet_jax import geometry, sampling, viz
from sbevnet_jax.data import authors_format

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")

# Camera-mismatch warning thresholds against the checkpoint's training camera.
REL_TOLERANCES = {"focal length": 0.10, "baseline": 0.10, "height": 0.10}   # relative
PRINCIPAL_POINT_TOLERANCE = 0.05     # fraction of the image width / height
PITCH_TOLERANCE_DEG = 1.0
MIN_VISIBLE_FRACTION = 0.05          # warn when fewer BEV cells than this are in view


class CameraError(ValueError):
  """The camera cannot be used with this checkpoint (the message says why and by how much)."""


# ----------------------------------------------------------------------------- cameras


@dataclasses.dataclass(frozen=True)
class CameraSpec:
  """A stereo camera over a flat ground, as the user states it.

  camera: intrinsics (px) and baseline (m) in the pixels of `size`.
  size: (W, H) the intrinsics refer to; None = the input images' own size.
  height: camera height above the ground (m); pitch_deg: tilt down (degrees, + = down).
  source: where it came from, for messages ("checkpoint config", "--camera", "calib FILE").
  """
  camera: geometry.Camera
  size: tuple[int, int] | None = None
  height: float = 1.5
  pitch_deg: float = 0.0
  source: str = "--camera"


def spec_from_config(config: Any) -> CameraSpec:
  """The checkpoint's training camera: config geometry at the network size, level."""
  g = config.geometry
  return CameraSpec(geometry.Camera.from_config(g), (int(g.image_w), int(g.image_h)),
                    float(g.camera_height), 0.0, "checkpoint config")


def parse_camera(text: str) -> geometry.Camera:
  """'f,cx,cy,tx' (pixels, pixels, pixels, metres) -> Camera; ValueError naming the problem."""
  parts = [p for p in re.split(r"[,\s]+", str(text).strip()) if p]
  try:
    vals = [float(p) for p in parts]
  except ValueError:
    raise ValueError(f"--camera {text!r}: expected four numbers f,cx,cy,tx") from None
  if len(vals) != 4:
    raise ValueError(f"--camera {text!r}: expected four numbers f,cx,cy,tx, got {len(vals)}")
  return geometry.Camera(*vals)


def _calib_matrix(entries: dict, names: Sequence[str], path: str) -> np.ndarray:
  for name in names:
    if name in entries:
      vals = entries[name]
      if len(vals) != 12:
        raise ValueError(f"{path}: {name} has {len(vals)} values, a 3x4 projection matrix needs 12")
      return np.asarray(vals, np.float64).reshape(3, 4)
  raise ValueError(f"{path}: no {' / '.join(names)} line (a KITTI calibration file has "
                   f"'P2: <12 numbers>' and 'P3: <12 numbers>'); found {sorted(entries)}")


def read_calib_entries(path: str) -> dict[str, list[float]]:
  """`key: numbers` lines of a KITTI-style calibration file (non-numeric lines are skipped)."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: calibration file not found")
  out = {}
  with open(path) as f:
    for line in f:
      key, sep, rest = line.partition(":")
      if not sep:
        continue
      try:
        out[key.strip()] = [float(v) for v in rest.split()]
      except ValueError:
        continue                                  # e.g. 'calib_time: 09-Jan-2012 13:57:47'
  return out


def read_kitti_calib(path: str) -> geometry.Camera:
  """Rectified stereo camera from a KITTI calibration file (object `P2`/`P3`, or raw
  `P_rect_02`/`P_rect_03`): f = P2[0,0], cx = P2[0,2], cy = P2[1,2]; each camera's x offset
  is (P[0,3] - cx P[2,3]) / f (P = K [I | t]), and tx = offset(P2) - offset(P3) > 0 (the right
  camera is to the right). Raises ValueError naming the file and the field."""
  entries = read_calib_entries(path)
  p2 = _calib_matrix(entries, ("P2", "P_rect_02"), path)
  p3 = _calib_matrix(entries, ("P3", "P_rect_03"), path)
  f, cx, cy = p2[0, 0], p2[0, 2], p2[1, 2]
  if not f > 0:
    raise ValueError(f"{path}: P2[0,0] = {f} is not a positive focal length")
  if abs(p2[1, 1] - f) > 1e-3 * f:
    raise ValueError(f"{path}: P2 has fx = {f} and fy = {p2[1, 1]}; the network needs square "
                     "pixels (fx = fy)")
  if not np.allclose(p3[:, :3], p2[:, :3], rtol=1e-4, atol=1e-6):
    raise ValueError(f"{path}: P2 and P3 have different intrinsics; the pair is not rectified")
  off2 = (p2[0, 3] - cx * p2[2, 3]) / f
  off3 = (p3[0, 3] - cx * p3[2, 3]) / f
  tx = off2 - off3
  if not tx > 0:
    raise ValueError(f"{path}: P3 is not to the right of P2 (baseline {tx:.4f} m from P2[0,3] = "
                     f"{p2[0, 3]}, P3[0,3] = {p3[0, 3]})")
  return geometry.Camera(float(f), float(cx), float(cy), float(tx))


def validate_spec(spec: CameraSpec) -> None:
  """Refuses values no camera can have (CameraError naming the value)."""
  c = spec.camera
  vals = {"f": c.f, "cx": c.cx, "cy": c.cy, "tx": c.tx, "camera height": spec.height,
          "pitch": spec.pitch_deg}
  bad = [k for k, v in vals.items() if not math.isfinite(v)]
  if bad:
    raise CameraError(f"camera ({spec.source}): {', '.join(bad)} not finite")
  if c.f <= 0 or c.tx <= 0:
    raise CameraError(f"camera ({spec.source}): f={c.f} px and tx={c.tx} m must be positive "
                      "(tx is the baseline; the right camera is tx metres to the right)")
  if spec.height <= 0:
    raise CameraError(f"camera ({spec.source}): height {spec.height} m must be positive "
                      "(metres above a flat ground)")
  if abs(spec.pitch_deg) >= 45:
    raise CameraError(f"camera ({spec.source}): pitch {spec.pitch_deg} deg is outside (-45, 45)")


# ----------------------------------------------------------------------------- resizing


@dataclasses.dataclass(frozen=True)
class Resize:
  """Centre crop of the input to the output aspect ratio (x0, y0, crop_w, crop_h), then a
  resize to (out_w, out_h). The crop is the whole image when the aspect ratios agree."""
  in_w: int
  in_h: int
  x0: int
  y0: int
  crop_w: int
  crop_h: int
  out_w: int
  out_h: int

  @classmethod
  def plan(cls, in_w: int, in_h: int, out_w: int, out_h: int, mode: str = "crop") -> "Resize":
    """mode 'crop': centre crop to the output aspect ratio, then resize (square pixels stay
    square); 'stretch': resize the whole image (fx and fy scale differently)."""
    if in_w < 1 or in_h < 1:
      raise ValueError(f"image size {in_w}x{in_h} is empty")
    if mode not in ("crop", "stretch"):
      raise ValueError(f"--resize={mode!r}: expected 'crop' or 'stretch'")
    if mode == "stretch" or math.isclose(in_w / in_h, out_w / out_h, rel_tol=1e-3):
      return cls(in_w, in_h, 0, 0, in_w, in_h, out_w, out_h)
    if in_w / in_h > out_w / out_h:                       # too wide: crop columns
      cw, ch = min(in_w, round(in_h * out_w / out_h)), in_h
    else:                                                 # too tall: crop rows
      cw, ch = in_w, min(in_h, round(in_w * out_h / out_w))
    return cls(in_w, in_h, (in_w - cw) // 2, (in_h - ch) // 2, cw, ch, out_w, out_h)

  @property
  def identity(self) -> bool:
    return (self.crop_w, self.crop_h, self.x0, self.y0) == (self.out_w, self.out_h, 0, 0) and (
        self.in_w, self.in_h) == (self.out_w, self.out_h)

  @property
  def cropped(self) -> bool:
    return (self.crop_w, self.crop_h) != (self.in_w, self.in_h)

  @property
  def scale(self) -> tuple[float, float]:
    return self.out_w / self.crop_w, self.out_h / self.crop_h

  def camera(self, cam: geometry.Camera) -> geometry.Camera:
    """The camera of the cropped and resized image. f is fx: it scales with the horizontal
    factor (the one disparities and lateral positions live in); fy is `fy(cam)`."""
    sx, sy = self.scale
    return geometry.Camera(cam.f * sx, (cam.cx - self.x0) * sx, (cam.cy - self.y0) * sy, cam.tx)

  def fy(self, cam: geometry.Camera) -> float:
    """The vertical focal length of the resized image: fx unless stretched (a crop to the
    aspect ratio leaves a rounding difference under 1%, ignored)."""
    sx, sy = self.scale
    return cam.f * (sy if abs(sy - sx) > 1e-2 * sx else sx)

  def image(self, img: np.ndarray) -> np.ndarray:
    """uint8 [in_h, in_w, 3] -> uint8 [out_h, out_w, 3] (PIL default filter, as the reader)."""
    if img.shape[:2] != (self.in_h, self.in_w):
      raise ValueError(f"image is {img.shape[1]}x{img.shape[0]}, this resize expects "
                       f"{self.in_w}x{self.in_h}")
    if self.identity:
      return img
    pil = Image.fromarray(img)
    if self.cropped:
      pil = pil.crop((self.x0, self.y0, self.x0 + self.crop_w, self.y0 + self.crop_h))
    return np.asarray(pil.resize((self.out_w, self.out_h)))

  def describe(self) -> str:
    crop = (f"centre crop to {self.crop_w}x{self.crop_h} at ({self.x0}, {self.y0}), "
            if self.cropped else "")
    return f"{self.in_w}x{self.in_h} -> {crop}resize to {self.out_w}x{self.out_h}"


def load_rgb(path: str) -> np.ndarray:
  """An image file as uint8 RGB [H, W, 3] (PIL `.convert('RGB')`, as the dataset reader)."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: image not found")
  try:
    with Image.open(path) as img:
      return np.asarray(img.convert("RGB"))
  except Exception as e:  # PIL raises several types for corrupt files
    raise ValueError(f"{path}: unreadable image ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------------------- ground geometry


def project_ground(cam: geometry.Camera, grid: geometry.BEVGrid, x, y, height: float,
                   pitch_deg: float = 0.0, fy: float | None = None):
  """Projects ground points (z = 0, vehicle frame) into the left image of a camera at `height`
  pitched down by `pitch_deg` (vertical focal length `fy`, default f).

  Returns (u, v, depth, d): continuous column and row (px), depth along the optical axis (m),
  disparity f tx / depth (px). Points behind the camera have depth <= 0.
  """
  t = math.radians(pitch_deg)
  dx = np.asarray(x, np.float64) - grid.ext_x
  dy = np.asarray(y, np.float64) - grid.ext_y
  depth = dx * math.cos(t) + height * math.sin(t)
  down = -dx * math.sin(t) + height * math.cos(t)
  with np.errstate(divide="ignore", invalid="ignore"):
    u = cam.cx + cam.f * dy / depth
    v = cam.cy + (cam.f if fy is None else fy) * down / depth
    d = cam.f * cam.tx / depth
  return u, v, depth, d


def ground_homography(cam: geometry.Camera, grid: geometry.BEVGrid, height: float,
                      pitch_deg: float = 0.0, fy: float | None = None) -> np.ndarray:
  """The authors' IPM homography M (image point -> warp pixel (n-1-Y, X)) for a camera at
  `height` over flat ground, pitched down by `pitch_deg` (vertical focal length `fy`, default
  f), with BEV cells on the level ground of the vehicle frame. Level with fy = f: exactly
  `geometry.ground_homography`. float64 (3, 3), M[2,2] = 1."""
  fy = cam.f if fy is None else float(fy)
  if pitch_deg == 0 and fy == cam.f:
    return geometry.ground_homography(cam, grid, height)
  t = math.radians(pitch_deg)
  c, s, h = math.cos(t), math.sin(t), float(height)
  # ground point (x, y) relative to the camera -> homogeneous image point (u depth, v depth, depth)
  g2i = np.array([[cam.cx * c, cam.f, cam.cx * h * s],
                  [cam.cy * c - fy * s, 0.0, (cam.cy * s + fy * c) * h],
                  [c, 0.0, h * s]])
  b0 = grid.xmin - grid.ext_x
  a0 = grid.ymin - grid.ext_y + grid.dy * (grid.n - 1)
  w2g = np.array([[0.0, grid.dx, b0], [-grid.dy, 0.0, a0], [0.0, 0.0, 1.0]])
  m = np.linalg.inv(g2i @ w2g)
  return m / m[2, 2]


def rgb_ipm_table(m: np.ndarray, n: int, image_h: int, image_w: int, valid=None):
  """Sampling table of the RGB IPM picture, as the datasets' `top_ipm` files are made.

  Warp pixel (q, r) = (n-1-Y, X) reads the left image at the continuous point M^-1 (q, r, 1),
  bilinearly at index position (u - 0.5, v - 0.5), black outside: what
  `cv2.warpPerspective(left, M @ translate(0.5, 0.5), (n, n))` computes (the synthetic writer's
  `ipm_picture`). Not `geometry.ipm_table`: that one reproduces torchgeometry's normalisation
  quirk of the network's *feature* warp, which the stored IPM pictures do not have.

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
  return geometry.bilinear_table(v, u, image_h, image_w)


_apply_table = jax.jit(sampling.apply_table)


def compute_ipm_rgb(left_u8: np.ndarray, table, n: int) -> np.ndarray:
  """The normalised RGB IPM picture float32 [n, n, 3] ([Y, X]) of a network-size left image.

  Sampled through `table` (`rgb_ipm_table`), rounded to uint8 like a stored `top_ipm` PNG,
  then ImageNet-normalised (black outside the image, as in the datasets)."""
  idx, w = table
  src = np.asarray(left_u8, np.float32)[None]                               # (1, H, W, 3)
  out = np.asarray(_apply_table(src, idx, w))[0].reshape(n, n, 3)
  return authors_format.normalize_rgb(np.clip(np.rint(out), 0, 255).astype(np.uint8))


def field_of_view(cam: geometry.Camera, grid: geometry.BEVGrid, image_w: int, image_h: int,
                  height: float, pitch_deg: float = 0.0, fy: float | None = None):
  """(in_view bool [n, n], disparity float64 [n, n]) in [Y, X] order: the cells whose ground
  point projects inside the left image in front of the camera, and each cell's ground
  disparity (px; inf behind the camera)."""
  x, y = geometry.bev_cell_points(grid)
  u, v, depth, d = project_ground(cam, grid, x, y, height, pitch_deg, fy)
  in_view = (depth > 1e-6) & (u >= 0) & (u < image_w) & (v >= 0) & (v < image_h)
  return in_view, np.where(depth > 1e-6, d, np.inf)


# ----------------------------------------------------------------------------- the setup


@dataclasses.dataclass
class Setup:
  """Everything fixed for one camera and one input image size.

  config: the checkpoint's config with this camera (geometry f, cx, cy, tx, camera_height at
    the network size): the model built from it has this camera's stereo table.
  camera: the camera of the network-size image; spec: the camera as given.
  resize: input image -> network image. ipm_m: float32 (11,) homography vector.
  ipm_table: RGB IPM sampling table. fov: bool [n, n] cells in view (and within max_disp when
  the variant uses stereo). warnings: what differs from the training camera.
  """
  config: ml_collections.ConfigDict
  camera: geometry.Camera
  spec: CameraSpec
  resize: Resize
  ipm_m: np.ndarray
  ipm_table: tuple
  fov: np.ndarray
  warnings: list
  fy: float | None = None          # vertical focal length (differs from f when stretched)

  @property
  def n(self) -> int:
    return int(self.config.geometry.n_hmap)

  @property
  def grid(self) -> geometry.BEVGrid:
    return geometry.BEVGrid.from_config(self.config.geometry)


def uses_stereo(config) -> bool:
  return str(config.model.variant) != "ipm_unet"


def camera_at_input(spec: CameraSpec, in_w: int, in_h: int) -> geometry.Camera:
  """The spec's camera in the pixels of a (in_w, in_h) input image."""
  if spec.size is None or tuple(spec.size) == (in_w, in_h):
    return spec.camera
  w, h = spec.size
  if not math.isclose(in_w / in_h, w / h, rel_tol=1e-3):
    raise CameraError(
        f"the images are {in_w}x{in_h} but the camera ({spec.source}) is stated for {w}x{h}, "
        "another aspect ratio; give this camera with --camera f,cx,cy,tx or --calib FILE")
  return spec.camera.scaled(in_w / w, in_h / h)


def make_setup(config, spec: CameraSpec | None, in_w: int, in_h: int,
               resize_mode: str = "crop") -> Setup:
  """Resolves the camera for (in_w x in_h) inputs, checks it against the checkpoint's training
  camera (warnings) and against the BEV grid (CameraError), and builds the IPM table."""
  g = config.geometry
  spec = spec or spec_from_config(config)
  validate_spec(spec)
  width, height_px = int(g.image_w), int(g.image_h)
  resize = Resize.plan(in_w, in_h, width, height_px, resize_mode)
  cam_in = camera_at_input(spec, in_w, in_h)
  cam, fy = resize.camera(cam_in), resize.fy(cam_in)
  grid = geometry.BEVGrid.from_config(g)
  in_view, disp = field_of_view(cam, grid, width, height_px, spec.height, spec.pitch_deg, fy)
  fov = check_view(config, cam, grid, spec, in_view, disp)
  cfg = ml_collections.ConfigDict(config.to_dict())
  cfg.geometry.f, cfg.geometry.cx, cfg.geometry.cy, cfg.geometry.tx = cam.f, cam.cx, cam.cy, cam.tx
  cfg.geometry.camera_height = float(spec.height)
  m = ground_homography(cam, grid, spec.height, spec.pitch_deg, fy)
  x, y = geometry.bev_cell_points(grid)
  ahead = project_ground(cam, grid, x, y, spec.height, spec.pitch_deg, fy)[2] > 1e-6
  warnings = camera_warnings(config, cam, spec, fov)
  if uses_stereo(config) and spec.pitch_deg:
    warnings.append(stereo_pitch_warning(cam, grid, spec, fov))
  return Setup(cfg, cam, spec, resize, geometry.ipm_m_vector(m, height_px, width),
               rgb_ipm_table(m, grid.n, height_px, width, ahead), fov, warnings, fy)


def check_view(config, cam, grid, spec: CameraSpec, in_view, disp) -> np.ndarray:
  """Refuses a camera that cannot see the BEV grid; returns the usable cells bool [n, n]."""
  g = config.geometry
  w, h, max_disp = int(g.image_w), int(g.image_h), int(g.max_disp)
  where = (f"the BEV grid x [{grid.xmin:g}, {grid.xmax:g}) m, y [{grid.ymin:g}, {grid.ymax:g}) m "
           f"(camera at {grid.ext_x:g}, {grid.ext_y:g})")
  cam_txt = (f"f={cam.f:.2f} cx={cam.cx:.2f} cy={cam.cy:.2f} px, tx={cam.tx:g} m, height "
             f"{spec.height:g} m, pitch {spec.pitch_deg:g} deg at {w}x{h} ({spec.source})")
  if not in_view.any():
    raise CameraError(f"no cell of {where} is in view of the camera {cam_txt}: the BEV range lies "
                      "outside the image")
  if not uses_stereo(config):
    return in_view
  try:
    geometry.check_geometry(cam, grid, w, h, max_disp)
  except ValueError as e:
    raise CameraError(f"{e} ({spec.source})") from None
  fov = in_view & (disp <= max_disp)
  if not fov.any():
    seen = disp[in_view]
    raise CameraError(f"the stereo table would be empty: the {int(in_view.sum())} cells of {where} "
                      f"in view have disparities {seen.min():.1f}..{seen.max():.1f} px, all beyond "
                      f"max_disp={max_disp} (camera {cam_txt})")
  return fov


def _rel(name: str, got: float, want: float, unit: str, fmt: str = ".2f"):
  rel = got / want - 1.0
  tol = REL_TOLERANCES[name]
  if abs(rel) <= tol:
    return None
  return (f"{name} {got:{fmt}} {unit} vs {want:{fmt}} {unit} ({100 * rel:+.1f}%, tolerance "
          f"±{100 * tol:.0f}%)")


def camera_warnings(config, cam: geometry.Camera, spec: CameraSpec, fov) -> list[str]:
  """Messages for every quantity that differs from the training camera beyond its tolerance."""
  train = spec_from_config(config)
  tc, g = train.camera, config.geometry
  w, h = int(g.image_w), int(g.image_h)
  diffs = [_rel("focal length", cam.f, tc.f, "px"), _rel("baseline", cam.tx, tc.tx, "m", ".3f"),
           _rel("height", spec.height, train.height, "m")]
  for name, got, want, size in (("cx", cam.cx, tc.cx, w), ("cy", cam.cy, tc.cy, h)):
    if abs(got - want) > PRINCIPAL_POINT_TOLERANCE * size:
      diffs.append(f"principal point {name} {got:.1f} px vs {want:.1f} px ({got - want:+.1f} px, "
                   f"tolerance ±{PRINCIPAL_POINT_TOLERANCE * size:.1f} px = "
                   f"{100 * PRINCIPAL_POINT_TOLERANCE:.0f}% of {size})")
  if abs(spec.pitch_deg) > PITCH_TOLERANCE_DEG:
    diffs.append(f"pitch {spec.pitch_deg:+.1f} deg vs 0 deg (tolerance ±{PITCH_TOLERANCE_DEG:g} deg)")
  out = []
  diffs = [d for d in diffs if d]
  if diffs:
    out.append(f"camera ({spec.source}, at the network size {w}x{h}) differs from the checkpoint's "
               f"training camera: {'; '.join(diffs)}. The stereo and IPM tables follow this "
               "camera, but the network never saw this view: expect lower accuracy.")
  frac = float(np.mean(fov))
  if frac < MIN_VISIBLE_FRACTION:
    out.append(f"only {100 * frac:.1f}% of the BEV cells are in view of this camera (within "
               f"max_disp for stereo); the rest of the layout is guesswork")
  return out


def stereo_pitch_warning(cam, grid, spec: CameraSpec, fov) -> str:
  """How far the level-camera stereo table is from the pitched camera's, over the cells in view."""
  x, y = geometry.bev_cell_points(grid)
  u_p, _, _, d_p = project_ground(cam, grid, x, y, spec.height, spec.pitch_deg)
  u_l, _, _, d_l = project_ground(cam, grid, x, y, spec.height, 0.0)
  dd, du = np.abs(d_p - d_l)[fov], np.abs(u_p - u_l)[fov]
  return (f"pitch {spec.pitch_deg:+.1f} deg: the IPM and the field of view use it, but the "
          "network's stereo table assumes a level camera; over the cells in view a cell's "
          f"disparity is off by up to {dd.max():.2f} px (median {np.median(dd):.2f}) and its image "
          f"column by up to {du.max():.2f} px")


# ----------------------------------------------------------------------------- batches


def precomputed_ipm(left_path: str):
  """(ipm_rgb float32 [N, N, 3], ipm_m float32 (11,)) stored next to an image of the authors'
  layout (`<split>/rgb_left/NAME.png` with `<split>/top_ipm/NAME.png` and
  `<split>/top_ipm_m/NAME.npy`), or None."""
  folder, name = os.path.split(os.path.abspath(left_path))
  if os.path.basename(folder) != "rgb_left":
    return None
  root, stem = os.path.dirname(folder), os.path.splitext(name)[0]
  ipm, m = os.path.join(root, "top_ipm", stem + ".png"), os.path.join(root, "top_ipm_m", stem + ".npy")
  if not (os.path.exists(ipm) and os.path.exists(m)):
    return None
  return authors_format.decode_ipm(ipm), authors_format.decode_ipm_m(m)


def prepare_batch(setup: Setup, left_u8: np.ndarray, right_u8: np.ndarray, *,
                  ipm_rgb: np.ndarray | None = None, ipm_m: np.ndarray | None = None) -> dict:
  """One frame as the batch the model reads (B = 1), plus `left_u8` for pictures.

  Args:
    left_u8, right_u8: uint8 RGB [H, W, 3] at the input size of `setup`.
    ipm_rgb, ipm_m: a precomputed normalised IPM picture [N, N, 3] ([Y, X]) and its 11-vector;
      computed from the camera and the ground plane when None.
  """
  if left_u8.shape != right_u8.shape:
    raise ValueError(f"left image is {left_u8.shape[1]}x{left_u8.shape[0]}, right image is "
                     f"{right_u8.shape[1]}x{right_u8.shape[0]}: a stereo pair has one size")
  left, right = setup.resize.image(left_u8), setup.resize.image(right_u8)
  n = setup.n
  if ipm_rgb is None:
    ipm_rgb = compute_ipm_rgb(left, setup.ipm_table, n)
  elif np.shape(ipm_rgb) != (n, n, 3):
    raise ValueError(f"precomputed IPM has shape {np.shape(ipm_rgb)}, the checkpoint's BEV grid "
                     f"needs ({n}, {n}, 3) (geometry.n_hmap={n})")
  m = setup.ipm_m if ipm_m is None else np.asarray(ipm_m, np.float32).reshape(11)
  return {"left": authors_format.normalize_rgb(left)[None],
          "right": authors_format.normalize_rgb(right)[None],
          "ipm_rgb": np.asarray(ipm_rgb, np.float32)[None], "ipm_m": m[None],
          "cam": setup.camera.as_array()[None], "left_u8": left}


# ----------------------------------------------------------------------------- pictures


def outline(mask: np.ndarray) -> np.ndarray:
  """bool: the cells of `mask` that touch a cell outside it (4-neighbourhood, border counts)."""
  m = np.pad(np.asarray(mask, bool), 1, constant_values=False)
  inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
  return np.asarray(mask, bool) & ~inner


def layout_picture(label: np.ndarray, fov: np.ndarray, palette=None, scale: int = 4) -> np.ndarray:
  """Top view of a predicted layout, `scale` x nearest, dimmed outside the camera's field of
  view, with the field of view's border in yellow (1 px). uint8 [n*scale, n*scale, 3]."""
  fov_tv = np.repeat(np.repeat(viz.top_view(np.asarray(fov, bool)), scale, 0), scale, 1)
  pic = np.repeat(np.repeat(viz.colorize(label, palette), scale, 0), scale, 1)
  pic = np.where(fov_tv[..., None], pic, (pic * 0.45).astype(np.uint8))
  pic[outline(fov_tv)] = (255, 220, 0)
  return pic


def grid_outline_points(setup: Setup, samples: int = 64) -> list[list[tuple[float, float]]]:
  """Image polylines (network-size pixels) of the BEV grid's border on the ground, cut where
  it goes behind the camera."""
  grid = setup.grid
  t = np.linspace(0.0, 1.0, samples)
  xs, ys = (grid.xmin, grid.xmax), (grid.ymin, grid.ymax)
  edges = [(xs[0] + (xs[1] - xs[0]) * t, np.full_like(t, ys[0])),
           (np.full_like(t, xs[1]), ys[0] + (ys[1] - ys[0]) * t),
           (xs[1] - (xs[1] - xs[0]) * t, np.full_like(t, ys[1])),
           (np.full_like(t, xs[0]), ys[1] - (ys[1] - ys[0]) * t)]
  lines = []
  for x, y in edges:
    u, v, depth, _ = project_ground(setup.camera, grid, x, y, setup.spec.height,
                                    setup.spec.pitch_deg, setup.fy)
    cur = []
    for ui, vi, di in zip(u, v, depth):
      if di > 1e-3 and abs(ui) < 1e5 and abs(vi) < 1e5:
        cur.append((float(ui), float(vi)))
      elif cur:
        lines.append(cur)
        cur = []
    if len(cur) > 1:
      lines.append(cur)
  return lines


def left_picture(setup: Setup, left_u8: np.ndarray, scale: float) -> np.ndarray:
  """The network-size left image, resized by `scale`, with the BEV grid's border drawn."""
  img = Image.fromarray(np.asarray(left_u8, np.uint8))
  img = img.resize((max(1, round(img.width * scale)), max(1, round(img.height * scale))),
                   Image.BILINEAR)
  draw = ImageDraw.Draw(img)
  for line in grid_outline_points(setup):
    draw.line([(u * scale, v * scale) for u, v in line], fill=(255, 220, 0), width=2)
  return np.asarray(img)


def panel(setup: Setup, left_u8: np.ndarray, ipm_rgb: np.ndarray, label: np.ndarray,
          class_ids, palette=None, *, height: int = 160, title: str = "") -> np.ndarray:
  """Left image (BEV grid border in yellow), IPM view, BEV layout (field of view outlined,
  dimmed outside), legend. uint8 RGB."""
  parts = [viz.titled(left_picture(setup, left_u8, height / left_u8.shape[0]), title or "left image",
                  height),
           viz.titled(viz.top_view(viz.denormalize(ipm_rgb)), "IPM view", height),
           viz.titled(layout_picture(label, setup.fov, palette), "BEV layout (field of view)", height),
           viz.legend(class_ids, palette, height=height + 18)]
  return viz.hstack(parts)


def layout_with_legend(label: np.ndarray, fov: np.ndarray, class_ids, palette=None) -> np.ndarray:
  """The colourised layout (top view, field of view outlined) next to its legend."""
  pic = layout_picture(label, fov, palette, scale=max(1, 256 // max(1, label.shape[0])))
  return viz.hstack([pic, viz.legend(class_ids, palette, height=pic.shape[0])])


def save_gif(path: str, pictures: Sequence[np.ndarray], fps: float = 4.0) -> str:
  """Animated GIF of equally sized RGB pictures (adaptive palette, looping)."""
  if not pictures:
    raise ValueError("save_gif: no pictures")
  frames = [Image.fromarray(np.asarray(p, np.uint8)).quantize(colors=128, method=Image.MEDIANCUT)
            for p in pictures]
  frames[0].save(path, save_all=True, append_images=frames[1:], loop=0, optimize=True,
                 duration=max(20, round(1000 / fps)))
  return path


# ----------------------------------------------------------------------------- folders


def list_images(folder: str) -> list[str]:
  """Image files of a folder, sorted by file name."""
  if not os.path.isdir(folder):
    raise FileNotFoundError(f"{folder}: not a folder")
  return sorted(os.path.join(folder, f) for f in os.listdir(folder)
                if f.lower().endswith(IMAGE_EXTS))


def pair_folders(left_dir: str, right_dir: str) -> list[tuple[str, str]]:
  """(left, right) pairs matched by sorted file name; an error when the counts differ."""
  left, right = list_images(left_dir), list_images(right_dir)
  if not left:
    raise ValueError(f"{left_dir}: no images ({', '.join(IMAGE_EXTS)})")
  if len(left) != len(right):
    raise ValueError(f"--left-dir {left_dir} has {len(left)} images but --right-dir {right_dir} "
                     f"has {len(right)}; pairs are matched by sorted file name")
  return list(zip(left, right))


# ----------------------------------------------------------------------------- the command


def cli_camera_spec(config, *, camera: str | None = None, calib: str | None = None,
                    camera_height: float | None = None, pitch_deg: float = 0.0) -> CameraSpec:
  """The camera `predict.py` uses: --camera or --calib (in the input images' pixels), else
  the checkpoint's; --camera-height / --pitch override the height (default: the checkpoint's
  geometry.camera_height) and the pitch (default 0, level)."""
  if camera and calib:
    raise ValueError("give either --camera f,cx,cy,tx or --calib FILE, not both")
  base = spec_from_config(config)
  height = base.height if camera_height is None else float(camera_height)
  if camera:
    return CameraSpec(parse_camera(camera), None, height, float(pitch_deg), "--camera")
  if calib:
    return CameraSpec(read_kitti_calib(calib), None, height, float(pitch_deg), f"calib {calib}")
  return dataclasses.replace(base, height=height, pitch_deg=float(pitch_deg))


def describe_setup(setup: Setup) -> str:
  c, s = setup.camera, setup.spec
  stretched = setup.fy is not None and abs(setup.fy - c.f) > 1e-9
  return (f"camera ({s.source}): f={c.f:.3f} cx={c.cx:.3f} cy={c.cy:.3f} px"
          + (f" (fy={setup.fy:.3f}: images stretched)" if stretched else "")
          + f", tx={c.tx:.4f} m, height {s.height:g} m, pitch {s.pitch_deg:g} deg at the network size "
          f"{setup.resize.out_w}x{setup.resize.out_h}; images {setup.resize.describe()}; "
          f"{100 * float(np.mean(setup.fov)):.0f}% of the BEV cells in view")


def frame_outputs(out_dir: str, stem: str) -> dict:
  return {"ids": os.path.join(out_dir, f"{stem}_ids.png"),
          "layout": os.path.join(out_dir, f"{stem}_layout.png"),
          "panel": os.path.join(out_dir, f"{stem}_panel.png"),
          "probs": os.path.join(out_dir, f"{stem}_probs.npy")}


def write_frame(pred, out_dir: str, stem: str, class_ids, palette, *, save_probs: bool = False):
  """Writes one frame's pictures; returns (paths, panel picture)."""
  paths = frame_outputs(out_dir, stem)
  viz.save_png(paths["ids"], viz.to_authors_png(pred.label))
  viz.save_png(paths["layout"], layout_with_legend(pred.label, pred.setup.fov, class_ids, palette))
  pic = panel(pred.setup, pred.left_u8, pred.ipm_rgb, pred.label, class_ids, palette, title=stem)
  viz.save_png(paths["panel"], pic)
  if save_probs:
    np.save(paths["probs"], pred.probs.astype(np.float16))
  else:
    del paths["probs"]
  return paths, pic


def run(checkpoint: str, pairs: Sequence[tuple[str, str]], out_dir: str, *,
        camera: str | None = None, calib: str | None = None, camera_height: float | None = None,
        pitch_deg: float = 0.0, ipm: str = "auto", resize: str = "crop", step: int | None = None,
        gif: bool | None = None,
        gif_fps: float = 4.0, save_probs: bool = False, progress: bool = True, log=print) -> dict:
  """`predict.py`: predicts every (left, right) pair with the checkpoint in `checkpoint`.

  resize: 'crop' (centre crop to the network's aspect ratio, then resize) or 'stretch'.
  ipm: 'auto' uses a precomputed IPM stored next to the images (authors' layout, images at the
  network size) and computes it otherwise; 'compute' always computes it from the camera.
  gif: write `sequence.gif` of the panels (default: when there are several pairs).
  Returns a report: frames, seconds, frames_per_s (after the first frame, which compiles),
  first_frame_s, outputs (per frame), gif, warnings, camera.
  """
  import time
  from tqdm.auto import tqdm
  from sbevnet_jax import checkpoints, inference
  if ipm not in ("auto", "compute"):
    raise ValueError(f"--ipm={ipm!r}: expected 'auto' or 'compute'")
  if not pairs:
    raise ValueError("no stereo pair given (--left/--right or --left-dir/--right-dir)")
  config, variables = checkpoints.restore_for_inference(checkpoint, step)
  spec = cli_camera_spec(config, camera=camera, calib=calib, camera_height=camera_height,
                         pitch_deg=pitch_deg)
  predictor = inference.Predictor(config, variables, resize=resize)
  os.makedirs(out_dir, exist_ok=True)
  seen, warnings, outputs, panels, times = set(), [], [], [], []
  ipm_sources = collections.Counter()
  for left_path, right_path in tqdm(pairs, desc="predict", unit="frame", disable=not progress or len(pairs) < 2):
    t0 = time.perf_counter()
    left, right = load_rgb(left_path), load_rgb(right_path)
    setup = predictor.setup(spec, left.shape[1], left.shape[0])
    if id(setup) not in seen:
      seen.add(id(setup))
      log(describe_setup(setup))
      for w in setup.warnings:
        log(f"WARNING: {w}")
        warnings.append(w)
    stored = precomputed_ipm(left_path) if ipm == "auto" and setup.resize.identity else None
    ipm_sources["precomputed" if stored else "computed"] += 1
    try:
      pred = predictor(left, right, spec, ipm_rgb=stored[0] if stored else None,
                       ipm_m=stored[1] if stored else None)
    except CameraError:
      raise
    except ValueError as e:                       # name the files of a bad pair
      raise ValueError(f"{left_path} / {right_path}: {e}") from None
    stem = os.path.splitext(os.path.basename(left_path))[0]
    paths, pic = write_frame(pred, out_dir, stem, predictor.class_ids, predictor.palette,
                             save_probs=save_probs)
    outputs.append(paths)
    panels.append(pic)
    times.append(time.perf_counter() - t0)
  report = {"frames": len(times), "seconds": float(sum(times)), "first_frame_s": times[0],
            "frames_per_s": (len(times) - 1) / sum(times[1:]) if len(times) > 1 else 1 / times[0],
            "outputs": outputs, "warnings": warnings, "ipm": dict(ipm_sources),
            "camera": describe_setup(setup), "gif": None}
  if gif if gif is not None else len(pairs) > 1:
    report["gif"] = save_gif(os.path.join(out_dir, "sequence.gif"), _same_size(panels), gif_fps)
  return report


def _same_size(pictures: Sequence[np.ndarray]) -> list[np.ndarray]:
  """Pads pictures (white) to the largest height and width, for a GIF."""
  h = max(p.shape[0] for p in pictures)
  w = max(p.shape[1] for p in pictures)
  out = []
  for p in pictures:
    canvas = np.full((h, w, 3), 255, np.uint8)
    canvas[:p.shape[0], :p.shape[1]] = p
    out.append(canvas)
  return out


def normalise_argv(argv: Sequence[str]) -> list[str]:
  """`--left-dir X` -> `--left_dir X` (flag names only; values are left alone)."""
  out = [argv[0]]
  for arg in argv[1:]:
    if arg.startswith("--") and len(arg) > 2:
      name, eq, value = arg[2:].partition("=")
      arg = "--" + name.replace("-", "_") + eq + value
    out.append(arg)
  return out
