"""Shared helpers for the benchmarks in bench/: timing, machine facts, XLA cost analysis, and
`write_record`, which every benchmark writes its JSON through.

Measurement plumbing, plus `random_batch` (a model batch of random values). Every record a
benchmark writes carries its provenance (`provenance`): the commit of the checkout (`git
rev-parse HEAD`, "unknown" outside a git checkout) and whether tracked files differed from it,
the CPU model (/proc/cpuinfo's model name) and the accelerator's device kind when the
measurement ran on one, and the UTC date. Importing this module imports `sbevnet_jax` first,
which sets the CPU XLA flags before jax is first imported.
"""
from __future__ import annotations

import importlib.metadata
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

import sbevnet_jax  # noqa: F401  (first: applies the CPU XLA flags before jax is imported)
from sbevnet_jax import fileio, host_malloc, models, sharding
from sbevnet_jax.provenance import accelerator, cpu_model, git_commit, provenance  # noqa: F401

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The keys `provenance` adds to every record.
PROVENANCE_KEYS = ("commit", "dirty", "cpu", "accelerator", "jax", "date")

# The authors' PyTorch network timed once on the project's 2-core AMD EPYC (torch 2.13, 2
# threads, CARLA config, float32), with JAX's float32 2048^3 matmul at 345 GFLOP/s on the same
# machine at the time. `ratio_to_reference` divides by that rate, so a slower or busier machine
# cancels; bench/vs_reference.py measures the reference itself instead.
REFERENCE_CPU = {
    "forward": {"batch": 1, "seconds": 1.44, "gflop": 441.6},
    "train": {"batch": 3, "seconds": 21.0},
    "matmul_gflops": 345.0,
}
# The CPU targets, as a fraction of the reference's matmul-normalised time.
TARGETS = {"forward": 0.95, "train": 1.0}


def with_provenance(record: dict, on_device: bool = True) -> dict:
  """`provenance()` first, then the record's own keys (a record cannot override them)."""
  out = provenance(on_device)
  out.update((k, v) for k, v in record.items() if k not in PROVENANCE_KEYS)
  return out


def write_record(path: str, record: dict, on_device: bool = True) -> dict:
  """Writes `with_provenance(record)` to `path` as JSON (atomically, folders made); returns
  what was written."""
  out = with_provenance(record, on_device)
  fileio.atomic_write_json(path, out, indent=1)
  return out


def versions() -> dict:
  out = {"python": platform.python_version()}
  for pkg in ("jax", "jaxlib", "flax", "optax", "grain", "numpy"):
    try:
      out[pkg] = importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
      out[pkg] = None
  return out


def device_info() -> dict:
  """The device the default backend runs on, plus the facts that move timings."""
  d = jax.devices()[0]
  kind = getattr(d, "device_kind", d.platform)
  info = {"device": f"{d.platform}:{kind}", "platform": d.platform, "device_kind": kind,
          "n_devices": jax.device_count(), "cpu_count": os.cpu_count(),
          "xla_flags": os.environ.get("XLA_FLAGS", ""),
          "malloc": host_malloc.allocator(),
          "machine": platform.machine()}
  return info | versions()


def load_avg() -> list[float]:
  return [round(v, 2) for v in os.getloadavg()]


def peak_rss_gb() -> float:
  """Peak resident set size of this process so far (Linux reports KiB, macOS bytes)."""
  r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
  return round(r / (1024 ** 3 if sys.platform == "darwin" else 1024 ** 2), 3)


def device_peak_gb() -> float | None:
  """Peak bytes in use on the first device (accelerators; None where not reported)."""
  try:
    stats = jax.devices()[0].memory_stats() or {}
  except Exception:  # noqa: BLE001  (CPU backends may not implement it)
    return None
  peak = stats.get("peak_bytes_in_use")
  return None if peak is None else round(peak / 1024 ** 3, 3)


def block(tree: Any) -> Any:
  return jax.block_until_ready(tree)


