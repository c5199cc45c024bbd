"""Small building blocks shared by the SBEVNet modules (channels-last).

Module names mirror the PyTorch reference's state_dict prefixes (e.g. a block called
`firstconv.0` holds `0` = conv and `1` = BatchNorm, exactly as `firstconv.0.0.weight` /
`firstconv.0.1.running_mean` there), so `torch_port` maps names mechanically.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import linen as nn

from sbevnet_jax import sampling

BN_EPS = 1e-5          # torch BatchNorm default
BN_MOMENTUM = 0.9      # flax convention: torch momentum 0.1


_SUM_BLOCKS = 32


def channel_sums(a):
  """The sum of [B, ..., C] over all axes but the last, as matrix-vector products.

  The rows are cut into about 32 blocks (whole batch elements first, so a batch-sharded
  array stays sharded), each summed by one product with a vector of ones, and the block
  sums added. On XLA's CPU backend this is 1.5-2.2x faster than `jnp.sum` over the leading
  axes (a strided reduce-window loop) and, being blocked, within 1e-6 of it; 0.94x the CARLA
  train step (docs/benchmarks.md, "The train step's non-convolution time").
  """
  b, c = a.shape[0], a.shape[-1]
  m = a.size // (b * c)
  k = max(d for d in range(1, max(1, _SUM_BLOCKS // b) + 1) if m % d == 0)
  blocks = a.reshape(b * k, m // k, c)
  ones = jnp.ones(blocks.shape[:2], a.dtype)
  return jnp.einsum("rn,rnc->rc", ones, blocks, precision=jax.lax.Precision.HIGHEST).sum(0)


# Train-mode BatchNorm is two functions with hand-written backward passes (XLA's CPU
# reductions for autodiff's version are slow): `_bn_stats` (batch mean, variance, 1/std) and
# `_bn_normalize` (the per-channel affine map they define). Their backward passes add up to
# the closed-form BatchNorm gradient, scale/std * (dy - (sum dy + xhat * sum dy*xhat) / n),
# with the same two channel sums. Split, the normalisation can be recomputed from the BN's
# input in the backward pass of the convolution that consumes it (`PendingBN`).


@jax.custom_vjp
def _bn_stats(x):
  """[B, ..., C] -> (batch mean, biased batch variance, 1/sqrt(var + eps)), float32 [C] each."""
  return _bn_stats_impl(x)


def _bn_stats_impl(x):
  xf = x.astype(jnp.float32)
  n = x.size // x.shape[-1]
  mean = channel_sums(xf) / n
  var = channel_sums(jnp.square(xf - mean)) / n
  return mean, var, jax.lax.rsqrt(var + BN_EPS)


def _bn_stats_fwd(x):
  mean, var, inv = _bn_stats_impl(x)
  return (mean, var, inv), (x, mean, inv)


def _bn_stats_bwd(res, cts):
  """Elementwise: d mean/dx = 1/n, d var/dx = 2 (x - mean)/n (its mean path sums to zero)."""
  x, mean, inv = res
  dmean, dvar, dinv = cts
  n = x.size // x.shape[-1]
  dv = dvar - 0.5 * inv * inv * inv * dinv
  dx = dmean / n + (2.0 / n) * dv * (x.astype(jnp.float32) - mean)
  return (dx.astype(x.dtype),)


_bn_stats.defvjp(_bn_stats_fwd, _bn_stats_bwd)


@jax.custom_vjp
def _bn_normalize(x, mean, inv, scale, bias):
  """(x - mean) * inv * scale + bias, per channel, computed as one multiply-add in float32."""
  return _bn_normalize_impl(x, mean, inv, scale, bias)


def _bn_normalize_impl(x, mean, inv, scale, bias):
  a = scale * inv
  return (x.astype(jnp.float32) * a + (bias - mean * a)).astype(x.dtype)


def _bn_normalize_fwd(x, mean, inv, scale, bias):
  return _bn_normalize_impl(x, mean, inv, scale, bias), (x, mean, inv, scale)


def _bn_normalize_bwd(res, dy):
  x, mean, inv, scale = res
  dy = dy.astype(jnp.float32)
  xhat = (x.astype(jnp.float32) - mean) * inv
  sum_dy = channel_sums(dy)
  sum_dy_xhat = channel_sums(dy * xhat)
  dx = (scale * inv) * dy
  dmean = -(scale * inv) * sum_dy
  dinv = scale * sum_dy_xhat / inv                  # d y / d inv = (x - mean) * scale
  return dx.astype(x.dtype), dmean, dinv, sum_dy_xhat, sum_dy


_bn_normalize.defvjp(_bn_normalize_fwd, _bn_normalize_bwd)


class PendingBN(NamedTuple):
  """A train-mode BatchNorm (+ ReLU) output that has not been computed yet.

  `BatchNorm(...)(x, defer=True)` returns one in training; a convolution of this module
  (`conv_of`) computes the normalisation (and ReLU) from the BN's input `x` as its own input
  and, in its backward pass, computes it again instead of storing it. The train step then
  keeps only the BN's input for both the BatchNorm's and the convolution's gradients, where
  it kept that and a (transposed) copy of the normalised map: XLA's temporaries for the CARLA
  train step 5.06 -> 4.05 GB at no measurable cost in time (docs/benchmarks.md, "Training
  memory"). Anything else that reads it calls `materialize`. Same arithmetic as computing the
  value first.
  """
  x: jax.Array
  mean: jax.Array
  inv: jax.Array
  scale: jax.Array
  bias: jax.Array
  relu: bool = False

  @property
  def shape(self):
    return self.x.shape

  @property
  def dtype(self):
    return self.x.dtype


def _pending_value(relu, x, mean, inv, scale, bias):
  y = _bn_normalize(x, mean, inv, scale, bias)
  return jax.nn.relu(y) if relu else y


def materialize(x):
  """The array a `PendingBN` stands for; any other value unchanged."""
  if isinstance(x, PendingBN):
    return _pending_value(x.relu, x.x, x.mean, x.inv, x.scale, x.bias)
  return x


def relu(x):
  """ReLU of an array, or a `PendingBN` that will apply it."""
  if isinstance(x, PendingBN):
    return x._replace(relu=True)
  return nn.relu(x)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _pending_conv(fn, relu_, x, mean, inv, scale, bias, kernel):
  return fn(_pending_value(relu_, x, mean, inv, scale, bias), kernel)


def _pending_conv_fwd(fn, relu_, x, mean, inv, scale, bias, kernel):
  return (_pending_conv(fn, relu_, x, mean, inv, scale, bias, kernel),
          (x, mean, inv, scale, bias, kernel))


def _pending_conv_bwd(fn, relu_, res, g):
  # The recomputation waits for this convolution's incoming gradient; without the dependency
  # XLA would run it in the forward pass and hold its output (`sampling.after_gradient`).
  res = (sampling.after_gradient(res[0], g),) + res[1:]
  _, vjp = jax.vjp(lambda x, m, i, s, b, k: fn(_pending_value(relu_, x, m, i, s, b), k), *res)
  return vjp(g)


_pending_conv.defvjp(_pending_conv_fwd, _pending_conv_bwd)


def conv_of(fn, x, kernel):
  """fn(x, kernel) for an array x; for a `PendingBN`, the same value with the normalised
  input recomputed in the backward pass rather than stored."""
  if isinstance(x, PendingBN):
    return _pending_conv(fn, x.relu, x.x, x.mean, x.inv, x.scale, x.bias, kernel)
  return fn(x, kernel)


class BatchNorm(nn.Module):
  """PyTorch BatchNorm semantics over the channel (last) axis.

  Variables as Flax's BatchNorm (`params`: scale, bias; `batch_stats`: mean, var). Eval mode
  folds the running statistics into one per-channel multiply-add. Train mode normalises with
  the batch statistics (under a sharded jit these are global-batch statistics), has a
  hand-written backward pass (XLA's CPU reductions for autodiff's version are slow), and
  updates the running averages as torch does: momentum 0.1, unbiased variance. With
  `defer=True` train mode returns a `PendingBN` for a convolution to consume.
  """
  train: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, defer: bool = False):
    c = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
    ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (c,), jnp.float32)
    ra_var = self.variable("batch_stats", "var", jnp.ones, (c,), jnp.float32)
    x = x.astype(self.dtype)
    if not self.train:
      a = scale * jax.lax.rsqrt(ra_var.value + BN_EPS)
      return x * a.astype(self.dtype) + (bias - ra_mean.value * a).astype(self.dtype)
    mean, var, inv = _bn_stats(x)
    if not self.is_initializing():
      n = x.size // c
      m = 1.0 - BN_MOMENTUM
      ra_mean.value = (1 - m) * ra_mean.value + m * jax.lax.stop_gradient(mean)
      ra_var.value = (1 - m) * ra_var.value + m * jax.lax.stop_gradient(var) * (n / max(n - 1, 1))
    if defer:
      return PendingBN(x, mean, inv, scale, bias)
    return _bn_normalize(x, mean, inv, scale, bias)


def batch_norm(train: bool, dtype: Any, name: str) -> BatchNorm:
  return BatchNorm(train=train, dtype=dtype, name=name)


class Conv2D(nn.Module):
  """torch Conv2d with symmetric padding `dilation * (kernel // 2)` (so 'same' at stride 1).

  Parameters and arithmetic as `flax.linen.Conv` (`kernel` [k, k, C, O], lecun-normal;
  optional `bias`, zeros); the input may also be a `PendingBN`.
  """
  features: int
  kernel: int = 3
  stride: int = 1
  dilation: int = 1
  bias: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    k, dt = self.kernel, self.dtype
    pad = self.dilation * (k // 2)
    kernel = self.param("kernel", nn.initializers.lecun_normal(),
                        (k, k, x.shape[-1], self.features), jnp.float32)

    def conv(v, w):
      return jax.lax.conv_general_dilated(
          v.astype(dt), w.astype(dt), (self.stride, self.stride), ((pad, pad), (pad, pad)),
          rhs_dilation=(self.dilation, self.dilation),
          dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y = conv_of(conv, x, kernel)
    if self.bias:
      y = y + self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32).astype(dt)
    return y


def conv2d(features: int, kernel: int = 3, *, stride: int = 1, dilation: int = 1,
           bias: bool = False, dtype: Any = jnp.float32, name: str) -> Conv2D:
  """torch Conv2d with symmetric padding `dilation * (kernel // 2)` (so 'same' at stride 1)."""
  return Conv2D(features, kernel, stride, dilation, bias, dtype, name=name)


class ConvBN(nn.Module):
  """conv (no bias) -> BatchNorm; names `0` and `1` as the reference's `convbn`.

  `defer=True`: in training, return the BatchNorm's output as a `PendingBN` (for a
  convolution to consume).
  """
  features: int
  kernel: int = 3
  stride: int = 1
  dilation: int = 1
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool, defer: bool = False):
    x = conv2d(self.features, self.kernel, stride=self.stride, dilation=self.dilation,
               dtype=self.dtype, name="0")(x)
    return batch_norm(train, self.dtype, "1")(x, defer)


class ResBlock2D(nn.Module):
  """convbn-ReLU-convbn added to its input, no ReLU after the add (names `0`, `2`)."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    y = relu(ConvBN(self.features, dtype=self.dtype, name="0")(x, train=train, defer=True))
    return ConvBN(self.features, dtype=self.dtype, name="2")(y, train=train) + materialize(x)


