"""A resume's comparison of the given config with the one its run directory saved.

`check_resume(run_dir, config, step=...)` names every field that differs from
`<run_dir>/config.json` and sorts each into one of four kinds:

* neutral (`config_lib.NEUTRAL_FIELDS`: logging, checkpoint cadence, reader parallelism, ...)
  and monitoring (`MONITORING_FIELDS`: what is evaluated or checked, not what is trained):
  accepted, one log line;
* schedule (`optim.num_epochs`): more epochs extend the run, fewer end it sooner; accepted with
  a log line, unless the checkpoint is already past the end of the shorter schedule;
* everything else changes what is trained (seed, model, geometry, loss, optimiser, dataset,
  ...): the resume is refused with `ConfigChangedError` naming the fields, the run directory
  and the two ways forward, unless each such field is named in `accept` (train.py's
  `--accept_changes`); accepted changes are logged and recorded in `config_changes.json`.

An optional feature that is off on both sides (`config_lib.OPTIONAL_FEATURES`) is no change
whatever its options hold, and a field a config saved before it existed lacks is read at its
`base_config()` default (`config_lib.load_run_config`), so a new field at its default is no
change either.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Iterable, Mapping
from typing import Any

import ml_collections

from sbevnet_jax import config_lib, errors, fileio

SCHEDULE_FIELDS = ("optim.num_epochs",)
# What is evaluated, checked or reported, not what is trained.
MONITORING_FIELDS = ("name", "eval", "train.eval_every_epochs", "train.check_degenerate",
                     "train.restart_on_collapse", "train.collapse_samples",
                     "train.collapse_threshold", "train.max_collapse_restarts",
                     "train.transfer_guard", "data.generate_if_missing",
                     "data.allow_outside_paths")
CHANGES_FILE = "config_changes.json"
ABSENT = "(absent)"


class ConfigChangedError(errors.ConfigError):
  """A resume whose config changes what is trained (the message names the fields)."""


def flat_fields(config: ml_collections.ConfigDict | Mapping) -> dict[str, Any]:
  """Dotted field paths -> JSON values (tuples as lists) of a config."""
  if isinstance(config, ml_collections.ConfigDict):
    config = json.loads(config.to_json())
  return config_lib.flatten(json.loads(json.dumps(config)))


def _matches(path: str, fields: Iterable[str]) -> bool:
  return any(path == f or path.startswith(f + ".") for f in fields)


def kind(path: str) -> str:
  """'neutral', 'monitoring', 'schedule' or 'trained' (the default: a field nobody has
  declared harmless changes what is trained)."""
  if _matches(path, config_lib.NEUTRAL_FIELDS):
    return "neutral"
  if _matches(path, MONITORING_FIELDS):
    return "monitoring"
  if _matches(path, SCHEDULE_FIELDS):
    return "schedule"
  return "trained"


def differences(saved: ml_collections.ConfigDict | Mapping,
                given: ml_collections.ConfigDict | Mapping) -> dict[str, tuple[Any, Any]]:
  """{path: (saved value, given value)} of every field that differs; `ABSENT` on the side
  that lacks it. Options of an optional feature that is off on both sides are skipped."""
  a, b = flat_fields(saved), flat_fields(given)
  skip = set()
  for switch, (off, options) in config_lib.OPTIONAL_FEATURES.items():
    if a.get(switch, off) == off and b.get(switch, off) == off:
      skip.update((switch,) + tuple(options))
  out = {}
  for path in sorted(set(a) | set(b)):
    if path in skip:
      continue
    old, new = a.get(path, ABSENT), b.get(path, ABSENT)
    if old != new:
      out[path] = (old, new)
  return out


def _value(v: Any) -> str:
  text = v if v is ABSENT else json.dumps(v)
  return text if len(text) <= 60 else text[:57] + "..."


def describe(changes: Mapping[str, tuple[Any, Any]]) -> str:
  """'seed 0 -> 1, optim.lr 0.001 -> 0.5'."""
  return ", ".join(f"{p} {_value(a)} -> {_value(b)}" for p, (a, b) in changes.items())


@dataclasses.dataclass
class ResumeCheck:
  """The differences of one resume, by kind, and the trained fields `accept` let through."""
  run_dir: str
  step: int
  changes: dict[str, tuple[Any, Any]]
  accepted: tuple[str, ...] = ()
  unused: tuple[str, ...] = ()    # fields `accept` named that did not change what is trained

  def of_kind(self, *kinds: str) -> dict[str, tuple[Any, Any]]:
    return {p: v for p, v in self.changes.items() if kind(p) in kinds}

  def log_lines(self) -> list[str]:
    """What the resume says about the changes (empty when there are none)."""
    lines = []
    if self.accepted:
      lines.append(f"continuing {self.run_dir} from step {self.step} with changes that alter "
                   f"what is trained, accepted by --accept_changes: "
                   f"{describe({p: self.changes[p] for p in self.accepted})} (recorded in "
                   f"{os.path.join(self.run_dir, CHANGES_FILE)})")
    sched = self.of_kind("schedule")
    if sched:
      (old, new), = sched.values()
      how = "extended" if isinstance(old, int) and isinstance(new, int) and new > old else \
          "changed"
      lines.append(f"the schedule is {how}: optim.num_epochs {_value(old)} -> {_value(new)}; "
                   f"resuming from step {self.step}")
    other = self.of_kind("neutral", "monitoring")
    if other:
      lines.append(f"config changes that do not alter what is trained: {describe(other)}")
    if self.unused:
      lines.append(f"--accept_changes named {', '.join(self.unused)}, which did not change "
                   "what is trained (nothing to accept)")
    return lines

  def record(self) -> str | None:
    """Appends the non-neutral changes to `<run_dir>/config_changes.json` (atomically);
    returns its path, or None when there was nothing to record."""
    noted = {p: {"saved": a, "given": b} for p, (a, b) in self.changes.items()
             if kind(p) != "neutral"}
    if not noted:
      return None
    path = os.path.join(self.run_dir, CHANGES_FILE)
    history = []
    if os.path.exists(path):
      try:
        with open(path) as f:
          history = json.load(f)
      except (OSError, json.JSONDecodeError):
        history = []
    history = history if isinstance(history, list) else []
    history.append({"time": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "resumed_from_step":
                    self.step, "changes": noted, "accepted": list(self.accepted)})
    return fileio.atomic_write_json(path, history, indent=1)


def check_resume(run_dir: str, config: ml_collections.ConfigDict, *, step: int,
                 accept: Iterable[str] = (), saved_total_steps: int | None = None
                 ) -> ResumeCheck:
  """Compares `config` with `<run_dir>/config.json` before resuming from `step`; raises
  `ConfigChangedError` for changes to what is trained that `accept` does not name, or for a
  schedule that ends before `step` (`saved_total_steps`: the saved run's length, from its
  checkpoint). An unreadable config.json raises `errors.CheckpointError` naming it."""
  saved = config_lib.load_run_config(run_dir)
  changes = differences(saved, config)
  accept = tuple(accept)
  trained = [p for p in changes if kind(p) == "trained"]
  refused = [p for p in trained if p not in accept]
  others = {p: v for p, v in changes.items() if p not in refused}
  if refused:
    also = f" (also different, and accepted: {describe(others)})" if others else ""
    verb = "this changes" if len(refused) == 1 else "these change"
    raise ConfigChangedError(
        f"{run_dir} holds a run trained to step {step} with another config: "
        f"{describe({p: changes[p] for p in refused})}{also}; {verb} what is trained, so "
        f"resuming would continue the old model. Train into a new workdir "
        f"(--workdir=NEW_DIR), or pass --accept_changes={','.join(refused)} to continue this "
        f"run from step {step} with the new values (recorded in "
        f"{os.path.join(run_dir, CHANGES_FILE)})")
  old_epochs = saved.optim.num_epochs
  new_epochs = config.optim.num_epochs
  if saved_total_steps and old_epochs and new_epochs < old_epochs:
    new_total = int(saved_total_steps) // int(old_epochs) * int(new_epochs)
    if step > new_total:
      raise ConfigChangedError(
          f"{run_dir} holds a run trained to step {step}, past the end of the schedule of "
          f"optim.num_epochs={new_epochs} ({new_total} steps; the run was saved with "
          f"{old_epochs} epochs); give --config.optim.num_epochs={old_epochs} or more to "
          "resume it, or train into a new workdir")
  return ResumeCheck(run_dir=run_dir, step=int(step), changes=changes,
                     accepted=tuple(p for p in trained if p in accept),
                     unused=tuple(p for p in accept if p not in trained))
