"""Times each SBEVNet stage alone (its own jit, random inputs) next to the whole forward pass.

usage:
  python bench/stage_times.py [--config=configs/carla.py] [--runs 3] [--json OUT.json]

XLA's CPU convolutions run asynchronously on the Eigen thread pool, so a profiler trace
(bench/profile_ops.py) sees their dispatch, not their work; this times each stage as its own
jitted function on inputs of the right shape instead (inference mode, float32 or the config's
dtype; the stereo-BEV stage as inference runs it, with the sparse tail for a fixed camera).
Stage FLOPs come from XLA's cost analysis of each stage, so GFLOP/s says how close a stage runs
to the machine's float32 matmul rate (measured in the same run unless --nomatmul).
Results: docs/benchmarks.md, "Where the time goes".
"""
from __future__ import annotations

import json
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# bench/ is not a package: its scripts find the repository and each other through sys.path.
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import sbevnet_jax  # noqa: E402,F401  (applies the CPU XLA flags before jax is imported)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from absl import flags  # noqa: E402

import common as bc  # noqa: E402  (bench/common.py)
from sbevnet_jax import cli, geometry, models  # noqa: E402
from sbevnet_jax.models.bev import StereoBEVReduce, make_tail_plan  # noqa: E402
from sbevnet_jax.models.cost_volume import CostVolumeRefine  # noqa: E402
from sbevnet_jax.models.features import FeatureExtractor  # noqa: E402
from sbevnet_jax.models.unet import BEVSegHead  # noqa: E402

FLAGS = flags.FlagValues()
_CONFIG = cli.DEFINE_config("config", os.path.join(ROOT, "configs", "carla.py"),
                            "config (configs/x.py[:arg] or a run directory)", flag_values=FLAGS)
flags.DEFINE_integer("runs", 3, "timed calls per stage (after one untimed call)",
                     flag_values=FLAGS)
flags.DEFINE_boolean("matmul", True, "time a float32 2048^3 matmul in the same run",
                     flag_values=FLAGS)
flags.DEFINE_string("json", None, "write the results here (default: not written)",
                    flag_values=FLAGS)

WHOLE = "whole forward"


def head_channels(spec: models.ModelSpec) -> int:
  """Channels of the BEV head's input in inference (`bev_concat`)."""
  return (spec.bev_channels * spec.uses_stereo + 3 * spec.uses_rgb_ipm
          + spec.feat_channels * (spec.uses_feat_ipm and spec.variant != "cmd"))


def stage_fns(spec: models.ModelSpec) -> dict:
  """name -> f(variables, inputs) for the four stages of a stereo variant, each running the
  model's own module on the model's variables (sub-trees by module name)."""
  s, dt = spec, jnp.dtype(spec.dtype)
  fe = FeatureExtractor(s.backbone_widths, s.backbone_blocks, s.spp_pools, s.spp_channels,
                        s.lastconv_channels, s.feat_channels, dt)
  refine = CostVolumeRefine(s.refine_channels, s.refine_blocks, s.max_disp // 4, dt)
  reduce = StereoBEVReduce(s.bev_channels, s.reduce_mode, dt)
  head = BEVSegHead(s.n_classes, s.unet_widths, s.head_res_blocks, dt)
  sub = lambda v, k: {c: v[c][k] for c in v if k in v[c]}
  plan = None
  if s.fixed_cam:
    idx, w = geometry.stereo_table(s.camera, s.grid, s.image_w, s.max_disp)
    plan = make_tail_plan(idx, w, s.image_w, s.max_disp)
  return {
      "feature_extraction (x2 images)": lambda v, x: (
          fe.apply(sub(v, "feature_extraction"), x["left"], train=False),
          fe.apply(sub(v, "feature_extraction"), x["right"], train=False)),
      "cost_vol_refine (volume conv + 3-D convs)": lambda v, x: refine.apply(
          sub(v, "cost_vol_refine"), x["feat"], x["feat_r"], train=False),
      # with a plan, only the pixels the stereo table reads (jit drops the full map)
      "ster_bev_feats (fold, 4 convs, x4)": lambda v, x: reduce.apply(
          sub(v, "ster_bev_feats"), x["refined"], train=False, plan=plan)[0 if plan is None else 1],
      "bev_seg_head (U-Net, res blocks)": lambda v, x: head.apply(
          sub(v, "bev_seg_head"), x["concat"], train=False)[0],
  }


def stage_inputs(spec: models.ModelSpec) -> dict:
  """Random inputs of each stage's shape (batch 1)."""
  k = iter(jax.random.split(jax.random.key(0), 8))
  h4, w4, d4 = spec.image_h // 4, spec.image_w // 4, spec.max_disp // 4
  r = lambda shape: jax.random.normal(next(k), shape, jnp.float32)
  img = (1, spec.image_h, spec.image_w, 3)
  return {"left": r(img), "right": r(img), "feat": r((1, h4, w4, spec.feat_channels)),
          "feat_r": r((1, h4, w4, spec.feat_channels)),
          "refined": r((1, d4, h4, w4, spec.refine_channels)),
          "concat": r((1, spec.n, spec.n, head_channels(spec)))}


def time_stages(config, runs: int) -> dict:
  """{stage or WHOLE: {median_s, cpu_s, gflop, gflops_per_s}} for a stereo variant's config."""
  model = models.build_model(config)
  if not model.spec.uses_stereo:
    raise ValueError(f"model.variant={model.spec.variant!r}: the stages timed here are the "
                     "stereo branch's; use a stereo variant")
  v = models.init_variables(model, 0, config)
  x = stage_inputs(model.spec)
  whole = jax.jit(lambda v, b: model.apply(v, b, train=False)[0])
  batch = {k: jnp.asarray(t) for k, t in models.dummy_batch(config, 1).items()
           if k in model.spec.input_keys}
  rows = {}
  for name, fn in list(stage_fns(model.spec).items()) + [(WHOLE, None)]:
    f, args = (whole, (v, batch)) if fn is None else (jax.jit(fn), (v, x))
    compiled = f.lower(*args).compile()
    cpu = []
    t = bc.time_calls(lambda: compiled(*args), warmup=1, runs=runs, cpu_out=cpu)
    g = bc.cost_gflop(compiled)
    med = statistics.median(t)
    rows[name] = {"median_s": round(med, 4), "cpu_s": round(statistics.median(cpu), 4),
                  "gflop": g, "gflops_per_s": round(g / med, 1) if g else None}
    print(f"{name:42s} {med:8.3f} s  cpu {rows[name]['cpu_s']:7.3f} s  {g or 0:7.1f} GFLOP  "
          f"{rows[name]['gflops_per_s'] or 0:6.1f} GFLOP/s", flush=True)
  return rows


def main(argv) -> int:
  if len(argv) > 1:
    print(f"unexpected arguments {argv[1:]} (see --help)", file=sys.stderr)
    return 2
  rows = time_stages(_CONFIG.value, FLAGS.runs)
  mm = bc.matmul_gflops() if FLAGS.matmul else None
  parts = sum(r["median_s"] for k, r in rows.items() if k != WHOLE)
  print(f"sum of stages {parts:.3f} s; matmul {mm['gflops'] if mm else '-'} GFLOP/s; "
        f"load {bc.load_avg()}")
  if FLAGS.json:
    with open(FLAGS.json, "w") as f:
      json.dump({"stages": rows, "matmul_f32_2048": mm, "load_avg": bc.load_avg()}
                | bc.device_info(), f, indent=1)
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
