"""Where the time goes: a per-HLO-op profile of the forward or the train step, by stage.

  python bench/experiments/profile_ops.py --config=configs/carla.py --what=forward --batch=1
  python bench/experiments/profile_ops.py --config=configs/carla.py --what=train --batch=3 \
      --json=out/profile_train.json

Runs the same compiled function as bench/speed.py under `jax.profiler.trace`, reads the
XSpace back with `jax.profiler.ProfileData`, and sums the wall time of each executed HLO
instruction (XLA's CPU runtime records one event per thunk). Each instruction is attributed
to the model stage in its `op_name` metadata (the Flax module path: feature_extraction,
cost_vol_refine, ster_bev_feats, bev_seg_head/unet, ...; `transpose(jvp(...))` marks the
backward pass) and to an op class (convolution, fusion, reduce, ...). Per-instruction FLOPs
come from the HLO text for convolutions (2 * output elements * kernel window * C_in).
"""
from __future__ import annotations

import collections
import glob
import json
import os
import re
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "bench"))

import sbevnet_jax  # noqa: E402,F401

from absl import app, flags  # noqa: E402
import jax  # noqa: E402
from ml_collections import config_flags  # noqa: E402

import common as bc  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file("config", "configs/carla.py", lock_config=False)
_WHAT = flags.DEFINE_enum("what", "forward", ["forward", "train"], "what to profile")
_BATCH = flags.DEFINE_integer("batch", 1, "batch size")
_RUNS = flags.DEFINE_integer("runs", 2, "profiled calls (after one warm-up)")
_TOP = flags.DEFINE_integer("top", 25, "instructions to list")
_JSON = flags.DEFINE_string("json", "", "write the profile here")

STAGES = ("feature_extraction", "cost_vol_refine", "ster_bev_feats", "bev_seg_head/unet",
          "bev_seg_head/dres", "bev_seg_head/classify", "bev_seg_head", "ipm_seg_head")


