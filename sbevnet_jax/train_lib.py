"""The SBEVNet training loop as a library: `train_and_evaluate(config, workdir)`.

State, step and loop; everything else lives in its own module: batches in
`data/pipeline.py` (grain), evaluation in `eval_lib.py`, devices and multi-host start-up in
`sharding.py`, logs in `metric_writer.py`, run directories in `checkpoints.py`.

* `TrainState` + `make_optimizer` + `create_train_state`.
* `train_step(state, batch, *, model, config)`: pure; `compile_train_step` jit-compiles it
  once over the 1-axis ('data',) device mesh: the batch sharded along the batch axis, the
  state replicated and donated. XLA computes BatchNorm statistics and gradients over the
  *global* batch (no `axis_name`), so 1 device, N devices and N processes give the same step.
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

import contextlib
import dataclasses
import functools
import json
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm
from absl import logging
from jax.experimental import multihost_utils

from sbevnet_jax import (
  checkpoints,
  config_diff,
  config_lib,
  eval_lib,
  fileio,
  geometry,
  losses,
  metrics,
  models,
  preemption,
  run_lock,
  sharding,
  validate,
  viz,
)
from sbevnet_jax.data import authors_format, pipeline
from sbevnet_jax.metric_writer import MetricWriter

COLLAPSED_FILE = "COLLAPSED.json"
PENDING_FILE = "epoch_end_pending.json"   # a stop cut the epoch end (evaluation) of this step


class NonFiniteError(FloatingPointError):
  """A non-finite loss or gradient norm; the state of the step before it is kept."""


class TrainingCollapsed(RuntimeError):  # noqa: N818 (a public name: an outcome, not a bug)
  """The authors' collapse check fired: one class covers most predicted BEV cells."""


# ----------------------------------------------------------------------------- state, optimiser


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array
  tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)

  @property
  def variables(self) -> dict:
    return {"params": self.params, "batch_stats": self.batch_stats}


