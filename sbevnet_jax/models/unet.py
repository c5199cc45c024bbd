"""The reference's BEV U-Net and segmentation head, generalised to any n_hmap."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

from sbevnet_jax.models.layers import (
  ConvTranspose2x2,
  ResBlock2D,
  batch_norm,
  conv2d,
  max_pool_2x2,
  pad_replicate_to,
  relu,
)


class UNet(nn.Module):
  """Contracting levels of two conv-BN-ReLU (convs with bias), 2x2 max pools; expanding path
  of 2x2 transposed convs, concat [upsampled, skip] and two conv-ReLU (no BN); output conv back
  to `out_channels`. When an upsampled map is smaller than its skip (odd sizes: 25 -> 12 -> 24
  for n = 100), it is replicate-padded on the right/bottom, which is exactly the reference's
  n_hmap == 100 special case and makes every other size work too.
  """
  out_channels: int
  widths: Sequence[int] = (64, 128, 256, 512, 512)
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    dt, w = self.dtype, self.widths
    skips = []
    for lvl in range(5):
      if lvl:
        x = max_pool_2x2(x)
      for j, (ci, bi) in enumerate(((0, 1), (3, 4))):
        x = conv2d(w[lvl], bias=True, dtype=dt, name=f"down.layer{lvl + 1}.{ci}")(x)
        x = relu(batch_norm(train, dt, f"down.layer{lvl + 1}.{bi}")(x, defer=j == 0))
      skips.append(x)                  # the second BatchNorm is not deferred: an array
    x = skips[4]
    # (upsample name, upsampled width, decoder layer name, decoder width)
    plan = (("54", w[3], "layer5", w[3]), ("43", w[2], "layer4", w[2]),
            ("32", w[1], "layer3", w[1]), ("21", w[0], "layer2", 2 * w[0]))
    for k, (up, up_w, layer, out_w) in enumerate(plan):
      skip = skips[3 - k]
      x = ConvTranspose2x2(up_w, dt, name=f"up.up_sample_{up}")(x)
      x = pad_replicate_to(x, skip.shape[1], skip.shape[2])
      x = jnp.concatenate([x, skip], -1)
      x = nn.relu(conv2d(out_w, bias=True, dtype=dt, name=f"up.{layer}.0")(x))
      x = nn.relu(conv2d(out_w, bias=True, dtype=dt, name=f"up.{layer}.2")(x))
    return conv2d(self.out_channels, bias=True, dtype=dt, name="up.layer1")(x)


class BEVSegHead(nn.Module):
  """UNet -> residual convbn blocks (`dres_2d_seg_k`) -> 3x3 conv (no bias) -> log-softmax."""
  n_classes: int
  unet_widths: Sequence[int] = (64, 128, 256, 512, 512)
  n_res_blocks: int = 3
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, *, train: bool):
    c = x.shape[-1]
    x = UNet(c, self.unet_widths, self.dtype, name="unet")(x, train=train)
    unet_out = x
    for k in range(1, self.n_res_blocks + 1):
      x = ResBlock2D(c, self.dtype, name=f"dres_2d_seg_{k}")(x, train=train)
    pre = x
    logits = conv2d(self.n_classes, dtype=self.dtype, name="classify_seg")(x).astype(jnp.float32)
    return jax.nn.log_softmax(logits, -1), {"unet_out": unet_out, "seg_head_pre_classify": pre,
                                            "logits": logits}
