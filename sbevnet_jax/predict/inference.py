"""Jit-compiled inference functions: one for other JAX code, one shared by every predicted frame.

    import sbevnet_jax
    from sbevnet_jax import checkpoints
    config, variables = checkpoints.restore_for_inference("runs/synthetic/ckpt_0")
    predict = sbevnet_jax.make_predict_fn(config)
    log_probs = predict(variables, batch)        # [B, N, N, n_classes], BEV order [Y, X]

`batch` holds what the variant reads (`models.ModelSpec.input_keys`): `left`, `right`
[B, H, W, 3] (ImageNet-normalised RGB), `ipm_rgb` [B, N, N, 3], `ipm_m` [B, 11] (the authors'
top_ipm_m) and `cam` [B, 4] (f, cx, cy, tx); extra keys are ignored. For SBEVNet-CMD the output
is the stereo head's and no IPM input is needed.

`class_predict_fn(config)` is the project's one cache of jitted inference functions: the numpy
predictor (`sbevnet_jax.predict.predictor`, docs/predict.md) calls it for every frame, so frames
of one model spec never recompile.
"""
from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from sbevnet_jax import models

TRACE_COUNTS: collections.Counter = collections.Counter()   # tests: traces of the cached functions
_CLASS_FNS: collections.OrderedDict = collections.OrderedDict()
MAX_CACHED = 16


def make_predict_fn(config, *, with_aux: bool = False) -> Callable:
  """Returns a pure, jitted `predict(variables, batch) -> log_probs` (or `(log_probs, aux)`).

  The model (and its sampling tables for a fixed camera) is built once here; shapes and the
  configuration are checked when `predict` is first traced, before XLA compiles anything. The
  function is retraced only when the batch shapes change. Each call builds a new function;
  `class_predict_fn` returns a cached one.
  """
  model = models.build_model(config)

  def predict(variables, batch):
    log_probs, aux = model.apply(variables, batch, train=False)
    return (log_probs, aux) if with_aux else log_probs

  return jax.jit(predict)


def cache_key(config) -> models.ModelSpec:
  """What decides the compiled function: the model spec (architecture, image size, BEV grid),
  with the camera only when `geometry.fixed_cam` bakes it into the stereo table (a
  per-sample-camera model reads `cam` from the batch, so one function serves every camera)."""
  spec = models.spec_from_config(config)
  if not spec.fixed_cam:
    spec = dataclasses.replace(spec, camera=models.ModelSpec.camera)
  return spec


def class_predict_fn(config) -> Callable:
  """Jitted `f(variables, batch) -> (probs [B, N, N, C], label int32 [B, N, N])` over
  `make_predict_fn(config)`, shared by every config with the same `cache_key`. The last
  `MAX_CACHED` keys are kept."""
  key = cache_key(config)
  if key in _CLASS_FNS:
    _CLASS_FNS.move_to_end(key)
    return _CLASS_FNS[key]
  log_probs_fn = make_predict_fn(config)

  def predict(variables, batch):
    TRACE_COUNTS["class_predict"] += 1                     # runs once per trace, not per call
    log_probs = log_probs_fn(variables, batch)
    return jnp.exp(log_probs), jnp.argmax(log_probs, axis=-1).astype(jnp.int32)

  _CLASS_FNS[key] = jax.jit(predict)
  while len(_CLASS_FNS) > MAX_CACHED:
    _CLASS_FNS.popitem(last=False)
  return _CLASS_FNS[key]
