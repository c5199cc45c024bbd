"""Prototype: the 3x3x3 convolution's shifted tap sum without materialising a padded tensor.

  python bench/experiments/conv3d_taps.py [--batch 1] [--train] [--rounds 3]

`layers.Conv3x3x3` runs one 2-D convolution with 3*C_out outputs over the disparity levels
folded into the batch, then `jnp.pad`s the whole [B, D, H, W, 3, C_out] result by one level
on each side and adds three slices of it. XLA's CPU backend materialises that padded tensor
(a `bitcast_pad_fusion` of ~57 MB per layer at the CARLA size, ten layers) and then sums it in
a second pass. Here each tap is sliced first and only the two shifted taps are padded
(`lax.pad` on a single-consumer slice), which XLA fuses with the add (and the BatchNorm and
ReLU after it) into one loop. The result is the same sum, bit for bit.

Adopted in the model (commit e53698d): `layers.Conv3x3x3` now sums the taps this way. This
script keeps the old form as `PadThenSliceConv3x3x3` ("stock" below) and times the lead's
refinement stack (ten `ConvBN3D` on a [B, 16, 72, 128, 64] volume, as `CostVolumeRefine` was
before its first convolution learned to read the feature maps directly) at the CARLA size with
the old and the tap-sum `Conv3x3x3`, alternating A/B rounds (the machine is shared: the minimum
over rounds is the figure to compare), and checks the outputs agree.
"""
from __future__ import annotations

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import sbevnet_jax  # noqa: E402,F401

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import linen as nn  # noqa: E402

import common as bc  # noqa: E402

from sbevnet_jax.models import layers  # noqa: E402

STOCK = layers.Conv3x3x3


class PadThenSliceConv3x3x3(nn.Module):
  """The pre-e53698d `layers.Conv3x3x3`: pad the whole per-tap output, then slice and add."""
  features: int
  dtype: object = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, d, h, w, c = x.shape
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, 3, c, self.features),
                        jnp.float32)
    k2 = jnp.transpose(kernel, (1, 2, 3, 0, 4)).reshape(3, 3, c, 3 * self.features)
    y = jax.lax.conv_general_dilated(
        x.reshape(b * d, h, w, c).astype(self.dtype), k2.astype(self.dtype), (1, 1),
        ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y = y.reshape(b, d, h, w, 3, self.features)
    y = jnp.pad(y, ((0, 0), (1, 1), (0, 0), (0, 0), (0, 0), (0, 0)))
    return y[:, 0:d, ..., 0, :] + y[:, 1:d + 1, ..., 1, :] + y[:, 2:d + 2, ..., 2, :]


# The tap-sum form is the model's own since e53698d.
TapSumConv3x3x3 = layers.Conv3x3x3


class RefineOnVolume(nn.Module):
  """dres0 (two ConvBN3D) + four residual blocks, all ten convolutions on a volume input."""
  channels: int = 32
  n_blocks: int = 4

  @nn.compact
  def __call__(self, vol, *, train: bool):
    c = self.channels
    x = nn.relu(layers.ConvBN3D(c, name="dres0.0")(vol, train=train))
    x = nn.relu(layers.ConvBN3D(c, name="dres0.2")(x, train=train))
    for i in range(1, self.n_blocks + 1):
      y = nn.relu(layers.ConvBN3D(c, name=f"dres{i}.0")(x, train=train))
      x = layers.ConvBN3D(c, name=f"dres{i}.2")(y, train=train) + x
    return x


def build(train: bool, batch: int):
  mod = RefineOnVolume(32, 4)
  vol = jax.random.normal(jax.random.key(0), (batch, 16, 72, 128, 64), jnp.float32)
  variables = mod.init(jax.random.key(1), vol[:1, :2, :8, :8], train=False)
  if not train:
    return jax.jit(lambda v, x: mod.apply(v, x, train=False)), variables, vol

  def loss(params, x):
    out, _ = mod.apply({"params": params, "batch_stats": variables["batch_stats"]}, x,
                       train=True, mutable=["batch_stats"])
    return jnp.mean(jnp.square(out))
  g = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
  return (lambda v, x: g(v["params"], x)), variables, vol


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--batch", type=int, default=1)
  p.add_argument("--train", action="store_true", help="value_and_grad, train-mode BatchNorm")
  p.add_argument("--rounds", type=int, default=3)
  p.add_argument("--runs", type=int, default=2)
  a = p.parse_args()
  fns = {}
  for name, cls in (("stock", PadThenSliceConv3x3x3), ("tap_sum", TapSumConv3x3x3)):
    layers.Conv3x3x3 = cls                 # ConvBN3D looks the class up at call time
    fn, v, vol = build(a.train, a.batch)
    jax.block_until_ready(fn(v, vol))      # trace + compile now, while the class is patched
    fns[name] = (fn, v, vol)
  layers.Conv3x3x3 = STOCK
  outs = {name: jax.block_until_ready(fn(v, vol)) for name, (fn, v, vol) in fns.items()}
  best, _ = bc.best_of_rounds({name: (lambda fn=fn, v=v, vol=vol: fn(v, vol))
                               for name, (fn, v, vol) in fns.items()},
                              rounds=a.rounds, runs=a.runs)
  diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
             for x, y in zip(jax.tree.leaves(outs["stock"]), jax.tree.leaves(outs["tap_sum"])))
  print(f"{'train' if a.train else 'forward'} batch {a.batch}: stock {best['stock']:.3f} s, "
        f"tap_sum {best['tap_sum']:.3f} s ({best['tap_sum'] / best['stock']:.2f}x); "
        f"max |diff| {diff:.2e}")


if __name__ == "__main__":
  main()
