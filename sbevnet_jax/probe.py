"""Trains a disparity head on a trained run's frozen cost volume and scores its depth.

The disparity probe (the paper's "3D feature volume analysis"): how much depth a trained
model's cost volume holds, although it was trained for the BEV layout only.

  python -m sbevnet_jax.probe --checkpoint DIR [--out OUT_DIR] [--steps N] [--lr 1e-3]
      [--dataset_json PATH]

`run_probe(run_dir, steps=...)` restores a trained run, freezes everything up to the refined
cost volume (`aux['cost_refined']` [B, D, H/4, W/4, C], an eval-mode forward: BatchNorm uses
the run's running statistics, and the volume is under `jax.lax.stop_gradient`), trains a fresh
`models.disparity.DisparityHead` on it with Adam on the training split's ground-truth
`disparity`, whatever depth signal trained the run (smooth-L1
over the pixels with known disparity, 0 < d < max_disp), sets the head's BatchNorm statistics
to their mean over a few training batches (`precise_bn_stats`), then scores the head on the
test split:

  epe       mean |pred - true| (px) over the pixels with known disparity
  bad3_pct  the 3-pixel error as the paper (and PSMNet) report it: percent of those pixels
            whose error exceeds 3 px
  d1_pct    KITTI's D1: percent whose error exceeds 3 px AND 5% of the true disparity

"Known" is 0 < d < max_disp in training and in the scores (the head cannot output more than
max_disp - 1; `known_outside_range_pct` reports how many known pixels that leaves out).
Results and settings go to `<out>/probe.json`. Batches come from the data package's grain
pipeline; the probe step and the evaluation step are each compiled once.
"""
from __future__ import annotations

import collections
import os
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from absl import app, flags, logging

from sbevnet_jax import checkpoints, cli, errors, fileio, losses, models
from sbevnet_jax.data import pipeline
from sbevnet_jax.models.disparity import DisparityHead
from sbevnet_jax.models.layers import BN_MOMENTUM

PROBE_FILE = "probe.json"
TRACE_COUNTS: collections.Counter = collections.Counter()   # tests: traces of the jitted steps


# ----------------------------------------------------------------------------- metrics


def disparity_error_sums(pred: jax.Array, target: jax.Array, max_disp: int,
                         valid: jax.Array | None = None) -> dict:
  """Per-batch sums behind the probe's scores (one division at the end, `disparity_metrics`).

  Args:
    pred, target: float [B, H, W] disparities (px); target 0 = unknown.
    max_disp: targets >= max_disp are not scored.
    valid: optional bool [B]: False for eval padding samples.
  Returns:
    float32 scalars: n_known, abs_err (sum |pred - target|), bad3 (error > 3 px), d1 (error
    > 3 px and > 5% of the target), n_known_any (target > 0, in range or not).
  """
  target = target.astype(jnp.float32)
  known = losses.known_disparity(target, max_disp)
  any_known = target > 0
  if valid is not None:
    keep = valid.astype(bool)[:, None, None]
    known, any_known = known & keep, any_known & keep
  err = jnp.abs(pred.astype(jnp.float32) - target)
  bad3 = known & (err > 3.0)
  d1 = bad3 & (err > 0.05 * target)
  f = lambda m: jnp.sum(m.astype(jnp.float32))
  return {"n_known": f(known), "abs_err": jnp.sum(jnp.where(known, err, 0.0)), "bad3": f(bad3),
          "d1": f(d1), "n_known_any": f(any_known)}


def disparity_metrics(sums: Mapping[str, float]) -> dict:
  """{'epe', 'bad3_pct', 'd1_pct', 'known_outside_range_pct', 'n_pixels'} from summed
  `disparity_error_sums`; NaN scores when no pixel was scored."""
  n = float(sums["n_known"])
  nan = float("nan")
  return {"epe": float(sums["abs_err"]) / n if n else nan,
          "bad3_pct": 100.0 * float(sums["bad3"]) / n if n else nan,
          "d1_pct": 100.0 * float(sums["d1"]) / n if n else nan,
          "known_outside_range_pct": (100.0 * (1.0 - n / float(sums["n_known_any"]))
                                      if float(sums["n_known_any"]) else nan),
          "n_pixels": int(n)}


# ----------------------------------------------------------------------------- the probe


def model_inputs(batch: Mapping[str, Any]) -> dict:
  return {k: batch[k] for k in models.INPUT_KEYS if k in batch}