def time_calls(fn: Callable[[], Any], *, warmup: int, runs: int, desc: str | None = None,
               cpu_out: list | None = None, kernel_out: list | None = None,
               between: Callable[[], Any] | None = None) -> list[float]:
  """Wall seconds of `runs` calls of `fn` (each blocked until its results are ready), after
  `warmup` untimed calls. The CPU seconds of this process (all threads) for each timed call
  are appended to `cpu_out` when given, and (kernel CPU seconds, minor page faults) to
  `kernel_out` (what the host allocator costs: sbevnet_jax/host_malloc.py); `between()` runs
  (untimed) after each timed call."""
  total = warmup + runs
  times = []
  for i in tqdm.tqdm(range(total), desc=desc, leave=False, disable=desc is None or total < 3):
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0, c0 = time.perf_counter(), time.process_time()
    block(fn())
    if i >= warmup:
      times.append(time.perf_counter() - t0)
      if cpu_out is not None:
        cpu_out.append(time.process_time() - c0)
      if kernel_out is not None:
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        kernel_out.append((r1.ru_stime - r0.ru_stime, r1.ru_minflt - r0.ru_minflt))
      if between is not None:
        between()
  return times


def summarize(times: Sequence[float], cpu: Sequence[float] = (),
              kernel: Sequence[tuple] = ()) -> dict:
  out = {"median_s": round(statistics.median(times), 5), "min_s": round(min(times), 5),
         "max_s": round(max(times), 5), "runs": len(times),
         "times_s": [round(t, 5) for t in times]}
  if cpu:
    out["cpu_median_s"] = round(statistics.median(cpu), 5)
  if kernel:
    out["kernel_cpu_median_s"] = round(statistics.median(k[0] for k in kernel), 3)
    out["page_faults_median"] = int(statistics.median(k[1] for k in kernel))
  return out


def compile_timed(jitted, *args) -> tuple[Any, float]:
  """(compiled executable, seconds for lowering + compiling), as train.py compiles
  (`sharding.aot_compile`, which also returns the compiler's freed heap to the OS)."""
  t0 = time.perf_counter()
  compiled = sharding.aot_compile(jitted, *args)
  return compiled, time.perf_counter() - t0


def cost_gflop(compiled) -> float | None:
  """FLOPs of one call from XLA's cost analysis, in GFLOP (None if the backend gives none)."""
  try:
    ca = compiled.cost_analysis()
  except Exception:  # noqa: BLE001
    return None
  if isinstance(ca, (list, tuple)):
    ca = ca[0] if ca else {}
  flops = (ca or {}).get("flops")
  return None if flops is None or flops < 0 else round(float(flops) / 1e9, 3)


def memory_analysis_gb(compiled) -> dict:
  """XLA's static buffer sizes for the executable (arguments, outputs, temporaries)."""
  try:
    m = compiled.memory_analysis()
  except Exception:  # noqa: BLE001
    return {}
  if m is None:
    return {}
  out = {}
  for key in ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
              "generated_code_size_in_bytes"):
    v = getattr(m, key, None)
    if v is not None:
      out[key.replace("_size_in_bytes", "_gb")] = round(v / 1024 ** 3, 3)
  return out


def matmul_gflops(n: int = 2048, *, runs: int = 10, dtype=jnp.float32) -> dict:
  """The rate of an n x n x n float32 matmul on the default device (the machine's yardstick)."""
  k1, k2 = jax.random.split(jax.random.key(0))
  a = jax.random.normal(k1, (n, n), dtype)
  b = jax.random.normal(k2, (n, n), dtype)
  f = jax.jit(jnp.dot)
  cpu = []
  times = time_calls(lambda: f(a, b), warmup=2, runs=runs, cpu_out=cpu)
  med, cmed = statistics.median(times), statistics.median(cpu)
  return {"n": n, "dtype": jnp.dtype(dtype).name, "median_s": round(med, 5),
          "gflops": round(2 * n ** 3 / med / 1e9, 1),
          "cpu_median_s": round(cmed, 5), "gflop_per_cpu_s": round(2 * n ** 3 / cmed / 1e9, 1)}


