"""A PSMNet-style disparity head over the refined cost volume (soft-argmin regression).

  refined [B, D, H/4, W/4, C]  (D = max_disp/4 levels; level k compares F_L(u) with F_R(u - k),
                                a shift of k feature pixels = 4k full-resolution pixels)
  ConvBN3D(C) - ReLU - Conv3x3x3(1)                     -> cost [B, D, H/4, W/4]
  trilinear upsample (`upsample_cost`)                  -> cost [B, max_disp, H, W]
  softmax over disparity, soft-argmin (`soft_argmin`)   -> disparity [B, H, W]

The disparity is in full-resolution pixels of the left image (its column u matches the right
image's column u - d), the convention of the `disparity` key of the data (docs/data.md).

Upsampling: spatially bilinear with `align_corners=False` (a feature pixel covers 4x4 image
pixels, as everywhere in the model); along disparity, output disparity i reads level i/4
linearly, so level k lands exactly on disparity 4k (the volume's shift), and the 3
disparities past 4(D-1) repeat level D-1's cost. PSMNet's trilinear
`F.upsample` with align_corners=False would put level k at disparity 4k + 1.5, an offset the
head would otherwise have to learn. Used by SBEVNet's optional disparity loss
(`loss.disparity_weight`), by the disparity probe (`sbevnet_jax.probe`) and by the
Pseudo-LiDAR baselines (`models.pseudo_lidar`).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from sbevnet_jax import sampling
from sbevnet_jax.models.layers import Conv3x3x3, ConvBN3D


def soft_argmin(cost: jax.Array) -> jax.Array:
  """Expected disparity under softmax(cost) over axis 1: sum_d d * p_d (PSMNet's regression).

  Args:
    cost: [B, D, H, W] matching scores (higher = more likely), disparity d = 0..D-1 px.
  Returns:
    float32 [B, H, W] disparity in px.
  """
  prob = jax.nn.softmax(cost.astype(jnp.float32), axis=1)                 # (B, D, H, W)
  d = jnp.arange(cost.shape[1], dtype=jnp.float32)
  return jnp.einsum("bdhw,d->bhw", prob, d)


def upsample_cost(cost: jax.Array, max_disp: int) -> jax.Array:
  """[B, D, h, w] per-level costs -> [B, max_disp, 4h, 4w] per-pixel, per-disparity costs.

  Disparity axis: output disparity i reads level position min(i / 4, D - 1) linearly (level k
  is disparity 4k). Spatial axes: bilinear, align_corners=False (torch `interpolate`).
  """
  b, d, h, w = cost.shape
  pos = np.minimum(np.arange(max_disp, dtype=np.float64) / 4.0, d - 1)
  i0 = np.floor(pos).astype(np.int32)
  i1 = np.minimum(i0 + 1, d - 1)
  frac = jnp.asarray((pos - i0).astype(np.float32), cost.dtype)[None, :, None, None]
  c0 = cost[:, i0]
  cost = c0 + (cost[:, i1] - c0) * frac                                    # (B, max_disp, h, w)
  x = cost.reshape(b * max_disp, h, w, 1)
  x = sampling.resize_bilinear(x, 4 * h, 4 * w, align_corners=False)      # (B*max_disp, 4h, 4w, 1)
  return x.reshape(b, max_disp, 4 * h, 4 * w)


class DisparityHead(nn.Module):
  """`__call__(refined [B, D, H/4, W/4, C], *, train) -> (disparity [B, H, W], cost
  [B, max_disp, H, W])`; see the module docstring. `channels`: width of the hidden 3-D conv."""
  max_disp: int
  channels: int = 32
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, refined, *, train: bool):
    b, d, h4, w4, c = refined.shape
    if 4 * d > self.max_disp:
      raise ValueError(f"DisparityHead: the volume has {d} levels, more than max_disp/4 = "
                       f"{self.max_disp // 4} (geometry.max_disp={self.max_disp})")
    x = nn.relu(ConvBN3D(self.channels, self.dtype, name="0")(refined, train=train))
    x = Conv3x3x3(1, self.dtype, name="1")(x)                              # (B, D, h, w, 1)
    cost = upsample_cost(x[..., 0].astype(jnp.float32), self.max_disp)    # (B, max_disp, H, W)
    return soft_argmin(cost), cost