def hlo_index(hlo_text: str) -> dict:
  """instruction name -> (opcode, op_name metadata, fused-computation op_names)."""
  out = {}
  for line in hlo_text.splitlines():
    m = re.match(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*? ([a-z][\w\-]*)\(", line)
    if not m:
      continue
    name, opcode = m.group(1), m.group(2)
    meta = re.search(r'op_name="([^"]*)"', line)
    kind = re.search(r"kind=(\w+)", line)
    calls = re.search(r"calls=%?([\w.\-]+)", line)
    out[name] = {"opcode": opcode, "op_name": meta.group(1) if meta else "",
                 "kind": kind.group(1) if kind else "", "calls": calls.group(1) if calls else ""}
  return out


def stage_of(op_name: str) -> str:
  s = "backward:" if "transpose(" in op_name else "forward:"
  for st in STAGES:
    if st in op_name:
      return s + st
  return s + ("loss/optimizer/other" if op_name else "unattributed")


def op_class(name: str, info: dict | None) -> str:
  if info is None:
    return re.sub(r"[.\d]+$", "", name)
  if info["opcode"] != "fusion":
    return info["opcode"]
  if "conv" in info["calls"] or "conv" in name:
    return "fusion(conv)"
  base = re.sub(r"[.\d_]+$", "", name)
  return f"fusion({info['kind'] or '?'}:{base})"


def profile(fn, runs: int, trace_dir: str):
  jax.block_until_ready(fn())
  with jax.profiler.trace(trace_dir):
    for _ in range(runs):
      jax.block_until_ready(fn())
  files = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
  if not files:
    raise RuntimeError(f"no .xplane.pb under {trace_dir}")
  data = jax.profiler.ProfileData.from_file(files[0])
  events = collections.defaultdict(float)
  counts = collections.Counter()
  for plane in data.planes:
    for line in plane.lines:
      for ev in line.events:
        events[ev.name] += ev.duration_ns / 1e9
        counts[ev.name] += 1
  return events, counts


def build(config, what: str, batch_size: int):
  """(callable running one step, compiled executable) as bench/speed.py builds them."""
  from sbevnet_jax import inference, models, train_lib
  model = models.build_model(config)
  inputs = bc.random_batch(model.spec, batch_size)
  variables = models.init_variables(model, 0, config)
  if what == "forward":
    batch = jax.device_put({k: inputs[k] for k in ("left", "right", "ipm_rgb", "ipm_m", "cam")})
    variables = jax.device_put(variables)
    compiled = inference.make_predict_fn(config).lower(variables, batch).compile()
    return (lambda: compiled(variables, batch)), compiled
  config.optim.batch_size = batch_size
  mesh = train_lib.make_mesh()
  tx = train_lib.make_optimizer(config)
  state = train_lib.put_replicated(train_lib.create_train_state(
      variables, tx, jax.random.key_data(jax.random.key(0))), mesh)
  batch = train_lib.shard_batch({k: inputs[k] for k in train_lib.TRAIN_KEYS}, mesh)
  compiled = train_lib.compile_train_step(model, config, mesh).lower(state, batch).compile()
  holder = {"s": state}

  def step():
    holder["s"], m = compiled(holder["s"], batch)
    return m
  return step, compiled


def summarize_profile(events, counts, index, runs: int):
  by_stage = collections.defaultdict(float)
  by_class = collections.defaultdict(float)
  rows = []
  for name, secs in events.items():
    info = index.get(name)
    if info is None:
      continue                                   # not an HLO instruction (runtime events)
    per_call = secs / runs
    by_stage[stage_of(info["op_name"])] += per_call
    by_class[op_class(name, info)] += per_call
    rows.append((per_call, name, info["opcode"], stage_of(info["op_name"]),
                 info["op_name"][-90:], counts[name] // runs))
  rows.sort(reverse=True)
  total = sum(by_stage.values())
  return total, dict(sorted(by_stage.items(), key=lambda kv: -kv[1])), dict(
      sorted(by_class.items(), key=lambda kv: -kv[1])), rows


def main(argv):
  del argv
  config = _CONFIG.value
  fn, compiled = build(config, _WHAT.value, _BATCH.value)
  index = hlo_index(compiled.as_text())
  wall = bc.time_calls(fn, warmup=0, runs=2)
  with tempfile.TemporaryDirectory() as d:
    events, counts = profile(fn, _RUNS.value, d)
  total, by_stage, by_class, rows = summarize_profile(events, counts, index, _RUNS.value)
  print(f"{_WHAT.value} batch {_BATCH.value}: wall {min(wall):.3f} s per call, "
        f"{total:.3f} s in HLO instructions (sum of thunk times; load {bc.load_avg()})")
  print("\nby stage:")
  for k, v in by_stage.items():
    print(f"  {k:40s} {v:8.3f} s  {100 * v / total:5.1f}%")
  print("\nby op class:")
  for k, v in by_class.items():
    print(f"  {k:40s} {v:8.3f} s  {100 * v / total:5.1f}%")
  print(f"\ntop {_TOP.value} instructions:")
  for per_call, name, opcode, stage, op_name, n in rows[:_TOP.value]:
    print(f"  {per_call * 1e3:9.1f} ms  {name:28s} {opcode:12s} {stage:32s} {op_name}")
  if _JSON.value:
    os.makedirs(os.path.dirname(os.path.abspath(_JSON.value)), exist_ok=True)
    with open(_JSON.value, "w") as f:
      json.dump({"what": _WHAT.value, "batch": _BATCH.value, "wall_s": wall,
                 "hlo_total_s": total, "by_stage_s": by_stage, "by_class_s": by_class,
                 "top": [dict(ms=r[0] * 1e3, name=r[1], opcode=r[2], stage=r[3], op_name=r[4])
                         for r in rows[:100]], "load_avg": bc.load_avg()}
                | bc.device_info(), f, indent=1)


if __name__ == "__main__":
  app.run(main)
