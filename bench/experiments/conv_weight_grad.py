"""Scratch experiment: a 3x3 convolution's weight gradient, XLA's against other forms.

  python bench/experiments/conv_weight_grad.py B H W C O      e.g. 6 144 256 32 32

Times the forward convolution, XLA's weight gradient (a VJP), and the same gradient as nine
shifted-slice matrix products over the flattened, zero-bordered map (`taps`, and `taps_chunk8`
with the rows cut into 8 batched blocks), and as the sum of B per-sample weight gradients
(`per_sample`: at batch 1 the output gradient's [H, W, 1, O] layout is a bitcast, so XLA
transposes only the input). Times through bench/common.py (which applies the project's CPU
XLA flags). Results: docs/benchmarks.md,
"The train step's non-convolution time".
"""
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common as bc  # noqa: E402  (bench/common.py; imports sbevnet_jax first: the XLA flags)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

DN = ("NHWC", "HWIO", "NHWC")


def timeit(f, *a):
  """Median wall seconds of five calls after one untimed call (`common.time_calls`)."""
  return statistics.median(bc.time_calls(lambda: f(*a), warmup=1, runs=5))


def conv(x, w):
  return lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=DN)


def _flat_padded(x, dy):
  b, h, w, c = x.shape
  wp = w + 2
  xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0))).reshape(-1, c)
  dyp = jnp.pad(dy, ((0, 0), (1, 1), (1, 1), (0, 0))).reshape(-1, dy.shape[-1])
  e = wp + 1
  return jnp.pad(xp, ((e, e), (0, 0))), dyp, e, wp


def dw_taps(x, dy, k=1):
  """dW[i, j] = sum over pixels of x shifted by (i-1, j-1) times dy: with a zero border on
  both, each shift is a contiguous row range of the flattened x."""
  c, o = x.shape[-1], dy.shape[-1]
  xpf, dyp, e, wp = _flat_padded(x, dy)
  n = dyp.shape[0]
  n2 = n // k * k
  gs = []
  for i in range(3):
    for j in range(3):
      s = e + (i - 1) * wp + (j - 1)
      a = lax.slice_in_dim(xpf, s, s + n, axis=0)
      if k == 1:
        gs.append(lax.dot_general(a, dyp, (((0,), (0,)), ((), ()))))
      else:
        g = lax.dot_general(a[:n2].reshape(k, -1, c), dyp[:n2].reshape(k, -1, o),
                            (((1,), (1,)), ((0,), (0,)))).sum(0)
        gs.append(g + a[n2:].T @ dyp[n2:])
  return jnp.stack(gs).reshape(3, 3, c, o)


def dw_per_sample(x, dy):
  """sum over b of XLA's weight gradient of the batch-1 convolution of sample b."""
  k0 = jnp.zeros((3, 3, x.shape[-1], dy.shape[-1]), x.dtype)
  out = 0.0
  for b in range(x.shape[0]):
    out = out + jax.vjp(lambda k: conv(x[b:b + 1], k), k0)[1](dy[b:b + 1])[0]
  return out


def main():
  b, h, w, c, o = (int(v) for v in sys.argv[1:6])
  key = jax.random.PRNGKey(0)
  x = jax.random.normal(key, (b, h, w, c))
  wt = jax.random.normal(key, (3, 3, c, o)) * 0.1
  dy = jax.random.normal(jax.random.PRNGKey(1), (b, h, w, o))
  gfl = 2 * b * h * w * c * o * 9 / 1e9
  xla_dw = jax.jit(lambda x, dy: jax.vjp(lambda k: conv(x, k), wt)[1](dy)[0])
  ref = xla_dw(x, dy)
  t = timeit(jax.jit(conv), x, wt)
  print(f"{(b, h, w, c, o)} {gfl:.2f} GFLOP: forward {t * 1e3:.0f} ms ({gfl / t:.0f} GFLOP/s)")
  forms = [("xla_dw", xla_dw), ("taps", dw_taps), ("taps_chunk8", lambda x, d: dw_taps(x, d, 8)),
           ("per_sample", dw_per_sample)]
  for name, f in forms:
    f = jax.jit(f)
    err = float(jnp.max(jnp.abs(f(x, dy) - ref)) / jnp.max(jnp.abs(ref)))
    t = timeit(f, x, dy)
    print(f"  {name:12s} {t * 1e3:6.0f} ms ({gfl / t:.0f} GFLOP/s), max rel. diff {err:.1e}",
          flush=True)


if __name__ == "__main__":
  main()
