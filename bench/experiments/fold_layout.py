"""Prototype: fold the refined volume's rows into channels without an element-wise transpose.

  python bench/experiments/fold_layout.py [--train] [--rounds 2]

`StereoBEVReduce` turns the [B, D, H, W, C] refined volume into [B, W, D, C*H] with channel
index c*H + h (the reference's permute + view). That is a transpose whose innermost output
axis (H) is strided in the input: XLA's CPU backend does it element by element
(`copy_bitcast_fusion`, the largest non-convolution op of the forward pass in
bench/results/profile_forward_cpu.json). Folding as h*C + c instead is a transpose of
contiguous C-float rows ([B, D, H, W, C] -> [B, W, D, H, C]); the first convolution's kernel
then has its input channels permuted the same way ([3, 3, C*H, O] viewed as [3, 3, C, H, O]
-> [3, 3, H, C, O]), a copy of contiguous O-float rows of a 5 MB weight. Same parameters, same
result up to float32 summation order.

Adopted in the model (commit d17b499): `StereoBEVReduce` now folds this way, so since then
"stock" below is the same computation as the prototype (the numbers in docs/benchmarks.md
were measured before). This times `StereoBEVReduce` (fold + dres4_2d_top + x4 upsample + dres4_2d_top_2) at the
CARLA size, stock against the permuted fold, alternating rounds; the minimum over rounds is
the figure to compare on a shared machine.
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

from sbevnet_jax import sampling  # noqa: E402
from sbevnet_jax.models import layers  # noqa: E402
from sbevnet_jax.models.bev import StereoBEVReduce  # noqa: E402


class PermutedConv(nn.Module):
  """3x3 conv over h*C + c folded channels holding the stock c*H + h kernel parameter."""
  features: int
  rows: int                       # H: rows folded into the channels

  @nn.compact
  def __call__(self, x):
    cin = x.shape[-1]
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, cin, self.features))
    k = kernel.reshape(3, 3, cin // self.rows, self.rows, self.features)
    k = k.transpose(0, 1, 3, 2, 4).reshape(3, 3, cin, self.features)
    return jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


class PermutedConvBN(nn.Module):
  """`layers.ConvBN` with the permuted fold: the same variable tree (`0/kernel`, `1/...`)."""
  features: int
  rows: int

  @nn.compact
  def __call__(self, x, *, train: bool):
    y = PermutedConv(self.features, self.rows, name="0")(x)
    return layers.batch_norm(train, jnp.float32, "1")(y)


def build(cls, train: bool):
  mod = cls(256)
  vol = jax.random.normal(jax.random.key(0), (1, 16, 72, 128, 32), jnp.float32)
  if not train:
    return jax.jit(lambda v, x: mod.apply(v, x, train=False)[0]), mod, vol

  def loss(params, stats, x):
    (out, _), _ = mod.apply({"params": params, "batch_stats": stats}, x, train=True,
                            mutable=["batch_stats"])
    return jnp.mean(jnp.square(out))
  g = jax.jit(jax.value_and_grad(loss, argnums=(0, 2)))
  return (lambda v, x: g(v["params"], v["batch_stats"], x)), mod, vol


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--train", action="store_true")
  p.add_argument("--rounds", type=int, default=2)
  p.add_argument("--runs", type=int, default=2)
  a = p.parse_args()
  stock_fn, stock, vol = build(StereoBEVReduce, a.train)
  fast_fn, _, _ = build(_Fast, a.train)
  v = stock.init(jax.random.key(1), vol, train=False)
  v = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.key(2), x.shape), v)
  fast_v = v                               # same variable tree
  runs = {"stock": (stock_fn, v), "fast_fold": (fast_fn, fast_v)}
  outs = {name: jax.block_until_ready(fn(var, vol)) for name, (fn, var) in runs.items()}
  best, _ = bc.best_of_rounds({name: (lambda fn=fn, var=var: fn(var, vol))
                               for name, (fn, var) in runs.items()},
                              rounds=a.rounds, runs=a.runs)
  ref = jax.tree.leaves(outs["stock"])[0] if not a.train else outs["stock"][0]
  got = jax.tree.leaves(outs["fast_fold"])[0] if not a.train else outs["fast_fold"][0]
  scale = float(np.max(np.abs(np.asarray(ref))))
  diff = float(np.max(np.abs(np.asarray(ref) - np.asarray(got))))
  print(f"{'train' if a.train else 'forward'}: stock {best['stock']:.3f} s, fast fold "
        f"{best['fast_fold']:.3f} s ({best['fast_fold'] / best['stock']:.2f}x); first output "
        f"max |diff| {diff:.2e} (max |out| {scale:.2e})")


class _Fast(nn.Module):
  """StereoBEVReduce with the h*C + c fold (variables: `to_fast` of the stock tree)."""
  channels: int = 256

  @nn.compact
  def __call__(self, vol, *, train: bool):
    b, d, h, w, c = vol.shape
    x = jnp.transpose(vol, (0, 3, 1, 2, 4)).reshape(b, w, d, h * c)   # channel = h*C + c
    x = nn.relu(PermutedConvBN(self.channels, h, name="dres4_2d_top.0")(x, train=train))
    x = layers.ConvBN(self.channels, name="dres4_2d_top.2")(x, train=train)
    lowres = x
    x = sampling.resize_bilinear(x, 4 * w, 4 * d, align_corners=True)
    up = x
    x = nn.relu(layers.ConvBN(self.channels, name="dres4_2d_top_2.0")(x, train=train))
    x = layers.ConvBN(self.channels, name="dres4_2d_top_2.2")(x, train=train)
    return x, {"bev_stereo_prewarp_lowres": lowres, "bev_stereo_prewarp_up": up}


if __name__ == "__main__":
  main()
