"""Training losses: visibility-masked pixel-wise cross-entropy and the CMD feature L1.

Shapes: BEV arrays are [B, N, N, ...] in network order ([Y, X]); `log_probs` are
log-softmax outputs [B, N, N, C]; `labels` int [B, N, N] raw dataset ids; `mask` bool [B, N, N]
visibility (True = the cell is in the camera's view and is supervised).
"""
from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp


def masked_cross_entropy(log_probs: jax.Array, labels: jax.Array,
                         mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Mean negative log-likelihood over the visible cells of the whole batch.

  Cells outside `mask` contribute nothing, whatever their label (like the authors'
  `NLLLoss2d(ignore_index=-100)` with the invisible labels set to -100). Labels outside
  [0, C) must be masked out. With no visible cell the loss is 0.

  Returns:
    (loss, n_visible): float32 scalars.
  """
  n_classes = log_probs.shape[-1]
  safe = jnp.clip(labels.astype(jnp.int32), 0, n_classes - 1)
  nll = -jnp.take_along_axis(log_probs, safe[..., None], axis=-1)[..., 0]  # (B, N, N)
  weight = mask.astype(log_probs.dtype)
  n_visible = jnp.sum(weight)
  loss = jnp.sum(jnp.where(mask, nll, 0.0)) / jnp.maximum(n_visible, 1.0)
  return loss, n_visible


def first_k_l1(ipm_feats: jax.Array, stereo_feats: jax.Array, k: int,
               stop_grad_ipm: bool = False) -> jax.Array:
  """Mean |R_ipm[..., :K] - R_stereo[..., :K]| over batch, cells and the first K channels.

  The paper's L_KT = ||R_IPM_feat[:K] - R_stereo[:K]||_1 (a mean, so that its scale does not
  grow with N or K). `k = -1` uses all channels of `ipm_feats`. With `stop_grad_ipm` the IPM
  features act as a fixed teacher; by default both branches receive the gradient.
  """
  c_ipm, c_st = ipm_feats.shape[-1], stereo_feats.shape[-1]
  k = c_ipm if k == -1 else int(k)
  if not 0 < k <= min(c_ipm, c_st):
    raise ValueError(f"config.model.cmd_k={k}: must be -1 or in 1..{min(c_ipm, c_st)} "
                     f"(IPM features have {c_ipm} channels, stereo BEV {c_st})")
  teacher = ipm_feats[..., :k]
  if stop_grad_ipm:
    teacher = jax.lax.stop_gradient(teacher)
  return jnp.mean(jnp.abs(teacher - stereo_feats[..., :k]))


def sbevnet_loss(log_probs: jax.Array, aux: Mapping[str, jax.Array], batch: Mapping[str, Any],
                 config: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The training loss of `config.model.variant` and its named parts (for logging).

  All variants: masked CE of `log_probs`. Variant `cmd` (SBEVNet-CMD):
  w_stereo * CE(stereo head) + w_ipm * CE(IPM head) + w_l1 * L1(first K feature channels),
  the weights from `config.loss` (the paper: all 1).
  """
  labels, mask = batch["label"], batch["mask"]
  ce, n_visible = masked_cross_entropy(log_probs, labels, mask)
  parts = {"ce": ce, "visible_frac": n_visible / mask.size}
  if config.model.variant != "cmd":
    return ce, parts
  for key in ("log_probs_ipm", "bev_ipm_feats", "bev_stereo"):
    if key not in aux:
      raise KeyError(f"variant 'cmd' needs aux[{key!r}] from the model; got {sorted(aux)}")
  lw = config.loss
  ce_ipm, _ = masked_cross_entropy(aux["log_probs_ipm"], labels, mask)
  l1 = first_k_l1(aux["bev_ipm_feats"], aux["bev_stereo"], config.model.cmd_k,
                  stop_grad_ipm=bool(lw.get("cmd_stop_grad_ipm", False)))
  total = (lw.cmd_ce_stereo_weight * ce + lw.cmd_ce_ipm_weight * ce_ipm
           + lw.cmd_l1_weight * l1)
  parts.update(ce_ipm=ce_ipm, cmd_l1=l1)
  return total, parts
