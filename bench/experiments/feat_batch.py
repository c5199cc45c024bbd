"""Prototype: the two feature extractions of the inference forward as ONE batch-2 call.

  python bench/experiments/feat_batch.py [--rounds 4] [--runs 2]

The reference runs the (shared-weight) feature extractor on the left image, then on the right.
In inference BatchNorm uses its running statistics, so it is a per-sample affine map and
running both images as one batch of 2 gives the same features. On XLA's CPU backend a
convolution over a batch of 2 has twice the work per call for the same weights, which the
Eigen thread pool may use better than two calls of half the size (the 32- and 64-channel
layers at 1/2 and 1/4 resolution run well below the machine's matmul rate). In training the
two calls must stay separate: train-mode BatchNorm takes statistics per call.

Times both forms at the CARLA size (512x288, float32, batch 1 per image), alternating rounds
(the minimum over rounds is the figure to compare on a shared machine), with process CPU time,
and checks that the features agree.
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
from configs import carla  # noqa: E402
from sbevnet_jax import models  # noqa: E402
from sbevnet_jax.models.features import FeatureExtractor  # noqa: E402


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--rounds", type=int, default=4)
  p.add_argument("--runs", type=int, default=2)
  a = p.parse_args()
  config = carla.get_config()
  model = models.build_model(config)
  s = model.spec
  v = models.init_variables(model, 0, config)
  fv = {c: v[c]["feature_extraction"] for c in v if "feature_extraction" in v[c]}
  fe = FeatureExtractor(s.backbone_widths, s.backbone_blocks, s.spp_pools, s.spp_channels,
                        s.lastconv_channels, s.feat_channels)
  k = jax.random.split(jax.random.key(0), 2)
  left = jax.random.uniform(k[0], (1, s.image_h, s.image_w, 3))
  right = jax.random.uniform(k[1], (1, s.image_h, s.image_w, 3))

  def two_calls(v, l, r):
    return fe.apply(v, l, train=False), fe.apply(v, r, train=False)

  def one_batch(v, l, r):
    f = fe.apply(v, jnp.concatenate([l, r], 0), train=False)
    return f[:1], f[1:]

  fns = {"two_calls": jax.jit(two_calls), "one_batch": jax.jit(one_batch)}
  outs = {n: jax.block_until_ready(f(fv, left, right)) for n, f in fns.items()}
  diff = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
             for x, y in zip(outs["two_calls"], outs["one_batch"]))
  best, best_cpu = bc.best_of_rounds({n: (lambda f=f: f(fv, left, right)) for n, f in fns.items()},
                                     rounds=a.rounds, runs=a.runs)
  print(f"feature extraction, left + right, CARLA size: two calls {best['two_calls']:.3f} s, "
        f"one batch-2 call {best['one_batch']:.3f} s ({best['one_batch'] / best['two_calls']:.2f}x "
        f"wall, {best_cpu['one_batch'] / best_cpu['two_calls']:.2f}x CPU); max |diff| {diff:.2e}")


if __name__ == "__main__":
  main()
