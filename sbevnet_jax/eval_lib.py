"""Evaluation: the one evaluator, used by training's periodic evaluation and collapse check,
by `evaluate.py` and by the study runner (both through `eval_runs`, which loads run
directories and writes the outputs).

`run_evaluation(models, variables, batches, config)` scores one or more models (and their
seed ensemble) over an iterable of eval batches with the authors' masked-IoU protocol
(`metrics.py`), in one jitted step per set of models (compiled once, cached across calls),
sharded over every device like training (`sharding.py`). With `parallax_control=True` every
model that uses stereo is also scored with the right image replaced by the left one (no
parallax at all), and the report gives its *stereo gain* (IoU with parallax minus without):
a gain near zero says the stereo branch is decorative.

Eval batches carry `valid` bool [B] (False = padding); padded samples count nowhere. Batches
smaller than the first one are padded here (`pad_batch`) so the step never recompiles.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from sbevnet_jax import metrics, models, sharding
from sbevnet_jax.data import pipeline

TARGET_KEYS = ("label", "mask", "valid")
NO_PARALLAX = " (right=left)"                                # suffix of a control's name
TRACE_COUNTS: dict[str, int] = {}                            # tests: traces per step kind
_INT32_SAFE = 2 ** 30


# ----------------------------------------------------------------------------- the step


def ensemble_log_probs(member_log_probs: Sequence[jax.Array]) -> jax.Array:
  """log of the mean of the members' class probabilities (exp of their log-probabilities)."""
  probs = jnp.mean(jnp.stack([jnp.exp(lp) for lp in member_log_probs]), axis=0)
  return jnp.log(probs)


def no_parallax(inputs: Mapping[str, jax.Array]) -> dict:
  """The batch with the right image replaced by the left one (zero disparity everywhere)."""
  return dict(inputs, right=inputs["left"])


class _AnySpec:
  """For modules without a `spec` (test fakes): reads every input, no stereo control."""
  input_keys = models.INPUT_KEYS
  uses_stereo = False


def _spec_of(model) -> Any:
  return getattr(model, "spec", None) or _AnySpec()


def _controlled(models_: Sequence[Any]) -> list[int]:
  """Indices of the members that read the right image (they get a parallax control)."""
  return [i for i, m in enumerate(models_) if _spec_of(m).uses_stereo]


def _eval_step(cms, variables, batch, rings, *, models: tuple, n_classes: int, parallax: bool):
  """One batch for every member, the ensemble when there are several, and the no-parallax
  controls when asked.

  Returns (cms + counts int32 [M', R, C+1, C], preds int32 [M', B, N, N]) in the order of
  `result_names`.
  """
  TRACE_COUNTS["eval_step"] = TRACE_COUNTS.get("eval_step", 0) + 1
  inputs = {k: batch[k] for k in models_inputs(models) if k in batch}
  lps = [m.apply(v, inputs, train=False)[0] for m, v in zip(models, variables)]
  if len(lps) > 1:
    lps.append(ensemble_log_probs(lps))
  if parallax:
    ctrl = _controlled(models)
    flat = no_parallax(inputs)
    ctrl_lps = [models[i].apply(variables[i], flat, train=False)[0] for i in ctrl]
    if len(lps) > len(models) and len(ctrl) == len(models):
      ctrl_lps.append(ensemble_log_probs(ctrl_lps))
    lps += ctrl_lps
  new = [metrics.confusion_step(cms[i], lp, batch, rings, n_classes=n_classes)
         for i, lp in enumerate(lps)]
  preds = jnp.stack([jnp.argmax(lp, -1).astype(jnp.int32) for lp in lps])
  return jnp.stack(new), preds


def models_inputs(models_: Sequence[Any]) -> tuple[str, ...]:
  """The batch keys the members read."""
  return tuple(k for k in models.INPUT_KEYS
               if any(k in _spec_of(m).input_keys for m in models_))


def result_names(names: Sequence[str], models_: Sequence[Any], parallax: bool) -> list[str]:
  """Members, then 'ensemble' (several members), then the controls '<name> (right=left)'."""
  out = list(names)
  if len(names) > 1:
    out.append("ensemble")
  if parallax:
    ctrl = _controlled(models_)
    out += [names[i] + NO_PARALLAX for i in ctrl]
    if len(names) > 1 and len(ctrl) == len(names):
      out.append("ensemble" + NO_PARALLAX)
  return out


@functools.lru_cache(maxsize=32)
def _jitted_step(models_: tuple, n_classes: int, parallax: bool, mesh):
  rep, data = sharding.replicated(mesh), sharding.batch_sharding(mesh)
  step = functools.partial(_eval_step, models=models_, n_classes=n_classes, parallax=parallax)
  return jax.jit(step, in_shardings=(rep, rep, data, rep), out_shardings=(rep, rep))


# ----------------------------------------------------------------------------- batches


