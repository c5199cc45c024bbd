"""Forward time of each SBEVNet stage alone at the CARLA size (jit per stage, float32).

  python bench/experiments/stage_times.py [--runs 3] [--json OUT.json]

XLA's CPU convolutions run asynchronously on the Eigen thread pool, so a profiler trace
(profile_ops.py) sees their dispatch, not their work; this times each stage as its own jitted
function on inputs of the right shape instead, next to the whole forward pass. Stage FLOPs
come from XLA's cost analysis of each stage, so GFLOP/s says how close a stage runs to the
machine's float32 matmul rate (measured in the same run).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import sbevnet_jax  # noqa: E402,F401

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import common as bc  # noqa: E402
from configs import carla  # noqa: E402
from sbevnet_jax import models  # noqa: E402
from sbevnet_jax.models import sbevnet as sbevnet_module  # noqa: E402
from sbevnet_jax.models.bev import StereoBEVReduce  # noqa: E402
from sbevnet_jax.models.cost_volume import CostVolumeRefine  # noqa: E402
from sbevnet_jax.models.features import FeatureExtractor  # noqa: E402
from sbevnet_jax.models.unet import BEVSegHead  # noqa: E402


def stage_fns(spec):
  s, dt = spec, jnp.float32
  fe = FeatureExtractor(s.backbone_widths, s.backbone_blocks, s.spp_pools, s.spp_channels,
                        s.lastconv_channels, s.feat_channels, dt)
  refine = CostVolumeRefine(s.refine_channels, s.refine_blocks, s.max_disp // 4, dt)
  reduce = StereoBEVReduce(s.bev_channels, s.reduce_mode, dt)
  head = BEVSegHead(s.n_classes, s.unet_widths, s.head_res_blocks, dt)
  sub = lambda v, k: {c: v[c][k] for c in v if k in v[c]}
  plan = sbevnet_module._tail_plan(s.camera, s.grid, s.image_w, s.max_disp)
  return {
      "feature_extraction (x2 images)": lambda v, x: (
          fe.apply(sub(v, "feature_extraction"), x["left"], train=False),
          fe.apply(sub(v, "feature_extraction"), x["right"], train=False)),
      "cost_vol_refine (volume conv + 9 3-D convs)": lambda v, x: refine.apply(
          sub(v, "cost_vol_refine"), x["feat"], x["feat_r"], train=False),
      # as in inference: the last two convs at the pixels the stereo table reads (TailPlan)
      "ster_bev_feats (fold, 4 convs, x4)": lambda v, x: reduce.apply(
          sub(v, "ster_bev_feats"), x["refined"], train=False, plan=plan)[1],
      "bev_seg_head (U-Net, res blocks)": lambda v, x: head.apply(sub(v, "bev_seg_head"),
                                                                  x["concat"], train=False)[0],
  }


def inputs(spec):
  k = iter(jax.random.split(jax.random.key(0), 8))
  h4, w4, d4 = spec.image_h // 4, spec.image_w // 4, spec.max_disp // 4
  n = spec.n
  r = lambda shape: jax.random.normal(next(k), shape, jnp.float32)
  img = (1, spec.image_h, spec.image_w, 3)
  return {"left": r(img), "right": r(img), "feat": r((1, h4, w4, spec.feat_channels)),
          "feat_r": r((1, h4, w4, spec.feat_channels)),
          "refined": r((1, d4, h4, w4, spec.refine_channels)),
          "concat": r((1, n, n, spec.bev_channels + 3 + spec.feat_channels))}


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--runs", type=int, default=3)
  p.add_argument("--json", default="")
  a = p.parse_args()
  config = carla.get_config()
  model = models.build_model(config)
  v = models.init_variables(model, 0, config)
  x = inputs(model.spec)
  mm = bc.matmul_gflops()
  rows = {}
  whole = jax.jit(lambda v, b: model.apply(v, b, train=False)[0])
  batch = {k: jnp.asarray(t) for k, t in models.dummy_batch(config, 1).items()
           if k in ("left", "right", "ipm_rgb", "ipm_m", "cam")}
  items = list(stage_fns(model.spec).items()) + [("whole forward", None)]
  for name, fn in items:
    f = whole if fn is None else jax.jit(fn)
    args = (v, batch) if fn is None else (v, x)
    compiled = f.lower(*args).compile()
    cpu = []
    t = bc.time_calls(lambda: compiled(*args), warmup=1, runs=a.runs, cpu_out=cpu)
    g = bc.cost_gflop(compiled)
    med = statistics.median(t)
    rows[name] = {"median_s": round(med, 4), "cpu_s": round(statistics.median(cpu), 4),
                  "gflop": g, "gflops_per_s": round(g / med, 1) if g else None}
    print(f"{name:38s} {med:8.3f} s  cpu {rows[name]['cpu_s']:7.3f} s  {g or 0:7.1f} GFLOP  "
          f"{rows[name]['gflops_per_s'] or 0:6.1f} GFLOP/s", flush=True)
  parts = sum(r["median_s"] for k, r in rows.items() if k != "whole forward")
  print(f"sum of stages {parts:.3f} s; matmul {mm['gflops']} GFLOP/s; load {bc.load_avg()}")
  if a.json:
    with open(a.json, "w") as f:
      json.dump({"stages": rows, "matmul_f32_2048": mm, "load_avg": bc.load_avg()}
                | bc.device_info(), f, indent=1)


if __name__ == "__main__":
  main()
