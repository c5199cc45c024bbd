"""A jit-compiled inference function for other JAX code.

    import sbevnet_jax
    from sbevnet_jax import checkpoints
    config, variables = checkpoints.restore_for_inference("runs/synthetic/ckpt_0")
    predict = sbevnet_jax.make_predict_fn(config)
    log_probs = predict(variables, batch)        # [B, N, N, n_classes], BEV order [Y, X]

`batch` holds `left`, `right` [B, H, W, 3] (ImageNet-normalised RGB), `ipm_rgb` [B, N, N, 3],
`ipm_m` [B, 11] (the authors' top_ipm_m) and `cam` [B, 4] (f, cx, cy, tx); a variant reads
only what it needs. For SBEVNet-CMD the output is the stereo head's.

Numpy API (your own images and camera; see docs/predict.md):

    from sbevnet_jax.inference import Predictor
    predictor = Predictor(config, variables)
    out = predictor(left_u8, right_u8, camera=(f, cx, cy, tx), camera_height=1.5)
    out.probs      # float32 [N, N, n_classes] class probabilities, [Y, X]
    out.label      # int32 [N, N] arg-max label ids
    out.color      # uint8 [N, N, 3] top-view picture in the project's palette

One jitted function per model spec and input shape is shared by all frames (no recompilation
per frame); a new camera with `geometry.fixed_cam` is a new stereo table, so one new compile.
"""
from __future__ import annotations

import collections
import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from sbevnet_jax import geometry, models, predict_lib, viz


def make_predict_fn(config, *, with_aux: bool = False) -> Callable:
  """Returns a pure, jitted `predict(variables, batch) -> log_probs` (or `(log_probs, aux)`).

  The model (and its sampling tables for a fixed camera) is built once here; shapes and the
  configuration are checked when `predict` is first traced, before XLA compiles anything. The
  function is retraced only when the batch shapes change.
  """
  model = models.build_model(config)

  def predict(variables, batch):
    log_probs, aux = model.apply(variables, batch, train=False)
    return (log_probs, aux) if with_aux else log_probs

  return jax.jit(predict)


# ----------------------------------------------------------------------------- numpy API
# Numpy images + a camera in, class probabilities and a coloured picture out. One jitted
# function per model spec (so per camera when the camera is fixed in the spec) and input
# shape, cached at module level: frames of one camera never recompile.

TRACE_COUNTS: collections.Counter = collections.Counter()   # tests: traces of the numpy API


@functools.lru_cache(maxsize=16)
def _class_predict_fn(spec: models.ModelSpec) -> Callable:
  model = models.SBEVNet(spec)

  def predict(variables, batch):
    TRACE_COUNTS["predict_frame"] += 1                     # runs once per trace, not per call
    log_probs, _ = model.apply(variables, batch, train=False)
    return jnp.exp(log_probs), jnp.argmax(log_probs, axis=-1).astype(jnp.int32)

  return jax.jit(predict)


def class_predict_fn(config) -> Callable:
  """Jitted `f(variables, batch) -> (probs [B, N, N, C], label int32 [B, N, N])`, shared by
  every config with the same model spec (architecture, image size, BEV grid, and the camera
  when `geometry.fixed_cam`; per-sample-camera models read `cam` from the batch, so one
  function serves every camera)."""
  spec = models.spec_from_config(config)
  if not spec.fixed_cam:
    spec = dataclasses.replace(spec, camera=models.ModelSpec.camera)
  return _class_predict_fn(spec)


@dataclasses.dataclass
class Prediction:
  """One frame's output. BEV arrays in the network order [Y, X] (rows lateral from ymin,
  columns depth from xmin); `color` is the top view (far at the top, left on the left).

  probs: float32 [N, N, n_classes] class probabilities; label: int32 [N, N] arg-max ids;
  color: uint8 [N, N, 3]; ipm_rgb: float32 [N, N, 3] the normalised IPM input used;
  left_u8: uint8 [H, W, 3] the network-size left image; setup: the camera setup
  (`predict_lib.Setup`: camera at the network size, field of view, warnings).
  """
  probs: np.ndarray
  label: np.ndarray
  color: np.ndarray
  ipm_rgb: np.ndarray
  left_u8: np.ndarray
  setup: predict_lib.Setup


