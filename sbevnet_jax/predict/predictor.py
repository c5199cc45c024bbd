"""Numpy in, numpy out: BEV layouts of your own stereo pairs with a checkpoint.

    from sbevnet_jax import checkpoints
    from sbevnet_jax.predict.predictor import Predictor
    config, variables = checkpoints.restore_for_inference("runs/synthetic/ckpt_0")
    predictor = Predictor(config, variables)
    out = predictor(left_u8, right_u8, camera=(f, cx, cy, tx), camera_height=1.5)
    out.probs      # float32 [N, N, n_classes] class probabilities, [Y, X]
    out.label      # int32 [N, N] arg-max label ids
    out.color      # uint8 [N, N, 3] top-view picture in the project's palette

A `Setup` is everything fixed for one camera (`cameras.CameraSpec`) and one input image size:
the resize to the network size (with the intrinsics following it), the checkpoint's config
with this camera (so the model built from it has this camera's stereo table), the field of
view, the warnings, and the IPM the variant reads. `prepare_batch` turns two uint8 images into
the batch the model reads, holding only the keys the variant reads at inference
(`models.ModelSpec.input_keys`): SBEVNet-CMD and the stereo-only variant get no IPM input, so
none is computed for them (the paper's SBEVNet-CMD predicts from the stereo branch alone).

Images of another size: centre-cropped to the network's aspect ratio (only when it differs),
then resized to the network size with PIL's default filter (bicubic, as the dataset reader);
the intrinsics follow (`cameras.Resize.camera`: cx, cy shift by the crop, then f, cx scale by
sx = out_w / crop_w and cy by sy = out_h / crop_h, continuous pixel convention).

One jitted function per model spec and input shape is shared by all frames
(`inference.class_predict_fn`, the one cache; no recompilation per frame); a new camera with
`geometry.fixed_cam` is a new stereo table, so one new compile.
"""
from __future__ import annotations

import dataclasses

import jax
import ml_collections
import numpy as np

from sbevnet_jax import geometry, models, sampling, viz
from sbevnet_jax.data import authors_format
from sbevnet_jax.predict import cameras, inference

# ----------------------------------------------------------------------------- RGB IPM

_apply_table = jax.jit(sampling.apply_table)


def compute_ipm_rgb(left_u8: np.ndarray, table, n: int) -> np.ndarray:
  """The normalised RGB IPM picture float32 [n, n, 3] ([Y, X]) of a network-size left image.

  Sampled through `table` (`geometry.rgb_ipm_table`), rounded to uint8 like a stored `top_ipm`
  PNG, then ImageNet-normalised (black outside the image, as in the datasets)."""
  idx, w = table
  src = np.asarray(left_u8, np.float32)[None]                               # (1, H, W, 3)
  out = np.asarray(_apply_table(src, idx, w))[0].reshape(n, n, 3)
  return authors_format.normalize_rgb(np.clip(np.rint(out), 0, 255).astype(np.uint8))


# ----------------------------------------------------------------------------- the setup


@dataclasses.dataclass
class Setup:
  """Everything fixed for one camera and one input image size.

  config: the checkpoint's config with this camera (geometry f, cx, cy, tx, camera_height at
    the network size): the model built from it has this camera's stereo table.
  camera: the camera of the network-size image; spec: the camera as given.
  resize: input image -> network image. fov: bool [n, n] cells in view (and within max_disp
    when the variant uses stereo). warnings: what differs from the training camera.
  input_keys: the batch keys the variant reads at inference (`models.ModelSpec.input_keys`).
  ipm_m: float32 (11,) homography vector, None when the variant reads no `ipm_m`.
  ipm_table: RGB IPM sampling table (`geometry.rgb_ipm_table`), None when it reads no `ipm_rgb`.
  fy: the vertical focal length (differs from f when the images are stretched).
  """
  config: ml_collections.ConfigDict
  camera: geometry.Camera
  spec: cameras.CameraSpec
  resize: cameras.Resize
  fov: np.ndarray
  warnings: list
  input_keys: tuple
  ipm_m: np.ndarray | None = None
  ipm_table: tuple | None = None
  fy: float | None = None

  @property
  def n(self) -> int:
    return int(self.config.geometry.n_hmap)

  @property
  def grid(self) -> geometry.BEVGrid:
    return geometry.BEVGrid.from_config(self.config.geometry)

  def grid_outline(self) -> list[list[tuple[float, float]]]:
    """Network-size image polylines of the BEV grid's border (`cameras.grid_outline_points`)."""
    return cameras.grid_outline_points(self.camera, self.grid, self.spec.height,
                                       self.spec.pitch_deg, self.fy)