def learning_rate(config: ml_collections.ConfigDict) -> Callable[[Any], Any]:
  """The schedule: constant `optim.lr` (the authors' Adam without decay)."""
  return optax.constant_schedule(float(config.optim.lr))


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Adam(lr, b1, b2), with global-norm clipping first when `optim.grad_clip > 0`."""
  o = config.optim
  adam = optax.adam(learning_rate(config), b1=float(o.b1), b2=float(o.b2))
  if float(o.grad_clip) > 0:
    return optax.chain(optax.clip_by_global_norm(float(o.grad_clip)), adam)
  return adam


def create_train_state(variables: Mapping, tx: optax.GradientTransformation,
                       rng: jax.Array) -> TrainState:
  params = variables["params"]
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                    rng=rng, tx=tx)


# ----------------------------------------------------------------------------- train step


def train_step(state: TrainState, batch: Mapping[str, jax.Array], *, model: Any,
               config: ml_collections.ConfigDict) -> tuple[TrainState, dict]:
  """One optimiser step on a (global) batch; pure, no host transfers.

  A non-finite loss or gradient norm leaves the state unchanged (metrics['finite'] = 0), so the
  host can stop with the last good state and checkpoints intact.
  """
  def loss_fn(params):
    variables = {"params": params, "batch_stats": state.batch_stats}
    (log_probs, aux), new_vars = model.apply(variables, batch, train=True,
                                             mutable=["batch_stats"])
    loss, parts = losses.sbevnet_loss(log_probs, aux, batch, config)
    return loss, (parts, new_vars["batch_stats"])

  (loss, (parts, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  grad_norm = optax.tree.norm(grads)
  finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
  new = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                      opt_state=opt_state)
  keep = lambda n, o: jnp.where(finite, n, o)
  new = jax.tree.map(keep, new, state.replace(step=state.step + 1))
  metrics = dict(parts, loss=loss, grad_norm=grad_norm, param_norm=optax.tree.norm(params),
                 update_norm=optax.tree.norm(updates), lr=learning_rate(config)(state.step),
                 finite=finite.astype(jnp.float32))
  return new, metrics


def compile_train_step(model: Any, config: ml_collections.ConfigDict, mesh):
  """`train_step` jitted once: batch sharded over 'data', state replicated and donated."""
  rep = sharding.replicated(mesh)
  step = functools.partial(train_step, model=model, config=config)
  return jax.jit(step, in_shardings=(rep, sharding.batch_sharding(mesh)),
                 out_shardings=(rep, rep), donate_argnums=(0,))


# ----------------------------------------------------------------------------- restore / init


def _zeros_like_batch(sample: Mapping[str, np.ndarray]) -> dict:
  return {k: np.zeros((1,) + np.shape(v), np.asarray(v).dtype) for k, v in sample.items()}


def init_state(model: Any, config: ml_collections.ConfigDict, sample: Mapping, mesh,
               tx: optax.GradientTransformation) -> TrainState:
  """A fresh replicated state from `config.seed` (the same on every process).

  The zero batch is an argument of the jitted init, not a closure constant: as a constant, XLA
  would constant-fold the whole forward pass at compile time (minutes on a CPU).
  """
  rep = sharding.replicated(mesh)
  dummy = sharding.put_replicated(_zeros_like_batch(sample), mesh)
  rng = sharding.put_replicated(np.asarray(jax.random.PRNGKey(int(config.seed))), mesh)

  def init(r, batch):
    init_rng, state_rng = jax.random.split(r)
    variables = model.init(init_rng, batch, train=False)
    return create_train_state(variables, tx, state_rng)

  return sharding.aot_compile(jax.jit(init, out_shardings=rep), rng, dummy,
                              opt_level=0)(rng, dummy)


def _train_items(state: TrainState) -> dict:
  return {"opt_state": state.opt_state, "rng": state.rng, "step": state.step}


def save_state(mngr, state: TrainState, meta: Mapping) -> None:
  checkpoints.save(mngr, int(jax.device_get(state.step)), variables=state.variables,
                   train=_train_items(state), meta=meta)


def restore_or_init(mngr, model: Any, config: ml_collections.ConfigDict, sample: Mapping,
                    mesh, tx: optax.GradientTransformation) -> tuple[TrainState, str, dict]:
  """Precedence: resume from this run's checkpoints > `config.init_from` > fresh init.
  Returns (state, how, the resumed checkpoint's meta or {})."""
  state = init_state(model, config, sample, mesh, tx)
  found = checkpoints.restore_latest_good(mngr, str(os.path.dirname(str(mngr.directory))),
                                          variables=state.variables, train=_train_items(state))
  if found is not None:
    step, variables, train, meta = found
    state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"],
                          opt_state=train["opt_state"], rng=train["rng"], step=train["step"])
    return state, f"resumed from step {step}", meta
  if config.init_from:
    variables, src_step = checkpoints.restore_variables(config.init_from)
    checkpoints.check_structure(variables["params"], state.params,
                                f"config.init_from={config.init_from!r}",
                                f"; check config.model in {config.init_from}/config.json")
    variables = sharding.put_replicated(variables, mesh)
    state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"],
                          opt_state=jax.jit(tx.init, out_shardings=sharding.replicated(mesh))(
                              variables["params"]))
    return state, f"initialised from {config.init_from} (step {src_step})", {}
  return state, f"fresh initialisation (seed {config.seed})", {}


# ----------------------------------------------------------------------------- the run


@dataclasses.dataclass
class Run:
  """Everything one training run holds besides the state (built once by `setup_run`)."""
  config: ml_collections.ConfigDict
  run_dir: str
  model: Any
  mesh: Any
  train_source: Any          # the whole train split
  subset: Any                # the part of it this run trains on (`train_fraction`)
  test_source: Any
  steps_per_epoch: int
  total_steps: int
  step_fn: Any
  writer: MetricWriter
  mngr: Any
  data_iter: Any = None
  last_saved: int = -1
  stops: preemption.StopSignals | None = None   # installed around the training loop

  def save(self, state: TrainState, step: int) -> None:
    """Checkpoints `state` (at `step`, with the data iterator's position) unless saved."""
    if step != self.last_saved:
      save_state(self.mngr, state, _meta(self, step))
      self.last_saved = step

  def interrupt_point(self) -> None:
    """In an evaluation's per-batch callback: `EvalInterrupted` once a stop is requested."""
    if self.stops is not None:
      self.stops.interrupt_point()


