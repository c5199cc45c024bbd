"""Which formulation of the model's 3x3 convolutions runs fastest in bf16 on this CPU.

  python bench/bf16_forms.py [--flag_sets=project,default,onednn] [--shapes=carla] [--runs 5] \
      [--out out/bf16_forms.json]

XLA's CPU backend reaches a CPU's bf16 matrix units (AMX) only for some formulations: a large
bf16 x bf16 -> float32 `dot` does, its bf16 convolutions may not. This is the measurement to
run on a CPU with AMX or AVX512-BF16 to find out which form `model.dtype=bfloat16` should use.
For each convolution shape of the CARLA model (batch 1, stride 1, padding 1; the refinement's
as the 2-D convolution it runs as) this times the forward of:

  conv_f32           lax.conv_general_dilated, float32 (what the float32 model runs)
  conv_bf16          the same on bf16 operands, bf16 output (what model.dtype=bfloat16 runs)
  conv_bf16_f32acc   bf16 operands, preferred_element_type=float32
  im2col_dot         the nine shifted slices concatenated to [B*H*W, 9C] (bf16), one dot with
                     the [9C, O] kernel, preferred_element_type=float32
  taps_dot           nine dots of shifted slices [B*H*W, C] x [C, O] (bf16 operands, float32
                     results), summed in float32

beside a 4096^3 matmul in float32 and in bf16 -> float32 (the yardstick), under each XLA flag
set, each in a fresh process (XLA reads its flags when jax starts):

  project   sbevnet_jax/xla_flags.py's flags (what every entry point here runs)
  default   no flags (SBEVNET_NO_XLA_FLAGS=1)
  onednn    --xla_cpu_use_onednn=true (XLA's oneDNN path)

Reports each form's GFLOP/s (median of --runs calls after one untimed call), its largest
error against the float32 convolution at HIGHEST precision relative to that output's largest
value, and the CPU's matrix features from /proc/cpuinfo (amx_bf16, amx_tile, avx512_bf16,
avx512f). The record adds the commit, CPU and date of `bench/common.py`'s provenance. On a
CPU without AMX or AVX512-BF16, XLA computes bf16 in float32 and every bf16 form is expected
to be slower than conv_f32. Results: docs/benchmarks.md.
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

from absl import flags  # noqa: E402

FLAG_SETS = {"project": {}, "default": {"SBEVNET_NO_XLA_FLAGS": "1"},
             "onednn": {"SBEVNET_NO_XLA_FLAGS": "1", "XLA_FLAGS": "--xla_cpu_use_onednn=true"}}
# (name, B, H, W, C, O): the CARLA model's 3x3 convolutions, batch 1
SHAPES = {
    "carla": [("features 32 ch (1/2 res)", 1, 144, 256, 32, 32),
              ("features 64 ch", 1, 72, 128, 64, 64),
              ("features 128 ch", 1, 72, 128, 128, 128),
              ("refinement (disparity in batch, 3 taps as outputs)", 16, 72, 128, 32, 96),
              ("stereo BEV tail 256 ch", 1, 512, 64, 256, 256),
              ("BEV head 291 ch", 1, 100, 100, 291, 291)],
    "tiny": [("tiny", 1, 8, 12, 4, 6)],
}
FORMS = ("conv_f32", "conv_bf16", "conv_bf16_f32acc", "im2col_dot", "taps_dot")
CPU_FEATURES = ("amx_bf16", "amx_tile", "avx512_bf16", "avx512f")

FLAGS = flags.FlagValues()
_SETS = flags.DEFINE_list("flag_sets", list(FLAG_SETS), f"XLA flag sets, from {list(FLAG_SETS)}; "
                          "'inprocess' = this process's flags, no child process",
                          flag_values=FLAGS)
_SHAPES = flags.DEFINE_enum("shapes", "carla", list(SHAPES), "shape set", flag_values=FLAGS)
_RUNS = flags.DEFINE_integer("runs", 5, "timed calls per form (after one untimed call)",
                             flag_values=FLAGS)
_MATMUL = flags.DEFINE_integer("matmul", 4096, "size of the yardstick matmul (0 = none)",
                               flag_values=FLAGS)
_JSON = flags.DEFINE_string("out", os.path.join("out", "bf16_forms.json"),
                            "write the results here ('' = do not write)", flag_values=FLAGS)
_CHILD = flags.DEFINE_string("child", None, "(internal) measure in this process, write JSON here",
                             flag_values=FLAGS)


def cpu_features(path: str = "/proc/cpuinfo") -> dict:
  """{feature: present} for CPU_FEATURES from the first `flags` line of `path`."""
  try:
    with open(path) as f:
      line = next((l for l in f if l.startswith("flags")), "")
  except OSError:
    line = ""
  have = set(line.split(":", 1)[-1].split())
  return {k: k in have for k in CPU_FEATURES}


def form_fns(jnp, lax):
  """name -> f(x [B, H, W, C] float32, k [3, 3, C, O] float32) -> float32 [B, H, W, O]."""
  def conv(x, k, **kw):
    return lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),
                                    dimension_numbers=("NHWC", "HWIO", "NHWC"), **kw)

  def shifted(x):
    b, h, w, _ = x.shape
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return [xp[:, i:i + h, j:j + w, :] for i in range(3) for j in range(3)]

  def im2col_dot(x, k):
    b, h, w, c = x.shape
    p = jnp.concatenate(shifted(x.astype(jnp.bfloat16)), -1).reshape(b * h * w, 9 * c)
    y = jnp.dot(p, k.astype(jnp.bfloat16).reshape(9 * c, -1),
                preferred_element_type=jnp.float32)
    return y.reshape(b, h, w, -1)

  def taps_dot(x, k):
    b, h, w, c = x.shape
    kb = k.astype(jnp.bfloat16).reshape(9, c, -1)
    y = sum(jnp.dot(s.reshape(b * h * w, c), kb[t], preferred_element_type=jnp.float32)
            for t, s in enumerate(shifted(x.astype(jnp.bfloat16))))
    return y.reshape(b, h, w, -1)

  return {
      "conv_f32": conv,
      "conv_bf16": lambda x, k: conv(x.astype(jnp.bfloat16),
                                     k.astype(jnp.bfloat16)).astype(jnp.float32),
      "conv_bf16_f32acc": lambda x, k: conv(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16),
                                            preferred_element_type=jnp.float32),
      "im2col_dot": im2col_dot,
      "taps_dot": taps_dot,
  }


def measure(shapes: list, runs: int, matmul: int) -> dict:
  """Times every form on every shape (and the yardstick matmuls) in this process."""
  import common as bc
  import jax
  import jax.numpy as jnp
  from jax import lax

  import sbevnet_jax  # noqa: F401  (the project's XLA flags unless opted out)

  def timed(fn, *args):
    compiled = jax.jit(fn).lower(*args).compile()
    out = jax.block_until_ready(compiled(*args))
    return statistics.median(bc.time_calls(lambda: compiled(*args), warmup=0, runs=runs)), out

  rows = []
  fns = form_fns(jnp, lax)
  for name, b, h, w, c, o in shapes:
    kx, kk = jax.random.split(jax.random.key(0))
    x = jax.random.normal(kx, (b, h, w, c), jnp.float32)
    k = jax.random.normal(kk, (3, 3, c, o), jnp.float32) * (2.0 / (9 * c)) ** 0.5
    exact = jax.jit(lambda x, k: fns["conv_f32"](x, k, precision="highest"))(x, k)
    scale = float(jnp.abs(exact).max())
    gflop = 2.0 * b * h * w * c * o * 9 / 1e9
    for form in FORMS:
      t, out = timed(fns[form], x, k)
      rows.append({"shape": name, "bhwco": [b, h, w, c, o], "form": form, "median_s": t,
                   "gflop": gflop, "gflops_per_s": gflop / t,
                   "max_rel_err": float(jnp.abs(out - exact).max()) / scale})
      print(f"{name:50s} {form:17s} {t * 1e3:9.2f} ms {gflop / t:7.1f} GFLOP/s  "
            f"err {rows[-1]['max_rel_err']:.1e}", flush=True)
  mm = {}
  if matmul:
    a = jax.random.normal(jax.random.key(1), (matmul, matmul), jnp.float32)
    for label, fn in (("float32", lambda a: jnp.dot(a, a)),
                      ("bf16_f32acc", lambda a: jnp.dot(a.astype(jnp.bfloat16),
                                                       a.astype(jnp.bfloat16),
                                                       preferred_element_type=jnp.float32))):
      t, _ = timed(fn, a)
      mm[label] = {"median_s": t, "gflops_per_s": 2.0 * matmul ** 3 / t / 1e9}
      print(f"matmul {matmul}^3 {label:12s} {t * 1e3:9.2f} ms "
            f"{mm[label]['gflops_per_s']:7.1f} GFLOP/s", flush=True)
  return {"rows": rows, "matmul": mm, "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "jax": jax.__version__}


def child_env(flag_set: str) -> dict:
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "SBEVNET_NO_XLA_FLAGS")}
  env.update(FLAG_SETS[flag_set])
  return env


def run_set(flag_set: str, shapes: str, runs: int, matmul: int, tmp: str) -> dict:
  """One flag set in a fresh process; its result, or {"error": ...} with the end of its log."""
  out = os.path.join(tmp, f"{flag_set}.json")
  argv = [sys.executable, os.path.abspath(__file__), f"--child={out}", f"--shapes={shapes}",
          f"--runs={runs}", f"--matmul={matmul}"]
  proc = subprocess.run(argv, env=child_env(flag_set), cwd=ROOT, capture_output=True, text=True)
  sys.stdout.write(proc.stdout)
  if proc.returncode != 0 or not os.path.exists(out):
    return {"error": f"exit {proc.returncode}", "log_tail": (proc.stdout + proc.stderr)[-2000:]}
  with open(out) as f:
    return json.load(f)


def markdown(results: dict) -> str:
  """One table: a row per (shape, form), a column of GFLOP/s per flag set."""
  sets = [s for s in results if "rows" in results[s]]
  lines = ["| shape (B, H, W, C -> O) | form | " + " | ".join(f"{s} GFLOP/s" for s in sets)
           + " | max error / max |", "|" + "---|" * (3 + len(sets))]
  if not sets:
    return "\n".join(lines)
  for i, row in enumerate(results[sets[0]]["rows"]):
    rates = [f"{results[s]['rows'][i]['gflops_per_s']:.1f}" for s in sets]
    lines.append(f"| {row['shape']} {tuple(row['bhwco'])} | {row['form']} | " + " | ".join(rates)
                 + f" | {row['max_rel_err']:.1e} |")
  for label in results[sets[0]].get("matmul", {}):
    rates = [f"{results[s]['matmul'][label]['gflops_per_s']:.1f}" for s in sets]
    lines.append(f"| matmul | {label} | " + " | ".join(rates) + " | |")
  return "\n".join(lines)


def main(argv) -> int:
  if len(argv) > 1:
    print(f"bench/bf16_forms.py: unexpected arguments {argv[1:]}", file=sys.stderr)
    return 2
  shapes, runs, matmul = SHAPES[_SHAPES.value], _RUNS.value, _MATMUL.value
  if runs < 1:
    print(f"bench/bf16_forms.py: --runs={runs}: must be >= 1", file=sys.stderr)
    return 2
  if _CHILD.value:
    with open(_CHILD.value, "w") as f:
      json.dump(measure(shapes, runs, matmul), f)
    return 0
  bad = [s for s in _SETS.value if s not in FLAG_SETS and s != "inprocess"]
  if bad or not _SETS.value:
    print(f"bench/bf16_forms.py: --flag_sets: unknown {bad}; choose from "
          f"{list(FLAG_SETS) + ['inprocess']}", file=sys.stderr)
    return 2
  import tempfile
  results = {}
  with tempfile.TemporaryDirectory(prefix="bf16_forms_") as tmp:
    for s in _SETS.value:
      print(f"--- flag set {s}", flush=True)
      results[s] = (measure(shapes, runs, matmul) if s == "inprocess"
                    else run_set(s, _SHAPES.value, runs, matmul, tmp))
  table = markdown(results)
  print("\n" + table)
  rec = {"host": platform.node(), "cpu_features": cpu_features(), "cpu_count": os.cpu_count(),
         "runs": runs,
         "shapes": _SHAPES.value, "flag_sets": {s: FLAG_SETS.get(s, {}) for s in _SETS.value},
         "results": results, "table": table, "load_avg": list(os.getloadavg())}
  if _JSON.value:
    import common as bc
    bc.write_record(_JSON.value, rec, on_device=False)
    print(f"wrote {_JSON.value}")
  failed = [s for s, r in results.items() if "error" in r]
  for s in failed:
    print(f"--- flag set {s}: {results[s]['error']}\n{results[s]['log_tail']}", file=sys.stderr)
  return 1 if failed else 0


if __name__ == "__main__":
  from sbevnet_jax import cli
  cli.run(main, FLAGS, __doc__)
