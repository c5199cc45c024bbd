"""From the refined volume and the left features to BEV feature maps (stereo and IPM branches)."""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from sbevnet_jax import sampling
from sbevnet_jax.models.layers import ConvBN, batch_norm, conv_of, relu


@dataclasses.dataclass(frozen=True, eq=False)
class TailPlan:
  """Static gather tables to run `dres4_2d_top_2` only where the stereo table reads.

  `pixels_b`: the flat [4W * 4D] map pixels the stereo table reads (its last conv's outputs);
  `nbr_a` [|A|, 9]: 3x3 inputs of the first conv's output pixels A (= pixels_b dilated by
  3x3) as flat map indices (the map size = the zero row); `nbr_b` [|B|, 9]: 3x3 inputs of the
  last conv's outputs as positions in A; `idx`/`w`: the stereo table over `pixels_b`.
  """
  rows: int
  cols: int
  pixels_b: np.ndarray
  nbr_a: np.ndarray
  nbr_b: np.ndarray
  idx: np.ndarray
  w: np.ndarray


def make_tail_plan(idx, w, rows: int, cols: int) -> TailPlan:
  """The `TailPlan` of a shared stereo table over a rows x cols (= 4W x 4D) map."""
  pixels_b, idx_b = sampling.compact_table(idx, w, rows * cols)
  pixels_a = sampling.dilate3x3(pixels_b, rows, cols)
  nbr_a = sampling.conv3x3_neighbours(pixels_a, np.arange(rows * cols), rows, cols)
  nbr_b = sampling.conv3x3_neighbours(pixels_b, pixels_a, rows, cols)
  return TailPlan(rows, cols, pixels_b, nbr_a, nbr_b, idx_b, np.asarray(w, np.float32))


class Conv3x3(nn.Module):
  """3x3 conv, padding 1, no bias, parameter `kernel` [3, 3, C, O] as `nn.Conv`'s.

  `__call__(x)` convolves a [B, H, W, C] map; `__call__(x, nbr)` computes the same
  convolution at listed pixels only (x: [B, S, C] values at the pixels `nbr` indexes,
  `sampling.conv3x3_at`).
  """
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, nbr=None):
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (3, 3, x.shape[-1], self.features), jnp.float32)
    dt = self.dtype
    if nbr is not None:
      return sampling.conv3x3_at(x.astype(dt), kernel.astype(dt), nbr)
    return conv_of(lambda v, k: jax.lax.conv_general_dilated(
        v.astype(dt), k.astype(dt), (1, 1), ((1, 1), (1, 1)),
        dimension_numbers=("NHWC", "HWIO", "NHWC")), x, kernel)


class TailConvBN(nn.Module):
  """`ConvBN` (names `0`, `1`) whose conv can also run at listed pixels (`Conv3x3`)."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, nbr=None, *, train: bool, defer: bool = False):
    x = Conv3x3(self.features, self.dtype, name="0")(x, nbr)
    return batch_norm(train, self.dtype, "1")(x, defer)


class StereoBEVReduce(nn.Module):
  """The reference's `StereoBEVFeats` up to (not including) the BEV resampling.

  [B, D, H, W, C] refined volume -> fold height into channels (the reference's permute+view,
  channel c * H + row; computed as row * C + c with the kernel permuted to match) ->
  [B, W, D, C*H] over the (image column, disparity) plane ->
  dres4_2d_top (convbn-ReLU-convbn) -> x4 bilinear upsample (align_corners=True) ->
  dres4_2d_top_2 -> [B, 4W, 4D, channels].

  Returns (prewarp map, read values or None, aux). With a `TailPlan` and `train=False`,
  dres4_2d_top_2 also runs at the pixels the stereo table reads only (~12% of the map at the
  CARLA config; in inference BatchNorm is per pixel, so this is exact), giving the second
  value [B, |pixels_b|, channels]; the full map is then for aux use only (jit drops it when
  unused). Training needs the whole map (batch statistics) and gets None.
  """
  channels: int = 256
  reduce_mode: str = "concat"          # concat (the reference) | sum (over the height)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, vol, *, train: bool, plan: TailPlan | None = None):
    b, d, h, w, c = vol.shape
    dt = self.dtype
    if self.reduce_mode == "concat":
      # Fold as channel h*C + c (a transpose of contiguous C-float rows) and permute the
      # kernel's input channels instead of the activations (see FoldedConvBN).
      x = jnp.transpose(vol, (0, 3, 1, 2, 4)).reshape(b, w, d, h * c)   # (B, W, D, H*C)
      x = FoldedConvBN(self.channels, c, h, dt, name="dres4_2d_top.0")(x, train=train, defer=True)
    else:
      x = jnp.transpose(vol.sum(2), (0, 2, 1, 3))                 # (B, W, D, C)
      x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top.0")(x, train=train, defer=True)
    x = relu(x)
    x = ConvBN(self.channels, dtype=dt, name="dres4_2d_top.2")(x, train=train)
    lowres = x                                                  # (B, W, D, 256)
    x = sampling.resize_bilinear(x, 4 * w, 4 * d, align_corners=True,
                                 form="matmul")
    up = x                                                      # (B, 4W, 4D, 256)
    conv_a = TailConvBN(self.channels, dt, name="dres4_2d_top_2.0")
    conv_b = TailConvBN(self.channels, dt, name="dres4_2d_top_2.2")
    full = conv_b(relu(conv_a(x, train=train, defer=True)), train=train)
    read = None
    if plan is not None and not train:
      if up.shape[1:3] != (plan.rows, plan.cols):
        raise ValueError(f"TailPlan is for a {plan.rows}x{plan.cols} map, got {up.shape[1:3]}")
      a = nn.relu(conv_a(up.reshape(b, -1, up.shape[-1]), plan.nbr_a, train=False))
      read = conv_b(a, plan.nbr_b, train=False)
    return full, read, {"bev_stereo_prewarp_lowres": lowres, "bev_stereo_prewarp_up": up}


class _FoldedConv(nn.Module):
  """3x3 conv (no bias) over rows folded as channel h*C + c, with the kernel stored in the
  reference's order c*H + h ([3, 3, C*H, O]), so weights port unchanged. Permuting the 5 MB
  kernel is cheaper than permuting the activations (the reference's permute+view is an
  element-wise transpose on XLA's CPU backend; docs/benchmarks.md, "What was tried")."""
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
  def __call__(self, x, *, train: bool, defer: bool = False):
    x = _FoldedConv(self.features, self.n_ch, self.n_rows, self.dtype, name="0")(x)
    return batch_norm(train, self.dtype, "1")(x, defer)


def warp_to_bev(src, table, n: int):
  """Resample [B, R, C, K] (or flat [B, S, K]) through a (idx, w) table of n*n cells ->
  [B, n, n, K] in [Y, X]."""
  idx, w = table
  out = sampling.apply_table(src, idx, w)                       # (B, n*n, K)
  return out.reshape(src.shape[0], n, n, src.shape[-1])