def setup_run(config: ml_collections.ConfigDict, run_dir: str, *, model: Any = None,
              sources: tuple[Any, Any] | None = None) -> Run:
  """Model, data, mesh, step function, checkpoint manager and writer of one run; validates
  the config (`validate.check_config`: every field, the network, the batch against the
  devices), then the data (every listed file present, the first sample of each split
  decodes) before anything is written or compiled."""
  mesh = sharding.make_mesh()
  validate.check_config(config, training=True, model=model is None, mesh=mesh)
  model = models.build_model(config) if model is None else model
  if sources is None:
    sources = (pipeline.open_split(config, "train"), pipeline.open_split(config, "test"))
  train_source, test_source = sources
  gb = int(config.optim.batch_size)
  validate.check_batch_fits(config, len(train_source))
  for split, source in (("train", train_source), ("test", test_source)):
    if len(source) == 0:
      raise authors_format.DatasetError("the split has no samples", split=split,
                                        path=config.data.get("dataset_json") or None)
    source[0]             # the first sample decodes (sizes, label ids): before anything is written

  indices = pipeline.train_subset(config, len(train_source))
  spe = pipeline.steps_per_epoch(len(indices), gb)
  total = int(config.optim.num_epochs) * spe
  mngr = checkpoints.make_manager(run_dir, keep=int(config.train.keep_checkpoints))
  if sharding.is_main_process():
    checkpoints.save_config(run_dir, config)
  return Run(config=config, run_dir=run_dir, model=model, mesh=mesh, train_source=train_source,
             subset=pipeline.Subset(train_source, indices), test_source=test_source,
             steps_per_epoch=spe, total_steps=total,
             step_fn=compile_train_step(model, config, mesh),
             writer=MetricWriter(run_dir, resume_step=mngr.latest_step() or 0,
                                 enabled=sharding.is_main_process(), config=config),
             mngr=mngr)


def compile_step(run: Run, state: TrainState, sample: Mapping[str, Any]) -> None:
  """Replaces the jitted train step by its compiled form (once per run)."""
  opt = int(run.config.train.get("xla_opt_level", -1))
  t0 = time.time()
  batch = sharding.abstract_batch(sample, int(run.config.optim.batch_size), run.mesh)
  run.step_fn = sharding.aot_compile(run.step_fn, state, batch, opt_level=opt)
  logging.info("compiled the train step in %.1f s", time.time() - t0)


def _meta(run: Run, step: int) -> dict:
  epoch, batch_in_epoch = divmod(step, run.steps_per_epoch)
  meta = dict(epoch=epoch, batch_in_epoch=batch_in_epoch, seed=int(run.config.seed),
              name=run.config.name, total_steps=run.total_steps, saved_at=time.time())
  if run.data_iter is not None:
    meta["data"] = pipeline.train_state_record(
        run.data_iter, int(run.config.data.get("num_workers", 0)), step)
  return meta


# ----------------------------------------------------------------------------- evaluation


