"""Cameras for prediction: how the user states one, calibration files, resizing, what it sees.

The network's geometry is camera-explicit: the stereo table and the IPM homography follow
from (f, cx, cy, tx), the camera height (and pitch) and the checkpoint's BEV grid, so a new
camera is a new table, not a new model. This module says which camera to use, how the images
and their intrinsics are brought to the network size and whether the camera is usable;
`predictor.py` builds the tables from it (with `geometry`).

* `CameraSpec(camera, size, height, pitch_deg, source)`: intrinsics in the pixels of `size`
  (W, H), or of the input images themselves when `size` is None (`--camera`, `--calib`).
  The checkpoint's camera (`spec_from_config`) is given at the network's input size
  (`geometry.image_w x image_h`) with `geometry.camera_height`, level (pitch 0).
* `read_kitti_calib`: f, cx, cy from P2; the baseline from the P2/P3 translations.
* `Resize`: images of another size are centre-cropped to the network's aspect ratio (only when
  it differs), then resized to the network size (PIL's default filter, as the dataset reader);
  the intrinsics follow (`Resize.camera`).
* `field_of_view`: the BEV cells whose ground point the left image sees, and their disparity.
* `validate_spec` refuses values no camera can have, `check_view` a camera that cannot see the
  BEV grid (`CameraError`, naming the values); `camera_warnings` says how far a usable camera
  is from the one the checkpoint was trained with.
* Pitch (camera tilted down by `pitch_deg` about its lateral axis, over a flat ground): enters
  the IPM homography (`geometry.ground_homography`) and the field of view exactly; the
  network's stereo table assumes a level camera (`geometry.stereo_grid`), so a pitched camera
  gets a warning that says how far off it is (`stereo_pitch_warning`).
"""
from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image

from sbevnet_jax import errors, geometry

# Camera-mismatch warning thresholds against the checkpoint's training camera.
REL_TOLERANCES = {"focal length": 0.10, "baseline": 0.10, "height": 0.10}   # relative
PRINCIPAL_POINT_TOLERANCE = 0.05     # fraction of the image width / height
PITCH_TOLERANCE_DEG = 1.0
MIN_VISIBLE_FRACTION = 0.05          # warn when fewer BEV cells than this are in view
MAX_PITCH_DEG = 45.0                 # refused at or beyond


class CameraError(errors.UserInputError):
  """The camera cannot be used with this checkpoint (the message says why and by how much)."""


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
    raise CameraError(f"--camera {text!r}: expected four numbers f,cx,cy,tx") from None
  if len(vals) != 4:
    raise CameraError(f"--camera {text!r}: expected four numbers f,cx,cy,tx, got {len(vals)}")
  return geometry.Camera(*vals)


CALIB_KEYS = ("P2", "P3", "P_rect_02", "P_rect_03")   # the rows a stereo camera is read from


def read_calib_entries(path: str) -> dict[str, list[float]]:
  """`key: numbers` lines of a KITTI-style calibration file. Lines of other keys whose values
  are not numbers are skipped (e.g. 'calib_time: 09-Jan-2012 13:57:47'); a projection row
  (`CALIB_KEYS`) that does not parse is a CameraError naming the line."""
  if not os.path.exists(path):
    raise errors.InputFileError(f"{path}: calibration file not found")
  try:
    with open(path, encoding="utf-8") as f:
      lines = f.readlines()
  except UnicodeDecodeError:
    raise CameraError(f"{path}: not a text calibration file (expected lines like "
                      "'P2: <12 numbers>')") from None
  except OSError as e:
    raise CameraError(f"{path}: calibration file cannot be read ({e.strerror or e})") from None
  out = {}
  for lineno, line in enumerate(lines, 1):
    key, sep, rest = line.partition(":")
    if not sep:
      continue
    key = key.strip()
    try:
      out[key] = [float(v) for v in rest.split()]
    except ValueError:
      if key in CALIB_KEYS:
        raise CameraError(f"{path}, line {lineno}: {key} has values that are not numbers "
                          f"({rest.strip()[:80]!r}); expected 12 numbers") from None
      continue
    if key in CALIB_KEYS and not all(math.isfinite(v) for v in out[key]):
      raise CameraError(f"{path}, line {lineno}: {key} holds non-finite values")
  return out


