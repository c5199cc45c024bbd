"""What is live at the peak of the compiled train step's memory, by model stage and buffer kind.

usage:
  python bench/experiments/peak_buffers.py [--config=configs/carla.py] [--batch=3] [--top=25]
      [--xla_flags="--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"]

Compiles train.py's step (`bench/speed.compile_train`) with XLA's dump flags into a temporary
folder and reads XLA's own accounts of it: the temporary-buffer size (`memory_analysis`), and
the buffers live at the peak of the heap simulation (`*-live-range.txt`, "Live ranges at N
(peak)"). Each buffer is attributed to the model stage of the JAX operation that made it (the
`op_name` metadata of the instruction, or of the fused computation it calls) and to its kind
(`transpose_copy_fusion`, `conv_general_dilated`, `copy`, ...). A "transposed duplicate" is a
transposed copy whose large operands are themselves live at the peak: memory the step could do
without by computing the transpose later. Nothing is timed. Results: docs/benchmarks.md,
"Training memory".
"""
from __future__ import annotations

import collections
import glob
import os
import re
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

from absl import flags  # noqa: E402

FLAGS = flags.FlagValues()
_CONFIG_PATH = flags.DEFINE_string("config", os.path.join(ROOT, "configs", "carla.py"),
                                   "config file (configs/x.py[:arg])", flag_values=FLAGS)
_BATCH = flags.DEFINE_integer("batch", 3, "train batch size", flag_values=FLAGS)
_TOP = flags.DEFINE_integer("top", 25, "rows of the (stage, kind) table", flag_values=FLAGS)
_XLA = flags.DEFINE_string("xla_flags", "", "extra XLA_FLAGS for this compile", flag_values=FLAGS)

_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s64": 8, "u64": 8, "f64": 8}


def nbytes(shape: str) -> int:
  m = re.match(r"(\w+)\[([\d,]*)\]", shape)
  if not m:
    return 0
  n = 1
  for d in m.group(2).split(","):
    n *= int(d) if d else 1
  return n * _BYTES.get(m.group(1), 4)


def parse_hlo(text: str) -> dict:
  """{instruction: (shape, op_name or '?', operand names)} of an optimised HLO module (from
  `profile_ops.hlo_index`; a fusion without a name of its own takes the last one inside)."""
  import profile_ops  # bench/profile_ops.py (imports jax: only after main() set the dump flags)
  info = {}
  for name, e in profile_ops.hlo_index(text).items():
    op = e["op_name"] or (e["called_op_names"][-1] if e["called_op_names"] else "?")
    info[name] = (e["shape"], op, e["operands"])
  return info


def peak_buffers(live_range_text: str) -> list[tuple[str, int]]:
  block = live_range_text.split("Live ranges at", 1)[1].split("Stack trace", 1)[0]
  return [(m.group(1), int(m.group(2)))
          for m in re.finditer(r"(\S+)\{\S*\}: (\d+) bytes", block)]


def stage_of(name: str, info: dict) -> str:
  """The model stage (e.g. `cost_vol_refine`) an instruction belongs to; copies follow their
  operand; '(state)' for parameters and optimiser state, '?' when XLA kept no name."""
  shape, op, operands = info.get(name, ("", "?", []))
  if op == "?" and name.startswith("copy") and operands:
    shape, op, _ = info.get(operands[0], ("", "?", []))
  if op.startswith("state."):
    return "(state)"
  parts = re.sub(r"transpose\(|jvp\(|\)", "", op.replace("jit(train_step)/", "")).split("/")
  return parts[1] if len(parts) > 1 and parts[0] == "SBEVNet" else ("?" if op == "?" else parts[0])


def summarize(info: dict, live: list[tuple[str, int]], top: int) -> dict:
  by_stage, by_pair, counts = collections.Counter(), collections.Counter(), collections.Counter()
  live_set = {n for n, _ in live}
  dup = 0
  for name, b in live:
    kind = re.sub(r"[_.]?\d+$", "", name)
    stage = stage_of(name, info)
    by_stage[stage] += b
    by_pair[(stage, kind)] += b
    counts[(stage, kind)] += 1
    if kind == "transpose_copy_fusion":
      big = [o for o in info.get(name, ("", "", []))[2] if nbytes(info.get(o, ("",))[0]) > 1 << 20]
      if big and all(o in live_set for o in big):
        dup += b
  total = sum(b for _, b in live)
  transposes = sum(b for (s, k), b in by_pair.items() if k == "transpose_copy_fusion")
  return {"peak_live_bytes": total, "transposed_copies_bytes": transposes,
          "transposed_duplicates_bytes": dup, "by_stage": by_stage.most_common(),
          "by_stage_and_kind": [(s, k, counts[(s, k)], b) for (s, k), b in by_pair.most_common(top)]}


def main(argv) -> int:
  if len(argv) > 1:
    print(f"unexpected arguments {argv[1:]} (see --help)", file=sys.stderr)
    return 2
  dump = tempfile.mkdtemp(prefix="sbevnet_peak_")
  os.environ["XLA_FLAGS"] = " ".join(filter(None, [
      os.environ.get("XLA_FLAGS", ""), _XLA.value, f"--xla_dump_to={dump}",
      "--xla_dump_hlo_as_text", "--xla_dump_hlo_module_re=.*train_step.*"]))
  import sbevnet_jax  # noqa: F401  (the project's CPU XLA flag, before jax is imported)
  import speed  # bench/speed.py
  from sbevnet_jax import config_lib
  config = config_lib.load_config(_CONFIG_PATH.value)
  _, compiled, _ = speed.compile_train(config, _BATCH.value)
  temp = compiled.memory_analysis().temp_size_in_bytes
  live_files = sorted(glob.glob(os.path.join(dump, "*train_step*after_optimizations-live-range.txt")))
  if not live_files:
    print(f"XLA wrote no live-range file into {dump}", file=sys.stderr)
    return 1
  stem = live_files[-1][:-len("-live-range.txt")]
  with open(stem + ".txt") as f:
    info = parse_hlo(f.read())
  with open(live_files[-1]) as f:
    live = peak_buffers(f.read())
  s = summarize(info, live, _TOP.value)
  print(f"XLA temporaries {temp / 1e9:.3f} GB; live at the peak {s['peak_live_bytes'] / 1e9:.3f} GB, "
        f"of which transposed copies {s['transposed_copies_bytes'] / 1e9:.3f} GB "
        f"({s['transposed_duplicates_bytes'] / 1e9:.3f} GB transposed duplicates)")
  print("by stage: " + ", ".join(f"{k} {v / 1e9:.3f}" for k, v in s["by_stage"]))
  print(f"{'MB':>9} {'n':>5}  stage [kind]")
  for stage, kind, n, b in s["by_stage_and_kind"]:
    print(f"{b / 1e6:9.1f} {n:5d}  {stage} [{kind}]")
  print(f"(dump kept in {dump})")
  return 0


if __name__ == "__main__":
  from sbevnet_jax import cli
  cli.run(main, FLAGS, __doc__)
