"""PSMNet "basic" feature extractor (the reference's `feature_extraction`), channels-last."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax.numpy as jnp
from flax import linen as nn

from sbevnet_jax import sampling
from sbevnet_jax.models.layers import ConvBN, avg_pool_floor, batch_norm, conv2d, materialize, relu


class BasicBlock(nn.Module):
  """conv1 = convbn-ReLU, conv2 = convbn, optional 1x1 conv-BN `downsample`; no ReLU after add."""
  features: int
  stride: int = 1
  dilation: int = 1
  downsample: bool = False
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    # conv1 is Sequential(convbn, ReLU): its convbn is `conv1.0`, holding `0` conv and `1` BN.
    y = ConvBN(self.features, 3, self.stride, self.dilation, self.dtype, name="conv1.0")(
        x, train=train, defer=True)
    y = ConvBN(self.features, 3, 1, self.dilation, self.dtype, name="conv2")(relu(y), train=train)
    if self.downsample:
      x = conv2d(self.features, 1, stride=self.stride, dtype=self.dtype, name="downsample.0")(x)
      x = batch_norm(train, self.dtype, "downsample.1")(x)
    return y + materialize(x)


class FeatureExtractor(nn.Module):
  """[B, H, W, 3] image -> [B, H/4, W/4, out_channels] features.

  firstconv (3 convbn-ReLU, the first of stride 2), four residual stages (stride 2 in the
  second, dilation 2 in the fourth), a spatial pyramid of average pools over the last stage
  (each 1x1 convbn-ReLU, bilinear align_corners=False back to H/4 x W/4), concat
  [stage2, stage4, pool8, pool16, pool32, pool64] and lastconv (convbn-ReLU, 1x1 conv).
  Pool sizes larger than the feature map are clamped to it, so small images work.
  """
  widths: Sequence[int] = (32, 32, 64, 128, 128)
  blocks: Sequence[int] = (3, 16, 3, 3)
  spp_pools: Sequence[int] = (64, 32, 16, 8)
  spp_channels: int = 32
  lastconv_channels: int = 128
  out_channels: int = 32
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, img, *, train: bool):
    w0 = self.widths[0]
    x = img.astype(self.dtype)
    for i, stride in enumerate((2, 1, 1)):                       # firstconv.0 / .2 / .4
      x = relu(ConvBN(w0, 3, stride, dtype=self.dtype, name=f"firstconv.{2 * i}")(
          x, train=train, defer=True))
    inplanes = w0
    stage_out = []
    for s, (planes, n_blocks, stride, dil) in enumerate(
        zip(self.widths[1:], self.blocks, (1, 2, 1, 1), (1, 1, 1, 2))):
      for j in range(n_blocks):
        first = j == 0
        x = BasicBlock(planes, stride if first else 1, dil,
                       downsample=first and (stride != 1 or inplanes != planes),
                       dtype=self.dtype, name=f"layer{s + 1}.{j}")(x, train=train)
        inplanes = planes
      stage_out.append(x)
    raw, skip = stage_out[1], stage_out[3]                        # layer2, layer4 outputs
    _, h4, w4, _ = skip.shape
    branches = {}
    for k, pool in enumerate(self.spp_pools):                     # branch1 = 64 ... branch4 = 8
      p = max(1, min(pool, h4, w4))
      y = avg_pool_floor(skip, p)
      conv = ConvBN(self.spp_channels, 1, dtype=self.dtype, name=f"branch{k + 1}.1")
      y = nn.relu(conv(y, train=train))
      branches[k + 1] = sampling.resize_bilinear(y, h4, w4, align_corners=False)
    x = jnp.concatenate([raw, skip] + [branches[k] for k in sorted(branches, reverse=True)], -1)
    conv = ConvBN(self.lastconv_channels, 3, dtype=self.dtype, name="lastconv.0")
    x = nn.relu(conv(x, train=train))
    return conv2d(self.out_channels, 1, dtype=self.dtype, name="lastconv.2")(x)

