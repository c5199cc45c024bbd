"""Prototype: the first refinement convolution without building the cost volume.

  python bench/experiments/costvol_split.py [--train] [--autodiff] [--rounds 2]

Level l of the concatenation volume is [F_L(u), F_R(u - l)] at columns u >= l and zero
elsewhere, so the first 3x3x3 convolution (2C -> O, padding 1) splits exactly into the kernel's
F_L half and F_R half:

  out(d, h, u) = sum_{kd, kw} [0 <= l < D] [v >= l] (P_L[kd, kw](h, v) + P_R[kd, kw](h, v - l)),
  l = d + kd - 1, v = u + kw - 1 (v outside [0, W) contributes nothing),

where P_X[kd, kw] = the 3x1 (rows only) convolution of F_X with K_X[kd, :, kw]: ONE 2-D
convolution per feature map with 9*O outputs (0.5 GFLOP each at the CARLA size) instead of the
16.3 GFLOP convolution over the [D, H, W, 2C] volume, followed by shifted, masked sums that XLA
fuses into one elementwise pass. The volume itself (9.4M floats) is never materialised.

This checks the split against `build_cost_volume` + `layers.Conv3x3x3` (same kernel) and times
both, forward or forward+backward (gradients for the kernel and both feature maps).

Adopted in the model: `models.cost_volume.VolumeConv3x3x3` is this computation (dres0.0 of
`CostVolumeRefine`). `VolumeInputRefine` below is the refinement as it was before (the volume
built, then ten `ConvBN3D`), for the whole-model A/B in patched_step.py (`--patch volume_input`).
"""
from __future__ import annotations

import argparse
import functools
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import sbevnet_jax  # noqa: E402,F401

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import common as bc  # noqa: E402

from flax import linen as nn  # noqa: E402

from sbevnet_jax.models import cost_volume, layers  # noqa: E402
from sbevnet_jax.models.cost_volume import build_cost_volume  # noqa: E402


class VolumeInputRefine(nn.Module):
  """`CostVolumeRefine` before the split: build the [B, D, H, W, 2C] volume, then 10 ConvBN3D."""
  channels: int = 32
  n_blocks: int = 4
  n_levels: int = 48
  dtype: object = jnp.float32

  @nn.compact
  def __call__(self, feat_left, feat_right, *, train: bool):
    c, dt = self.channels, self.dtype
    vol = build_cost_volume(feat_left, feat_right, self.n_levels).astype(dt)
    x = nn.relu(layers.ConvBN3D(c, dt, name="dres0.0")(vol, train=train))
    x = nn.relu(layers.ConvBN3D(c, dt, name="dres0.2")(x, train=train))
    for i in range(1, self.n_blocks + 1):
      y = nn.relu(layers.ConvBN3D(c, dt, name=f"dres{i}.0")(x, train=train))
      x = layers.ConvBN3D(c, dt, name=f"dres{i}.2")(y, train=train) + x
    return x


def first_conv_split(feat_l, feat_r, kernel, n_levels: int, custom_grad: bool = True):
  """== Conv3x3x3(kernel)(build_cost_volume(feat_l, feat_r, n_levels)); [B, D, H, W, O].

  The model's `cost_volume.volume_conv3x3x3`; with `custom_grad=False` the same sums without
  the hand-written adjoint (autodiff differentiates the unrolled sum), for the comparison.
  """
  if custom_grad:
    return cost_volume.volume_conv3x3x3(feat_l, feat_r, kernel, n_levels)
  c = feat_l.shape[-1]
  pl = cost_volume._row_taps(feat_l, kernel[:, :, :, :c], feat_l.dtype)
  pr = cost_volume._row_taps(feat_r, kernel[:, :, :, c:], feat_l.dtype)
  return cost_volume._assemble_impl(pl, pr, n_levels)


def stock_first_conv(feat_l, feat_r, kernel, n_levels: int):
  vol = build_cost_volume(feat_l, feat_r, n_levels)
  return layers.Conv3x3x3(kernel.shape[-1]).apply({"params": {"kernel": kernel}}, vol)


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--train", action="store_true", help="value_and_grad w.r.t. kernel and features")
  p.add_argument("--rounds", type=int, default=2)
  p.add_argument("--runs", type=int, default=2)
  p.add_argument("--small", action="store_true", help="tiny shapes (a quick exactness check)")
  p.add_argument("--autodiff", action="store_true",
                 help="split without the hand-written adjoint (autodiff's backward)")
  a = p.parse_args()
  b, h, w, c, o, dl = (1, 8, 24, 4, 5, 6) if a.small else (1, 72, 128, 32, 32, 16)
  k = iter(jax.random.split(jax.random.key(0), 3))
  fl = jax.random.normal(next(k), (b, h, w, c))
  fr = jax.random.normal(next(k), (b, h, w, c))
  kern = jax.random.normal(next(k), (3, 3, 3, 2 * c, o)) / np.sqrt(27 * 2 * c)
  fns = {}
  split = functools.partial(first_conv_split, custom_grad=not a.autodiff)
  for name, f in (("stock", stock_first_conv), ("split", split)):
    if a.train:
      loss = lambda fl, fr, kern, f=f: jnp.sum(jnp.sin(f(fl, fr, kern, dl)))
      fns[name] = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    else:
      fns[name] = jax.jit(lambda fl, fr, kern, f=f: f(fl, fr, kern, dl))
  outs = {n: jax.block_until_ready(f(fl, fr, kern)) for n, f in fns.items()}
  diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
             for x, y in zip(jax.tree.leaves(outs["stock"]), jax.tree.leaves(outs["split"])))
  scale = max(float(np.max(np.abs(np.asarray(x)))) for x in jax.tree.leaves(outs["stock"]))
  best, _ = bc.best_of_rounds({n: (lambda f=f: f(fl, fr, kern)) for n, f in fns.items()},
                             rounds=a.rounds, runs=a.runs)
  print(f"{'forward+backward' if a.train else 'forward'} first refinement conv "
        f"[{b},{dl},{h},{w},{2 * c}] -> {o}: stock (volume + conv) {best['stock']:.4f} s, split "
        f"{best['split']:.4f} s ({best['split'] / best['stock']:.2f}x); max |diff| {diff:.2e} "
        f"(max |value| {scale:.2e})")


if __name__ == "__main__":
  main()
