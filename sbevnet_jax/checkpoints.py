"""Run directories and Orbax checkpoints.

A run directory `<workdir_root>/<config.name>/ckpt_<seed>/` holds

    config.json        the resolved config (`config.to_json()`); `load_config` rebuilds it
    checkpoints/<step>/  one Orbax step per save, three items:
        variables/     {'params', 'batch_stats'}: all that inference needs
        train/         {'opt_state', 'rng', 'step'}: the rest of the training state
        meta/          JSON: step, epoch, data position, seed, wall time ...

`variables` is its own item so that `restore_for_inference` reads nothing else, and so that a
run directory written by `save_for_inference` (no optimizer state) is a valid checkpoint for
`evaluate.py` and for `--config.init_from`.

Atomicity: Orbax writes a step into a `<step>.orbax-checkpoint-tmp-*` folder and renames it
when every item is complete, so a process killed during a save leaves only a temporary folder
that is ignored (and removed when the next manager opens the directory); the previous step
stays the latest good one.

Faults (docs/reliability.md): every read of a run directory turns a missing, empty, truncated
or foreign one into an `errors.CheckpointError` naming the path (`load_config`, `restore`,
`restore_variables`). Training resumes with `restore_latest_good`: the newest step that
restores; a step that does not is moved to `<run_dir>/corrupt_checkpoints/<step>` with a
warning naming it, and the next older one is tried (all unreadable: a CheckpointError, never
a silent restart from scratch). A save that fails (disk full, ...) raises
`errors.CheckpointSaveError` naming the previous, intact step. `SBEVNET_FAULT` and
`save_hook` inject faults for the tests (`fault_point`).
"""
from __future__ import annotations

import contextlib
import errno
import glob
import logging as std_logging
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from absl import logging

from sbevnet_jax import config_lib, errors, fileio

CONFIG_FILE = config_lib.RUN_CONFIG_FILE
CKPT_SUBDIR = "checkpoints"
ITEMS = ("variables", "train", "meta")
CORRUPT_SUBDIR = "corrupt_checkpoints"   # unreadable steps that resume moved aside
CONFIG_SECTIONS = config_lib.RUN_CONFIG_SECTIONS
_READ_ERRORS = (ValueError, KeyError, OSError)   # what Orbax / tensorstore raise on bad files


# ----------------------------------------------------------------------------- run dirs


def default_run_dir(config: ml_collections.ConfigDict) -> str:
  """`<workdir_root>/<name>/ckpt_<seed>`: several seeds side by side for the ensemble."""
  return os.path.join(config.workdir_root, config.name, f"ckpt_{config.seed}")


def checkpoint_dir(run_dir: str) -> str:
  return os.path.join(os.path.abspath(run_dir), CKPT_SUBDIR)


def save_config(run_dir: str, config: ml_collections.ConfigDict) -> str:
  """Writes `run_dir/config.json` atomically (temp file + rename) and returns its path."""
  return fileio.atomic_write(os.path.join(run_dir, CONFIG_FILE),
                             config.to_json(indent=2, sort_keys=True))


def load_config(run_dir: str) -> ml_collections.ConfigDict:
  """The resolved config saved in `run_dir/config.json` (`config_lib.load_run_config`): JSON
  lists turned back into tuples, and the fields the file lacks (a run saved before they were
  added to `config_lib.base_config()`) at their current defaults, every saved value winning,
  so that old checkpoints keep loading.

  A missing directory or config.json, an empty, truncated or unparsable file, or a JSON file
  that is not a config of this project raise `errors.CheckpointError` naming the path."""
  return config_lib.load_run_config(run_dir)


def step_dir(run_dir: str, step: int) -> str:
  return os.path.join(checkpoint_dir(run_dir), str(int(step)))


def _short(e: BaseException, limit: int = 500) -> str:
  """`Type: message` on one line (tensorstore's spec dump dropped); a long one keeps its start
  and its end (the cause)."""
  text = " ".join(f"{type(e).__name__}: {e}".split())
  text = re.sub(r"\s*\[tensorstore_spec=.*\]\s*$", "", text)
  half = (limit - 5) // 2
  return text if len(text) <= limit else f"{text[:half]} ... {text[-half:]}"