def pad_batch(batch: Mapping[str, Any], batch_size: int) -> dict:
  """Pads every array along axis 0 to `batch_size` (zeros) and sets `valid` (False = pad)."""
  b = int(np.shape(batch["label"])[0])
  if b > batch_size:
    raise ValueError(f"eval batch of {b} samples is larger than the first batch ({batch_size})")
  out = {k: np.asarray(v) for k, v in batch.items()}
  out["valid"] = np.asarray(out.get("valid", np.ones(b, bool)), bool)
  if b == batch_size:
    return out
  for k, v in out.items():
    if v.ndim and v.shape[0] == b:
      out[k] = np.concatenate([v, np.zeros((batch_size - b,) + v.shape[1:], v.dtype)])
  return out


def _step_inputs(batch: Mapping[str, Any], keys: Sequence[str]) -> dict:
  missing = [k for k in ("label", "mask") + tuple(keys) if k not in batch]
  if missing:
    raise KeyError(f"eval batch lacks {missing}; it has {sorted(batch)} (see the batch "
                   "contract in docs/evaluation.md)")
  return {k: np.asarray(batch[k]) for k in tuple(keys) + TARGET_KEYS if k in batch}


# ----------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class EvalResult:
  """Counts of one evaluation. `confusion` int64 [M', R, C+1, C] in the order of `names`;
  `controls` maps a model's name to its no-parallax control's name."""
  names: list[str]
  confusion: np.ndarray
  edges: np.ndarray
  class_ids: dict[str, int]
  frames: int
  seconds: float
  frames_per_s: float
  controls: dict[str, str] = dataclasses.field(default_factory=dict)
  devices: int = 1                      # devices each batch was sharded over

  def split_confusion(self, i: int | str) -> np.ndarray:
    """[C+1, C] confusion of model i (or of that name) over the whole split (all rings)."""
    if isinstance(i, str):
      i = self.names.index(i)
    return self.confusion[i].sum(0)

  def metrics(self, name: str) -> dict:
    """`metrics.named_metrics` of one model."""
    return metrics.named_metrics(self.split_confusion(name), self.class_ids)


def run_evaluation(models_: Sequence[Any], variables: Sequence[Any], batches: Iterable,
                   config, *, names: Sequence[str] | None = None,
                   on_batch: Callable[[dict, np.ndarray], None] | None = None,
                   total: int | None = None, progress: bool = True,
                   parallax_control: bool = False, mesh=None, desc: str = "eval") -> EvalResult:
  """Evaluates members (and their ensemble when there are several) over `batches`.

  Args:
    models_, variables: the members (flax modules and their {'params','batch_stats'}; host
      arrays or arrays already replicated over `mesh`).
    batches: iterable of this process's numpy batch dicts (the data contract; `valid`
      optional). A batch is padded to a multiple of the local device count.
    config: the config that defines the BEV grid, classes and distance bins.
    names: one name per member (default member_0 ...); 'ensemble' is appended for M > 1.
    on_batch: called with (padded host batch, preds int32 [M', B, N, N]) after each batch.
    total: number of batches for the progress bar.
    parallax_control: also score every stereo member with right = left (`NO_PARALLAX`).
    mesh: the device mesh (default: every device, as training).
  """
  if len(models_) != len(variables) or not models_:
    raise ValueError(f"run_evaluation: {len(models_)} models and {len(variables)} variables")
  names = list(names or [f"member_{i}" for i in range(len(models_))])
  parallax = bool(parallax_control) and bool(_controlled(models_))
  all_names = result_names(names, models_, parallax)
  controls = {n: n + NO_PARALLAX for n in all_names if n + NO_PARALLAX in all_names}
  mesh = sharding.make_mesh() if mesh is None else mesh
  n_classes = int(config.model.n_classes)
  class_ids = metrics.class_ids_of(config)
  edges = metrics.distance_edges(config)
  step = _jitted_step(tuple(models_), n_classes, parallax, mesh)
  rings = sharding.put_replicated(metrics.ring_ids(config), mesh)
  variables = tuple(sharding.replicate(v, mesh) for v in variables)
  keys = models_inputs(models_)
  shape = (len(all_names), len(edges) + 1, n_classes + 1, n_classes)
  zeros = lambda: sharding.put_replicated(np.zeros(shape, np.int32), mesh)
  cms, host = zeros(), np.zeros(shape, np.int64)
  frames, since_flush, batch_size = 0, 0, None
  local_devices, p = jax.local_device_count(), jax.process_index()
  t0 = t_first = time.perf_counter()
  first_frames = 0
  bar = tqdm(batches, total=total, desc=desc, unit="batch", leave=False,
             disable=not progress or p != 0)
  for i, raw in enumerate(bar):
    if batch_size is None:
      b = int(np.shape(raw["label"])[0])
      batch_size = math.ceil(b / local_devices) * local_devices
    batch = pad_batch(raw, batch_size)
    cms, preds = step(cms, variables, sharding.shard_batch(_step_inputs(batch, keys), mesh),
                      rings)
    frames += int(batch["valid"].sum())
    since_flush += batch["label"][0].size * batch_size * jax.process_count()
    if since_flush >= _INT32_SAFE // 2:
      host += np.asarray(cms, np.int64)
      cms, since_flush = zeros(), 0
    if on_batch is not None:
      on_batch(batch, np.asarray(preds)[:, p * batch_size:(p + 1) * batch_size])
    if i == 0:
      jax.block_until_ready(cms)
      t_first, first_frames = time.perf_counter(), frames
    bar.set_postfix(frames=frames)
  host += np.asarray(cms, np.int64)
  t_end = time.perf_counter()
  steady = t_end - t_first
  fps = ((frames - first_frames) / steady if frames > first_frames and steady > 0
         else frames / max(t_end - t0, 1e-9))
  return EvalResult(all_names, host, edges, class_ids, frames, t_end - t0, fps, controls,
                    mesh.size)


