"""The whole forward / train step with the prototypes of bench/experiments/ patched in, A/B.

  python bench/experiments/patched_step.py --what forward --batch 1 [--rounds 2 --runs 3]
  python bench/experiments/patched_step.py --what train --batch 1 --rounds 1 --runs 2

Alternates the stock model with the patched one (`--patch old_pad`: `conv3d_taps.py`'s
pre-e53698d `Conv3x3x3`; `--patch volume_input`: the refinement that builds the cost volume
and convolves it, from `costvol_split.py`; `--patch dense_tail`: inference computes the whole
stereo-BEV map instead of the pixels the stereo table reads; several joined by commas, e.g.
`--patch volume_input,dense_tail` = the model as of 404c93f), each timed with bench/speed.py's
own `bench_forward` / `bench_train` (so the same compiled functions the harness times), and reports the minimum median over rounds (the
machine is shared) plus the CPU-time figures. With `--parity DIR` it also runs the parity
fixture through the patched model and prints top_seg's max |diff|.
"""
from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench"), HERE]

import sbevnet_jax  # noqa: E402,F401

import jax  # noqa: E402

import common as bc  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import conv3d_taps  # noqa: E402
import costvol_split  # noqa: E402
import speed  # noqa: E402
from configs import carla  # noqa: E402
from sbevnet_jax.models import layers  # noqa: E402
from sbevnet_jax.models import sbevnet as sbevnet_module  # noqa: E402

# (module, attribute, replacement). The model's Conv3x3x3 is the tap sum since e53698d and its
# refinement reads the feature maps directly since 71f1cd0; these patch the previous forms back.
PATCHES = {"tap_sum": (layers, "Conv3x3x3", conv3d_taps.TapSumConv3x3x3),
           "old_pad": (layers, "Conv3x3x3", conv3d_taps.PadThenSliceConv3x3x3),
           "volume_input": (sbevnet_module, "CostVolumeRefine", costvol_split.VolumeInputRefine),
           # no TailPlan: inference computes the whole stereo-BEV map (as before 'sparse tail')
           "dense_tail": (sbevnet_module, "_tail_plan", lambda *args: None)}


@contextlib.contextmanager
def patched(patch: str, on: bool = True):
  """Applies one patch, or several joined by commas (e.g. `volume_input,dense_tail`)."""
  saved = []
  for one in patch.split(","):
    module, name, cls = PATCHES[one]
    saved.append((module, name, getattr(module, name)))
    if on:
      setattr(module, name, cls)
  try:
    yield
  finally:
    for module, name, stock in reversed(saved):
      setattr(module, name, stock)


def run(what: str, batch: int, runs: int, on: bool, patch: str) -> dict:
  with patched(patch, on):
    fn = speed.bench_forward if what == "forward" else speed.bench_train
    return fn(carla.get_config(), batch, warmup=1, runs=runs)


def compiled_forward(batch: int, on: bool, patch: str):
  """The compiled inference function of the stock or patched model, ready to call."""
  with patched(patch, on):                  # tracing happens here, under the patch
    return speed.compile_forward(carla.get_config(), batch)[0]


def interleaved(batch: int, pairs: int, patch: str) -> dict:
  """Alternates single calls (stock, patched, patched, stock, ...) and returns the per-pair
  time ratios patched / stock. The host's speed drifts over tens of seconds, so comparing
  neighbouring calls cancels it where comparing rounds of several calls does not."""
  fns = {"stock": compiled_forward(batch, False, patch), "patched": compiled_forward(batch, True, patch)}
  for f in fns.values():
    bc.block(f())                           # warm-up
  times = {"stock": [], "patched": []}
  for i in range(pairs):
    order = ("stock", "patched") if i % 2 == 0 else ("patched", "stock")
    for name in order:
      t0 = time.perf_counter()
      bc.block(fns[name]())
      times[name].append(time.perf_counter() - t0)
  ratios = sorted(p / s for p, s in zip(times["patched"], times["stock"]))
  q = lambda f: ratios[min(len(ratios) - 1, int(f * len(ratios)))]
  return {"pairs": pairs, "times_stock": [round(t, 4) for t in times["stock"]],
          "times_patched": [round(t, 4) for t in times["patched"]],
          "ratio_median": round(statistics.median(ratios), 4),
          "ratio_q25": round(q(0.25), 4), "ratio_q75": round(q(0.75), 4)}