def _calib_matrix(entries: dict, names: Sequence[str], path: str) -> np.ndarray:
  """The first of `names` in `entries` as a float64 (3, 4) projection matrix."""
  for name in names:
    if name in entries:
      vals = entries[name]
      if len(vals) != 12:
        raise CameraError(f"{path}: {name} has {len(vals)} values, a 3x4 projection matrix "
                          "needs 12")
      return np.asarray(vals, np.float64).reshape(3, 4)
  raise CameraError(f"{path}: no {' / '.join(names)} line (a KITTI calibration file has "
                    f"'P2: <12 numbers>' and 'P3: <12 numbers>'); found {sorted(entries)}")


def read_kitti_calib(path: str) -> geometry.Camera:
  """Rectified stereo camera from a KITTI calibration file (object `P2`/`P3`, or raw
  `P_rect_02`/`P_rect_03`): f = P2[0,0], cx = P2[0,2], cy = P2[1,2]; each camera's x offset
  is (P[0,3] - cx P[2,3]) / f (P = K [I | t]), and tx = offset(P2) - offset(P3) > 0 (the right
  camera is to the right). Raises CameraError naming the file and the field."""
  entries = read_calib_entries(path)
  p2 = _calib_matrix(entries, ("P2", "P_rect_02"), path)
  p3 = _calib_matrix(entries, ("P3", "P_rect_03"), path)
  f, cx, cy = p2[0, 0], p2[0, 2], p2[1, 2]
  if not f > 0:
    raise CameraError(f"{path}: P2[0,0] = {f} is not a positive focal length")
  if abs(p2[1, 1] - f) > 1e-3 * f:
    raise CameraError(f"{path}: P2 has fx = {f} and fy = {p2[1, 1]}; the network needs square "
                     "pixels (fx = fy)")
  if not np.allclose(p3[:, :3], p2[:, :3], rtol=1e-4, atol=1e-6):
    raise CameraError(f"{path}: P2 and P3 have different intrinsics; the pair is not rectified")
  off2 = (p2[0, 3] - cx * p2[2, 3]) / f
  off3 = (p3[0, 3] - cx * p3[2, 3]) / f
  tx = off2 - off3
  if not tx > 0:
    raise CameraError(f"{path}: P3 is not to the right of P2 (baseline {tx:.4f} m from P2[0,3] = "
                     f"{p2[0, 3]}, P3[0,3] = {p3[0, 3]})")
  return geometry.Camera(float(f), float(cx), float(cy), float(tx))


def spec_from_args(config, *, camera: str | None = None, calib: str | None = None,
                   camera_height: float | None = None, pitch_deg: float = 0.0) -> CameraSpec:
  """The camera `predict.py` uses: `--camera` or `--calib` (in the input images' pixels), else
  the checkpoint's; `--camera_height` / `--pitch` override the height (default: the
  checkpoint's geometry.camera_height) and the pitch (default 0, level)."""
  if camera and calib:
    raise CameraError("give either --camera f,cx,cy,tx or --calib FILE, not both")
  base = spec_from_config(config)
  height = base.height if camera_height is None else float(camera_height)
  if camera:
    return CameraSpec(parse_camera(camera), None, height, float(pitch_deg), "--camera")
  if calib:
    return CameraSpec(read_kitti_calib(calib), None, height, float(pitch_deg), f"calib {calib}")
  return dataclasses.replace(base, height=height, pitch_deg=float(pitch_deg))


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
  if abs(spec.pitch_deg) >= MAX_PITCH_DEG:
    raise CameraError(f"camera ({spec.source}): pitch {spec.pitch_deg} deg is outside "
                      f"(-{MAX_PITCH_DEG:g}, {MAX_PITCH_DEG:g})")


def camera_at_input(spec: CameraSpec, in_w: int, in_h: int) -> geometry.Camera:
  """The spec's camera in the pixels of a (in_w, in_h) input image; refuses a principal point
  outside that image."""
  if spec.size is None or tuple(spec.size) == (in_w, in_h):
    cam = spec.camera
  else:
    w, h = spec.size
    if not math.isclose(in_w / in_h, w / h, rel_tol=1e-3):
      raise CameraError(
          f"the images are {in_w}x{in_h} but the camera ({spec.source}) is stated for {w}x{h}, "
          "another aspect ratio; give this camera with --camera f,cx,cy,tx or --calib FILE")
    cam = spec.camera.scaled(in_w / w, in_h / h)
  if not (0 <= cam.cx <= in_w and 0 <= cam.cy <= in_h):
    raise CameraError(f"camera ({spec.source}): principal point (cx, cy) = ({cam.cx:g}, "
                      f"{cam.cy:g}) px lies outside the image ({in_w}x{in_h}: cx must be in "
                      f"[0, {in_w}], cy in [0, {in_h}]); the intrinsics are in the given images' "
                      "pixels")
  return cam


