"""Concatenation cost volume (built with vmap over disparity levels) and its 3-D refinement.

The refinement's first convolution reads the two feature maps directly (`VolumeConv3x3x3`):
it computes exactly `Conv3x3x3(build_cost_volume(F_L, F_R, D))` without materialising the
[B, D, H, W, 2C] volume. `build_cost_volume` stays the definition (the model returns it as the
aux `cost_volume`, which jit drops unless someone asks for it, e.g. the parity check).
"""
from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from sbevnet_jax.models.layers import ConvBN3D, batch_norm, materialize, relu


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


# --- the first 3x3x3 convolution straight from the feature maps ------------------------------
#
# With K = [K_L | K_R] split along its input channels and l = d + kd - 1, v = u + kw - 1:
#
#   out(d, h, u) = sum_{kd, kw} [0 <= l < D] [l <= v < W]
#                    (P_L[kd, kw](h, v) + P_R[kd, kw](h, v - l))
#
# where P_X[kd, kw] is the 3x1 (rows only, padding 1) convolution of F_X with K_X[kd, :, kw]:
# one 2-D convolution per feature map with 9*O outputs, then masked, shifted sums (static
# shifts that XLA fuses into one elementwise pass). The sums get a hand-written adjoint (the
# same masked shifts run backwards); autodiff's version of the unrolled sum is ~3.6x slower.


def _row_taps(f, k_half, dtype):
  """[B, H, W, C] x [3 kd, 3 kh, 3 kw, C, O] -> [B, H, W, 3 kd, 3 kw, O] in float32.

  Computed in `dtype`, returned in float32 so that the 18-term sums below accumulate in
  float32 under bf16 too (a 3-D convolution accumulates all its terms before rounding).
  """
  kd, kh, kw, c, o = k_half.shape
  k = jnp.transpose(k_half, (1, 3, 0, 2, 4)).reshape(kh, 1, c, kd * kw * o)
  y = jax.lax.conv_general_dilated(f.astype(dtype), k.astype(dtype), (1, 1), ((1, 1), (0, 0)),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                   preferred_element_type=jnp.float32)
  b, h, w, _ = y.shape
  return y.reshape(b, h, w, kd, kw, o)


def _shift_cols(p, s: int):
  """q[:, :, u] = p[:, :, u - s], zero where u - s falls outside [0, W); p is [B, H, W, O]."""
  w = p.shape[2]
  if abs(s) >= w:
    return jnp.zeros_like(p)
  zero = jnp.zeros((), p.dtype)
  if s >= 0:
    return jax.lax.pad(p[:, :, :w - s], zero, [(0, 0, 0), (0, 0, 0), (s, 0, 0), (0, 0, 0)])
  return jax.lax.pad(p[:, :, -s:], zero, [(0, 0, 0), (0, 0, 0), (0, -s, 0), (0, 0, 0)])


def _terms(n_levels: int, w: int):
  """Static (d, kd, kw, shift_L, shift_R, mask_L, mask_R) for every term of the sum.

  The masks are [1, 1, W, 1] boolean numpy arrays over the output column u.
  """
  u = np.arange(w)[None, None, :, None]
  for d in range(n_levels):
    for kd in range(3):
      l = d + kd - 1
      if not 0 <= l < n_levels:
        continue
      for kw in range(3):
        v = u + kw - 1                                          # the volume column read
        yield d, kd, kw, 1 - kw, l - kw + 1, v >= l, (v >= l) & (v < w)


def _assemble_impl(pl, pr, n_levels: int):
  w = pl.shape[2]
  levels = [None] * n_levels
  for d, kd, kw, sl, sr, ml, mr in _terms(n_levels, w):
    t = (jnp.where(ml, _shift_cols(pl[:, :, :, kd, kw], sl), 0)
         + jnp.where(mr, _shift_cols(pr[:, :, :, kd, kw], sr), 0))
    levels[d] = t if levels[d] is None else levels[d] + t
  return jnp.stack(levels, axis=1)                              # [B, D, H, W, O]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _assemble(pl, pr, n_levels):
  return _assemble_impl(pl, pr, n_levels)


