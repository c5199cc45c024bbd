"""The training loop of one run: `setup_run` (model, data, mesh, checkpoints, logs),
`compile_step` (its compiled train step), the loop over steps with its epoch ends
(evaluation, the authors' collapse check), non-finite and data errors, and stopping on a
signal."""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np
import tqdm
from absl import logging

from sbevnet_jax import (
  checkpoints,
  eval_lib,
  fileio,
  geometry,
  metrics,
  models,
  preemption,
  sharding,
  validate,
  viz,
)
from sbevnet_jax.data import authors_format, pipeline
from sbevnet_jax.metric_writer import MetricWriter
from sbevnet_jax.training.state import (
  TrainState,
  compiled_train_step,
  save_state,
)

COLLAPSED_FILE = "COLLAPSED.json"
PENDING_FILE = "epoch_end_pending.json"   # a stop cut the epoch end (evaluation) of this step


class NonFiniteError(FloatingPointError):
  """A non-finite loss or gradient norm; the state of the step before it is kept."""


class TrainingCollapsed(RuntimeError):  # noqa: N818 (a public name: an outcome, not a bug)
  """The authors' collapse check fired: one class covers most predicted BEV cells."""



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
  writer: MetricWriter
  mngr: Any
  step_fn: Any = None        # the compiled train step (`compile_step`)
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
             writer=MetricWriter(run_dir, resume_step=mngr.latest_step() or 0,
                                 enabled=sharding.is_main_process(), config=config),
             mngr=mngr)


def compile_step(run: Run, state: TrainState, sample: Mapping[str, Any]) -> None:
  """Sets the run's compiled train step (`compiled_train_step`)."""
  t0 = time.time()
  run.step_fn = compiled_train_step(run.model, run.config, run.mesh, state, sample)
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
