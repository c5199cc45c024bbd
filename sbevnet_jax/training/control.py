"""Run control: the run directory's lock, the resume check of a saved config, one seed's
training (`train_once`), the restarts after a collapse, and `train_and_evaluate`."""
from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterable
from typing import Any

import jax
import ml_collections
import numpy as np
from absl import logging
from jax.experimental import multihost_utils

from sbevnet_jax import (
  checkpoints,
  config_diff,
  config_lib,
  preemption,
  run_lock,
  sharding,
)
from sbevnet_jax.data import pipeline
from sbevnet_jax.metric_writer import MetricWriter
from sbevnet_jax.training.loop import (
  COLLAPSED_FILE,
  Run,
  TrainingCollapsed,
  _close,
  _done_pending_epoch_end,
  _epoch_end,
  _preempted,
  _stopped_before_training,
  _take_pending_epoch_end,
  compile_step,
  log_eval,
  setup_run,
  train_loop,
)
from sbevnet_jax.training.state import (
  TrainState,
  make_optimizer,
  restore_or_init,
)


@contextlib.contextmanager
def lock_run_dir(run_dir: str):
  """Holds `run_dir`'s training lock (`run_lock`) while the block runs; a run directory
  another run holds raises `run_lock.WorkdirBusyError` on every process. Process 0 takes the
  lock and tells the others."""
  lock, err = None, None
  if sharding.is_main_process():
    try:
      lock = run_lock.RunLock(run_dir).acquire()
    except run_lock.WorkdirBusyError as e:
      err = e
  if jax.process_count() > 1:
    busy = int(multihost_utils.broadcast_one_to_all(np.int32(err is not None)))
    if busy and err is None:
      err = run_lock.WorkdirBusyError(f"{run_dir} is in use by another training run (process "
                                      "0 found its lock held; its message names the holder)")
  if err is not None:
    raise err
  try:
    yield lock
  finally:
    if lock is not None:
      lock.release()


def check_resume(run_dir: str, config: ml_collections.ConfigDict,
                 accept_changes: Iterable[str] = ()) -> config_diff.ResumeCheck | None:
  """Before resuming `run_dir`: compares `config` with the saved one (`config_diff`), logs the
  accepted differences and records them; refuses changes to what is trained. None when there
  is no checkpoint to resume."""
  step = checkpoints.latest_step(run_dir)
  if step is None:
    return None
  meta = checkpoints.read_meta(run_dir, step)
  check = config_diff.check_resume(run_dir, config, step=step, accept=accept_changes,
                                   saved_total_steps=meta.get("total_steps"))
  for line in check.log_lines():
    (logging.warning if check.accepted or check.unused else logging.info)(line)
  if sharding.is_main_process():
    check.record()
  return check


def train_once(config: ml_collections.ConfigDict, run_dir: str, *, model: Any = None,
               sources: tuple[Any, Any] | None = None, stop_after_steps: int | None = None,
               accept_changes: Iterable[str] = ()) -> dict:
  """One seed: lock the run directory, check a resume's config, set up, restore or init,
  train to the end (or `stop_after_steps`), save."""
  with lock_run_dir(run_dir):
    check_resume(run_dir, config, accept_changes)
    sharding.barrier("resume-checked")   # every process read the directory before it changes
    return _train_locked(config, run_dir, model=model, sources=sources,
                         stop_after_steps=stop_after_steps)


def _train_locked(config: ml_collections.ConfigDict, run_dir: str, *, model: Any,
                  sources: tuple[Any, Any] | None, stop_after_steps: int | None) -> dict:
  t0 = time.time()
  run = setup_run(config, run_dir, model=model, sources=sources)
  finished = closed = False
  try:
    sample = dict(run.train_source[0])
    assumed = run.mngr.latest_step() or 0
    state, how, meta = restore_or_init(run.mngr, run.model, config, sample, run.mesh,
                                       make_optimizer(config))
    start = int(jax.device_get(state.step))
    if how.startswith("resumed"):
      run.last_saved = start               # that step is on disk: never saved again
    if start != assumed:          # fell back past an unreadable step: its log records go too
      run.writer.close()
      run.writer = MetricWriter(run_dir, resume_step=start, enabled=sharding.is_main_process(),
                                config=config)
    compile_step(run, state, sample)
    stop = run.total_steps if stop_after_steps is None else min(run.total_steps,
                                                                 int(stop_after_steps))
    run.data_iter, data_how = pipeline.train_iterator(config, run.train_source,
                                                      num_steps=run.total_steps,
                                                      start_step=start, record=meta.get("data"))
    logging.info("%s: %s (%s); steps %d..%d of %d (%d per epoch) on %d devices, %d processes",
                 run_dir, how, data_how, start, stop, run.total_steps, run.steps_per_epoch,
                 run.mesh.size, jax.process_count())
    # The handlers stay in place until the data workers, the checkpoint manager and the logs
    # are closed: a signal after the last save changes nothing.
    with preemption.StopSignals(first_step=start) as run.stops:
      try:
        state, result_metrics = _train_steps(run, state, start, stop)
        finished = True
      finally:
        closed = True
        _close(run, quiet=not finished)
      if run.stops.requested:
        logging.warning("%s arrived after the last step of this run (step %d, saved): it "
                        "finished; exiting normally", run.stops.signal_name, stop)
  finally:
    run.stops = None
    if not closed:
      _close(run, quiet=True)
  result = dict(result_metrics, step=stop, run_dir=run_dir, wall_s=time.time() - t0, how=how)
  result["state"] = state
  return result