class PairedMatmul:
  """Times a few float32 2048^3 matmuls right after each timed call (`between=`), so each
  call has its own yardstick taken under the same load; `rates` are GFLOP/s per call. One
  untimed matmul first: the first one after a large call runs cold (caches, idle threads)."""

  def __init__(self, n: int = 2048, reps: int = 3):
    k1, k2 = jax.random.split(jax.random.key(1))
    self.a, self.b = jax.random.normal(k1, (n, n)), jax.random.normal(k2, (n, n))
    self.f, self.n, self.reps, self.rates = jax.jit(jnp.dot), n, reps, []
    block(self.f(self.a, self.b))

  def __call__(self) -> None:
    t = time_calls(lambda: self.f(self.a, self.b), warmup=1, runs=self.reps)
    self.rates.append(2 * self.n ** 3 / statistics.median(t) / 1e9)


def paired_ratio(what: str, times: Sequence[float], rates: Sequence[float], batch: int) -> dict:
  """Median over calls of (call seconds x the matmul rate right after it) / reference work."""
  ref = REFERENCE_CPU.get(what)
  if ref is None or batch != ref["batch"] or not rates:
    return {}
  theirs = ref["seconds"] * REFERENCE_CPU["matmul_gflops"]
  ratios = [t * g / theirs for t, g in zip(times, rates)]
  return {"paired_matmul_gflops": [round(g, 1) for g in rates],
          "ratio_paired": round(statistics.median(ratios), 3),
          "ratios_paired": [round(r, 3) for r in ratios]}


def ratio_to_reference(what: str, seconds: float, batch: int, matmul: dict | None,
                       cpu_seconds: float | None = None) -> dict:
  """Our time against the reference's, both in units of the float32 matmul of their runs.

  `ratio_to_reference` = (our seconds x our matmul GFLOP/s) / (reference seconds x its matmul
  GFLOP/s); below 1 is faster. Only defined for the CPU at the reference's batch size.
  `ratio_cpu_time` does the same with CPU seconds (process time, all threads) of both our
  call and the matmul: on a machine shared with other jobs it is the steadier of the two,
  and it equals the wall ratio when both use the two cores fully.
  """
  ref = REFERENCE_CPU.get(what)
  if ref is None or matmul is None or batch != ref["batch"]:
    return {}
  ours = seconds * matmul["gflops"]
  theirs = ref["seconds"] * REFERENCE_CPU["matmul_gflops"]
  ratio = ours / theirs
  out = {"reference_s": ref["seconds"], "reference_matmul_gflops": REFERENCE_CPU["matmul_gflops"],
         "ratio_to_reference": round(ratio, 3), "target_ratio": TARGETS[what],
         "reference_s_at_this_matmul": round(theirs / matmul["gflops"], 3),
         "meets_target": bool(ratio <= TARGETS[what])}
  if cpu_seconds and matmul.get("gflop_per_cpu_s"):
    out["ratio_cpu_time"] = round(cpu_seconds * matmul["gflop_per_cpu_s"] / theirs, 3)
  return out


def random_batch(spec, batch_size: int, seed: int = 0) -> dict:
  """A model batch with random images/IPM and labels (the camera fields of `dummy_batch`)."""
  out = models.dummy_batch(spec, batch_size)
  rng = np.random.default_rng(seed)
  for key in ("left", "right", "ipm_rgb"):
    out[key] = rng.standard_normal(out[key].shape).astype(np.float32)
  out["label"] = rng.integers(0, spec.n_classes, out["label"].shape).astype(np.int32)
  out["mask"] = rng.random(out["mask"].shape) < 0.7
  if spec.disparity_head or spec.is_pseudo_lidar:   # trained on disparity
    b, h, w = out["left"].shape[:3]
    out["disparity"] = (rng.random((b, h, w)) * spec.max_disp).astype(np.float32)
  if spec.variant == "pseudo_lidar_seg":                                # and front-view labels
    out["seg"] = rng.integers(0, spec.n_classes, out["left"].shape[:3]).astype(np.int32)
  return out
