"""Prototype: the first refinement convolution without building the cost volume.

  python bench/experiments/costvol_split.py [--train] [--rounds 2]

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
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

import sbevnet_jax  # noqa: E402,F401

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from flax import linen as nn  # noqa: E402

from sbevnet_jax.models import layers  # noqa: E402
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


def _row_conv(f, k_half):
  """[B, H, W, C] x [3 (kd), 3 (kh), 3 (kw), C, O] -> [B, H, W, 3, 3, O] (kd, kw taps)."""
  kd, kh, kw, c, o = k_half.shape
  k = jnp.transpose(k_half, (1, 3, 0, 2, 4)).reshape(kh, 1, c, kd * kw * o)
  y = jax.lax.conv_general_dilated(f, k, (1, 1), ((1, 1), (0, 0)),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"))
  b, h, w, _ = y.shape
  return y.reshape(b, h, w, kd, kw, o)


def _shift_w(p, s: int):
  """q[..., u, :] = p[..., u - s, :] (zeros where u - s is outside [0, W)); p is [B, H, W, O]."""
  w = p.shape[2]
  if s >= w or -s >= w:
    return jnp.zeros_like(p)
  if s >= 0:
    return jnp.pad(p[:, :, :w - s], ((0, 0), (0, 0), (s, 0), (0, 0)))
  return jnp.pad(p[:, :, -s:], ((0, 0), (0, 0), (0, -s), (0, 0)))


def _taps(n_levels: int, w: int):
  """Static (d, kd, kw, shift_left, shift_right, l) for every term of the masked tap sum."""
  for d in range(n_levels):
    for kd in range(3):
      l = d + kd - 1
      if 0 <= l < n_levels:
        for kw in range(3):
          yield d, kd, kw, 1 - kw, l - kw + 1, l


def _masks(w: int, kw: int, l: int):
  cols = jnp.arange(w)[None, None, :, None]
  v = cols + kw - 1                                             # the volume column read
  return v >= l, (v >= l) & (v < w)


def _assemble_fwd_impl(pl, pr, n_levels: int):
  """[B, H, W, 3, 3, O] per-tap row convolutions -> [B, D, H, W, O] masked, shifted sums."""
  w = pl.shape[2]
  levels = [0.0] * n_levels
  for d, kd, kw, sl, sr, l in _taps(n_levels, w):
    keep_l, keep_r = _masks(w, kw, l)
    levels[d] = (levels[d] + jnp.where(keep_l, _shift_w(pl[:, :, :, kd, kw], sl), 0)
                 + jnp.where(keep_r, _shift_w(pr[:, :, :, kd, kw], sr), 0))
  return jnp.stack(levels, axis=1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _assemble(pl, pr, n_levels):
  return _assemble_fwd_impl(pl, pr, n_levels)


def _assemble_fwd(pl, pr, n_levels):
  return _assemble_fwd_impl(pl, pr, n_levels), pl.shape


def _assemble_bwd(n_levels, shape, g):
  """The adjoint: the same masked shifts run backwards (shift by -s), summed per tap."""
  w = shape[2]
  dl = [[0.0] * 3 for _ in range(3)]
  dr = [[0.0] * 3 for _ in range(3)]
  for d, kd, kw, sl, sr, l in _taps(n_levels, w):
    keep_l, keep_r = _masks(w, kw, l)
    gd = g[:, d]
    dl[kd][kw] = dl[kd][kw] + _shift_w(jnp.where(keep_l, gd, 0), -sl)
    dr[kd][kw] = dr[kd][kw] + _shift_w(jnp.where(keep_r, gd, 0), -sr)
  zero = jnp.zeros(shape[:3] + shape[5:], g.dtype)
  stack = lambda t: jnp.stack([jnp.stack([t[a][b] if not isinstance(t[a][b], float) else zero
                                          for b in range(3)], 3) for a in range(3)], 3)
  return stack(dl), stack(dr)


_assemble.defvjp(_assemble_fwd, _assemble_bwd)


def first_conv_split(feat_l, feat_r, kernel, n_levels: int, custom_grad: bool = True):
  """== Conv3x3x3(kernel)(build_cost_volume(feat_l, feat_r, n_levels)); [B, D, H, W, O]."""
  c = feat_l.shape[-1]
  pl = _row_conv(feat_l, kernel[:, :, :, :c])                   # (B, H, W, kd, kw, O)
  pr = _row_conv(feat_r, kernel[:, :, :, c:])
  if custom_grad:
    return _assemble(pl, pr, n_levels)
  return _assemble_fwd_impl(pl, pr, n_levels)


def stock_first_conv(feat_l, feat_r, kernel, n_levels: int):
  vol = build_cost_volume(feat_l, feat_r, n_levels)
  return layers.Conv3x3x3(kernel.shape[-1]).apply({"params": {"kernel": kernel}}, vol)


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--train", action="store_true", help="value_and_grad w.r.t. kernel and features")
  p.add_argument("--rounds", type=int, default=2)
  p.add_argument("--runs", type=int, default=2)
  p.add_argument("--small", action="store_true", help="tiny shapes (a quick exactness check)")
  a = p.parse_args()
  b, h, w, c, o, dl = (1, 8, 24, 4, 5, 6) if a.small else (1, 72, 128, 32, 32, 16)
  k = iter(jax.random.split(jax.random.key(0), 3))
  fl = jax.random.normal(next(k), (b, h, w, c))
  fr = jax.random.normal(next(k), (b, h, w, c))
  kern = jax.random.normal(next(k), (3, 3, 3, 2 * c, o)) / np.sqrt(27 * 2 * c)
  fns = {}
  for name, f in (("stock", stock_first_conv), ("split", first_conv_split)):
    if a.train:
      loss = lambda fl, fr, kern, f=f: jnp.sum(jnp.sin(f(fl, fr, kern, dl)))
      fns[name] = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    else:
      fns[name] = jax.jit(lambda fl, fr, kern, f=f: f(fl, fr, kern, dl))
  outs = {n: jax.block_until_ready(f(fl, fr, kern)) for n, f in fns.items()}
  diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
             for x, y in zip(jax.tree.leaves(outs["stock"]), jax.tree.leaves(outs["split"])))
  scale = max(float(np.max(np.abs(np.asarray(x)))) for x in jax.tree.leaves(outs["stock"]))
  best = {n: float("inf") for n in fns}
  for r in range(a.rounds):
    for n, f in fns.items():
      for _ in range(a.runs):
        t0 = time.perf_counter()
        jax.block_until_ready(f(fl, fr, kern))
        best[n] = min(best[n], time.perf_counter() - t0)
    print(f"round {r}: " + ", ".join(f"{n} {t:.4f} s" for n, t in best.items()),
          f"(load {os.getloadavg()[0]:.1f})", flush=True)
  print(f"{'forward+backward' if a.train else 'forward'} first refinement conv "
        f"[{b},{dl},{h},{w},{2 * c}] -> {o}: stock (volume + conv) {best['stock']:.4f} s, split "
        f"{best['split']:.4f} s ({best['split'] / best['stock']:.2f}x); max |diff| {diff:.2e} "
        f"(max |value| {scale:.2e})")


if __name__ == "__main__":
  main()
