"""A jit-compiled inference function for other JAX code.

    import sbevnet_jax
    from sbevnet_jax import checkpoints
    config, variables = checkpoints.restore_for_inference("runs/synthetic/ckpt_0")
    predict = sbevnet_jax.make_predict_fn(config)
    log_probs = predict(variables, batch)        # [B, N, N, n_classes], BEV order [Y, X]

`batch` holds what the variant reads (`models.ModelSpec.input_keys`): `left`, `right`
[B, H, W, 3] (ImageNet-normalised RGB), `ipm_rgb` [B, N, N, 3], `ipm_m` [B, 11] (the authors'
top_ipm_m) and `cam` [B, 4] (f, cx, cy, tx); extra keys are ignored. For SBEVNet-CMD the output
is the stereo head's and no IPM input is needed.

Numpy images and a camera in, probabilities and pictures out: `sbevnet_jax.predictor`
(docs/predict.md), built on this function.
"""
from __future__ import annotations

from typing import Callable

import jax

from sbevnet_jax import models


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