def _is_closed_loop_noise(args) -> bool:
  tb = args.exc_traceback
  while tb is not None and tb.tb_next is not None:
    tb = tb.tb_next
  return (args.exc_type is RuntimeError and str(args.exc_value) == "Event loop is closed"
          and tb is not None and tb.tb_frame.f_code.co_filename.endswith(
              os.path.join("asyncio", "base_events.py")))


def _silence_aborted_reads() -> None:
  """After Orbax gives up on a step, tensorstore still completes the reads it had started
  and calls back into Orbax's event loop, which is closed by then: each callback reports
  'RuntimeError: Event loop is closed' through sys.unraisablehook, a traceback on stderr
  long after our message, and asyncio reports the reads nobody awaits any more ('Future
  exception was never retrieved'). Those (and only those) are dropped; the hook chains to
  the previous one for everything else."""
  prev = sys.unraisablehook
  if getattr(prev, "_sbevnet_quiet", False):
    return
  std_logging.getLogger("asyncio").addFilter(
      lambda r: "exception was never retrieved" not in r.getMessage())

  def hook(args):
    if not _is_closed_loop_noise(args):
      prev(args)

  hook._sbevnet_quiet = True
  sys.unraisablehook = hook


def read_error(path: str, e: BaseException, hint: str = "") -> errors.CheckpointError:
  """A CheckpointError for a step Orbax could not read (the reason on one line)."""
  return errors.CheckpointError(f"checkpoint {path} cannot be read (truncated, corrupt or "
                                f"not written by this project): {_short(e)}{hint}")


class _DropOrbaxLogs(std_logging.Filter):
  def filter(self, record):
    return record.levelno >= std_logging.CRITICAL or "orbax" not in record.pathname


@contextlib.contextmanager
def quiet_orbax():
  """Drops Orbax's own log lines (below CRITICAL) while we read a checkpoint: its warnings
  about read-only managers and its errors about a file it cannot parse. A failure becomes
  one `errors.CheckpointError` that carries the reason; the rest is noise on stderr. Also
  installs `_silence_aborted_reads` (once)."""
  _silence_aborted_reads()
  f = _DropOrbaxLogs()
  logger = std_logging.getLogger("absl")
  logger.addFilter(f)
  try:
    yield
  finally:
    logger.removeFilter(f)


# ----------------------------------------------------------------------------- managers


def make_manager(run_dir: str, *, keep: int | None = None,
                 read_only: bool = False) -> ocp.CheckpointManager:
  """An Orbax manager over `run_dir/checkpoints` keeping the last `keep` steps (None: all)."""
  options = ocp.CheckpointManagerOptions(
      max_to_keep=keep, create=not read_only, read_only=read_only,
      cleanup_tmp_directories=not read_only)
  with quiet_orbax():              # it reads every step's metadata (a bad one: resume says so)
    return ocp.CheckpointManager(checkpoint_dir(run_dir), options=options, item_names=ITEMS)


# ----------------------------------------------------------------------------- faults

FAULT_ENV = "SBEVNET_FAULT"
save_hook: Callable[[int], None] | None = None   # tests: called with the step before each save


def fault_point(point: str, step: int) -> None:
  """Test-only fault injection at `point` of saving `step`, from `SBEVNET_FAULT`:

    kill_during_save:STEP[:DELAY_S]   SIGKILL this process DELAY_S (default 0) seconds after
                                      the save of STEP started (its write still in flight)
    sleep_during_save:STEP:SECONDS    sleep there (a window for an outside kill)

  Unset (always, outside tests): nothing happens."""
  spec = os.environ.get(FAULT_ENV, "")
  if not spec:
    return
  kind, _, rest = spec.partition(":")
  args = rest.split(":") if rest else []
  if point != "during_save" or not args or int(args[0]) != int(step):
    return
  delay = float(args[1]) if len(args) > 1 else 0.0
  if kind == "kill_during_save":
    time.sleep(delay)
    logging.flush()
    os.kill(os.getpid(), signal.SIGKILL)
  elif kind == "sleep_during_save":
    time.sleep(delay)


def _is_disk_error(e: BaseException) -> bool:
  text = str(e)
  return (isinstance(e, OSError) or "No space left on device" in text
          or "Disk quota exceeded" in text or "ENOSPC" in text)