def make_setup(config, spec: cameras.CameraSpec | None, in_w: int, in_h: int,
               resize_mode: str = "crop") -> Setup:
  """Resolves the camera for (in_w x in_h) inputs, checks it against the checkpoint's training
  camera (warnings) and against the BEV grid (`cameras.CameraError`), and builds the IPM the
  variant reads (none for `stereo` and `cmd`)."""
  g = config.geometry
  train = cameras.spec_from_config(config)
  spec = spec or train
  cameras.validate_spec(spec)
  width, height_px = int(g.image_w), int(g.image_h)
  resize = cameras.Resize.plan(in_w, in_h, width, height_px, resize_mode)
  cam_in = cameras.camera_at_input(spec, in_w, in_h)
  cam, fy = resize.camera(cam_in), resize.fy(cam_in)
  grid = geometry.BEVGrid.from_config(g)
  model_spec = models.spec_from_config(config)
  in_view, disp = cameras.field_of_view(cam, grid, width, height_px, spec.height,
                                        spec.pitch_deg, fy)
  fov = cameras.check_view(cam, grid, spec, in_view, disp, image_w=width, image_h=height_px,
                           max_disp=int(g.max_disp), stereo=model_spec.uses_stereo)
  cfg = ml_collections.ConfigDict(config.to_dict())
  cfg.geometry.f, cfg.geometry.cx, cfg.geometry.cy, cfg.geometry.tx = cam.f, cam.cx, cam.cy, cam.tx
  cfg.geometry.camera_height = float(spec.height)
  warnings = cameras.camera_warnings(train, cam, spec, fov)
  if model_spec.uses_stereo and spec.pitch_deg:
    warnings.append(cameras.stereo_pitch_warning(cam, grid, spec, fov))
  keys = model_spec.input_keys
  setup = Setup(cfg, cam, spec, resize, fov, warnings, keys, fy=fy)
  if "ipm_m" in keys or "ipm_rgb" in keys:
    m = cameras.ipm_homography(cam, grid, spec, fy)      # CameraError: not finite / singular
    if "ipm_m" in keys:
      setup.ipm_m = geometry.ipm_m_vector(m, height_px, width)
    if "ipm_rgb" in keys:
      x, y = geometry.bev_cell_points(grid)
      depth = cameras.project_ground(cam, grid, x, y, spec.height, spec.pitch_deg, fy)[2]
      setup.ipm_table = geometry.rgb_ipm_table(m, grid.n, height_px, width, valid=depth > 1e-6)
  return setup


def describe_setup(setup: Setup) -> str:
  """One line: the camera at the network size, the resize, the share of cells in view."""
  c, s = setup.camera, setup.spec
  stretched = setup.fy is not None and abs(setup.fy - c.f) > 1e-9
  return (f"camera ({s.source}): f={c.f:.3f} cx={c.cx:.3f} cy={c.cy:.3f} px"
          + (f" (fy={setup.fy:.3f}: images stretched)" if stretched else "")
          + f", tx={c.tx:.4f} m, height {s.height:g} m, pitch {s.pitch_deg:g} deg at the network "
          f"size {setup.resize.out_w}x{setup.resize.out_h}; images {setup.resize.describe()}; "
          f"{100 * float(np.mean(setup.fov)):.0f}% of the BEV cells in view")