def _train_steps(run: Run, state: TrainState, start: int, stop: int) -> tuple[TrainState, dict]:
  """The part of a run under `run.stops`: a cut epoch end of `start` first, the steps
  `start..stop`, the final evaluation; saved and committed. Returns the state and the last
  evaluation's metrics."""
  result_metrics = {}
  if run.stops.should_stop(start):
    raise _stopped_before_training(run, start)
  if start and _take_pending_epoch_end(run, start):
    logging.info("%s: the epoch end of step %d (evaluation, collapse check) was cut by a "
                 "stop; running it now", run.run_dir, start)
    try:
      result_metrics = _epoch_end(run, start, state)
    except preemption.EvalInterrupted:
      raise _preempted(run, state, start, None, epoch_end_pending=True) from None
    _done_pending_epoch_end(run)
  if start < stop:
    state, result_metrics = train_loop(run, state, start, stop)
    run.save(state, stop)
  if stop == run.total_steps and not result_metrics:
    try:
      result_metrics = log_eval(run, stop, state.variables)
    except preemption.EvalInterrupted:
      raise _preempted(run, state, stop, None, epoch_end_pending=True) from None
  checkpoints.wait(run.mngr, stop)
  return state, result_metrics


def _seed_dir(config: ml_collections.ConfigDict, workdir: str | None, attempt: int) -> str:
  if workdir is None:
    return checkpoints.default_run_dir(config)
  return workdir if attempt == 0 else f"{workdir.rstrip('/')}_seed{config.seed}"


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | None = None, *,
                       model: Any = None, sources: tuple[Any, Any] | None = None,
                       stop_after_steps: int | None = None,
                       accept_changes: Iterable[str] = ()) -> dict:
  """Trains `config` into `workdir` (default `<workdir_root>/<name>/ckpt_<seed>`), resuming.

  One run per run directory: a directory another training holds is refused
  (`run_lock.WorkdirBusyError`). A resume whose config changes what is trained is refused
  (`config_diff.ConfigChangedError`) unless `accept_changes` names every such field; more
  epochs extend the run. SIGTERM / SIGINT save the step in flight and raise
  `preemption.Preempted` (a SystemExit with status 143 / 130); the same call resumes from it.

  With `train.restart_on_collapse`, a run whose collapse check fires is abandoned (its
  directory keeps COLLAPSED.json) and training restarts from scratch with seed + 1, in the
  default directory of that seed (or `<workdir>_seed<seed>` for an explicit workdir), up to
  `train.max_collapse_restarts` times. `stop_after_steps` returns after that step (saved), as
  a job with a time limit would; running again continues.

  Returns the final eval metrics ('miou', 'iou/<class>', ...), 'step', 'run_dir', 'wall_s' and
  the final 'state'.
  """
  sharding.maybe_initialize_distributed()
  restarts = int(config.train.get("max_collapse_restarts", 3))
  for attempt in range(restarts + 1):
    run_dir = _seed_dir(config, workdir, attempt)
    if os.path.exists(os.path.join(run_dir, COLLAPSED_FILE)) and config.train.restart_on_collapse:
      logging.warning("%s collapsed earlier; moving on to the next seed", run_dir)
    else:
      try:
        return train_once(config, run_dir, model=model, sources=sources,
                          stop_after_steps=stop_after_steps, accept_changes=accept_changes)
      except TrainingCollapsed as e:
        if not config.train.restart_on_collapse or attempt == restarts:
          raise
        logging.warning("%s; restarting from scratch with seed %d", e, config.seed + 1)
    config = config_lib.with_seed(config, int(config.seed) + 1)
  raise TrainingCollapsed(f"{restarts + 1} seeds collapsed in a row")