def log_eval(run: Run, step: int, variables: Any) -> dict:
  """Periodic evaluation on the test split (`eval_lib`, the authors' protocol): per-class
  IoU, mIoU, the stereo gain of the parallax control, and a few pictures."""
  c = run.config
  images, n_images = [], int(c.train.get("log_images", 3))

  def keep(batch, preds):
    run.interrupt_point()
    for i in np.flatnonzero(batch["valid"]):
      if len(images) < n_images:
        images.append({k: batch[k][i] for k in ("left", "ipm_rgb", "label", "mask")
                       if k in batch} | {"pred": preds[0, i]})

  res = eval_lib.evaluate_source([run.model], [variables], c, run.test_source,
                                 limit=int(c.eval.get("max_samples", 0)) or None, on_batch=keep,
                                 parallax_control=bool(c.eval.get("parallax_control", True)),
                                 mesh=run.mesh, desc=f"eval @ {step}")
  name = res.names[0]
  out = metrics.flat_metrics(res.split_confusion(0), res.class_ids)
  cm = res.split_confusion(0)
  out["accuracy"] = float(np.trace(cm[:-1]) / max(cm.sum(), 1))
  if name in res.controls:
    gain = eval_lib.stereo_gain(res.metrics(name), res.metrics(res.controls[name]))
    out["stereo_gain/miou"] = gain["miou"]
    out.update({f"stereo_gain/iou/{k}": v for k, v in gain["iou"].items()})
  run.writer.scalars(step, {f"eval/{k}": v for k, v in out.items()})
  if sharding.is_main_process() and images:
    _log_pictures(run, step, images)
  return out


def _log_pictures(run: Run, step: int, images: Sequence[Mapping]) -> None:
  class_ids = dict(run.config.eval.class_ids)
  palette = viz.palette_for(class_ids)
  folder = os.path.join(run.run_dir, "images")
  os.makedirs(folder, exist_ok=True)
  for i, s in enumerate(images):
    pic = viz.panel(s["left"], s.get("ipm_rgb"), s["label"], s["pred"], s["mask"], class_ids,
                    palette, grid=geometry.BEVGrid.from_config(run.config.geometry), height=160,
                    title=f"test sample {i}, step {step}")
    run.writer.image(step, f"eval/prediction_{i}", pic)
    viz.save_png(os.path.join(folder, f"step{step:07d}_sample{i}.png"), pic)


def check_collapse(run: Run, step: int, variables: Any) -> None:
  """The authors' check on the first `train.collapse_samples` training samples (eval mode)."""
  c = run.config
  n = min(int(c.train.get("collapse_samples", 100)), len(run.subset))
  hist = np.zeros((int(c.model.n_classes),), np.int64)

  def count(batch, preds):
    run.interrupt_point()
    hist[:] += metrics.class_histogram(preds[0], batch["valid"], len(hist))

  eval_lib.evaluate_source([run.model], [variables], c, run.subset, limit=n, on_batch=count,
                           mesh=run.mesh, desc="collapse check")
  threshold = float(c.train.get("collapse_threshold", 0.85))
  collapsed, cls, frac = metrics.is_collapsed(hist, threshold)
  run.writer.scalars(step, {"train/max_class_fraction": frac})
  if collapsed:
    info = {"step": step, "seed": int(c.seed), "class": cls, "fraction": frac}
    if sharding.is_main_process():
      fileio.atomic_write_json(os.path.join(run.run_dir, COLLAPSED_FILE), info)
    raise TrainingCollapsed(
        f"training collapsed at step {step} (seed {c.seed}): class {cls} takes {frac:.1%} of "
        f"the predicted BEV cells on {n} training samples (threshold {threshold:.0%}); "
        "restart with another seed, or set --config.train.restart_on_collapse=True to do so "
        "automatically")
  logging.info("collapse check at step %d: largest class %d at %.1f%% (fine)", step, cls,
               100 * frac)


def _summary(m: Mapping[str, float]) -> str:
  """A progress line in percent: 'mIoU 47.12% (road 70.1, ..., stereo gain +3.20)'."""
  parts = [f"{k[4:]} {100 * v:.1f}" for k, v in m.items() if k.startswith("iou/")]
  if "stereo_gain/miou" in m:
    parts.append(f"stereo gain {100 * m['stereo_gain/miou']:+.2f}")
  return f"mIoU {100 * m['miou']:.2f}% ({', '.join(parts)})"


# ----------------------------------------------------------------------------- the loop


