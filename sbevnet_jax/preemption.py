"""SIGTERM and SIGINT during training: finish the step in flight, save it, exit.

SIGTERM is what SLURM, Kubernetes and preemptible cloud VMs send before they kill a job;
SIGINT is Ctrl-C. While `StopSignals` is installed (the training loop), the first of either
only records the request; the loop asks `should_stop(step)` after every step and, when it says
so, saves that step, waits for the write, and raises `Preempted`, a `SystemExit` with status
128 + the signal number (143 for SIGTERM, 130 for SIGINT: what a shell reports for a process
the signal ended). Later signals while it saves are logged and change nothing; SIGKILL still
ends the process at once, and a save cut short by it is never a checkpoint (Orbax commits a
step by renaming its folder), so the previous step stays restorable.

Several processes (one per host) must save the same step. With JAX's preemption service
(`jax.distributed`, on by default) its C++ handler owns SIGTERM: the notice reaches every host
through the coordination service and `multihost_utils.reached_preemption_sync_point(step)`
turns true on all of them at the same step (one past the furthest host's step at the notice);
SIGINT is handed to that handler as a SIGTERM of this process. Without the service, each
host's handler records the signal and `should_stop` gathers the flags of all processes every
step (a small all-gather), so they stop together too.

Before the loop (set-up, restore, compilation) nothing new is trained, so nothing is lost: in
a single process SIGTERM keeps its default action there (the process ends at once); with JAX's
service a notice that early is held by JAX and not acted on, and the scheduler's SIGKILL
ends the run.

After the run (finished, or stopped and saved), a process that only has to exit calls
`ignore_from_now()`: a late signal is ignored and leaves its exit status as it was.

Evaluation between steps can be cut short in a single-process run: its per-batch callbacks
call `interrupt_point()`, which raises `EvalInterrupted` once a stop is requested (the trained
state is complete then; the loop saves it and marks its evaluation as still to do).
"""
from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable

import jax
import numpy as np
from absl import logging
from jax.experimental import multihost_utils

SIGNALS = (signal.SIGTERM, signal.SIGINT)


def exit_status(signum: int) -> int:
  """The documented exit status after a stop by `signum`: 128 + its number."""
  return 128 + int(signum)


def ignore_from_now() -> None:
  """For a process whose run has ended (finished, or stopped with its step saved) and that
  only has to exit: SIGTERM and SIGINT are ignored from now on, so that the process ends with
  the status its run decided (0, or 143 / 130). Ignored, not handled in Python: the
  interpreter puts Python handlers back to the default action while it shuts down (and JAX's
  teardown can take a second), an ignored signal stays ignored."""
  if threading.current_thread() is threading.main_thread():
    for s in SIGNALS:
      signal.signal(s, signal.SIG_IGN)


class Preempted(SystemExit):
  """Training stopped by a signal after saving `step`; exits with 128 + the signal number."""

  def __init__(self, signum: int, step: int | None, message: str):
    super().__init__(exit_status(signum))
    self.signum, self.step, self.message = int(signum), step, message

  def __str__(self) -> str:
    return self.message


class EvalInterrupted(BaseException):
  """Raised inside an evaluation once a stop is requested (not an `Exception`, so that no
  `except Exception` on the way swallows it)."""


class StopSignals:
  """The SIGTERM / SIGINT handlers of one training loop (a context manager)."""

  def __init__(self, *, first_step: int = 0, process_count: int | None = None,
               log: Callable[[str], None] = logging.warning):
    self.first_step = int(first_step)   # multi-process: told to JAX's service at once
    self.process_count = jax.process_count() if process_count is None else int(process_count)
    self.log = log
    self.signum: int | None = None      # the first signal received (locally)
    self.count = 0
    self.jax_sync = False               # multi-process: JAX's preemption service decides
    self._previous: dict = {}

  # -- installing

  def __enter__(self) -> StopSignals:
    if threading.current_thread() is not threading.main_thread():
      self.log("training outside the main thread: SIGTERM / SIGINT keep their default action")
      return self
    if self.process_count > 1:
      self.jax_sync = self._jax_service_owns_sigterm()
    for s in SIGNALS:
      if s == signal.SIGTERM and self.jax_sync:
        continue
      self._previous[s] = signal.signal(s, self._handle)
    return self

  def __exit__(self, *exc) -> None:
    for s, h in self._previous.items():
      signal.signal(s, h if h is not None else signal.SIG_DFL)
    self._previous = {}

  def _jax_service_owns_sigterm(self) -> bool:
    """True when jax.distributed runs with its preemption service, whose C++ handler took
    SIGTERM when it started (unless a Python handler replaced it since). Tells the service
    the loop's first step, so that a notice from now on sets a sync point the loop reaches."""
    if not jax.distributed.is_initialized() or callable(signal.getsignal(signal.SIGTERM)):
      return False
    try:
      multihost_utils.reached_preemption_sync_point(self.first_step)
    except RuntimeError:                 # the service is disabled
      return False
    return True

  # -- the handler

  def _handle(self, signum: int, frame) -> None:
    name = signal.Signals(signum).name
    self.count += 1
    if self.signum is None:
      self.signum, self.time = signum, time.time()
      self.log(f"{name} received: finishing the step in flight, then saving it and exiting "
               f"(status {exit_status(signum)})")
      if self.jax_sync and signum != signal.SIGTERM:   # JAX's handler tells the other hosts
        os.kill(os.getpid(), signal.SIGTERM)
    else:
      self.log(f"{name} received again: still saving; the save goes on (SIGKILL would stop "
               "at once and keep the previous checkpoint)")

  # -- asking

  @property
  def requested(self) -> bool:
    """Whether this process received a stop signal."""
    return self.signum is not None

  def should_stop(self, step: int) -> bool:
    """Whether every process stops after `step` (call it after every step, on every process,
    with the same step)."""
    if self.process_count <= 1:
      return self.requested
    if self.jax_sync:
      if multihost_utils.reached_preemption_sync_point(int(step)):
        self.signum = self.signum or signal.SIGTERM
        return True
      return False
    flags = np.asarray(multihost_utils.process_allgather(np.int32(self.signum or 0)))
    if flags.any():
      self.signum = self.signum or int(flags.max())
      return True
    return False

  def interrupt_point(self) -> None:
    """Raises `EvalInterrupted` when a stop is requested in a single-process run (several
    processes finish their evaluation together and stop at the next step)."""
    if self.process_count <= 1 and self.requested:
      raise EvalInterrupted()

  @property
  def signal_name(self) -> str:
    return signal.Signals(self.signum or signal.SIGTERM).name
