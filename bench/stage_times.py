"""Times each SBEVNet stage alone beside the whole forward pass, or (--train) the train step.

Each stage runs as its own jit on random inputs; with --train, each stage's forward + backward
beside the whole train step. The record also has the stages' XLA FLOPs and CPU seconds, the
device, and the commit, CPU or device and date (`bench/common.py`).

usage:
  python bench/stage_times.py [--config=configs/carla.py] [--runs 3] [--out OUT.json]
  python bench/stage_times.py --train [--batch_size 3] ...    # forward + backward, train-mode BN

XLA's CPU convolutions run asynchronously on the Eigen thread pool, so a profiler trace
(bench/profile_ops.py) sees their dispatch, not their work; this times each stage as its own
jitted function on inputs of the right shape instead (inference mode, float32 or the config's
dtype; the stereo-BEV stage as inference runs it, with the sparse tail for a fixed camera).
Stage FLOPs come from XLA's cost analysis of each stage, so GFLOP/s says how close a stage runs
to the machine's float32 matmul rate (measured in the same run unless --nomatmul).
With --train each stage runs as training runs it (batch statistics, the dense stereo-BEV
tail) and is differentiated with respect to its parameters and to the inputs that carry a
gradient in the network (not the images), one VJP with a cotangent of ones; the whole row is
`training.compile_train_step`, the step train.py runs (loss, gradients, Adam, statistics).
Results: docs/benchmarks.md.
"""
from __future__ import annotations

import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# bench/ is not a package: its scripts find the repository and each other through sys.path.
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import common as bc  # noqa: E402  (bench/common.py)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from absl import flags  # noqa: E402

import sbevnet_jax  # noqa: E402,F401  (applies the CPU XLA flags before jax is imported)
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
flags.DEFINE_boolean("train", False, "forward + backward of each stage and the whole train step",
                     flag_values=FLAGS)
flags.DEFINE_integer("batch_size", None, "batch size (default: 1, or 3 with --train)",
                     flag_values=FLAGS)
flags.DEFINE_string("out", None, "write the results here (default: not written)",
                    flag_values=FLAGS)

WHOLE = "whole forward"
WHOLE_TRAIN = "whole train step (train.py's)"
# the stage inputs that carry a gradient in the network (the images do not)
INPUT_GRADS = {"feature_extraction": (), "cost_vol_refine": ("feat", "feat_r"),
               "ster_bev_feats": ("refined",), "bev_seg_head": ("concat",)}


def head_channels(spec: models.ModelSpec) -> int:
  """Channels of the BEV head's input in inference (`bev_concat`)."""
  return (spec.bev_channels * spec.uses_stereo + 3 * spec.uses_rgb_ipm
          + spec.feat_channels * (spec.uses_feat_ipm and spec.variant != "cmd"))