def _scalar_means(history: Sequence[Mapping[str, Any]]) -> dict:
  host = jax.device_get(list(history))
  return {f"train/{k}": float(np.mean([h[k] for h in host])) for k in host[0]}


def _raise_if_nonfinite(run: Run, step: int, metrics: Mapping) -> None:
  if float(jax.device_get(metrics["finite"])) < 1.0:
    run.mngr.wait_until_finished()
    m = jax.device_get(metrics)
    raise NonFiniteError(
        f"non-finite loss or gradient at step {step} (loss {m['loss']}, grad norm "
        f"{m['grad_norm']}); the update was not applied; last good checkpoint: step "
        f"{run.mngr.latest_step()} in {checkpoints.checkpoint_dir(run.run_dir)}")


def _stopped_by_data(run: Run, step: int, e: authors_format.DatasetError
                     ) -> authors_format.DatasetError:
  """A bad file found mid-run: finish the pending save (the state it holds is good) and say
  where training stopped and which checkpoint a rerun resumes from. Nothing is saved now."""
  checkpoints.wait(run.mngr)
  latest = run.mngr.latest_step()
  resume = (f"the latest checkpoint is step {latest}, which a rerun resumes from"
            if latest is not None else "no checkpoint was saved yet")
  return authors_format.DatasetError(
      f"{e.reason}; training stopped before step {step + 1} (nothing saved after it; {resume}); "
      f"fix the file (python -m sbevnet_jax.data.check {run.config.data.dataset_json} lists "
      "every bad one)", split=e.split, index=e.index, key=e.key, path=e.path)


def _epoch_end(run: Run, done: int, state: TrainState) -> dict:
  """After the last step of an epoch: the evaluation (`train.eval_every_epochs`, and always
  after the last epoch) and the collapse check; returns the evaluation's metrics ({} if none).
  A stop requested meanwhile (single process) raises `preemption.EvalInterrupted`."""
  c = run.config
  epoch, out = done // run.steps_per_epoch, {}
  if epoch % int(c.train.eval_every_epochs) == 0 or done == run.total_steps:
    out = log_eval(run, done, state.variables)
    tqdm.tqdm.write(f"epoch {epoch} step {done}: {_summary(out)}")
  if c.train.check_degenerate:
    check_collapse(run, done, state.variables)
  return out


def _preempted(run: Run, state: TrainState, done: int, step_metrics: Mapping | None, *,
               epoch_end_pending: bool) -> preemption.Preempted:
  """A stop after step `done`: saves it (unless saved; never past a non-finite step), marks
  its epoch end as still to do when it was cut, waits until the step is committed and on disk,
  logs where and how to resume; returns the `Preempted` to raise."""
  if step_metrics is not None:
    _raise_if_nonfinite(run, done - 1, step_metrics)
  run.save(state, done)
  checkpoints.wait(run.mngr, done)
  checkpoints.make_durable(run.run_dir, done)
  if epoch_end_pending and sharding.is_main_process():
    fileio.atomic_write_json(os.path.join(run.run_dir, PENDING_FILE), {"step": int(done)})
  name, signum = run.stops.signal_name, run.stops.signum
  msg = (f"{name}: saved step {done} to {checkpoints.step_dir(run.run_dir, done)} and stopped "
         f"(exit status {preemption.exit_status(signum)}); run the same command again to "
         f"resume from step {done} (or: python train.py --config={run.run_dir} "
         f"--workdir={run.run_dir})")
  logging.warning(msg)
  return preemption.Preempted(signum, done, msg)


def _stopped_before_training(run: Run, start: int) -> preemption.Preempted:
  """A stop requested before the first new step: nothing to save."""
  name, signum = run.stops.signal_name, run.stops.signum
  latest = run.mngr.latest_step()
  where = (f"the latest checkpoint is step {latest}, which the same command resumes from"
           if latest is not None else "no checkpoint exists yet; the same command starts afresh")
  msg = (f"{name}: stopped before training step {start + 1} (nothing new to save: {where}; "
         f"exit status {preemption.exit_status(signum)})")
  logging.warning(msg)
  return preemption.Preempted(signum, latest, msg)


