"""Small building blocks shared by the SBEVNet modules (channels-last).

Module names mirror the PyTorch reference's state_dict prefixes (e.g. a block called
`firstconv.0` holds `0` = conv and `1` = BatchNorm, exactly as `firstconv.0.0.weight` /
`firstconv.0.1.running_mean` there), so `torch_port` maps names mechanically.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

BN_EPS = 1e-5          # torch BatchNorm default
BN_MOMENTUM = 0.9      # flax convention: torch momentum 0.1


@jax.custom_vjp
def _bn_train(x, scale, bias):
  """Train-mode BatchNorm over all axes but the last: (y, batch mean, biased batch var)."""
  y, mean, var, _ = _bn_train_fwd_impl(x, scale, bias)
  return y, mean, var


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


def _bn_train_fwd_impl(x, scale, bias):
  xf = x.astype(jnp.float32)
  n = x.size // x.shape[-1]
  mean = channel_sums(xf) / n
  var = channel_sums(jnp.square(xf - mean)) / n
  inv = jax.lax.rsqrt(var + BN_EPS)
  a = scale * inv
  y = (xf * a + (bias - mean * a)).astype(x.dtype)
  return y, mean, var, inv


def _bn_train_fwd(x, scale, bias):
  y, mean, var, inv = _bn_train_fwd_impl(x, scale, bias)
  return (y, mean, var), (x, mean, inv, scale)


def _bn_train_bwd(res, cts):
  """The closed-form BatchNorm gradient: two channel reductions instead of autodiff's many."""
  x, mean, inv, scale = res
  dy = cts[0].astype(jnp.float32)                   # mean/var only feed the running averages
  n = x.size // x.shape[-1]
  xhat = (x.astype(jnp.float32) - mean) * inv
  sum_dy = channel_sums(dy)
  sum_dy_xhat = channel_sums(dy * xhat)
  dx = (scale * inv) * (dy - (sum_dy + xhat * sum_dy_xhat) / n)
  return dx.astype(x.dtype), sum_dy_xhat, sum_dy


_bn_train.defvjp(_bn_train_fwd, _bn_train_bwd)


class BatchNorm(nn.Module):
  """PyTorch BatchNorm semantics over the channel (last) axis.

  Variables as Flax's BatchNorm (`params`: scale, bias; `batch_stats`: mean, var). Eval mode
  folds the running statistics into one per-channel multiply-add. Train mode normalises with
  the batch statistics (under a sharded jit these are global-batch statistics), has a
  hand-written backward pass (XLA's CPU reductions for autodiff's version are slow), and
  updates the running averages as torch does: momentum 0.1, unbiased variance.
  """
  train: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    c = x.shape[-1]
    scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
    bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
    ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (c,), jnp.float32)
    ra_var = self.variable("batch_stats", "var", jnp.ones, (c,), jnp.float32)
    x = x.astype(self.dtype)
    if not self.train:
      a = scale * jax.lax.rsqrt(ra_var.value + BN_EPS)
      return x * a.astype(self.dtype) + (bias - ra_mean.value * a).astype(self.dtype)
    y, mean, var = _bn_train(x, scale, bias)
    if not self.is_initializing():
      n = x.size // c
      m = 1.0 - BN_MOMENTUM
      ra_mean.value = (1 - m) * ra_mean.value + m * jax.lax.stop_gradient(mean)
      ra_var.value = (1 - m) * ra_var.value + m * jax.lax.stop_gradient(var) * (n / max(n - 1, 1))
    return y


def batch_norm(train: bool, dtype: Any, name: str) -> BatchNorm:
  return BatchNorm(train=train, dtype=dtype, name=name)


def conv2d(features: int, kernel: int = 3, *, stride: int = 1, dilation: int = 1,
           bias: bool = False, dtype: Any = jnp.float32, name: str) -> nn.Conv:
  """torch Conv2d with symmetric padding `dilation * (kernel // 2)` (so 'same' at stride 1)."""
  pad = dilation * (kernel // 2)
  return nn.Conv(features, (kernel, kernel), strides=(stride, stride),
                 padding=((pad, pad), (pad, pad)), kernel_dilation=(dilation, dilation),
                 use_bias=bias, dtype=dtype, param_dtype=jnp.float32, name=name)


class ConvBN(nn.Module):
  """conv (no bias) -> BatchNorm; names `0` and `1` as the reference's `convbn`."""
  features: int
  kernel: int = 3
  stride: int = 1
  dilation: int = 1
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    x = conv2d(self.features, self.kernel, stride=self.stride, dilation=self.dilation,
               dtype=self.dtype, name="0")(x)
    return batch_norm(train, self.dtype, "1")(x)


class ResBlock2D(nn.Module):
  """convbn-ReLU-convbn added to its input, no ReLU after the add (names `0`, `2`)."""
  features: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    y = nn.relu(ConvBN(self.features, dtype=self.dtype, name="0")(x, train=train))
    return ConvBN(self.features, dtype=self.dtype, name="2")(y, train=train) + x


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
    k2 = jnp.transpose(kernel, (1, 2, 3, 0, 4)).reshape(3, 3, c, 3 * self.features)
    y = jax.lax.conv_general_dilated(
        x.reshape(b * d, h, w, c).astype(self.dtype), k2.astype(self.dtype), (1, 1),
        ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return _tap_sum(y.reshape(b, d, h, w, 3, self.features))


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
  def __call__(self, x, *, train: bool):
    x = Conv3x3x3(self.features, dtype=self.dtype, name="0")(x)
    return batch_norm(train, self.dtype, "1")(x)


class ConvTranspose2x2(nn.Module):
  """torch ConvTranspose2d(k=2, s=2) with bias: out[2i+a, 2j+b, o] = bias[o] + sum_c x[i,j,c] W[a,b,c,o]."""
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
  """AvgPool2d(kernel=stride=k, no padding, floor): trailing rows/cols that do not fill are dropped."""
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