def frozen_volume(model: Any, variables: Mapping, batch: Mapping[str, Any]) -> jax.Array:
  """The trained model's refined cost volume [B, D, H/4, W/4, C], eval mode, no gradient.

  Only `cost_refined` is used, so jit drops the rest of the forward pass (BEV branches, head).
  """
  _, aux = model.apply(variables, model_inputs(batch), train=False)
  if "cost_refined" not in aux:
    raise errors.UserInputError(f"model variant {model.spec.variant!r} has no refined cost volume "
                     "(aux['cost_refined']) to probe")
  return jax.lax.stop_gradient(aux["cost_refined"].astype(jnp.float32))


def probe_loss(head_params: Any, head_stats: Any, variables: Mapping, batch: Mapping, *,
               model: Any, head: DisparityHead) -> tuple[jax.Array, tuple[dict, Any]]:
  """Smooth-L1 of the probe head on the frozen volume; ((l1), ({'disp_l1', 'disp_epe'},
  new head batch_stats))."""
  vol = frozen_volume(model, variables, batch)
  (pred, _), new = head.apply({"params": head_params, "batch_stats": head_stats}, vol,
                              train=True, mutable=["batch_stats"])
  l1, epe, _ = losses.disparity_loss(pred, batch["disparity"], head.max_disp)
  return l1, ({"disp_l1": l1, "disp_epe": epe}, new["batch_stats"])


def make_probe_step(model: Any, head: DisparityHead, tx: optax.GradientTransformation):
  """Jitted `step(head_state, variables, batch) -> (head_state, metrics)`; head_state =
  (params, batch_stats, opt_state), donated. Only the head's parameters are differentiated."""
  def step(head_state, variables, batch):
    TRACE_COUNTS["probe_step"] += 1
    params, stats, opt_state = head_state
    (_, (metrics, stats)), grads = jax.value_and_grad(
        probe_loss, has_aux=True)(params, stats, variables, batch, model=model, head=head)
    updates, opt_state = tx.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), stats, opt_state), metrics

  return jax.jit(step, donate_argnums=(0,))


def make_bn_stats_fn(model: Any, head: DisparityHead):
  """Jitted `f(params, stats, variables, batch) -> this batch's BatchNorm statistics` of the
  head: with the running values zeroed, one train-mode update leaves (1 - BN_MOMENTUM) x the
  batch's mean and (unbiased) variance, so dividing gives them exactly."""
  def bn_stats(params, stats, variables, batch):
    TRACE_COUNTS["probe_bn"] += 1
    zero = jax.tree.map(jnp.zeros_like, stats)
    _, new = head.apply({"params": params, "batch_stats": zero},
                        frozen_volume(model, variables, batch), train=True,
                        mutable=["batch_stats"])
    return jax.tree.map(lambda x: x / (1.0 - BN_MOMENTUM), new["batch_stats"])

  return jax.jit(bn_stats)


def precise_bn_stats(bn_fn, params, stats, variables, batches) -> Any:
  """The head's running BatchNorm statistics replaced by their mean over `batches` ("precise
  BN"). The exponential average of training starts at (mean 0, var 1), which lingers for
  ~log(var)/log(0.9) steps when the head's activations are small (an untrained or weakly
  trained volume; var 1e-6 takes ~130 steps); its eval-mode output is then wrong although
  its training loss is low. The head has one BatchNorm (on the first convolution), so this is
  exact for it."""
  acc, n = None, 0
  for batch in batches:
    out = jax.device_get(bn_fn(params, stats, variables, batch))
    acc = out if acc is None else jax.tree.map(np.add, acc, out)
    n += 1
  if n == 0:
    return stats
  return jax.tree.map(lambda a: jnp.asarray(a / n, jnp.float32), acc)


def make_eval_step(model: Any, head: DisparityHead):
  """Jitted `evaluate(head_vars, variables, batch) -> disparity_error_sums` (eval mode)."""
  def evaluate(head_vars, variables, batch):
    TRACE_COUNTS["probe_eval"] += 1
    pred, _ = head.apply(head_vars, frozen_volume(model, variables, batch), train=False)
    return disparity_error_sums(pred, batch["disparity"], head.max_disp, batch.get("valid"))

  return jax.jit(evaluate)


def _require_disparity(source: Any, split: str) -> None:
  if not getattr(source, "has_disparity", False):
    raise errors.UserInputError(
        f"the disparity probe needs the dataset key 'disparity' (left disparity PNGs), but "
        f"split {split!r} of {getattr(source, 'dataset_json', source)!r} does not list it; "
        "use a dataset that has it (the synthetic generator writes it) or pass "
        "--dataset_json / dataset_json=")


def _to_device(batch: Mapping[str, np.ndarray], keys) -> dict:
  return {k: jnp.asarray(batch[k]) for k in keys if k in batch}


