"""Retraining one recorded seed to check it reproduces (`reproduce.py --verify=ROW:SEED`): the
record of a fresh training of the same (row, seed), compared field by field with the recorded
one, and the provenance that differs."""
from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping

from sbevnet_jax import errors, provenance
from sbevnet_jax.studies.identity import run_dir
from sbevnet_jax.studies.runner import (
  RESULTS_FILE,
  Plan,
  _recorded,
  evaluate_run,
  harvest,
  load_results,
  recorded_elsewhere,
  tasks,
  train_run,
)

RECORD_FIELDS = ("miou", "iou", "stereo_gain", "no_parallax", "distance")   # what a rerun matches


def verify(plan: Plan, row_name: str, seed: int, scratch: str, *,
           log: Callable[[str], None] = print) -> dict:
  """Retrains one recorded (row, seed) of `plan` from scratch into `scratch` and compares its
  record with the recorded one, field by field (`RECORD_FIELDS`, exact floats). Returns
  {'same': bool, 'differences': {field: (recorded, now)}, 'provenance': {field: (recorded,
  now)} for the commit, tree state, CPU and jax that differ, 'record', 'recorded'}."""
  results = load_results(plan.out_dir)
  rows = [r for r in plan.rows if r.name == row_name]
  if not rows:
    raise errors.UserInputError(f"--verify: {row_name!r} is not a row of study {plan.study!r} "
                                f"(rows: {[r.name for r in plan.rows]})")
  if rows[0].kind != "train":
    raise errors.UserInputError(f"--verify: {row_name!r} is a probe row; verify the trained "
                                "row it probes")
  task = next(t for t in tasks(dataclasses.replace(plan, rows=rows, seeds=[int(seed)])))
  recorded = _recorded(results, task) or recorded_elsewhere(plan).get((task.chash, str(seed)))
  if recorded is None:
    raise errors.UserInputError(f"--verify: {row_name!r} seed {seed} is not recorded in "
                                f"{os.path.join(plan.out_dir, RESULTS_FILE)} under its current "
                                "config (train it first)")
  run_path = run_dir(os.path.join(scratch, "runs"), plan.row_config(rows[0]), int(seed))
  if os.path.exists(run_path):
    raise errors.UserInputError(f"--verify: {run_path} exists; give an empty scratch folder")
  log(f"[verify] {row_name} seed {seed}: training again in {run_path}")
  train_run(task.config, run_path, provenance.git_commit())
  evaluate_run(run_path, task.config)
  record = harvest(run_path, task.chash)
  diffs = {k: (recorded.get(k), record.get(k)) for k in RECORD_FIELDS
           if (k in recorded or k in record) and recorded.get(k) != record.get(k)}
  old, new = recorded.get("provenance") or {}, record.get("provenance") or {}
  prov = {k: (old.get(k, "not recorded"), new.get(k)) for k in ("commit", "dirty", "cpu", "jax")
          if old.get(k, "not recorded") != new.get(k)}
  return {"same": not diffs, "differences": diffs, "provenance": prov, "record": record,
          "recorded": recorded}


def verify_text(row_name: str, seed: int, out: Mapping) -> str:
  """What `reproduce.py --verify` prints."""
  head = f"{row_name} seed {seed}: "
  if out["same"]:
    text = head + "bitwise the same record (mIoU " + f"{100 * out['record']['miou']:.2f})"
  else:
    lines = [f"  {k}: recorded {a!r}, now {b!r}" for k, (a, b) in out["differences"].items()]
    text = head + "the record differs:\n" + "\n".join(lines)
  if out["provenance"]:
    text += "\nprovenance that differs: " + "; ".join(
        f"{k} recorded {a!r}, now {b!r}" for k, (a, b) in out["provenance"].items())
  return text