def save_failed(mngr: ocp.CheckpointManager, step: int | None,
                e: BaseException) -> errors.CheckpointSaveError:
  """The error for a failed save of `step`: names it, the reason and the previous step (which
  is intact: Orbax commits a step by renaming its temporary folder, and deletes old steps
  only after a commit). The failed step's temporary folders are removed (disk space)."""
  root = str(mngr.directory)
  try:                    # an earlier step still being written completes (or fails) first
    mngr.wait_until_finished()
  except Exception:  # noqa: BLE001  (it failed too: it is then not listed below)
    pass
  if step is not None:
    for tmp in glob.glob(os.path.join(root, f"{int(step)}.orbax-checkpoint-tmp*")):
      shutil.rmtree(tmp, ignore_errors=True)
  try:
    with quiet_orbax():
      mngr.reload()
      good = [s for s in mngr.all_steps() if s != step]
  except Exception:  # noqa: BLE001  (listing a directory on a failing disk: report without it)
    good = []
  reason = (f"[Errno {e.errno}] {e.strerror}" if isinstance(e, OSError) and e.strerror
            else _short(e))
  full = isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT) or \
      "No space left" in str(e)
  prev = (f"the previous checkpoint, step {max(good)}, is intact; " if good
          else "no earlier checkpoint exists; ")
  what = "free some disk space (or lower --config.train.keep_checkpoints)" if full \
      else "fix the cause"
  at = f"step {step}" if step is not None else "a checkpoint"
  return errors.CheckpointSaveError(
      f"saving {at} to {root} failed: {reason}; {prev}{what} and rerun the same command to "
      "resume from it")


def save(mngr: ocp.CheckpointManager, step: int, *, variables: Mapping, train: Mapping | None,
         meta: Mapping) -> bool:
  """Starts an asynchronous save of one step; `wait(mngr)` (or the next save) completes it.
  A failure that is the disk's (OSError, 'No space left on device') raises
  `errors.CheckpointSaveError` (`save_failed`)."""
  step = int(step)
  items = dict(variables=ocp.args.StandardSave(dict(variables)),
               meta=ocp.args.JsonSave(dict(meta, step=step)))
  if train is not None:
    items["train"] = ocp.args.StandardSave(dict(train))
  try:
    if save_hook is not None:
      save_hook(step)
    ok = mngr.save(step, args=ocp.args.Composite(**items), force=True)
  except Exception as e:
    if _is_disk_error(e):
      raise save_failed(mngr, step, e) from e
    raise
  fault_point("during_save", step)
  return ok


def wait(mngr: ocp.CheckpointManager, step: int | None = None) -> None:
  """`mngr.wait_until_finished()`, a failed background write as `save_failed`."""
  try:
    mngr.wait_until_finished()
  except Exception as e:
    if _is_disk_error(e):
      raise save_failed(mngr, step, e) from e
    raise


def make_durable(run_dir: str, step: int) -> None:
  """fsyncs every file and folder of a committed step and the checkpoint folder, so that the
  step survives the machine going down right after (a preempted VM powered off with unwritten
  pages in its cache). A file system that cannot fsync a folder is skipped silently."""
  root = step_dir(run_dir, step)

  def sync(path: str, flags: int) -> None:
    try:
      fd = os.open(path, flags)
    except OSError:
      return
    try:
      os.fsync(fd)
    except OSError:
      pass
    finally:
      os.close(fd)

  for dirpath, _, names in os.walk(root):
    for n in names:
      sync(os.path.join(dirpath, n), os.O_RDONLY)
    sync(dirpath, os.O_RDONLY)
  sync(checkpoint_dir(run_dir), os.O_RDONLY)


def read_meta(run_dir: str, step: int) -> dict:
  """The `meta` item of a step ({} when it has none or cannot be read)."""
  try:
    with quiet_orbax():
      mngr = make_manager(run_dir, read_only=True)
      try:
        out = mngr.restore(int(step), args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
      finally:
        mngr.close()
  except _READ_ERRORS:
    return {}
  meta = out["meta"]
  return dict(meta) if isinstance(meta, Mapping) else {}


def latest_step(run_dir: str) -> int | None:
  """The newest complete step in `run_dir/checkpoints` (None if there is none)."""
  if not os.path.isdir(checkpoint_dir(run_dir)):
    return None
  with quiet_orbax():
    mngr = make_manager(run_dir, read_only=True)
    try:
      return mngr.latest_step()
    finally:
      mngr.close()


def _abstract(template: Any) -> Any:
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, template)