def ipm_homography(cam: geometry.Camera, grid: geometry.BEVGrid, spec: CameraSpec,
                   fy: float | None = None) -> np.ndarray:
  """`geometry.ground_homography` of this camera, refused (CameraError) when it is not
  finite or singular (a degenerate camera: the ground cannot be warped to the BEV grid)."""
  try:
    with np.errstate(all="ignore"):
      m = geometry.ground_homography(cam, grid, spec.height, pitch_deg=spec.pitch_deg, fy=fy)
    problem = geometry.homography_problem(m)
  except np.linalg.LinAlgError as e:
    problem = f"cannot be computed ({e})"
  if problem:
    raise CameraError(f"camera ({spec.source}: f={cam.f:g} cx={cam.cx:g} cy={cam.cy:g} px, "
                      f"height {spec.height:g} m, pitch {spec.pitch_deg:g} deg): its IPM ground "
                      f"homography {problem}")
  return m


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
  def plan(cls, in_w: int, in_h: int, out_w: int, out_h: int, mode: str = "crop") -> Resize:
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


# ----------------------------------------------------------------------------- what it sees


def project_ground(cam: geometry.Camera, grid: geometry.BEVGrid, x, y, height: float,
                   pitch_deg: float = 0.0, fy: float | None = None):
  """Projects ground points (z = 0, vehicle frame) into the left image of a camera at `height`
  pitched down by `pitch_deg`, with vertical focal length `fy` (default f).

  The point is turned into the level camera's frame (the rotation of
  `geometry.ground_homography`) and projected with `geometry.project_points`.
  Args: x, y: float arrays (m, vehicle frame), broadcastable.
  Returns: (u, v, depth, d): continuous column and row (px), depth along the optical axis (m),
    disparity f tx / depth (px); float64. Points behind the camera have depth <= 0.
  """
  t = math.radians(pitch_deg)
  dx = np.asarray(x, np.float64) - grid.ext_x
  depth = dx * math.cos(t) + height * math.sin(t)
  down = height * math.cos(t) - dx * math.sin(t)
  with np.errstate(divide="ignore", invalid="ignore"):
    u, v, d = geometry.project_points(cam, grid, grid.ext_x + depth, y, height - down, height)
  if fy is not None:
    v = cam.cy + (v - cam.cy) * (float(fy) / cam.f)
  return u, v, depth, d


def field_of_view(cam: geometry.Camera, grid: geometry.BEVGrid, image_w: int, image_h: int,
                  height: float, pitch_deg: float = 0.0, fy: float | None = None):
  """(in_view bool [n, n], disparity float64 [n, n]) in [Y, X] order: the cells whose ground
  point projects inside the left image in front of the camera, and each cell's ground
  disparity (px; inf behind the camera)."""
  x, y = geometry.bev_cell_points(grid)
  u, v, depth, d = project_ground(cam, grid, x, y, height, pitch_deg, fy)
  in_view = (depth > 1e-6) & (u >= 0) & (u < image_w) & (v >= 0) & (v < image_h)
  return in_view, np.where(depth > 1e-6, d, np.inf)


def grid_outline_points(cam: geometry.Camera, grid: geometry.BEVGrid, height: float,
                        pitch_deg: float = 0.0, fy: float | None = None,
                        samples: int = 64) -> list[list[tuple[float, float]]]:
  """Image polylines [(u, v), ...] (px) of the BEV grid's border on the ground, cut where it
  goes behind the camera."""
  t = np.linspace(0.0, 1.0, samples)
  xs, ys = (grid.xmin, grid.xmax), (grid.ymin, grid.ymax)
  edges = [(xs[0] + (xs[1] - xs[0]) * t, np.full_like(t, ys[0])),
           (np.full_like(t, xs[1]), ys[0] + (ys[1] - ys[0]) * t),
           (xs[1] - (xs[1] - xs[0]) * t, np.full_like(t, ys[1])),
           (np.full_like(t, xs[0]), ys[1] - (ys[1] - ys[0]) * t)]
  lines = []
  for x, y in edges:
    u, v, depth, _ = project_ground(cam, grid, x, y, height, pitch_deg, fy)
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


