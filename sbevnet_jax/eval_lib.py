"""Evaluation: the one evaluator, used by training's periodic evaluation and collapse check,
by `evaluate.py` and by the study runner.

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
import glob
import json
import math
import os
import re
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from sbevnet_jax import checkpoints, errors, geometry, metrics, models, sharding, validate, viz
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


# ----------------------------------------------------------------------------- run directories


_GRID_FIELDS = ("xmin", "xmax", "ymin", "ymax", "n_hmap", "camera_ext_x", "camera_ext_y",
                "image_w", "image_h")


def check_compatible(configs: Sequence[Any], names: Sequence[str]) -> None:
  """Raises errors.CheckpointError naming the member and field when members differ in BEV
  grid or classes."""
  Mismatch = errors.CheckpointError  # noqa: N806
  ref, ref_name = configs[0], names[0]
  for cfg, name in zip(configs[1:], names[1:]):
    for f in _GRID_FIELDS:
      a, b = ref.geometry[f], cfg.geometry[f]
      if not math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9):
        raise Mismatch(f"ensemble members differ in the BEV grid: {ref_name} has "
                       f"geometry.{f}={a}, {name} has geometry.{f}={b}")
    if int(ref.model.n_classes) != int(cfg.model.n_classes):
      raise Mismatch(f"ensemble members differ in classes: {ref_name} has model.n_classes="
                     f"{ref.model.n_classes}, {name} has {cfg.model.n_classes}")
    if metrics.class_ids_of(ref) != metrics.class_ids_of(cfg):
      raise Mismatch(f"ensemble members differ in classes: {ref_name} has eval.class_ids="
                     f"{metrics.class_ids_of(ref)}, {name} has {metrics.class_ids_of(cfg)}")


def member_names(run_dirs: Sequence[str]) -> list[str]:
  """Short unique names: the folder name (ckpt_0), or parent/folder when those collide."""
  paths = [os.path.normpath(os.path.abspath(d)) for d in run_dirs]
  base = [os.path.basename(p) for p in paths]
  if len(set(base)) == len(base):
    return base
  return [os.path.join(os.path.basename(os.path.dirname(p)), b) for p, b in zip(paths, base)]


def expand_dirs(patterns: Sequence[str]) -> list[str]:
  """Run dirs from paths or unexpanded globs (`'runs/x/ckpt_*'`), in order, naturally sorted."""
  out = []
  for p in patterns:
    if any(ch in p for ch in "*?[") and not os.path.exists(p):
      hits = sorted(glob.glob(p), key=lambda s: [int(t) if t.isdigit() else t
                                                 for t in re.split(r"(\d+)", s)])
      if not hits:
        raise errors.CheckpointNotFoundError(f"--ensemble {p!r}: no directory matches")
      out += hits
    else:
      out.append(p)
  return out


def load_members(run_dirs: Sequence[str], step: int | None = None):
  """Rebuilds every member from its saved config: (names, configs, models, variables).

  Every bad member is refused (`errors.UserInputError` naming it) before any is restored: a
  missing, empty or foreign run directory, a config the network cannot take
  (`validate.check_config`), members that do not share the BEV grid and classes
  (`check_compatible`); then a checkpoint that cannot be read or whose variables do not fit
  its config's model (`validate.check_variables`).
  """
  if not run_dirs:
    raise errors.UserInputError("no checkpoint directory given (--ensemble DIR [DIR ...])")
  run_dirs = expand_dirs(run_dirs)
  names = member_names(run_dirs)
  configs = [checkpoints.load_config(d) for d in run_dirs]
  for d, config in zip(run_dirs, configs):
    try:
      validate.check_config(config)
    except errors.ConfigError as e:
      raise errors.ConfigError(f"{d}/{checkpoints.CONFIG_FILE}: {e}") from e
  check_compatible(configs, names)
  mods, variables = [], []
  for d in run_dirs:
    config, v = checkpoints.restore_for_inference(d, step)
    validate.check_variables(config, v, d)
    mods.append(models.build_model(config))
    variables.append(v)
  return names, configs, mods, variables


class PredictionWriter:
  """`on_batch` callback: per sample the raw id PNG (authors' orientation, file[X, Y]), the
  colourised top view, and side-by-side panels for the first `n_panels` samples."""

  def __init__(self, out_dir: str, class_ids: Mapping[str, int], n_panels: int = 8,
               pred_index: int = 0, grid: geometry.BEVGrid | None = None):
    self.viz, self.class_ids, self.n_panels = viz, dict(class_ids), int(n_panels)
    self.grid = grid                      # the panels' metre scale and ego vehicle
    self.pred_index = int(pred_index)     # which model's prediction (the ensemble's, if any)
    self.palette = viz.palette_for(class_ids)
    self.pred_dir = os.path.join(out_dir, "predictions")
    self.panel_dir = os.path.join(out_dir, "panels")
    os.makedirs(self.pred_dir, exist_ok=True)
    os.makedirs(self.panel_dir, exist_ok=True)
    viz.save_png(os.path.join(out_dir, "legend.png"), viz.legend(self.class_ids, self.palette))
    self.count, self.panels = 0, []

  def __call__(self, batch: Mapping[str, np.ndarray], preds: np.ndarray) -> None:
    v = self.viz
    for b in np.flatnonzero(batch["valid"]):
      idx = int(batch["index"][b]) if "index" in batch else self.count
      pred = preds[self.pred_index, b]
      v.save_png(os.path.join(self.pred_dir, f"{idx:06d}.png"), v.to_authors_png(pred))
      v.save_png(os.path.join(self.pred_dir, f"{idx:06d}_color.png"), v.colorize(pred, self.palette))
      if len(self.panels) < self.n_panels:
        ipm = batch["ipm_rgb"][b] if "ipm_rgb" in batch else None
        pic = v.panel(batch["left"][b], ipm, batch["label"][b], pred, batch["mask"][b],
                      self.class_ids, self.palette, grid=self.grid, title=f"sample {idx}")
        path = os.path.join(self.panel_dir, f"{idx:06d}.png")
        v.save_png(path, pic)
        self.panels.append(path)
      self.count += 1


def output_paths(out_dir: str) -> dict:
  """Where `write_outputs` puts the metrics, the table and the distance curves."""
  return {k: os.path.join(out_dir, f) for k, f in (
      ("metrics", "metrics.json"), ("table", "table.md"), ("curves_json", "distance_curves.json"),
      ("curves_png", "distance_curves.png"))}


def write_outputs(rep: Mapping, out_dir: str) -> dict:
  """metrics.json, table.md, distance_curves.json and .png in `out_dir`; returns the paths."""
  os.makedirs(out_dir, exist_ok=True)
  paths = output_paths(out_dir)
  with open(paths["metrics"], "w") as f:
    json.dump({k: v for k, v in rep.items() if k != "distance_curves"}, f, indent=2)
  with open(paths["table"], "w") as f:
    f.write(markdown_table(rep))
  with open(paths["curves_json"], "w") as f:
    json.dump(rep["distance_curves"], f, indent=2)
  curves = {n: c for n, c in rep["distance_curves"].items() if not n.endswith(NO_PARALLAX)}
  viz.plot_distance_curves(curves, paths["curves_png"])
  return paths


def evaluate_run_dirs(run_dirs: Sequence[str], *, split: str = "test", out_dir: str | None = None,
                      dataset_json: str | None = None, batch_size: int | None = None,
                      save_predictions: bool = False, num_panels: int = 8,
                      max_samples: int | None = None, step: int | None = None,
                      parallax_control: bool = False, batches=None,
                      progress: bool = True) -> dict:
  """`evaluate.py`: every member, their ensemble, the table, curves and pictures.

  The dataset is the first member's `config.data.dataset_json` (or `dataset_json`), read with
  the members' shared geometry through the input pipeline; `batches` (an iterable of batch
  dicts) replaces it in tests. Returns the report (`report`) with `outputs` (written paths).
  """
  run_dirs = expand_dirs(run_dirs)
  names, configs, mods, variables = load_members(run_dirs, step)
  config = configs[0]
  if dataset_json:
    config.data.dataset_json = dataset_json
  total = None
  if batches is None:
    bs = int(batch_size or config.eval.batch_size) * jax.local_device_count()
    batches, total = pipeline.eval_batches(config, pipeline.open_split(config, split), bs,
                                           max_samples)
  out_dir = out_dir or os.path.join(os.path.dirname(os.path.abspath(run_dirs[0])), f"eval_{split}")
  main = result_names(names, mods, False)[-1]          # the ensemble when there are several
  writer = (PredictionWriter(out_dir, metrics.class_ids_of(config), num_panels,
                             pred_index=len(names) if main == "ensemble" else 0,
                             grid=geometry.BEVGrid.from_config(config.geometry))
            if save_predictions else None)
  res = run_evaluation(mods, variables, batches, config, names=names, on_batch=writer,
                       total=total, progress=progress, parallax_control=parallax_control)
  rep = report(res)
  rep.update(split=split, dataset_json=config.data.dataset_json, run_dirs=list(run_dirs),
             outputs=output_paths(out_dir))
  if writer is not None:
    rep["outputs"].update(predictions=writer.pred_dir, panels=writer.panels,
                          legend=os.path.join(out_dir, "legend.png"))
  write_outputs(rep, out_dir)
  return rep