def run_probe(run_dir: str, *, steps: int = 1000, out_dir: str | None = None,
              lr: float = 1e-3, batch_size: int | None = None, eval_batch_size: int | None = None,
              eval_max_samples: int | None = None, seed: int = 0, ckpt_step: int | None = None,
              dataset_json: str | None = None, log_every: int = 100,
              bn_batches: int = 20) -> dict:
  """Trains a disparity head on the frozen refined volume of `run_dir` and scores it.

  Args:
    run_dir: a run directory (train.py, or `checkpoints.save_for_inference`).
    steps: Adam steps on training batches.
    out_dir: where probe.json goes (default `<run_dir>/probe`).
    lr: Adam learning rate (betas 0.9, 0.999).
    batch_size: training batch (default the run's `optim.batch_size`).
    eval_batch_size: test batch (default the run's `eval.batch_size`).
    eval_max_samples: score only the first N test samples (default / 0: all).
    seed: the head's initialisation and the batch order.
    ckpt_step: checkpoint step (default the latest).
    dataset_json: read another dataset than the run's `data.dataset_json`.
    log_every: training metrics are averaged and logged every this many steps.
    bn_batches: after training, the head's BatchNorm statistics are the mean over this many
      training batches (`precise_bn_stats`; 0 keeps the running averages).
  Returns:
    What probe.json holds: the test scores ('epe', 'bad3_pct', 'd1_pct', ...), the training
    curve ('history'), timings ('seconds_per_100_steps', ...) and the settings.
  """
  if steps < 1:
    raise errors.UserInputError(f"run_probe: steps={steps} must be at least 1")
  t_start = time.time()
  config, variables = checkpoints.restore_for_inference(run_dir, ckpt_step)
  if dataset_json:
    config.data.dataset_json = dataset_json
  config.loss.disparity_key = "disparity"   # scored against the ground truth, whatever trained
  model = models.build_model(config)
  if not model.spec.uses_stereo:
    raise errors.UserInputError(
        f"{run_dir}: model.variant={model.spec.variant!r} has no cost volume; the "
                     "disparity probe needs a stereo variant")
  train_src = pipeline.open_split(config, "train")
  test_src = pipeline.open_split(config, "test")
  _require_disparity(train_src, "train")
  _require_disparity(test_src, "test")
  max_disp = int(config.geometry.max_disp)
  head = DisparityHead(max_disp, int(config.model.refine_channels))
  bs = int(batch_size or config.optim.batch_size)
  ebs = int(eval_batch_size or config.eval.batch_size)
  keys = models.INPUT_KEYS + ("disparity",)

  vol_shape = jax.eval_shape(
      lambda v, b: frozen_volume(model, v, b), variables,
      {k: jax.ShapeDtypeStruct((bs,) + np.shape(a), np.asarray(a).dtype)
       for k, a in train_src[0].items() if k in keys})
  head_vars = models.module_init(head, int(seed), vol_shape, train=False)
  tx = optax.adam(float(lr), b1=0.9, b2=0.999)
  state = (head_vars["params"], head_vars["batch_stats"], tx.init(head_vars["params"]))
  step_fn = make_probe_step(model, head, tx)

  d = config.data
  train_ds = pipeline.train_dataset(train_src, global_batch=bs, seed=int(seed), num_steps=steps,
                                    num_workers=int(d.get("num_workers", 0)),
                                    prefetch=int(d.get("prefetch", 2)), process_index=0,
                                    process_count=1)
  history, window, t_compile, t_loop = [], [], 0.0, None
  for i, batch in enumerate(train_ds):
    t0 = time.time()
    state, metrics = step_fn(state, variables, _to_device(batch, keys))
    window.append(metrics)
    if i == 0:
      jax.block_until_ready(state)
      t_compile, t_loop = time.time() - t0, time.time()
    if (i + 1) % log_every == 0 or i + 1 == steps:
      host = jax.device_get(window)
      rec = {"step": i + 1} | {k: float(np.mean([m[k] for m in host])) for k in host[0]}
      if not np.isfinite(rec["disp_l1"]):
        raise FloatingPointError(f"probe of {run_dir}: non-finite loss at step {i + 1}: {rec}")
      history.append(rec)
      logging.info("probe step %d: disp_l1 %.4f epe %.3f", i + 1, rec["disp_l1"], rec["disp_epe"])
      window = []
  jax.block_until_ready(state)
  t_train = time.time() - t_loop
  params, stats, _ = state
  if bn_batches > 0:
    bn_ds = pipeline.train_dataset(train_src, global_batch=bs, seed=int(seed) + 1,
                                   num_steps=int(bn_batches), num_workers=0, process_index=0,
                                   process_count=1)
    stats = precise_bn_stats(make_bn_stats_fn(model, head), params, stats, variables,
                             (_to_device(b, keys) for b in bn_ds))

  eval_fn = make_eval_step(model, head)
  head_vars = {"params": params, "batch_stats": stats}
  sums = collections.defaultdict(float)
  t0 = time.time()
  n_test = 0
  for batch in pipeline.eval_dataset(test_src, batch_size=ebs, limit=eval_max_samples or None,
                                     num_workers=int(d.get("num_workers", 0)),
                                     process_index=0, process_count=1):
    out = jax.device_get(eval_fn(head_vars, variables, _to_device(batch, keys + ("valid",))))
    for k, v in out.items():
      sums[k] += float(v)
    n_test += int(np.sum(batch["valid"]))
  result = disparity_metrics(sums)
  result.update(
      run_dir=os.path.abspath(run_dir), checkpoint_step=checkpoints.latest_step(run_dir)
      if ckpt_step is None else int(ckpt_step), variant=model.spec.variant,
      dataset_json=config.data.dataset_json, max_disp=max_disp, steps=int(steps), lr=float(lr),
      batch_size=bs, eval_batch_size=ebs, seed=int(seed), bn_batches=int(bn_batches),
      train_samples=len(train_src),
      test_samples=n_test, head_params=int(sum(np.size(x) for x in jax.tree.leaves(params))),
      history=history, compile_seconds=round(t_compile, 2),
      seconds_per_100_steps=(round(100 * t_train / (steps - 1), 2) if steps > 1 else None),
      eval_seconds=round(time.time() - t0, 2), wall_seconds=round(time.time() - t_start, 2))
  out_dir = out_dir or os.path.join(run_dir, "probe")
  os.makedirs(out_dir, exist_ok=True)
  fileio.atomic_write_json(os.path.join(out_dir, PROBE_FILE), result, indent=1)
  result["out_dir"] = out_dir
  return result


