"""A/B of the train step (or forward) against the same model with earlier forms patched back in.

usage:
  python bench/ab_step.py --patch=reduce_sums,gather_upsample [--what=train] [--pairs 4]
  python bench/ab_step.py --patch=gather_upsample --what=forward --pairs 10

Both models are compiled in one process, then called as interleaved pairs (the order
alternating from pair to pair); the figure is the median over pairs of (current / patched)
time, so drift of the machine slower than one pair cancels (the host's speed moves by tens of
percent from minute to minute, docs/benchmarks.md). Patches (comma-separated, combinable):

  reduce_sums       BatchNorm's channel sums as `jnp.sum` over the leading axes (before 4b8aecc)
                    instead of `layers.channel_sums`' blocked matrix-vector products
  gather_upsample   the stereo BEV's x4 upsample as gathers (`resize_bilinear(form="lerp")`,
                    before 4b8aecc) instead of one-hot products
  stored_bn         a convolution of a deferred BatchNorm(+ReLU) output convolves the
                    normalised map and stores it for its backward pass (before `PendingBN`)
                    instead of recomputing it there from the BN's input

Each patch replaces a function at trace time, so the patched model is the earlier code's
arithmetic (same values up to float32 summation order). Results: docs/benchmarks.md, "The
train step, stage by stage".
"""
from __future__ import annotations

import contextlib
import json
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import sbevnet_jax  # noqa: E402,F401  (applies the CPU XLA flags before jax is imported)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from absl import flags  # noqa: E402

import common as bc  # noqa: E402  (bench/common.py)
import speed  # noqa: E402  (bench/speed.py: the compiled forward / train step)
from sbevnet_jax import cli, sampling  # noqa: E402
from sbevnet_jax.models import layers  # noqa: E402

FLAGS = flags.FlagValues()
_CONFIG = cli.DEFINE_config("config", os.path.join(ROOT, "configs", "carla.py"),
                            "config (configs/x.py[:arg] or a run directory)", flag_values=FLAGS)
_PATCH = flags.DEFINE_list("patch", ["reduce_sums", "gather_upsample"],
                           "earlier forms to patch into the B model", flag_values=FLAGS)
_WHAT = flags.DEFINE_enum("what", "train", ["train", "forward"], "what to time",
                          flag_values=FLAGS)
_BATCH = flags.DEFINE_integer("batch", None, "batch size (default: 3 train, 1 forward)",
                              flag_values=FLAGS)
_PAIRS = flags.DEFINE_integer("pairs", 4, "interleaved pairs of calls", flag_values=FLAGS)
_JSON = flags.DEFINE_string("json", None, "write the record here", flag_values=FLAGS)


def _sum_leading(a):
  return jnp.sum(a, tuple(range(a.ndim - 1)))


def _stored_bn(orig):
  def conv(fn, relu, x, mean, inv, scale, bias, kernel):
    return fn(layers._pending_value(relu, x, mean, inv, scale, bias), kernel)
  return conv


def _gather_resize(orig):
  def resize(x, out_h, out_w, *, align_corners, form="lerp"):
    del form
    return orig(x, out_h, out_w, align_corners=align_corners, form="lerp")
  return resize


PATCHES = {
    "reduce_sums": (layers, "channel_sums", lambda orig: _sum_leading),
    "gather_upsample": (sampling, "resize_bilinear", _gather_resize),
    "stored_bn": (layers, "_pending_conv", _stored_bn),
}


@contextlib.contextmanager
def patched(names):
  """The named earlier forms in place while the body traces (and compiles) a model."""
  unknown = [n for n in names if n not in PATCHES]
  if unknown:
    raise ValueError(f"--patch: unknown {unknown}; known: {sorted(PATCHES)}")
  saved = []
  try:
    for n in names:
      mod, attr, make = PATCHES[n]
      saved.append((mod, attr, getattr(mod, attr)))
      setattr(mod, attr, make(getattr(mod, attr)))
    yield
  finally:
    for mod, attr, orig in reversed(saved):
      setattr(mod, attr, orig)


def build(config, what: str, batch: int):
  if what == "train":
    step, compiled, _ = speed.compile_train(config, batch)
  else:
    step, compiled, _ = speed.compile_forward(config, batch)
  jax.block_until_ready(step())
  return step, compiled


def interleave(calls: dict, pairs: int) -> dict:
  """{name: [seconds per call]} over `pairs` rounds, the order alternating each round."""
  names = list(calls)
  times = {n: [] for n in names}
  for i in range(pairs):
    for n in (names if i % 2 == 0 else names[::-1]):
      t0 = time.perf_counter()
      jax.block_until_ready(calls[n]())
      times[n].append(time.perf_counter() - t0)
    print(f"pair {i + 1}/{pairs}: " + ", ".join(f"{n} {times[n][-1]:.2f} s" for n in names),
          flush=True)
  return times


def main(argv) -> int:
  if len(argv) > 1:
    print(f"unexpected arguments {argv[1:]} (see --help)", file=sys.stderr)
    return 2
  config, what = _CONFIG.value, _WHAT.value
  batch = _BATCH.value or (3 if what == "train" else 1)
  calls, hlo, gflop, temp = {}, {}, {}, {}
  for name, patches in (("current", []), ("patched", _PATCH.value)):
    with patched(patches):
      calls[name], compiled = build(config, what, batch)
    text = compiled.as_text()
    hlo[name] = {op: text.count(f" {op}(") for op in ("gather", "reduce-window", "dot")}
    gflop[name] = bc.cost_gflop(compiled)
    temp[name] = compiled.memory_analysis().temp_size_in_bytes
  if (hlo["current"] == hlo["patched"] and gflop["current"] == gflop["patched"]
      and temp["current"] == temp["patched"]):
    raise RuntimeError(f"the patches {_PATCH.value} changed nothing in the compiled program")
  times = interleave(calls, _PAIRS.value)
  ratios = [a / b for a, b in zip(times["current"], times["patched"])]
  rec = {"what": what, "batch": batch, "patch": _PATCH.value, "times_s": times,
         "median_s": {n: statistics.median(t) for n, t in times.items()},
         "current_over_patched_per_pair": ratios,
         "current_over_patched_median": statistics.median(ratios), "hlo_ops": hlo, "gflop": gflop,
         "xla_temp_bytes": temp,
         "load_avg": bc.load_avg()} | bc.device_info()
  print(f"{what} b{batch}: current {rec['median_s']['current']:.3f} s, patched "
        f"({','.join(_PATCH.value)}) {rec['median_s']['patched']:.3f} s; current / patched, "
        f"median of {len(ratios)} pairs: {rec['current_over_patched_median']:.3f} "
        f"({', '.join(f'{r:.3f}' for r in ratios)}); XLA temporaries "
        f"{temp['current'] / 1e9:.2f} against {temp['patched'] / 1e9:.2f} GB")
  if _JSON.value:
    os.makedirs(os.path.dirname(os.path.abspath(_JSON.value)), exist_ok=True)
    with open(_JSON.value, "w") as f:
      json.dump(rec, f, indent=1)
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