def evaluate_source(models_: Sequence[Any], variables: Sequence[Any], config, source, *,
                    batch_size: int | None = None, limit: int | None = None, **kwargs
                    ) -> EvalResult:
  """`run_evaluation` over a random-access source through the input pipeline's eval batches
  (`batch_size` per device, default `config.eval.batch_size`)."""
  bs = int(batch_size or config.eval.batch_size) * jax.local_device_count()
  batches, total = pipeline.eval_batches(config, source, bs, limit)
  return run_evaluation(models_, variables, batches, config, total=total, **kwargs)


# ----------------------------------------------------------------------------- reports


def stereo_gain(with_parallax: Mapping, without: Mapping) -> dict:
  """{'miou': a - b, 'iou': {name: a - b}} between two `named_metrics` rows."""
  return {"miou": with_parallax["miou"] - without["miou"],
          "iou": {n: with_parallax["iou"][n] - without["iou"][n] for n in with_parallax["iou"]}}


def report(res: EvalResult) -> dict:
  """JSON-ready summary: per-model rows, seed mean/std, ensemble and its gain, stereo gains
  of the parallax controls, distance curves."""
  rows = {n: res.metrics(n) for n in res.names}
  members = [n for n in res.names if n != "ensemble" and not n.endswith(NO_PARALLAX)]
  out = {"class_ids": dict(res.class_ids), "models": rows, "members": members,
         "frames": res.frames, "seconds": res.seconds, "frames_per_s": res.frames_per_s,
         "devices": res.devices,
         "protocol": "argmax over all classes; cells inside the mask; TP/FP/FN summed over the "
                     "split; IoU=TP/(TP+FP+FN); mIoU = mean over the named classes; metrics "
                     "are fractions"}
  keys = ["miou"] + [f"iou/{n}" for n in res.class_ids]

  def vec(r):
    return np.array([r["miou"]] + [r["iou"][n] for n in res.class_ids])

  if len(members) > 1:
    mean, std = metrics.seed_mean_std([vec(rows[m]) for m in members])
    out["seed_mean"] = dict(zip(keys, mean.tolist()))
    out["seed_std"] = dict(zip(keys, std.tolist()))
    out["ensemble_gain"] = dict(zip(keys, (vec(rows["ensemble"]) - mean).tolist()))
  if res.controls:
    out["parallax_control"] = "right image replaced by the left one"
    out["stereo_gain"] = {n: stereo_gain(rows[n], rows[c]) for n, c in res.controls.items()}
  out["distance_curves"] = {n: metrics.distance_curves(res.confusion[i], res.edges,
                                                       res.class_ids)
                            for i, n in enumerate(res.names)}
  return out


def markdown_table(rep: Mapping) -> str:
  """The paper-style table (percent, 2 decimals): one row per model, seed mean +- std,
  ensemble, ensemble gain, and with a parallax control each model's row without parallax and
  its stereo gain."""
  names = list(rep["class_ids"])
  lines = ["| method | mIoU | " + " | ".join(names) + " |",
           "|---" * (len(names) + 2) + "|"]

  def row(label, vals):
    lines.append(f"| {label} | " + " | ".join(vals) + " |")

  def pct(r):
    return [f"{100 * r['miou']:.2f}"] + [f"{100 * r['iou'][n]:.2f}" for n in names]

  for m in rep["members"]:
    row(m, pct(rep["models"][m]))
  keys = ["miou"] + [f"iou/{n}" for n in names]
  if "seed_mean" in rep:
    mean, std, gain = rep["seed_mean"], rep["seed_std"], rep["ensemble_gain"]
    row(f"mean ± std ({len(rep['members'])} seeds)",
        [f"{100 * mean[k]:.2f} ± {100 * std[k]:.2f}" for k in keys])
    row(f"ensemble ({len(rep['members'])})", pct(rep["models"]["ensemble"]))
    row("ensemble gain", [f"{100 * gain[k]:+.2f}" for k in keys])
  for n, g in rep.get("stereo_gain", {}).items():
    row(n + NO_PARALLAX, pct(rep["models"][n + NO_PARALLAX]))
    row(f"**stereo gain** {n}", [f"{100 * g['miou']:+.2f}"]
        + [f"{100 * g['iou'][c]:+.2f}" for c in names])
  return "\n".join(lines) + "\n"