# ----------------------------------------------------------------------------- CLI


FLAGS = flags.FlagValues()      # the CLI's own flags (importing this module defines no global)
flags.DEFINE_string("checkpoint", None, "run directory of the trained model (train.py output or "
                    "checkpoints.save_for_inference); required", flag_values=FLAGS)
flags.DEFINE_string("out", None, "output directory for probe.json (default: CHECKPOINT/probe)",
                    flag_values=FLAGS)
flags.DEFINE_integer("steps", 1000, "training steps of the probe head (Adam)", flag_values=FLAGS)
flags.DEFINE_float("lr", 1e-3, "learning rate of the probe head (Adam)", flag_values=FLAGS)
flags.DEFINE_integer("batch_size", None, "training batch (default: the run's optim.batch_size)",
                     flag_values=FLAGS)
flags.DEFINE_integer("eval_batch_size", None, "test batch (default: the run's eval.batch_size)",
                     flag_values=FLAGS)
flags.DEFINE_integer("max_samples", None, "score only the first N test samples (default: all)",
                     flag_values=FLAGS)
flags.DEFINE_integer("seed", 0, "seed of the head's initialisation and of the batch order",
                     flag_values=FLAGS)
flags.DEFINE_integer("step", None, "checkpoint step to probe (default: the latest)",
                     flag_values=FLAGS)
cli.DEFINE_dataset_json("dataset.json to read (default: the saved config's data.dataset_json)",
                        FLAGS)
flags.DEFINE_integer("log_every", 100, "log the mean training loss every N steps",
                     flag_values=FLAGS)
flags.DEFINE_integer("bn_batches", 20, "training batches over which the head's BatchNorm "
                     "statistics are averaged after training (0: keep the running averages)",
                     flag_values=FLAGS)


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  F = FLAGS
  if not F.checkpoint:
    raise app.UsageError("--checkpoint DIR is required (a run directory)")
  res = run_probe(F.checkpoint, steps=F.steps, out_dir=F.out, lr=F.lr, batch_size=F.batch_size,
                  eval_batch_size=F.eval_batch_size, eval_max_samples=F.max_samples,
                  seed=F.seed, ckpt_step=F.step, dataset_json=F.dataset_json,
                  log_every=F.log_every, bn_batches=F.bn_batches)
  print(f"{res['run_dir']} ({res['variant']}): EPE {res['epe']:.3f} px, 3-px error "
        f"{res['bad3_pct']:.2f}%, D1 {res['d1_pct']:.2f}% on {res['test_samples']} test "
        f"samples; wrote {os.path.join(res['out_dir'], PROBE_FILE)}")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
