"""Concatenation cost volume (built with vmap over disparity levels) and its 3-D refinement."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from sbevnet_jax.models.layers import ConvBN3D


def build_cost_volume(feat_left, feat_right, n_levels: int):
  """[B, H, W, C] x 2 -> [B, D, H, W, 2C] with D = n_levels (= max_disp / 4).

  Level d holds [F_L(u), F_R(u - d)] at columns u >= d and zeros at u < d (both halves), as
  the reference's `build_cost_volume`.
  """
  w = feat_left.shape[2]
  cols = jnp.arange(w)

  def level(d):
    keep = (cols >= d)[None, None, :, None]
    shifted = jnp.roll(feat_right, d, axis=2)                   # shifted[u] = F_R[u - d]
    return jnp.where(keep, jnp.concatenate([feat_left, shifted], -1), 0)

  vol = jax.vmap(level)(jnp.arange(n_levels))                   # (D, B, H, W, 2C)
  return jnp.moveaxis(vol, 0, 1)                                # (B, D, H, W, 2C)


class CostVolumeRefine(nn.Module):
  """dres0: convbn3d-ReLU-convbn3d-ReLU; dres1..N: convbn3d-ReLU-convbn3d, added to the input."""
  channels: int = 32
  n_blocks: int = 4
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, vol, *, train: bool):
    c, dt = self.channels, self.dtype
    x = nn.relu(ConvBN3D(c, dt, name="dres0.0")(vol.astype(dt), train=train))
    x = nn.relu(ConvBN3D(c, dt, name="dres0.2")(x, train=train))
    for i in range(1, self.n_blocks + 1):
      y = nn.relu(ConvBN3D(c, dt, name=f"dres{i}.0")(x, train=train))
      x = ConvBN3D(c, dt, name=f"dres{i}.2")(y, train=train) + x
    return x
