"""Where and when something was computed: the checkout's commit, the CPU, the accelerator, the
jax version and the UTC date. The benchmarks' records and the study runner's seed records
carry it."""
from __future__ import annotations

import datetime
import os
import platform
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# What the tools write into a checkout (results and the results page): a difference there is
# output, not code, and does not make a record's tree dirty.
OUTPUTS = ("results", "docs/results.md")


def git_commit(root: str = ROOT) -> tuple[str, bool | None]:
  """(HEAD's commit, whether tracked files other than the `OUTPUTS` differ from it) of the git
  checkout whose top level is `root`; ("unknown", None) when `root` is not one (an unpacked
  archive, no git)."""
  def git(*args):
    return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True,
                          timeout=60)
  try:
    top = git("rev-parse", "--show-toplevel", "HEAD")
    lines = top.stdout.splitlines()
    if top.returncode != 0 or len(lines) != 2 or (
        os.path.realpath(lines[0]) != os.path.realpath(root)):
      return "unknown", None
    status = git("status", "--porcelain", "--untracked-files=no", "--", ".",
                 *(f":(exclude){p}" for p in OUTPUTS))
  except (OSError, subprocess.SubprocessError):
    return "unknown", None
  return lines[1], (bool(status.stdout.strip()) if status.returncode == 0 else None)


def cpu_model(path: str = "/proc/cpuinfo") -> str:
  """The CPU's model name (the first `model name` line of `path`; else what `platform` says),
  the number of CPUs and its widest vector units (`vector_units`), e.g. "AMD EPYC, 2 CPUs,
  AVX-512 + BF16". Cloud CPUs often hide their model ("AMD EPYC"), and training is not bitwise
  the same across vector units, so the record names them."""
  name, flags = "", ""
  try:
    with open(path) as f:
      for line in f:
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not name:
          name = value.strip()
        elif key in ("flags", "Features") and not flags:
          flags = value
  except OSError:
    pass
  name = name or platform.processor() or platform.machine() or "unknown"
  units = vector_units(flags.split())
  return f"{name}, {os.cpu_count()} CPUs" + (f", {units}" if units else "")


def vector_units(flags) -> str:
  """The x86 vector extensions among /proc/cpuinfo's `flags` that change what XLA's CPU code
  does: "AVX2", "AVX-512", with "+ BF16" (avx512_bf16) and "+ AMX" (amx_tile); "" for none
  of them (another architecture, or no flags line)."""
  flags = set(flags)
  parts = ["AVX-512"] if "avx512f" in flags else ["AVX2"] if "avx2" in flags else []
  parts += [tag for flag, tag in (("avx512_bf16", "BF16"), ("amx_tile", "AMX")) if flag in flags]
  return " + ".join(parts)


VECTOR_UNITS = ("AVX2", "AVX-512", "BF16", "AMX")   # the parts `vector_units` joins


def recorded_units(cpu: str) -> str:
  """The vector units a recorded `cpu_model()` string names ("AVX-512 + BF16"), "" when it
  names none (a record made before they were named, or a CPU without them)."""
  last = cpu.rsplit(", ", 1)[-1] if cpu.count(", ") >= 2 else ""
  return last if last and all(u in VECTOR_UNITS for u in last.split(" + ")) else ""


NOT_RECORDED = "provenance not recorded"


def family(record: dict | None) -> str:
  """The machine family a record's provenance names, the unit of bitwise reproducibility: its
  accelerator, else its CPU's vector units ("AVX2", "AVX-512 + BF16"); "CPU with unnamed
  vector units" when its cpu string names none; `NOT_RECORDED` without provenance."""
  if not record:
    return NOT_RECORDED
  if record.get("accelerator"):
    return str(record["accelerator"])
  return recorded_units(str(record.get("cpu", ""))) or "CPU with unnamed vector units"


def accelerator() -> str | None:
  """The device kind of jax's default device when it is an accelerator (None on the CPU)."""
  import jax  # here: the commit and the CPU need no jax backend
  d = jax.devices()[0]
  return None if d.platform == "cpu" else str(getattr(d, "device_kind", d.platform))


def jax_version() -> str:
  """jax's and jaxlib's versions, e.g. "0.10.2" (or "jax 0.10.2, jaxlib 0.10.1" when they
  differ), read from the installed packages without starting jax."""
  from importlib import metadata
  def version(name):
    try:
      return metadata.version(name)
    except metadata.PackageNotFoundError:
      return "unknown"
  jax, jaxlib = version("jax"), version("jaxlib")
  return jax if jax == jaxlib else f"jax {jax}, jaxlib {jaxlib}"


def provenance(on_device: bool = True, code: tuple[str, bool | None] | None = None) -> dict:
  """{commit, dirty, cpu, accelerator, jax, date}: what a record needs to say where and when it
  was measured (training is bitwise deterministic on one CPU and jax version, not across
  them). `on_device`: the measurement ran on jax's default device (a tool that only runs CPU
  work, or other processes, passes False, so jax's backend is not started for this).
  `code`: the (commit, dirty) of `git_commit()` read when the job started, for a long job
  (the checkout may move on while it runs; the record names the code the job ran)."""
  commit, dirty = git_commit() if code is None else code
  return {"commit": commit, "dirty": dirty, "cpu": cpu_model(),
          "accelerator": accelerator() if on_device else None, "jax": jax_version(),
          "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")}