def parity_with_patch(fixture: str, patch: str) -> float:
  from sbevnet_jax import parity
  with patched(patch), jax.default_matmul_precision("highest"):
    results, _, _ = parity.run(fixture, verbose=False)
  return results["top_seg"][0]


def main():
  p = argparse.ArgumentParser()
  p.add_argument("--what", choices=("forward", "train"), default="forward")
  p.add_argument("--batch", type=int, default=1)
  p.add_argument("--rounds", type=int, default=2)
  p.add_argument("--runs", type=int, default=3)
  p.add_argument("--patch", default="tap_sum",
                 help=f"one of {tuple(PATCHES)}, or several joined by commas")
  p.add_argument("--parity", default="")
  p.add_argument("--json", default="", help="write both records and the ratio here")
  p.add_argument("--interleave", type=int, default=0,
                 help="forward only: N pairs of single calls alternating stock and patched, "
                 "per-pair ratios (instead of rounds)")
  a = p.parse_args()
  unknown = [x for x in a.patch.split(",") if x not in PATCHES]
  if unknown:
    p.error(f"unknown --patch {unknown}; known: {tuple(PATCHES)}")
  mm = bc.matmul_gflops()
  if a.interleave:
    if a.what != "forward":
      p.error("--interleave times the forward only")
    out = {"what": a.what, "batch": a.batch, "patch": a.patch,
           **interleaved(a.batch, a.interleave, a.patch), "matmul_f32_2048": mm,
           "load_avg": bc.load_avg()} | bc.device_info()
    print(f"forward batch {a.batch}, {a.interleave} interleaved pairs: {a.patch} / stock = "
          f"{out['ratio_median']:.3f} (quartiles {out['ratio_q25']:.3f}-{out['ratio_q75']:.3f}); "
          f"stock median {statistics.median(out['times_stock']):.3f} s, patched "
          f"{statistics.median(out['times_patched']):.3f} s")
    if a.json:
      with open(a.json, "w") as fh:
        json.dump(out, fh, indent=1, default=str)
    return
  best = {}
  for r in range(a.rounds):
    for label, on in (("stock", False), (a.patch, True)):
      rec = run(a.what, a.batch, a.runs, on, a.patch)
      old = best.get(label)
      if old is None or rec["median_s"] < old["median_s"]:
        best[label] = rec
      print(f"round {r} {label}: median {rec['median_s']:.3f} s, cpu {rec['cpu_median_s']:.3f} "
            f"s, compile {rec['compile_s']:.1f} s (load {bc.load_avg()[0]})", flush=True)
  s, f = best["stock"], best[a.patch]
  print(f"{a.what} batch {a.batch}: stock {s['median_s']:.3f} s -> {a.patch} {f['median_s']:.3f} s "
        f"({f['median_s'] / s['median_s']:.3f}x wall, "
        f"{f['cpu_median_s'] / s['cpu_median_s']:.3f}x CPU time); matmul {mm['gflops']} GFLOP/s")
  out = {"what": a.what, "batch": a.batch, "patch": a.patch, "rounds": a.rounds, "runs": a.runs,
         "stock": s, "patched": f, "ratio_wall": round(f["median_s"] / s["median_s"], 4),
         "ratio_cpu": round(f["cpu_median_s"] / s["cpu_median_s"], 4),
         "matmul_f32_2048": mm, "load_avg": bc.load_avg()} | bc.device_info()
  if a.parity:
    out["parity_top_seg_patched"] = parity_with_patch(a.parity, a.patch)
    print(f"parity top_seg max |diff| with {a.patch}: {out['parity_top_seg_patched']:.3e}")
  if a.json:
    with open(a.json, "w") as fh:
      json.dump(out, fh, indent=1, default=str)


if __name__ == "__main__":
  main()