def stage_fns(spec: models.ModelSpec, train: bool = False) -> dict:
  """name -> f(variables, inputs) for the four stages of a stereo variant, each running the
  model's own module on the model's variables (sub-trees by module name); with `train`, in
  training mode (batch statistics; the updated statistics are dropped) with the dense tail."""
  s, dt = spec, jnp.dtype(spec.dtype)
  fe = FeatureExtractor(s.backbone_widths, s.backbone_blocks, s.spp_pools, s.spp_channels,
                        s.lastconv_channels, s.feat_channels, dt)
  refine = CostVolumeRefine(s.refine_channels, s.refine_blocks, s.max_disp // 4, dt)
  reduce = StereoBEVReduce(s.bev_channels, s.reduce_mode, dt)
  head = BEVSegHead(s.n_classes, s.unet_widths, s.head_res_blocks, dt)
  sub = lambda v, k: {c: v[c][k] for c in v if k in v[c]}
  plan = None
  if s.fixed_cam and not train:
    idx, w = geometry.stereo_table(s.camera, s.grid, s.image_w, s.max_disp)
    plan = make_tail_plan(idx, w, s.image_w, s.max_disp)

  def run(v, module, key, *args, **kw):
    if not train:
      return module.apply(sub(v, key), *args, train=False, **kw)
    return module.apply(sub(v, key), *args, train=True, mutable=["batch_stats"], **kw)[0]
  return {
      "feature_extraction (x2 images)": lambda v, x: (
          run(v, fe, "feature_extraction", x["left"]),
          run(v, fe, "feature_extraction", x["right"])),
      "cost_vol_refine (volume conv + 3-D convs)": lambda v, x: run(
          v, refine, "cost_vol_refine", x["feat"], x["feat_r"]),
      # with a plan, only the pixels the stereo table reads (jit drops the full map)
      "ster_bev_feats (fold, 4 convs, x4)": lambda v, x: run(
          v, reduce, "ster_bev_feats", x["refined"], plan=plan)[0 if plan is None else 1],
      "bev_seg_head (U-Net, res blocks)": lambda v, x: run(
          v, head, "bev_seg_head", x["concat"])[0],
  }


def with_backward(name: str, fn):
  """f(v, x) -> the gradients of <output, 1> with respect to v's params and the stage inputs
  that carry a gradient (INPUT_GRADS), for a stage function of stage_fns(train=True)."""
  keys = INPUT_GRADS[name.split(" ")[0]]

  def f(v, x):
    def g(params, grad_in):
      return fn({**v, "params": params}, {**x, **grad_in})
    out, vjp = jax.vjp(g, v["params"], {k: x[k] for k in keys})
    return vjp(jax.tree.map(jnp.ones_like, out))
  return f


def stage_inputs(spec: models.ModelSpec, batch: int = 1) -> dict:
  """Random inputs of each stage's shape."""
  k = iter(jax.random.split(jax.random.key(0), 8))
  h4, w4, d4 = spec.image_h // 4, spec.image_w // 4, spec.max_disp // 4
  r = lambda shape: jax.random.normal(next(k), shape, jnp.float32)
  img = (batch, spec.image_h, spec.image_w, 3)
  return {"left": r(img), "right": r(img), "feat": r((batch, h4, w4, spec.feat_channels)),
          "feat_r": r((batch, h4, w4, spec.feat_channels)),
          "refined": r((batch, d4, h4, w4, spec.refine_channels)),
          "concat": r((batch, spec.n, spec.n, head_channels(spec)))}


def default_batch(train: bool) -> int:
  return 3 if train else 1


def time_stages(config, runs: int, *, train: bool = False, batch: int | None = None) -> dict:
  """{stage or WHOLE / WHOLE_TRAIN: {median_s, cpu_s, gflop, gflops_per_s}} for a stereo
  variant's config: the forward, or with `train` forward + backward and the whole train step
  (batch: `default_batch(train)` unless given)."""
  batch = batch or default_batch(train)
  model = models.build_model(config)
  if not model.spec.uses_stereo:
    raise ValueError(f"model.variant={model.spec.variant!r}: the stages timed here are the "
                     "stereo branch's; use a stereo variant")
  v = models.init_variables(model, 0, config)
  x = stage_inputs(model.spec, batch)
  todo = []                                   # (name, compiled, call), compiled before timing
  for name, fn in stage_fns(model.spec, train).items():
    compiled = jax.jit(with_backward(name, fn) if train else fn).lower(v, x).compile()
    todo.append((name, compiled, lambda c=compiled: c(v, x)))
  if train:
    import speed
    step, compiled, _ = speed.compile_train(config, batch)
    todo.append((WHOLE_TRAIN, compiled, step))
  else:
    b = {k: jnp.asarray(t) for k, t in models.dummy_batch(config, batch).items()
         if k in model.spec.input_keys}
    compiled = jax.jit(lambda v, b: model.apply(v, b, train=False)[0]).lower(v, b).compile()
    todo.append((WHOLE, compiled, lambda c=compiled: c(v, b)))
  rows = {}
  for name, compiled, call in todo:
    cpu = []
    t = bc.time_calls(call, warmup=1, runs=runs, cpu_out=cpu)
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
  rows = time_stages(_CONFIG.value, FLAGS.runs, train=FLAGS.train, batch=FLAGS.batch_size)
  mm = bc.matmul_gflops() if FLAGS.matmul else None
  parts = sum(r["median_s"] for k, r in rows.items() if k not in (WHOLE, WHOLE_TRAIN))
  print(f"sum of stages {parts:.3f} s; matmul {mm['gflops'] if mm else '-'} GFLOP/s; "
        f"load {bc.load_avg()}")
  if FLAGS.out:
    bc.write_record(FLAGS.out, {"stages": rows, "mode": "train" if FLAGS.train else "forward",
                                 "batch": FLAGS.batch_size or default_batch(FLAGS.train),
                                 "matmul_f32_2048": mm, "load_avg": bc.load_avg()}
                    | bc.device_info())
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