def restore(mngr: ocp.CheckpointManager, step: int, *, variables: Any,
            train: Any) -> tuple[Any, Any, dict]:
  """Restores one training step onto the structure, shapes and shardings of the templates;
  a step that cannot be read raises `errors.CheckpointError` naming its folder."""
  args = ocp.args.Composite(variables=ocp.args.StandardRestore(_abstract(variables)),
                            train=ocp.args.StandardRestore(_abstract(train)),
                            meta=ocp.args.JsonRestore())
  try:
    with quiet_orbax():
      out = mngr.restore(int(step), args=args)
    meta = out["meta"]
    if not isinstance(meta, Mapping):
      raise ValueError(f"meta item is {type(meta).__name__}, not a JSON object")
  except _READ_ERRORS as e:
    raise read_error(os.path.join(str(mngr.directory), str(int(step))), e) from e
  return out["variables"], out["train"], dict(meta)


def quarantine(run_dir: str, step: int) -> str:
  """Moves the unreadable `step` out of `run_dir/checkpoints` into
  `run_dir/corrupt_checkpoints/<step>[.N]`; returns where it went."""
  dest_root = os.path.join(run_dir, CORRUPT_SUBDIR)
  os.makedirs(dest_root, exist_ok=True)
  dest, k = os.path.join(dest_root, str(int(step))), 1
  while os.path.exists(dest):
    dest, k = os.path.join(dest_root, f"{int(step)}.{k}"), k + 1
  os.replace(step_dir(run_dir, step), dest)
  return dest


def restore_latest_good(mngr: ocp.CheckpointManager, run_dir: str, *, variables: Any,
                        train: Any, move_bad: bool = True,
                        log: Callable[[str], None] = logging.warning):
  """Resume: the newest step of `mngr` that restores, as (step, variables, train, meta), or
  None when there is no step at all.

  A step that does not restore (truncated, corrupt) is reported with `log` (naming it and the
  reason), moved aside (`quarantine`, when `move_bad`) and the next older step is tried. When
  every step is unreadable, or an earlier resume moved steps aside and none is left, raises
  `errors.CheckpointError`: a run is never silently restarted from scratch."""
  steps = sorted(mngr.all_steps(), reverse=True)
  bad = []
  for step in steps:
    try:
      v, t, meta = restore(mngr, step, variables=variables, train=train)
    except errors.CheckpointError as e:
      where = quarantine(run_dir, step) if move_bad else step_dir(run_dir, step)
      bad.append(f"step {step} ({where})")
      older = [s for s in steps if s < step]
      log(f"{e}; moved it to {where}; "
          + (f"falling back to step {older[0]}" if older else "no older step is left"))
      continue
    if bad:
      mngr.reload()
    return step, v, t, meta
  if bad:
    mngr.reload()
    raise errors.CheckpointError(
        f"no checkpoint of {checkpoint_dir(run_dir)} can be read (moved aside: "
        f"{', '.join(bad)}); to train from scratch, remove {run_dir} or pick another --workdir")
  moved = os.path.join(run_dir, CORRUPT_SUBDIR)
  if os.path.isdir(moved) and os.listdir(moved):
    raise errors.CheckpointError(
        f"{checkpoint_dir(run_dir)} holds no checkpoint but {moved} holds unreadable ones an "
        f"earlier resume moved aside ({', '.join(sorted(os.listdir(moved)))}); to train from "
        f"scratch, remove {moved} (or {run_dir})")
  return None


# ----------------------------------------------------------------------------- inference


def _resolve_step(run_dir: str, step: int | None) -> tuple[int, list[int]]:
  ckpt = checkpoint_dir(run_dir)
  if not os.path.isdir(run_dir):
    raise errors.CheckpointNotFoundError(f"{run_dir}: no such run directory")
  latest = latest_step(run_dir)
  if latest is None:
    raise errors.CheckpointNotFoundError(
        f"{ckpt}: no complete checkpoint (a run killed before its first save, or not a run "
        "directory)")
  with quiet_orbax():
    mngr = make_manager(run_dir, read_only=True)
    try:
      steps = sorted(mngr.all_steps())
    finally:
      mngr.close()
  if step is not None and int(step) not in steps:
    raise errors.CheckpointError(f"{ckpt}: no step {step} (steps saved: {steps})")
  return (latest if step is None else int(step)), steps


