"""Helpers shared by the tests: the repository root, the environment of a test subprocess,
running a tool's main in-process, a free port, and breaking files on purpose."""
import os
import socket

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


def run_tool(module, *args, guard: bool = True):
  """A tool's `main` in-process with its own flags parsed (reset after). `guard`: as `cli.run`,
  a refused input is exit status 2; without, its exception propagates."""
  from sbevnet_jax import cli
  rest = cli.parse_flags(module.FLAGS, [module.__name__, *args], module.__doc__)
  try:
    return (cli.guard(module.main) if guard else module.main)(rest)
  finally:
    module.FLAGS.unparse_flags()


def free_port() -> int:
  """A TCP port on 127.0.0.1 that nothing listens on now."""
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]
