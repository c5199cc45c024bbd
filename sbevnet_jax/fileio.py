"""Writing files that are never left half-written: `atomic_write` and `atomic_write_json`.

The payload goes to a temporary file beside the target, is flushed to disk, and replaces the
target by a rename (atomic on POSIX file systems): a reader, or a run killed mid-write, sees
either the old file or the new one, never a mixture.
"""
from __future__ import annotations

import json
import os
from typing import Any


def atomic_write(path: str, payload: str | bytes) -> str:
  """Writes `payload` (text or bytes) to `path` atomically and durably; returns `path`."""
  folder = os.path.dirname(os.path.abspath(path))
  os.makedirs(folder, exist_ok=True)
  tmp = f"{path}.tmp.{os.getpid()}"
  with open(tmp, "wb" if isinstance(payload, bytes) else "w") as f:
    f.write(payload)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)
  try:                                   # the rename itself survives a power cut
    fd = os.open(folder, os.O_RDONLY)
    try:
      os.fsync(fd)
    finally:
      os.close(fd)
  except OSError:                        # some file systems cannot fsync a directory
    pass
  return path


def atomic_write_json(path: str, obj: Any, **dump_kwargs: Any) -> str:
  """`atomic_write` of `json.dumps(obj, **dump_kwargs)`."""
  return atomic_write(path, json.dumps(obj, **dump_kwargs))
