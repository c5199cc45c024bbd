"""XLA flags that make this network faster on the CPU, applied before jax is imported.

`--xla_cpu_experimental_ynn_fusion_type=individual_dot` keeps XLA's YNNPACK path for matrix
products only; convolutions then take XLA's Eigen path, which is 15-40% faster for this
network (docs/benchmarks.md). The flag is experimental, and an unknown flag aborts the
process, so it is only added for jaxlib versions where it was verified, only when jax has not
been imported yet, and never when SBEVNET_NO_XLA_FLAGS=1 is set.
"""
from __future__ import annotations

import importlib.metadata
import os
import sys

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=individual_dot",)
VERIFIED_JAXLIB = ("0.10.",)


def apply() -> bool:
  """Adds CPU_FLAGS to XLA_FLAGS when safe. Returns True when they are in effect."""
  if os.environ.get("SBEVNET_NO_XLA_FLAGS") == "1":
    return False
  flags = os.environ.get("XLA_FLAGS", "")
  if all(f in flags for f in CPU_FLAGS):
    return True
  if "jax" in sys.modules:
    return False
  try:
    version = importlib.metadata.version("jaxlib")
  except importlib.metadata.PackageNotFoundError:
    return False
  if not version.startswith(VERIFIED_JAXLIB):
    return False
  os.environ["XLA_FLAGS"] = " ".join([flags] + [f for f in CPU_FLAGS if f not in flags]).strip()
  return True
