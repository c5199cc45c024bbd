"""Helpers shared by the tests: the repository root, the environment of a test subprocess,
and breaking files on purpose."""
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Variables of the calling shell that would change what a child process computes or where it
# connects (device count, multi-host start-up, injected faults).
_CHILD_DROP = ("XLA_FLAGS", "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
               "SBEVNET_FAULT")


def child_env(**extra: str) -> dict:
  """os.environ for a CPU-only child process that imports this checkout: without the variables
  in `_CHILD_DROP`, with JAX_PLATFORMS=cpu, PYTHONPATH=ROOT and `extra`."""
  env = {k: v for k, v in os.environ.items() if k not in _CHILD_DROP}
  env.update(JAX_PLATFORMS="cpu", PYTHONPATH=ROOT, **extra)
  return env


def truncate_files(folder: str) -> None:
  """Cuts every file below `folder` to half its size (a write interrupted mid-way)."""
  for dirpath, _, names in os.walk(folder):
    for n in names:
      p = os.path.join(dirpath, n)
      with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) // 2)