class Conv3x3x3(nn.Module):
  """3x3x3 cross-correlation, padding 1, no bias, on [B, D, H, W, C] volumes.

  Runs as ONE 2-D convolution over the disparity levels folded into the batch, with the three
  disparity taps stacked as 3*C_out outputs, then a shifted sum over the taps. Mathematically
  identical to conv3d; on XLA's CPU backend 2-D convolutions are ~7x faster than 3-D ones.
  The parameter is the ordinary [kd, kh, kw, C_in, C_out] kernel.
  """
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, d, h, w, c = x.shape
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, 3, c, self.features),
                        jnp.float32)
    o, dt = self.features, self.dtype

    def conv(v, k):
      k2 = jnp.transpose(k, (1, 2, 3, 0, 4)).reshape(3, 3, c, 3 * o)
      y = jax.lax.conv_general_dilated(
          v.reshape(b * d, h, w, c).astype(dt), k2.astype(dt), (1, 1),
          ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
      return _tap_sum(y.reshape(b, d, h, w, 3, o))
    return conv_of(conv, x, kernel)


def _tap_sum(y):
  """[B, D, H, W, 3, C] per-tap outputs -> [B, D, H, W, C]: out[d] = y0[d-1] + y1[d] + y2[d+1].

  Slicing each tap before padding it (rather than padding the whole tensor, then slicing)
  lets XLA fuse the pads into the sum instead of materialising a padded copy (measured in
  docs/benchmarks.md, "What was tried": refinement 0.77x forward, 0.67x forward+backward).
  """
  zero = jnp.zeros((), y.dtype)
  cfg = lambda lo, hi: [(0, 0, 0), (lo, hi, 0)] + [(0, 0, 0)] * (y.ndim - 3)
  below = jax.lax.pad(y[:, :-1, ..., 0, :], zero, cfg(1, 0))    # y0[d-1], zero at d = 0
  above = jax.lax.pad(y[:, 1:, ..., 2, :], zero, cfg(0, 1))     # y2[d+1], zero at d = D-1
  return below + y[:, :, ..., 1, :] + above


class ConvBN3D(nn.Module):
  """conv3d (no bias) -> BatchNorm3d, names `0` and `1`."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool, defer: bool = False):
    x = Conv3x3x3(self.features, dtype=self.dtype, name="0")(x)
    return batch_norm(train, self.dtype, "1")(x, defer)


class ConvTranspose2x2(nn.Module):
  """torch ConvTranspose2d(k=2, s=2) with bias:
  out[2i+a, 2j+b, o] = bias[o] + sum_c x[i,j,c] W[a,b,c,o]."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, h, w, c = x.shape
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (2, 2, c, self.features),
                        jnp.float32)
    bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
    y = jnp.einsum("bhwc,xyco->bhxwyo", x.astype(self.dtype), kernel.astype(self.dtype))
    return y.reshape(b, 2 * h, 2 * w, self.features) + bias.astype(self.dtype)


def avg_pool_floor(x, k: int):
  """AvgPool2d(kernel=stride=k, no padding, floor): trailing rows/cols that do not fill are
  dropped."""
  b, h, w, c = x.shape
  oh, ow = h // k, w // k
  x = x[:, :oh * k, :ow * k].reshape(b, oh, k, ow, k, c)
  return x.mean(axis=(2, 4))


def max_pool_2x2(x):
  """MaxPool2d(2, stride 2), floor."""
  b, h, w, c = x.shape
  x = x[:, :h // 2 * 2, :w // 2 * 2].reshape(b, h // 2, 2, w // 2, 2, c)
  return x.max(axis=(2, 4))


def pad_replicate_to(x, h: int, w: int):
  """Replicate the last row/column until x is [B, h, w, C] (the reference's 12->24->25 pad)."""
  _, xh, xw, _ = x.shape
  return jnp.pad(x, ((0, 0), (0, h - xh), (0, w - xw), (0, 0)), mode="edge")

