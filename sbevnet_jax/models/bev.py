"""From the refined volume and the left features to BEV feature maps (stereo and IPM branches)."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from sbevnet_jax import sampling
from sbevnet_jax.models.layers import ConvBN, batch_norm


class StereoBEVReduce(nn.Module):
  """The reference's `StereoBEVFeats` up to (not including) the BEV resampling.

  [B, D, H, W, C] refined volume -> fold height into channels (the reference's permute+view,
  channel c * H + row; computed as row * C + c with the kernel permuted to match) -> [B, W, D, C*H] over the (image column, disparity) plane ->
  dres4_2d_top (convbn-ReLU-convbn) -> x4 bilinear upsample (align_corners=True) ->
  dres4_2d_top_2 -> [B, 4W, 4D, channels].
  """
  channels: int = 256
  reduce_mode: str = "concat"          # concat (the reference) | sum (over the height)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, vol, *, train: bool):
    b, d, h, w, c = vol.shape
    dt = self.dtype
    if self.reduce_mode == "concat":
      # Fold as channel h*C + c (a transpose of contiguous C-float rows) and permute the
      # kernel's input channels instead of the activations (see FoldedConvBN).
      x = jnp.transpose(vol, (0, 3, 1, 2, 4)).reshape(b, w, d, h * c)   # (B, W, D, H*C)
      x = FoldedConvBN(self.channels, c, h, dt, name="dres4_2d_top.0")(x, train=train)
    else:
      x = jnp.transpose(vol.sum(2), (0, 2, 1, 3))                 # (B, W, D, C)
      x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top.0")(x, train=train)
    x = nn.relu(x)
    x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top.2")(x, train=train)
    lowres = x                                                  # (B, W, D, 256)
    x = sampling.resize_bilinear(x, 4 * w, 4 * d, align_corners=True)
    up = x                                                      # (B, 4W, 4D, 256)
    x = nn.relu(ConvBN(self.channels, dtype=dt, name="dres4_2d_top_2.0")(x, train=train))
    x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top_2.2")(x, train=train)
    return x, {"bev_stereo_prewarp_lowres": lowres, "bev_stereo_prewarp_up": up}


class _FoldedConv(nn.Module):
  """3x3 conv (no bias) over rows folded as channel h*C + c, with the kernel stored in the
  reference's order c*H + h ([3, 3, C*H, O]), so weights port unchanged. Permuting the 5 MB
  kernel is cheaper than permuting the activations (the reference's permute+view is an
  element-wise transpose on XLA's CPU backend; bench/experiments/fold_layout.py)."""
  features: int
  n_ch: int
  n_rows: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    c, h, o = self.n_ch, self.n_rows, self.features
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, c * h, o), jnp.float32)
    k = kernel.reshape(3, 3, c, h, o).transpose(0, 1, 3, 2, 4).reshape(3, 3, h * c, o)
    return jax.lax.conv_general_dilated(x.astype(self.dtype), k.astype(self.dtype), (1, 1),
                                        ((1, 1), (1, 1)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


class FoldedConvBN(nn.Module):
  """`ConvBN` with `_FoldedConv` (names `0`, `1` as the reference's convbn)."""
  features: int
  n_ch: int
  n_rows: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    x = _FoldedConv(self.features, self.n_ch, self.n_rows, self.dtype, name="0")(x)
    return batch_norm(train, self.dtype, "1")(x)


def warp_to_bev(src, table, n: int):
  """Resample [B, R, C, K] through a (idx, w) table of n*n cells -> [B, n, n, K] in [Y, X]."""
  idx, w = table
  out = sampling.apply_table(src, idx, w)                       # (B, n*n, K)
  return out.reshape(src.shape[0], n, n, src.shape[-1])