def prepare_batch(setup: Setup, left_u8: np.ndarray, right_u8: np.ndarray, *,
                  ipm_rgb: np.ndarray | None = None,
                  ipm_m: np.ndarray | None = None) -> tuple[dict, np.ndarray]:
  """One frame as the batch the model reads (B = 1), and the network-size left image.

  Args:
    left_u8, right_u8: uint8 RGB [H, W, 3] at the input size of `setup`.
    ipm_rgb, ipm_m: a precomputed normalised IPM picture [N, N, 3] ([Y, X]) and its 11-vector
      (the authors' `top_ipm`, `top_ipm_m`); computed from the camera and the ground plane
      when None. Used only when the variant reads them (`setup.input_keys`).
  Returns: ({key: float32 [1, ...]} for the keys in `setup.input_keys`, uint8 [h, w, 3]).
  """
  if left_u8.shape != right_u8.shape:
    raise ValueError(f"left image is {left_u8.shape[1]}x{left_u8.shape[0]}, right image is "
                     f"{right_u8.shape[1]}x{right_u8.shape[0]}: a stereo pair has one size")
  left, right = setup.resize.image(left_u8), setup.resize.image(right_u8)
  n, keys, batch = setup.n, setup.input_keys, {}
  if "left" in keys:
    batch["left"] = authors_format.normalize_rgb(left)[None]
  if "right" in keys:
    batch["right"] = authors_format.normalize_rgb(right)[None]
  if "ipm_rgb" in keys:
    if ipm_rgb is None:
      ipm_rgb = compute_ipm_rgb(left, setup.ipm_table, n)
    elif np.shape(ipm_rgb) != (n, n, 3):
      raise ValueError(f"precomputed IPM has shape {np.shape(ipm_rgb)}, the checkpoint's BEV "
                       f"grid needs ({n}, {n}, 3) (geometry.n_hmap={n})")
    batch["ipm_rgb"] = np.asarray(ipm_rgb, np.float32)[None]
  if "ipm_m" in keys:
    m = setup.ipm_m if ipm_m is None else np.asarray(ipm_m, np.float32).reshape(11)
    batch["ipm_m"] = m[None]
  if "cam" in keys:
    batch["cam"] = setup.camera.as_array()[None]
  return batch, left


# ----------------------------------------------------------------------------- prediction


@dataclasses.dataclass
class Prediction:
  """One frame's output. BEV arrays in the network order [Y, X] (rows lateral from ymin,
  columns depth from xmin); `color` is the top view (far at the top, left on the left).

  probs: float32 [N, N, n_classes] class probabilities; label: int32 [N, N] arg-max ids;
  color: uint8 [N, N, 3]; ipm_rgb: float32 [N, N, 3] the normalised IPM input used (None when
  the variant reads none: `stereo`, `cmd`); left_u8: uint8 [H, W, 3] the network-size left
  image; setup: the camera setup (`Setup`: camera at the network size, field of view, warnings).
  """
  probs: np.ndarray
  label: np.ndarray
  color: np.ndarray
  ipm_rgb: np.ndarray | None
  left_u8: np.ndarray
  setup: Setup


def batch_from_images(config, left_u8: np.ndarray, right_u8: np.ndarray, camera=None, *,
                      camera_height: float | None = None) -> dict:
  """The model's batch (B = 1) of one stereo pair: every input `models.INPUT_KEYS` names, in
  the order `sbevnet_jax.make_predict_fn` and the exported function take them (what the
  variant does not read is zeros; `cam` is the camera at the network size). `left_u8`,
  `right_u8`: uint8 RGB [H, W, 3]; `camera` as `Predictor` takes it (None: the checkpoint's),
  the images cropped and resized to the network's size, the IPM computed from the camera."""
  left, right = _as_u8(left_u8, "left"), _as_u8(right_u8, "right")
  spec = Predictor(config, None).camera_spec(camera, camera_height)
  setup = make_setup(config, spec, left.shape[1], left.shape[0])
  batch, _ = prepare_batch(setup, left, right)
  shapes = models.batch_shapes(models.spec_from_config(setup.config), 1)
  batch.setdefault("cam", setup.camera.as_array()[None])
  return {k: batch[k] if k in batch else np.zeros(shapes[k], np.float32)
          for k in models.INPUT_KEYS}