def _take_pending_epoch_end(run: Run, start: int) -> bool:
  """Whether a stop cut the epoch end (evaluation, collapse check) of step `start`, which
  this run resumes from; the marker of another step is dropped."""
  path = os.path.join(run.run_dir, PENDING_FILE)
  if not os.path.exists(path):
    return False
  try:
    with open(path) as f:
      step = int(json.load(f)["step"])
  except (OSError, ValueError, KeyError, TypeError):
    step = -1
  if step != start:
    sharding.barrier("pending-epoch-end")        # every process has read it before it goes
    if sharding.is_main_process():
      os.remove(path)
    return False
  return True


def _done_pending_epoch_end(run: Run) -> None:
  sharding.barrier("pending-epoch-end-done")
  if sharding.is_main_process():
    with contextlib.suppress(FileNotFoundError):
      os.remove(os.path.join(run.run_dir, PENDING_FILE))


def train_loop(run: Run, state: TrainState, start: int, stop: int) -> tuple[TrainState, dict]:
  """Steps [start, stop): log, checkpoint, evaluate and check for collapse on schedule. A
  stop signal (`run.stops`) ends it after the step in flight: that step is saved and
  `preemption.Preempted` raised."""
  c, spe = run.config, run.steps_per_epoch
  log_every, ckpt_every = int(c.train.log_every), int(c.train.checkpoint_every)
  guard = c.train.get("transfer_guard", "disallow")
  history, prev, eval_metrics, t_log = [], None, {}, time.time()
  bar = tqdm.tqdm(total=run.total_steps, initial=start, desc=c.name, dynamic_ncols=True,
                  disable=not sharding.is_main_process())
  for step in range(start, stop):
    try:
      local = next(run.data_iter)
    except authors_format.DatasetError as e:
      raise _stopped_by_data(run, step, e) from e
    batch = sharding.shard_batch(local, run.mesh)
    with jax.transfer_guard(guard):
      state, step_metrics = run.step_fn(state, batch)
    if prev is not None:
      _raise_if_nonfinite(run, step - 1, prev)
    prev, done = step_metrics, step + 1
    history.append(step_metrics)
    bar.update(1)
    stopping = run.stops is not None and run.stops.should_stop(done)   # all processes agree
    if done % log_every == 0 or done == stop or stopping:
      _raise_if_nonfinite(run, step, step_metrics)
      scalars = _scalar_means(history)
      scalars["train/steps_per_second"] = len(history) / max(time.time() - t_log, 1e-9)
      run.writer.scalars(done, scalars)
      bar.set_postfix(loss=f"{scalars['train/loss']:.4f}",
                      sps=f"{scalars['train/steps_per_second']:.2f}")
      history, t_log = [], time.time()
    if done % ckpt_every == 0:
      _raise_if_nonfinite(run, step, step_metrics)   # never save past a skipped step
      run.save(state, done)
    if stopping:
      bar.close()
      raise _preempted(run, state, done, step_metrics, epoch_end_pending=done % spe == 0)
    if done % spe == 0:
      try:
        eval_metrics = _epoch_end(run, done, state) or eval_metrics
      except preemption.EvalInterrupted:
        bar.close()
        raise _preempted(run, state, done, step_metrics, epoch_end_pending=True) from None
  bar.close()
  if prev is not None:
    _raise_if_nonfinite(run, stop - 1, prev)
  return state, eval_metrics


def _close(run: Run, quiet: bool) -> None:
  """Stops the data workers, completes pending saves and closes the logs. `quiet` (an error
  is already on its way out): a second failure here is logged, not raised over it."""
  for close in (getattr(run.data_iter, "close", None), run.mngr.close, run.writer.close):
    if close is None:
      continue
    try:
      close()
    except Exception as e:
      if not quiet:
        raise
      logging.warning("while stopping after an error: %s: %s", type(e).__name__, e)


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
