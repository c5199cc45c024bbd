"""From the refined volume and the left features to BEV feature maps (stereo and IPM branches)."""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp
from flax import linen as nn

from sbevnet_jax import sampling
from sbevnet_jax.models.layers import ConvBN


class StereoBEVReduce(nn.Module):
  """The reference's `StereoBEVFeats` up to (not including) the BEV resampling.

  [B, D, H, W, C] refined volume -> fold height into channels (channel = c * H + row, the
  reference's permute+view) -> [B, W, D, C*H] over the (image column, disparity) plane ->
  dres4_2d_top (convbn-ReLU-convbn) -> x4 bilinear upsample (align_corners=True) ->
  dres4_2d_top_2 -> [B, 4W, 4D, channels].
  """
  channels: int = 256
  reduce_mode: str = "concat"          # concat (the reference) | sum (over the height)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, vol, *, train: bool):
    b, d, h, w, c = vol.shape
    x = jnp.transpose(vol, (0, 3, 1, 4, 2))                     # (B, W, D, C, H)
    x = x.reshape(b, w, d, c * h) if self.reduce_mode == "concat" else x.sum(-1)
    dt = self.dtype
    x = nn.relu(ConvBN(self.channels, dtype=dt, name="dres4_2d_top.0")(x, train=train))
    x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top.2")(x, train=train)
    lowres = x                                                  # (B, W, D, 256)
    x = sampling.resize_bilinear(x, 4 * w, 4 * d, align_corners=True)
    up = x                                                      # (B, 4W, 4D, 256)
    x = nn.relu(ConvBN(self.channels, dtype=dt, name="dres4_2d_top_2.0")(x, train=train))
    x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top_2.2")(x, train=train)
    return x, {"bev_stereo_prewarp_lowres": lowres, "bev_stereo_prewarp_up": up}


def warp_to_bev(src, table, n: int):
  """Resample [B, R, C, K] through a (idx, w) table of n*n cells -> [B, n, n, K] in [Y, X]."""
  idx, w = table
  out = sampling.apply_table(src, idx, w)                       # (B, n*n, K)
  return out.reshape(src.shape[0], n, n, src.shape[-1])
