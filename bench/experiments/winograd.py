"""Prototype: 3x3 convolutions as Winograd F(2x2, 3x3) (16 batched matrix products).

  python bench/experiments/winograd.py

Winograd's F(2x2, 3x3) computes each 2x2 output tile from a 4x4 input tile with 16
multiplications per (input, output) channel pair instead of 36: input transform B^T d B,
16 batched [tiles, C] x [C, O] products with G g G^T, output transform A^T m A. Written here as
strided slices and adds (which XLA fuses) around one batched einsum, and compared with XLA's
convolution on the largest 3x3 shapes of the CARLA forward (the head's 291-channel residual
convs at 100x100, the feature extractor's 128-channel convs and lastconv). Result on the
2-core machine (load ~1, float32): 1.4-2.4x SLOWER than XLA's Eigen convolution on every
shape (errors ~3e-6), so not adopted; see docs/benchmarks.md.
"""
from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import sbevnet_jax  # noqa: E402,F401

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import common as bc  # noqa: E402

_NHWC = ("NHWC", "HWIO", "NHWC")
G = np.array([[1, 0, 0], [.5, .5, .5], [.5, -.5, .5], [0, 0, 1]], np.float32)   # kernel transform
# (largest 3x3 shapes of the CARLA forward: H, W, C_in, C_out)
SHAPES = ((100, 100, 291, 291), (72, 128, 128, 128), (100, 100, 64, 64), (72, 128, 320, 128))


def conv(x, k):
  return jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=_NHWC)


def wino(x, k):
  """3x3 convolution, padding 1, as Winograd F(2x2, 3x3); x [B, H, W, C], k [3, 3, C, O]."""
  b, h, w, c = x.shape
  o = k.shape[-1]
  ty, tx = (h + 1) // 2, (w + 1) // 2
  xp = jnp.pad(x, ((0, 0), (1, 1 + 2 * ty - h), (1, 1 + 2 * tx - w), (0, 0)))
  r = [xp[:, i:i + 2 * ty:2] for i in range(4)]                 # input transform B^T d B
  rows = [r[0] - r[2], r[1] + r[2], r[2] - r[1], r[1] - r[3]]
  v = []
  for t in rows:
    cc = [t[:, :, j:j + 2 * tx:2] for j in range(4)]
    v += [cc[0] - cc[2], cc[1] + cc[2], cc[2] - cc[1], cc[1] - cc[3]]
  v = jnp.stack(v).reshape(16, b * ty * tx, c)
  u = jnp.einsum("ai,ijco,bj->abco", G, k, G).reshape(16, c, o)  # G g G^T
  m = jnp.einsum("tpc,tco->tpo", v, u).reshape(4, 4, b, ty, tx, o)
  out = []                                                       # output transform A^T m A
  for q in (m[0] + m[1] + m[2], m[1] - m[2] - m[3]):
    out.append(jnp.stack([q[0] + q[1] + q[2], q[1] - q[2] - q[3]], 3))   # [b, ty, tx, 2, o]
  return jnp.stack(out, 2).reshape(b, 2 * ty, 2 * tx, o)[:, :h, :w]


def main():
  fns = {"conv": jax.jit(conv), "wino": jax.jit(wino)}
  for h, w, c, o in SHAPES:
    x = jax.random.normal(jax.random.key(0), (1, h, w, c))
    k = jax.random.normal(jax.random.key(1), (3, 3, c, o)) / np.sqrt(9 * c)
    ref = jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=_NHWC,
                                       precision="highest")
    err = {n: float(jnp.max(jnp.abs(f(x, k) - ref))) for n, f in fns.items()}
    best, _ = bc.best_of_rounds({n: (lambda f=f: f(x, k)) for n, f in fns.items()},
                                rounds=3, runs=3, unit="ms")
    print(f"{h}x{w} {c}->{o}: conv {best['conv'] * 1e3:.1f} ms, wino {best['wino'] * 1e3:.1f} ms "
          f"({best['wino'] / best['conv']:.2f}x); max |err| conv {err['conv']:.1e}, wino "
          f"{err['wino']:.1e} (max |out| {float(jnp.max(jnp.abs(ref))):.1f})", flush=True)


if __name__ == "__main__":
  main()