def check_view(cam: geometry.Camera, grid: geometry.BEVGrid, spec: CameraSpec, in_view, disp, *,
               image_w: int, image_h: int, max_disp: int, stereo: bool) -> np.ndarray:
  """Refuses a camera that cannot see the BEV grid (CameraError); returns the usable cells
  bool [n, n]: in view, and within max_disp when the variant uses stereo (`stereo`)."""
  where = (f"the BEV grid x [{grid.xmin:g}, {grid.xmax:g}) m, y [{grid.ymin:g}, {grid.ymax:g}) m "
           f"(camera at {grid.ext_x:g}, {grid.ext_y:g})")
  cam_txt = (f"f={cam.f:.2f} cx={cam.cx:.2f} cy={cam.cy:.2f} px, tx={cam.tx:g} m, height "
             f"{spec.height:g} m, pitch {spec.pitch_deg:g} deg at {image_w}x{image_h} "
             f"({spec.source})")
  if not in_view.any():
    raise CameraError(f"no cell of {where} is in view of the camera {cam_txt}: the BEV range lies "
                      "outside the image")
  if not stereo:
    return in_view
  try:
    geometry.check_geometry(cam, grid, image_w, image_h, max_disp, in_view=in_view)
  except ValueError as e:
    raise CameraError(f"{e} (camera {cam_txt})") from None
  return in_view & (disp <= max_disp)


def _rel(name: str, got: float, want: float, unit: str, fmt: str = ".2f") -> str | None:
  rel = got / want - 1.0
  tol = REL_TOLERANCES[name]
  if abs(rel) <= tol:
    return None
  return (f"{name} {got:{fmt}} {unit} vs {want:{fmt}} {unit} ({100 * rel:+.1f}%, tolerance "
          f"±{100 * tol:.0f}%)")


def camera_warnings(train: CameraSpec, cam: geometry.Camera, spec: CameraSpec, fov) -> list[str]:
  """Messages for every quantity of `cam` (at the network size; height and pitch from `spec`)
  that differs from the training camera `train` (`spec_from_config`) beyond its tolerance, and
  for a field of view `fov` (bool [n, n]) that covers little of the BEV grid."""
  tc = train.camera
  w, h = train.size
  diffs = [_rel("focal length", cam.f, tc.f, "px"), _rel("baseline", cam.tx, tc.tx, "m", ".3f"),
           _rel("height", spec.height, train.height, "m")]
  for name, got, want, size in (("cx", cam.cx, tc.cx, w), ("cy", cam.cy, tc.cy, h)):
    if abs(got - want) > PRINCIPAL_POINT_TOLERANCE * size:
      diffs.append(f"principal point {name} {got:.1f} px vs {want:.1f} px ({got - want:+.1f} px, "
                   f"tolerance ±{PRINCIPAL_POINT_TOLERANCE * size:.1f} px = "
                   f"{100 * PRINCIPAL_POINT_TOLERANCE:.0f}% of {size})")
  if abs(spec.pitch_deg - train.pitch_deg) > PITCH_TOLERANCE_DEG:
    diffs.append(f"pitch {spec.pitch_deg:+.1f} deg vs {train.pitch_deg:g} deg (tolerance "
                 f"±{PITCH_TOLERANCE_DEG:g} deg)")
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


def stereo_pitch_warning(cam: geometry.Camera, grid: geometry.BEVGrid, spec: CameraSpec,
                         fov) -> str:
  """How far the level-camera stereo table is from the pitched camera's, over the cells in
  view (`fov` bool [n, n])."""
  x, y = geometry.bev_cell_points(grid)
  u_p, _, _, d_p = project_ground(cam, grid, x, y, spec.height, spec.pitch_deg)
  u_l, _, _, d_l = project_ground(cam, grid, x, y, spec.height, 0.0)
  dd, du = np.abs(d_p - d_l)[fov], np.abs(u_p - u_l)[fov]
  return (f"pitch {spec.pitch_deg:+.1f} deg: the IPM and the field of view use it, but the "
          "network's stereo table assumes a level camera; over the cells in view a cell's "
          f"disparity is off by up to {dd.max():.2f} px (median {np.median(dd):.2f}) and its image "
          f"column by up to {du.max():.2f} px")