def _assemble_fwd(pl, pr, n_levels):
  return _assemble_impl(pl, pr, n_levels), None


def _assemble_bwd(n_levels, _, g):
  b, _, h, w, o = g.shape
  gl = [[None] * 3 for _ in range(3)]
  gr = [[None] * 3 for _ in range(3)]
  for d, kd, kw, sl, sr, ml, mr in _terms(n_levels, w):
    gd = g[:, d]
    tl = _shift_cols(jnp.where(ml, gd, 0), -sl)
    tr = _shift_cols(jnp.where(mr, gd, 0), -sr)
    gl[kd][kw] = tl if gl[kd][kw] is None else gl[kd][kw] + tl
    gr[kd][kw] = tr if gr[kd][kw] is None else gr[kd][kw] + tr
  zero = jnp.zeros((b, h, w, o), g.dtype)

  def stack(t):
    return jnp.stack([jnp.stack([zero if t[i][j] is None else t[i][j] for j in range(3)], 3)
                      for i in range(3)], 3)                    # [B, H, W, 3, 3, O]

  return stack(gl), stack(gr)


_assemble.defvjp(_assemble_fwd, _assemble_bwd)


def volume_conv3x3x3(feat_left, feat_right, kernel, n_levels: int, dtype=jnp.float32):
  """== Conv3x3x3 with `kernel` [3, 3, 3, 2C, O] applied to build_cost_volume(F_L, F_R, D)."""
  c = feat_left.shape[-1]
  if kernel.shape[3] != 2 * c:
    raise ValueError(f"kernel {kernel.shape} does not take 2 x {c} feature channels")
  pl = _row_taps(feat_left, kernel[:, :, :, :c], dtype)
  pr = _row_taps(feat_right, kernel[:, :, :, c:], dtype)
  return _assemble(pl, pr, n_levels).astype(dtype)


class VolumeConv3x3x3(nn.Module):
  """`Conv3x3x3` of the concatenation cost volume, computed from the two feature maps.

  Same parameter ("kernel", [kd, kh, kw, 2C, O]) as `layers.Conv3x3x3`, so checkpoints and the
  torch port see no difference. At the CARLA size this is 0.3x the time of building the volume
  and convolving it, forward and backward (docs/benchmarks.md, "What was tried").
  """
  features: int
  n_levels: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat_left, feat_right):
    c = feat_left.shape[-1]
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, 3, 2 * c, self.features),
                        jnp.float32)
    return volume_conv3x3x3(feat_left, feat_right, kernel, self.n_levels, self.dtype)


class VolumeConvBN3D(nn.Module):
  """`ConvBN3D` (names `0`, `1`) whose input is the cost volume of (F_L, F_R)."""
  features: int
  n_levels: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat_left, feat_right, *, train: bool, defer: bool = False):
    x = VolumeConv3x3x3(self.features, self.n_levels, self.dtype, name="0")(feat_left, feat_right)
    return batch_norm(train, self.dtype, "1")(x, defer)


class CostVolumeRefine(nn.Module):
  """dres0: convbn3d-ReLU-convbn3d-ReLU; dres1..N: convbn3d-ReLU-convbn3d, added to the input.

  Takes the two feature maps; dres0's first convolution consumes their cost volume
  (`n_levels` disparity levels) without building it.
  """
  channels: int = 32
  n_blocks: int = 4
  n_levels: int = 48
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat_left, feat_right, *, train: bool):
    c, dt = self.channels, self.dtype
    x = relu(VolumeConvBN3D(c, self.n_levels, dt, name="dres0.0")(
        feat_left.astype(dt), feat_right.astype(dt), train=train, defer=True))
    x = relu(ConvBN3D(c, dt, name="dres0.2")(x, train=train, defer=True))
    for i in range(1, self.n_blocks + 1):
      y = relu(ConvBN3D(c, dt, name=f"dres{i}.0")(x, train=train, defer=True))
      x = ConvBN3D(c, dt, name=f"dres{i}.2")(y, train=train) + materialize(x)
    return materialize(x)
