"""Prototype: three exact ways to run one 3x3x3 refinement convolution as 2-D convolutions.

  python bench/experiments/refine_forms.py [--rounds 3]

At the CARLA size ([1, 16, 72, 128, 32] -> 32 channels, 8.15 GFLOP) the refinement's 3-D
convolutions are the model's least efficient large convolutions (K = 9 x 32 inputs per output
for the 2-D convolution, N = 96 outputs). Compared here, all with the same [3, 3, 3, C, O] kernel:

  taps_out  (the model's `layers.Conv3x3x3`): disparity folded into the batch, the three
            disparity taps as 3*O output channels, then a shifted sum over disparity;
  taps_in   the three disparity-shifted inputs concatenated as 3*C input channels, one 2-D
            convolution to O (K = 27 x 32, N = 32);
  rows_only a 3x1 (rows only) convolution with the 9 (disparity, column) taps as 9*O outputs
            (K = 3 x 32, N = 288), then a 9-term shifted sum over disparity and columns.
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

import common as bc  # noqa: E402

from sbevnet_jax.models import layers  # noqa: E402

B, D, H, W, C, O = 1, 16, 72, 128, 32, 32
_NHWC = ("NHWC", "HWIO", "NHWC")


def taps_out(x, k):
  return layers.Conv3x3x3(O).apply({"params": {"kernel": k}}, x)


def _pad_axis(t, axis: int, lo: int, hi: int):
  cfg = [(0, 0, 0)] * t.ndim
  cfg[axis] = (lo, hi, 0)
  return jax.lax.pad(t, jnp.zeros((), t.dtype), cfg)


def taps_in(x, k):
  below = _pad_axis(x[:, :-1], 1, 1, 0)                          # x[d - 1]
  above = _pad_axis(x[:, 1:], 1, 0, 1)                           # x[d + 1]
  xx = jnp.concatenate([below, x, above], -1).reshape(B * D, H, W, 3 * C)
  kk = jnp.transpose(k, (1, 2, 0, 3, 4)).reshape(3, 3, 3 * C, O)
  y = jax.lax.conv_general_dilated(xx, kk, (1, 1), ((1, 1), (1, 1)), dimension_numbers=_NHWC)
  return y.reshape(B, D, H, W, O)


def rows_only(x, k):
  kk = jnp.transpose(k, (1, 3, 0, 2, 4)).reshape(3, 1, C, 9 * O)
  y = jax.lax.conv_general_dilated(x.reshape(B * D, H, W, C), kk, (1, 1), ((1, 1), (0, 0)),
                                   dimension_numbers=_NHWC).reshape(B, D, H, W, 3, 3, O)
  out = 0
  for kd in range(3):
    for kw in range(3):                      # out[d, u] += y[d + kd - 1, u + kw - 1, kd, kw]
      sd, sw = 1 - kd, 1 - kw
      t = y[:, max(-sd, 0):D - max(sd, 0), :, max(-sw, 0):W - max(sw, 0), kd, kw]
      out = out + _pad_axis(_pad_axis(t, 1, max(sd, 0), max(-sd, 0)), 3, max(sw, 0), max(-sw, 0))
  return out


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--rounds", type=int, default=3)
  p.add_argument("--runs", type=int, default=3)
  a = p.parse_args()
  x = jax.random.normal(jax.random.key(0), (B, D, H, W, C))
  k = jax.random.normal(jax.random.key(1), (3, 3, 3, C, O)) / np.sqrt(27 * C)
  fns = {n: jax.jit(f) for n, f in (("taps_out", taps_out), ("taps_in", taps_in),
                                     ("rows_only", rows_only))}
  ref = jax.lax.conv_general_dilated(x, k, (1, 1, 1), [(1, 1)] * 3,
                                     dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                     precision="highest")
  for n, f in fns.items():
    print(f"{n}: max |diff| to conv3d {float(jnp.max(jnp.abs(f(x, k) - ref))):.1e}")
  best, _ = bc.best_of_rounds({n: (lambda f=f: f(x, k)) for n, f in fns.items()},
                             rounds=a.rounds, runs=a.runs, unit="ms")
  gflop = 2 * B * D * H * W * 27 * C * O / 1e9
  print("one refinement conv, CARLA size: " + ", ".join(
      f"{n} {t * 1e3:.1f} ms ({gflop / t:.0f} GFLOP/s)" for n, t in best.items()))


if __name__ == "__main__":
  main()