class Predictor:
  """Predicts BEV layouts of stereo pairs with one checkpoint, for any number of cameras.

      config, variables = checkpoints.restore_for_inference("runs/synthetic/ckpt_0")
      predictor = Predictor(config, variables)
      out = predictor(left_u8, right_u8, camera=(f, cx, cy, tx), camera_height=1.5)
      out.probs, out.label, out.color

  `camera`: None (the checkpoint's), a `geometry.Camera` or 4 numbers (f, cx, cy, tx) in the
  pixels of the given images, or a `predict_lib.CameraSpec`. Images of another size than the
  network's are cropped to its aspect ratio and resized (`resize='stretch'`: resized whole, fx
  and fy scaling apart), the intrinsics following. Setups are cached per (camera, image size);
  `CameraError` when the camera cannot see the BEV grid.
  """

  def __init__(self, config, variables, *, palette: np.ndarray | None = None,
               resize: str = "crop"):
    self.config, self.variables, self.resize = config, variables, resize
    self.class_ids = _class_ids(config)
    self.palette = viz.palette_for(self.class_ids) if palette is None else palette
    self._setups: dict = {}

  def camera_spec(self, camera=None, camera_height=None, pitch_deg: float = 0.0):
    if isinstance(camera, predict_lib.CameraSpec):
      return camera
    base = predict_lib.spec_from_config(self.config)
    height = base.height if camera_height is None else float(camera_height)
    if camera is None:
      return dataclasses.replace(base, height=height, pitch_deg=float(pitch_deg))
    if not isinstance(camera, geometry.Camera):
      camera = geometry.Camera.from_array(camera)
    return predict_lib.CameraSpec(camera, None, height, float(pitch_deg), "camera argument")

  def setup(self, spec: predict_lib.CameraSpec, in_w: int, in_h: int) -> predict_lib.Setup:
    key = (spec, in_w, in_h)
    if key not in self._setups:
      self._setups[key] = predict_lib.make_setup(self.config, spec, in_w, in_h, self.resize)
    return self._setups[key]

  def __call__(self, left: np.ndarray, right: np.ndarray, camera=None, *, camera_height=None,
               pitch_deg: float = 0.0, ipm_rgb=None, ipm_m=None) -> Prediction:
    """left, right: uint8 RGB [H, W, 3]; ipm_rgb/ipm_m: optional precomputed IPM input."""
    left, right = _as_u8(left, "left"), _as_u8(right, "right")
    spec = self.camera_spec(camera, camera_height, pitch_deg)
    setup = self.setup(spec, left.shape[1], left.shape[0])
    batch = predict_lib.prepare_batch(setup, left, right, ipm_rgb=ipm_rgb, ipm_m=ipm_m)
    left_u8 = batch.pop("left_u8")
    probs, label = class_predict_fn(setup.config)(self.variables, batch)
    label = np.asarray(label[0])
    return Prediction(np.asarray(probs[0]), label, viz.colorize(label, self.palette),
                      batch["ipm_rgb"][0], left_u8, setup)


def predict_frame(config, variables, left: np.ndarray, right: np.ndarray, camera=None, *,
                  camera_height=None, pitch_deg: float = 0.0, ipm_rgb=None,
                  ipm_m=None) -> Prediction:
  """One stereo pair: `Predictor(config, variables)(left, right, camera, ...)`. The jitted
  function is cached across calls, so repeated frames of one camera do not recompile."""
  return Predictor(config, variables)(left, right, camera, camera_height=camera_height,
                                      pitch_deg=pitch_deg, ipm_rgb=ipm_rgb, ipm_m=ipm_m)


def _as_u8(img, name: str) -> np.ndarray:
  img = np.asarray(img)
  if img.ndim != 3 or img.shape[2] != 3:
    raise ValueError(f"{name} image must be RGB [H, W, 3], got shape {img.shape}")
  if img.dtype != np.uint8:
    raise ValueError(f"{name} image must be uint8 RGB (0..255), got {img.dtype}; the ImageNet "
                     "normalisation is applied here")
  return img


def _class_ids(config) -> dict:
  raw = config.eval.class_ids
  raw = raw.to_dict() if hasattr(raw, "to_dict") else dict(raw)
  return {str(k): int(v) for k, v in raw.items()}
