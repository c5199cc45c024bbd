"""Profiles the forward or the train step per HLO instruction and sums the time by stage.

usage:
  python bench/profile_ops.py --config=configs/carla.py --what=forward --batch_size=1
  python bench/profile_ops.py --config=configs/carla.py --what=train --batch_size=3 \
      --out=out/profile_train.json

Runs the same compiled function as bench/speed.py under `jax.profiler.trace`, reads the
XSpace back with `jax.profiler.ProfileData`, and sums the wall time of each executed HLO
instruction (XLA's CPU runtime records one event per thunk). Each instruction is attributed
to the model stage in its `op_name` metadata (the Flax module path: feature_extraction,
cost_vol_refine, ster_bev_feats, bev_seg_head/unet, ...; `transpose(jvp(...))` marks the
backward pass) and to an op class (convolution, fusion, reduce, ...). Per-instruction FLOPs
come from the HLO text for convolutions (2 * output elements * kernel window * C_in). --out
writes the sums, the top 100 instructions, the device and the commit, CPU or device and date
(`bench/common.py`). XLA's CPU convolutions run asynchronously on its thread pool, so on the
CPU their events cover dispatch only: the profile measures the non-convolution work exactly,
bench/stage_times.py the rest. Results: docs/benchmarks.md.
"""
from __future__ import annotations

import collections
import glob
import os
import re
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# bench/ is not a package: its scripts find the repository and each other through sys.path.
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import common as bc  # noqa: E402  (bench/common.py)
import jax  # noqa: E402
import speed  # noqa: E402  (bench/speed.py: the functions it times)
from absl import flags  # noqa: E402

import sbevnet_jax  # noqa: E402,F401  (applies the CPU XLA flags before jax is imported)
from sbevnet_jax import cli  # noqa: E402

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
_CONFIG = cli.DEFINE_config("config", os.path.join(ROOT, "configs", "carla.py"),
                            "config (configs/x.py[:arg] or a run directory)", **_F)
_WHAT = flags.DEFINE_enum("what", "forward", ["forward", "train"], "what to profile", **_F)
_BATCH = flags.DEFINE_integer("batch_size", 1, "batch size", **_F)
_RUNS = flags.DEFINE_integer("runs", 2, "profiled calls (after one warm-up)", **_F)
_TOP = flags.DEFINE_integer("top", 25, "instructions to list", **_F)
_JSON = flags.DEFINE_string("out", "", "write the profile here (default: not written)", **_F)

STAGES = ("feature_extraction", "cost_vol_refine", "ster_bev_feats", "bev_seg_head/unet",
          "bev_seg_head/dres", "bev_seg_head/classify", "bev_seg_head", "ipm_seg_head")


def hlo_index(hlo_text: str) -> dict:
  """instruction name -> {opcode, op_name, kind, calls, shape, operands, called_op_names} of
  an HLO module's text: `op_name` is the instruction's own metadata ('' if none), `calls` the
  computation a fusion calls and `called_op_names` the op_names inside that computation
  (XLA often names a fusion only there)."""
  called_ops = {m.group(1): re.findall(r'op_name="([^"]+)"', m.group(2))
                for m in re.finditer(r"^%?([\w.\-]+) \([^\n]*\{\n(.*?)\n\}", hlo_text,
                                     re.M | re.S)}
  out = {}
  for line in hlo_text.splitlines():
    m = re.match(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*?) ([a-z][\w\-]*)\((.*?)\)", line)
    if not m:
      continue
    name, opcode = m.group(1), m.group(3)
    meta = re.search(r'op_name="([^"]*)"', line)
    kind = re.search(r"kind=(\w+)", line)
    calls = re.search(r"calls=%?([\w.\-]+)", line)
    callee = calls.group(1) if calls else ""
    out[name] = {"opcode": opcode, "op_name": meta.group(1) if meta else "",
                 "kind": kind.group(1) if kind else "", "calls": callee,
                 "shape": m.group(2), "operands": re.findall(r"%([\w.\-]+)", m.group(4)),
                 "called_op_names": called_ops.get(callee, [])}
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
  """(callable running one step, compiled executable): bench/speed.py's forward (the jitted
  `make_predict_fn`) or train step (`training.compile_train_step`) on a random batch."""
  if what == "forward":
    call, compiled, _ = speed.compile_forward(config, batch_size)
    return call, compiled
  call, compiled, _ = speed.compile_train(config, batch_size)
  return call, compiled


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


def main(argv) -> int:
  if len(argv) > 1:
    print(f"unexpected arguments {argv[1:]} (see --help)", file=sys.stderr)
    return 2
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
  for per_call, name, opcode, stage, op_name, _n in rows[:_TOP.value]:
    print(f"  {per_call * 1e3:9.1f} ms  {name:28s} {opcode:12s} {stage:32s} {op_name}")
  if _JSON.value:
    bc.write_record(_JSON.value, {
        "what": _WHAT.value, "batch": _BATCH.value, "wall_s": wall, "hlo_total_s": total,
        "by_stage_s": by_stage, "by_class_s": by_class,
        "top": [dict(ms=r[0] * 1e3, name=r[1], opcode=r[2], stage=r[3], op_name=r[4])
                for r in rows[:100]], "load_avg": bc.load_avg()} | bc.device_info())
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
