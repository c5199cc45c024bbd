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
import os, sys, time
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
import sbevnet_jax
import jax, jax.numpy as jnp, numpy as np
conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
G = np.array([[1, 0, 0], [.5, .5, .5], [.5, -.5, .5], [0, 0, 1]], np.float32)
def wino(x, k):
  b, h, w, c = x.shape; o = k.shape[-1]
  ty, tx = (h + 1) // 2, (w + 1) // 2
  xp = jnp.pad(x, ((0, 0), (1, 1 + 2 * ty - h), (1, 1 + 2 * tx - w), (0, 0)))
  R = [xp[:, i:i + 2 * ty:2] for i in range(4)]
  rows = [R[0] - R[2], R[1] + R[2], R[2] - R[1], R[1] - R[3]]
  V = []
  for t in rows:
    Cc = [t[:, :, j:j + 2 * tx:2] for j in range(4)]
    V += [Cc[0] - Cc[2], Cc[1] + Cc[2], Cc[2] - Cc[1], Cc[1] - Cc[3]]
  V = jnp.stack(V).reshape(16, b * ty * tx, c)
  U = jnp.einsum("ai,ijco,bj->abco", G, k, G).reshape(16, c, o)
  M = jnp.einsum("tpc,tco->tpo", V, U).reshape(4, 4, b, ty, tx, o)
  r0 = M[0] + M[1] + M[2]; r1 = M[1] - M[2] - M[3]
  out = []
  for r in (r0, r1):
    out.append(jnp.stack([r[0] + r[1] + r[2], r[1] - r[2] - r[3]], 3))   # [b,ty,tx,2,o]
  y = jnp.stack(out, 2)   # [b, ty, 2, tx, 2, o]
  return y.reshape(b, 2 * ty, 2 * tx, o)[:, :h, :w]


def main():
  fc, fw = jax.jit(conv), jax.jit(wino)
  for (h, w, c, o) in ((100, 100, 291, 291), (72, 128, 128, 128), (100, 100, 64, 64), (72, 128, 320, 128)):
    x = jax.random.normal(jax.random.key(0), (1, h, w, c)); k = jax.random.normal(jax.random.key(1), (3, 3, c, o)) / np.sqrt(9 * c)
    ref = jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"), precision="highest")
    a, bb = fc(x, k), fw(x, k)
    err_c = float(jnp.max(jnp.abs(a - ref))); err_w = float(jnp.max(jnp.abs(bb - ref)))
    best = {}
    for r in range(3):
      for n, f in (("conv", fc), ("wino", fw)):
        t0 = time.perf_counter()
        for _ in range(3): f(x, k).block_until_ready()
        best[n] = min(best.get(n, 9), (time.perf_counter() - t0) / 3)
    print(h, w, c, o, f"conv {best['conv']*1e3:.1f} ms wino {best['wino']*1e3:.1f} ms ({best['wino']/best['conv']:.2f}x) err conv {err_c:.1e} wino {err_w:.1e} max {float(jnp.max(jnp.abs(ref))):.1f}", flush=True)


if __name__ == "__main__":
  main()
