"""SBEVNet training as a library: `train_and_evaluate(config, workdir)`.

Modules: `state` (the state, optimiser and train step), `loop` (one run's loop, its epoch
ends and stops), `control` (the run directory's lock, resume checks, restarts).

State, step and loop; everything else lives in its own module: batches in
`data/pipeline.py` (grain), evaluation in `eval_lib.py`, devices and multi-host start-up in
`sharding.py`, logs in `metric_writer.py`, run directories in `checkpoints.py`.

* `TrainState` + `make_optimizer` + `create_train_state`.
* `train_step(state, batch, *, model, config)`: pure; `compile_train_step` jit-compiles it
  once over the 1-axis ('data',) device mesh: the batch sharded along the batch axis, the
  state replicated and donated; `compiled_train_step` is that program compiled for a state
  and a batch shape, once per model and config (`config_lib.program_key`). XLA computes
  BatchNorm statistics and gradients over the *global* batch (no `axis_name`), so 1 device,
  N devices and N processes give the same step.
* The loop reads this process's rows of each global batch from the grain pipeline; the
  iterator's state is saved in every checkpoint, so a resumed run sees exactly the batches
  the uninterrupted one would have seen (bitwise-equal parameters on the same machine).
* After each epoch (`train.eval_every_epochs`) the test split is scored by `eval_lib` (with
  the parallax control for stereo variants, `eval.parallax_control`), and the authors'
  collapse check predicts `train.collapse_samples` training samples.

Start-up (`train_once`): the run directory's training lock (`run_lock`: one run per
directory); a resume's config compared with the saved one (`config_diff`: a change to what is
trained is refused unless accepted); then the precedence of `restore_or_init`: resume from
`workdir/checkpoints` if it holds a complete step; else `config.init_from` (params and
batch_stats of another run directory, fresh optimizer); else a fresh initialisation from
`config.seed`.

Stopping (`preemption`): SIGTERM or SIGINT during the loop finishes the step in flight (or
cuts an evaluation short), saves that step with the data position, waits until it is on disk
and raises `preemption.Preempted` (exit status 143 / 130). A cut epoch end is marked in
`epoch_end_pending.json` and run first by the resume.
"""
from __future__ import annotations

from sbevnet_jax.metric_writer import MetricWriter
from sbevnet_jax.training.control import (
  check_resume,
  lock_run_dir,
  train_and_evaluate,
  train_once,
)
from sbevnet_jax.training.loop import (
  COLLAPSED_FILE,
  PENDING_FILE,
  NonFiniteError,
  Run,
  TrainingCollapsed,
  check_collapse,
  compile_step,
  log_eval,
  setup_run,
  train_loop,
)
from sbevnet_jax.training.state import (
  TrainState,
  compile_train_step,
  compiled_train_step,
  create_train_state,
  init_state,
  learning_rate,
  make_optimizer,
  restore_or_init,
  save_state,
  train_step,
)

__all__ = [
  "COLLAPSED_FILE",
  "MetricWriter",
  "NonFiniteError",
  "PENDING_FILE",
  "Run",
  "TrainState",
  "TrainingCollapsed",
  "check_collapse",
  "check_resume",
  "compile_step",
  "compile_train_step",
  "compiled_train_step",
  "create_train_state",
  "init_state",
  "learning_rate",
  "lock_run_dir",
  "log_eval",
  "make_optimizer",
  "restore_or_init",
  "save_state",
  "setup_run",
  "train_and_evaluate",
  "train_loop",
  "train_once",
  "train_step",
]
