"""The C heap allocator of an entry point's process: tcmalloc when the system has it.

XLA's CPU runtime allocates the buffers of a compiled step afresh on every call and frees them
at its end. glibc's malloc serves blocks above 32 MB (most of a training step's buffers) with
`mmap` and hands them back with `munmap`, so every step page-faults its memory in again: on the
CARLA train step at batch 3, ~970,000 page faults (3.7 GB) and ~5 s of kernel CPU time per
step. tcmalloc keeps freed pages for reuse: ~4,000 faults per step, the same peak RSS
(docs/benchmarks.md, "The host allocator"). glibc's own knobs do not get there: with mmap off
(`M_MMAP_MAX=0`) its per-thread arenas still map large blocks; with one arena as well the faults
go but fragmentation takes peak RSS from 5.9 to 9.7 GB.

The allocator is fixed when a process starts (`LD_PRELOAD`), so the user-facing entry points
(train.py, evaluate.py, predict.py, reproduce.py) call `reexec_with_tcmalloc()` before they
import jax, and `cli.run` calls it for every other tool (which then pays its imports twice,
~3 s): when the library is installed (Debian/Ubuntu:
`apt install libtcmalloc-minimal4`) and not loaded yet, the process re-executes itself once with
it preloaded; its child processes inherit it. `SBEVNET_MALLOC=system` opts out. Without the
library nothing changes. Library code that imports sbevnet_jax is never re-executed.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

OPT_OUT = "SBEVNET_MALLOC"          # =system: keep the C library's malloc
REEXEC_MARK = "SBEVNET_MALLOC_REEXEC"
_NAMES = ("libtcmalloc_minimal.so.4", "libtcmalloc.so.4")


def _lib_dirs() -> list[str]:
  multiarch = getattr(sys.implementation, "_multiarch", "")
  dirs = [os.path.join(sys.prefix, "lib"), "/usr/local/lib"]
  if multiarch:
    dirs += [f"/usr/lib/{multiarch}", f"/lib/{multiarch}"]
  return dirs + ["/usr/lib64", "/usr/lib"]


def find_tcmalloc() -> str | None:
  """Path (or, found only by the loader's cache, soname) of an installed tcmalloc, else None."""
  for d in _lib_dirs():
    for name in _NAMES:
      path = os.path.join(d, name)
      if os.path.isfile(path):
        return path
  for short in ("tcmalloc_minimal", "tcmalloc"):
    found = ctypes.util.find_library(short)
    if found:
      return found
  return None


def allocator(maps: str = "/proc/self/maps") -> str:
  """'tcmalloc' when it is mapped into this process, else 'system' (Linux: /proc/self/maps)."""
  try:
    with open(maps) as f:
      return "tcmalloc" if "tcmalloc" in f.read() else "system"
  except OSError:
    return "system"


def _without_tcmalloc(preload: str) -> list[str]:
  return [p for p in preload.replace(":", " ").split() if "tcmalloc" not in p]


def preload_env(env: dict, lib: str | None = None) -> dict | None:
  """`env` with tcmalloc first in LD_PRELOAD (other entries kept), or None when it is not
  installed, the user opted out, or this is not Linux."""
  if not sys.platform.startswith("linux") or env.get(OPT_OUT) == "system":
    return None
  lib = lib or find_tcmalloc()
  if lib is None:
    return None
  out = dict(env)
  out["LD_PRELOAD"] = " ".join([lib] + _without_tcmalloc(env.get("LD_PRELOAD", "")))
  return out


def system_env(env: dict) -> dict:
  """`env` with tcmalloc taken out of LD_PRELOAD (for a child that must use the system malloc)."""
  out = dict(env)
  rest = _without_tcmalloc(env.get("LD_PRELOAD", ""))
  if rest:
    out["LD_PRELOAD"] = " ".join(rest)
  else:
    out.pop("LD_PRELOAD", None)
  return out


def release_freed_heap() -> bool:
  """Hands the C heap's freed pages back to the OS: tcmalloc's `ReleaseFreeMemory` when it is
  loaded, else glibc's `malloc_trim`. False when neither is there.

  XLA's compiler frees what it used, but the heap keeps the pages: after compiling the CARLA
  train step the process holds ~0.9 GB it no longer uses, which would stay under the step's
  own buffers in its peak RSS (docs/benchmarks.md, "The train step's non-convolution time";
  `sharding.aot_compile` calls this after every compile).
  """
  try:
    if allocator() == "tcmalloc":
      ctypes.CDLL(None).MallocExtension_ReleaseFreeMemory()
      return True
    return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
  except (OSError, AttributeError):
    return False


def reexec_with_tcmalloc() -> None:
  """Replaces this process by itself with tcmalloc preloaded, when that applies (see the
  module's doc); returns when it does not (or the exec fails). At most once per process
  chain: the re-executed process carries REEXEC_MARK."""
  if os.environ.get(REEXEC_MARK) or allocator() == "tcmalloc":
    return
  env = preload_env(dict(os.environ))
  argv = list(getattr(sys, "orig_argv", []))
  if env is None or len(argv) < 2:
    return
  env[REEXEC_MARK] = "1"
  sys.stdout.flush()
  sys.stderr.flush()
  try:
    os.execve(sys.executable, [sys.executable] + argv[1:], env)
  except OSError:
    return
