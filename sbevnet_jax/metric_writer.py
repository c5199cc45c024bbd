"""Training logs: JSONL (`metrics.jsonl`) and TensorBoard events (`tb/`) in a run directory.

Only process 0 writes. Metrics are stored as fractions (IoU 0.47, not 47%); printed tables
and progress lines show percent. A resumed run first drops the records past the step it
resumed from (written by a run killed after its last save), so the log has no duplicates.
TensorBoard also gets the resolved config as hyperparameters (the HParams tab).
"""
from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from tensorboardX import SummaryWriter

from sbevnet_jax import config_lib, fileio


def _flat_hparams(config: Any) -> dict:
  """Config -> {'optim.lr': 0.001, ...} of scalars and strings (tuples as text)."""
  raw = config.to_dict() if hasattr(config, "to_dict") else dict(config)
  return {k: v if isinstance(v, (bool, int, float, str)) else str(v)
          for k, v in config_lib.flatten(raw).items()}


class MetricWriter:
  """`scalars(step, {...})`, `image(step, name, hwc_uint8)`, `close()`; inert when disabled."""

  def __init__(self, run_dir: str, resume_step: int = 0, enabled: bool = True,
               config: Any = None):
    self.enabled = enabled
    self.path = os.path.join(run_dir, "metrics.jsonl")
    self.tb = None
    if not enabled:
      return
    os.makedirs(run_dir, exist_ok=True)
    self._truncate_after(resume_step)
    self.tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=resume_step or None)
    if config is not None and not resume_step:
      self.tb.add_hparams(_flat_hparams(config), {}, name=".", global_step=0)

  def _truncate_after(self, step: int) -> None:
    if not os.path.exists(self.path):
      return
    keep = []
    with open(self.path) as f:
      for line in f:
        if not line.strip():
          continue
        try:
          rec = json.loads(line)
        except json.JSONDecodeError:       # a line cut by a kill mid-write
          continue
        if rec.get("step", 0) <= step:
          keep.append(line if line.endswith("\n") else line + "\n")
    fileio.atomic_write(self.path, "".join(keep))   # a kill here loses no record

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    rec = {"step": int(step), "time": time.time()} | {k: float(v) for k, v in values.items()}
    with open(self.path, "a") as f:
      f.write(json.dumps(rec) + "\n")
    for k, v in values.items():
      self.tb.add_scalar(k, float(v), int(step))

  def image(self, step: int, name: str, picture: np.ndarray) -> None:
    if self.enabled:
      self.tb.add_image(name, np.asarray(picture, np.uint8), int(step), dataformats="HWC")

  def close(self) -> None:
    if self.tb is not None:
      self.tb.close()