class Predictor:
  """Predicts BEV layouts of stereo pairs with one checkpoint, for any number of cameras.

      config, variables = checkpoints.restore_for_inference("runs/synthetic/ckpt_0")
      predictor = Predictor(config, variables)
      out = predictor(left_u8, right_u8, camera=(f, cx, cy, tx), camera_height=1.5)
      out.probs, out.label, out.color

  `camera`: None (the checkpoint's), a `geometry.Camera` or 4 numbers (f, cx, cy, tx) in the
  pixels of the given images, or a `cameras.CameraSpec`. Images of another size than the
  network's are cropped to its aspect ratio and resized (`resize='stretch'`: resized whole, fx
  and fy scaling apart), the intrinsics following. Setups are cached per (camera, image size);
  `cameras.CameraError` when the camera cannot see the BEV grid.
  """

  def __init__(self, config, variables, *, palette: np.ndarray | None = None,
               resize: str = "crop"):
    self.config, self.variables, self.resize = config, variables, resize
    self.class_ids = class_ids_of(config)
    self.palette = viz.palette_for(self.class_ids) if palette is None else palette
    self._setups: dict = {}

  def camera_spec(self, camera=None, camera_height=None,
                  pitch_deg: float = 0.0) -> cameras.CameraSpec:
    """The `cameras.CameraSpec` of a `camera` argument (see the class docstring)."""
    if isinstance(camera, cameras.CameraSpec):
      return camera
    base = cameras.spec_from_config(self.config)
    height = base.height if camera_height is None else float(camera_height)
    if camera is None:
      return dataclasses.replace(base, height=height, pitch_deg=float(pitch_deg))
    if not isinstance(camera, geometry.Camera):
      camera = geometry.Camera.from_array(camera)
    return cameras.CameraSpec(camera, None, height, float(pitch_deg), "camera argument")

  def setup(self, spec: cameras.CameraSpec, in_w: int, in_h: int) -> Setup:
    """The cached `Setup` of a camera and an input image size."""
    key = (spec, in_w, in_h)
    if key not in self._setups:
      self._setups[key] = make_setup(self.config, spec, in_w, in_h, self.resize)
    return self._setups[key]

  def __call__(self, left: np.ndarray, right: np.ndarray, camera=None, *, camera_height=None,
               pitch_deg: float = 0.0, ipm_rgb=None, ipm_m=None) -> Prediction:
    """left, right: uint8 RGB [H, W, 3]; ipm_rgb/ipm_m: optional precomputed IPM input."""
    left, right = _as_u8(left, "left"), _as_u8(right, "right")
    spec = self.camera_spec(camera, camera_height, pitch_deg)
    setup = self.setup(spec, left.shape[1], left.shape[0])
    batch, left_u8 = prepare_batch(setup, left, right, ipm_rgb=ipm_rgb, ipm_m=ipm_m)
    probs, label = inference.class_predict_fn(setup.config)(self.variables, batch)
    label = np.asarray(label[0])
    used_ipm = batch["ipm_rgb"][0] if "ipm_rgb" in batch else None
    return Prediction(np.asarray(probs[0]), label, viz.colorize(label, self.palette),
                      used_ipm, left_u8, setup)


def predict_frame(config, variables, left: np.ndarray, right: np.ndarray, camera=None, *,
                  camera_height=None, pitch_deg: float = 0.0, ipm_rgb=None,
                  ipm_m=None) -> Prediction:
  """One stereo pair: `Predictor(config, variables)(left, right, camera, ...)`. The jitted
  function is cached across calls, so repeated frames of one camera do not recompile."""
  return Predictor(config, variables)(left, right, camera, camera_height=camera_height,
                                      pitch_deg=pitch_deg, ipm_rgb=ipm_rgb, ipm_m=ipm_m)


def class_ids_of(config) -> dict[str, int]:
  """The config's `eval.class_ids` as a plain {name: id} dict."""
  raw = config.eval.class_ids
  raw = raw.to_dict() if hasattr(raw, "to_dict") else dict(raw)
  return {str(k): int(v) for k, v in raw.items()}


def _as_u8(img, name: str) -> np.ndarray:
  img = np.asarray(img)
  if img.ndim != 3 or img.shape[2] != 3:
    raise ValueError(f"{name} image must be RGB [H, W, 3], got shape {img.shape}")
  if img.dtype != np.uint8:
    raise ValueError(f"{name} image must be uint8 RGB (0..255), got {img.dtype}; the ImageNet "
                     "normalisation is applied here")
  return img