def restore_variables(run_dir: str, step: int | None = None) -> tuple[dict, int]:
  """{'params', 'batch_stats'} of a step (default latest) as host numpy arrays, and the step.

  Reads the array metadata first, so a checkpoint written on any device topology (GPU, several
  hosts) restores on a single CPU. A step that cannot be read (truncated, corrupt, foreign)
  raises `errors.CheckpointError` naming its folder and the other steps there.
  """
  step, steps = _resolve_step(run_dir, step)
  path = os.path.join(checkpoint_dir(run_dir), str(step), "variables")
  others = [s for s in steps if s != step]
  hint = f"; other steps there: {others} (pass --step N)" if others else ""
  if not os.path.isdir(path):
    raise errors.CheckpointError(f"checkpoint {os.path.dirname(path)} has no 'variables' item "
                                 f"(not written by this project?){hint}")
  try:
    with quiet_orbax():
      meta = ocp.PyTreeCheckpointer().metadata(path)
    tree = getattr(meta, "item_metadata", meta)
    tree = getattr(tree, "tree", tree)
    restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    with quiet_orbax():
      mngr = make_manager(run_dir, read_only=True)
      try:
        out = mngr.restore(step, args=ocp.args.Composite(
            variables=ocp.args.PyTreeRestore(restore_args=restore_args)))
      finally:
        mngr.close()
  except _READ_ERRORS as e:
    raise read_error(os.path.dirname(path), e, hint) from e
  variables = dict(out["variables"])
  if not isinstance(variables.get("params"), Mapping):
    raise errors.CheckpointError(f"checkpoint {os.path.dirname(path)}: its variables hold no "
                                 f"'params' (keys {sorted(variables)}); not a checkpoint of "
                                 "this project")
  variables.setdefault("batch_stats", {})
  return variables, step


def check_structure(got: Any, want: Any, where: str, hint: str = "") -> None:
  """Raises `errors.CheckpointError` when the arrays of `got` do not have the paths and shapes
  of `want` (e.g. `models.variable_shapes(model)`), naming the first differences."""
  shapes = lambda t: {jax.tree_util.keystr(k): tuple(np.shape(v)) for k, v in
                      jax.tree_util.tree_flatten_with_path(t)[0]}
  a, b = shapes(got), shapes(want)
  if a != b:
    missing = sorted(set(b) - set(a))[:3]
    extra = sorted(set(a) - set(b))[:3]
    wrong = [f"{k}: {a[k]} vs {b[k]}" for k in sorted(set(a) & set(b)) if a[k] != b[k]][:3]
    parts = ([f"missing {missing}"] if missing else []) + ([f"unexpected {extra}"] if extra
                                                           else []) + \
        ([f"shapes (checkpoint vs model) {wrong}"] if wrong else [])
    raise errors.CheckpointError(f"{where}: its variables do not fit this model "
                                 f"({'; '.join(parts)}){hint}")


def save_for_inference(run_dir: str, config: ml_collections.ConfigDict, variables: Mapping,
                       step: int = 0) -> str:
  """Writes a run directory (config.json + a variables-only checkpoint) that evaluate.py reads.

  Used for converted weights (e.g. the authors' PyTorch checkpoints). Returns `run_dir`.
  """
  missing = {"params", "batch_stats"} - set(variables)
  if missing:
    raise errors.CheckpointError(
        f"save_for_inference({run_dir!r}): variables lack {sorted(missing)}; "
                     "expected {'params': ..., 'batch_stats': ...}")
  save_config(run_dir, config)
  host = jax.tree.map(np.asarray, {"params": variables["params"],
                                   "batch_stats": variables["batch_stats"]})
  mngr = make_manager(run_dir)
  try:
    save(mngr, step, variables=host, train=None, meta={"source": "save_for_inference"})
    wait(mngr, step)
  finally:
    mngr.close()
  return run_dir


def restore_for_inference(run_dir: str, step: int | None = None
                          ) -> tuple[ml_collections.ConfigDict, dict]:
  """(config, {'params', 'batch_stats'}) of `run_dir` at `step` (default: the latest)."""
  config = load_config(run_dir)
  variables, _ = restore_variables(run_dir, step)
  return config, jax.tree.map(jax.numpy.asarray, variables)
