"""Scratch experiment: BatchNorm's channel sums over a [..., C] tensor, four forms.

  python bench/experiments/channel_sums.py 3 512 64 256     (the stereo BEV map, batch 3)

`jnp.sum` over the leading axes (before 4b8aecc), one matrix-vector product with a ones
vector, a two-level reshape-and-sum, and the blocked products `layers.channel_sums` uses
(32 blocks); for the backward's two sums (dy, dy * x_hat) and the forward's mean and
variance. Times through bench/common.py (which applies the project's CPU XLA flags). Results: docs/benchmarks.md, "The train step's
non-convolution time".
"""
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common as bc  # noqa: E402  (bench/common.py; imports sbevnet_jax first: the XLA flags)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def timeit(f, *a):
  """Median wall seconds of five calls after one untimed call (`common.time_calls`)."""
  return statistics.median(bc.time_calls(lambda: f(*a), warmup=1, runs=5))


def main():
  shape = tuple(int(v) for v in sys.argv[1:])
  x = jax.random.normal(jax.random.PRNGKey(0), shape)
  dy = jax.random.normal(jax.random.PRNGKey(1), shape)
  c = shape[-1]
  axes = tuple(range(len(shape) - 1))
  n = x.size // c
  mean, inv = jnp.mean(x, axes), 1.0 / jnp.std(x, axes)
  ones = lambda m: jnp.ones((m,), x.dtype)

  def blocked(a, r=32):
    a = a.reshape(-1, c)
    if a.shape[0] % r:
      return ones(a.shape[0]) @ a
    return jnp.einsum("rn,rnc->rc", jnp.ones((r, a.shape[0] // r)), a.reshape(r, -1, c)).sum(0)

  forms = {
      "jnp.sum": lambda a: jnp.sum(a, axes),
      "one product": lambda a: ones(n) @ a.reshape(n, c),
      "reshape-sum": lambda a: a.reshape(-1, 64, c).sum(1).sum(0),
      "blocked products": blocked,
  }
  ref = None
  for name, s in forms.items():
    bwd = jax.jit(lambda x, dy, s=s: (s(dy), s(dy * (x - mean) * inv)))
    fwd = jax.jit(lambda x, s=s: (s(x) / n, s(jnp.square(x - s(x) / n)) / n))
    out = bwd(x, dy)
    ref = ref or out
    err = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))) for a, b in zip(out, ref))
    print(f"{name:17s} backward sums {timeit(bwd, x, dy) * 1e3:6.1f} ms, mean + variance "
          f"{timeit(fwd, x) * 1e3:6.1f} ms, max rel. diff to jnp.sum {err:.1e}", flush=True)


if __name__ == "__main__":
  main()
