"""Masked-IoU evaluation (the authors' protocol), seed ensembles and distance curves.

Protocol (the authors' `sbevnet/evaluate.py`, `EvaluateIOU` with `mask_key='mask'`):
arg-max over ALL output classes; only cells inside the visibility mask count; true/false
positives and false negatives are summed over the whole split (not averaged per image);
IoU = TP / (TP + FP + FN) per class; mIoU = mean over the five named classes of
`config.eval.class_ids` (name -> raw label id). A named class with TP + FP + FN = 0 over the
split has IoU 0 in the table (the authors add 1e-12 to the denominator), and is listed under
`undefined`.

The accumulator is a ring-resolved confusion matrix int32 [R, C + 1, C] (R distance rings,
ground-truth row, predicted column; row C collects ground-truth ids outside [0, C), which can
only be false negatives of nothing and false positives of the predicted class). It is summed
inside one jitted step per set of models (compiled once, cached across calls), and flushed to
an int64 host total before int32 could overflow. Summing over rings gives the split's
confusion matrix; summing rings up to / after a distance gives the distance curves.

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

from sbevnet_jax import geometry

MODEL_KEYS = ("left", "right", "ipm_rgb", "ipm_m", "cam")   # what model.apply reads
TARGET_KEYS = ("label", "mask", "valid")
NAMED_ORDER = ("road", "sidewalk", "car", "building", "vegetation")
TRACE_COUNTS: dict[str, int] = {}                            # tests: traces per step kind
_INT32_SAFE = 2 ** 30


# ----------------------------------------------------------------------------- classes, rings


def class_ids_of(config) -> dict[str, int]:
  """`config.eval.class_ids` as an ordered plain dict: the five paper classes first."""
  raw = config.eval.class_ids
  raw = raw.to_dict() if hasattr(raw, "to_dict") else dict(raw)
  if not raw:
    raise ValueError("config.eval.class_ids is empty; it must map class names to label ids")
  names = [n for n in NAMED_ORDER if n in raw] + sorted(n for n in raw if n not in NAMED_ORDER)
  n_classes = int(config.model.n_classes)
  out = {}
  for n in names:
    cid = int(raw[n])
    if not 0 <= cid < n_classes:
      raise ValueError(f"config.eval.class_ids[{n!r}] = {cid} is outside the model's "
                       f"{n_classes} output classes (config.model.n_classes)")
    out[n] = cid
  return out


def cell_distances(config) -> np.ndarray:
  """Metric distance (m) of every BEV cell's lower-edge point from the left camera, [Y, X]."""
  grid = geometry.BEVGrid.from_config(config.geometry)
  x, y = geometry.bev_cell_points(grid)
  return np.hypot(x - grid.ext_x, y - grid.ext_y)


def distance_edges(config) -> np.ndarray:
  """Sorted distances d (m) of the curves, from `config.eval.distance_bins_m`."""
  edges = np.asarray(tuple(config.eval.distance_bins_m), np.float64).reshape(-1)
  if edges.size and np.any(np.diff(edges) <= 0):
    raise ValueError(f"config.eval.distance_bins_m must increase strictly, got {tuple(edges)}")
  return edges


def ring_ids(config) -> np.ndarray:
  """int32 [N, N] ring of each cell: ring k holds edges[k-1] < distance <= edges[k]."""
  return np.searchsorted(distance_edges(config), cell_distances(config), side="left"
                         ).astype(np.int32)


# ----------------------------------------------------------------------------- confusion


def confusion_matrix(pred, label, mask, rings, *, n_classes: int, n_rings: int):
  """Ring-resolved confusion counts of one batch (jittable).

  Args:
    pred: int [B, N, N] predicted ids in [0, n_classes); label: int [B, N, N] ground truth;
    mask: bool [B, N, N] cells that count; rings: int32 [N, N] ring of each cell.
  Returns: int32 [n_rings, n_classes + 1, n_classes]; [r, g, p] counts cells of ring r with
    ground truth g (n_classes = any id outside [0, n_classes)) predicted as p.
  """
  c = n_classes
  gt = jnp.where((label >= 0) & (label < c), label, c)
  ring = jnp.broadcast_to(rings, label.shape)
  flat = (ring * (c + 1) + gt) * c + pred.astype(jnp.int32)     # (B, N, N)
  counts = jnp.zeros((n_rings * (c + 1) * c,), jnp.int32)
  counts = counts.at[flat.reshape(-1)].add(mask.reshape(-1).astype(jnp.int32))
  return counts.reshape(n_rings, c + 1, c)


def counted_mask(batch) -> jax.Array:
  """bool [B, N, N]: visibility mask of the real (valid) samples."""
  mask = jnp.asarray(batch["mask"]).astype(bool)
  if "valid" in batch:
    mask = mask & jnp.asarray(batch["valid"]).astype(bool)[:, None, None]
  return mask


def confusion_step(cm, log_probs, batch, rings, *, n_classes: int):
  """cm + the batch's counts; `cm` int32 [R, C+1, C]; arg-max over all classes (jittable).

  Bind with `functools.partial(confusion_step, n_classes=C)` and `jax.jit` it once.
  """
  pred = jnp.argmax(log_probs, axis=-1)
  return cm + confusion_matrix(pred, batch["label"], counted_mask(batch), rings,
                               n_classes=n_classes, n_rings=cm.shape[0])


def ensemble_log_probs(member_log_probs: Sequence[jax.Array]) -> jax.Array:
  """log of the mean of the members' class probabilities (exp of their log-probabilities)."""
  probs = jnp.mean(jnp.stack([jnp.exp(lp) for lp in member_log_probs]), axis=0)
  return jnp.log(probs)


def _eval_step(cms, variables, batch, rings, *, models: tuple, n_classes: int):
  """One batch for every member (and the ensemble when there are several).

  Returns (cms + counts int32 [M', R, C+1, C], preds int32 [M', B, N, N]); M' = M, or M + 1
  with the ensemble last.
  """
  TRACE_COUNTS["eval_step"] = TRACE_COUNTS.get("eval_step", 0) + 1
  inputs = {k: batch[k] for k in MODEL_KEYS if k in batch}
  lps = [m.apply(v, inputs, train=False)[0] for m, v in zip(models, variables)]
  if len(lps) > 1:
    lps.append(ensemble_log_probs(lps))
  new = [confusion_step(cms[i], lp, batch, rings, n_classes=n_classes)
         for i, lp in enumerate(lps)]
  preds = jnp.stack([jnp.argmax(lp, -1).astype(jnp.int32) for lp in lps])
  return jnp.stack(new), preds


@functools.lru_cache(maxsize=32)
def _jitted_step(models: tuple, n_classes: int):
  return jax.jit(functools.partial(_eval_step, models=models, n_classes=n_classes))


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


def _device_batch(batch: Mapping[str, Any]) -> dict:
  missing = [k for k in ("left", "right", "label", "mask") if k not in batch]
  if missing:
    raise KeyError(f"eval batch lacks {missing}; it has {sorted(batch)} (see the batch "
                   "contract in docs/evaluation.md)")
  keys = [k for k in MODEL_KEYS + TARGET_KEYS if k in batch]
  return {k: jnp.asarray(batch[k]) for k in keys}


# ----------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class EvalResult:
  """Counts of one evaluation. `confusion` int64 [M', R, C+1, C] in the order of `names`."""
  names: list[str]
  confusion: np.ndarray
  edges: np.ndarray
  class_ids: dict[str, int]
  frames: int
  seconds: float
  frames_per_s: float

  def split_confusion(self, i: int) -> np.ndarray:
    """[C+1, C] confusion of model i over the whole split (all rings)."""
    return self.confusion[i].sum(0)


def run_evaluation(models: Sequence[Any], variables: Sequence[Any], batches: Iterable,
                   config, *, names: Sequence[str] | None = None,
                   on_batch: Callable[[dict, np.ndarray], None] | None = None,
                   total: int | None = None, progress: bool = True) -> EvalResult:
  """Evaluates members (and their ensemble when there are several) over `batches`.

  Args:
    models, variables: the members (flax modules and their {'params','batch_stats'}).
    batches: iterable of numpy batch dicts (the data contract; `valid` optional).
    config: the config that defines the BEV grid, classes and distance bins.
    names: one name per member (default member_0 ...); 'ensemble' is appended for M > 1.
    on_batch: called with (padded host batch, preds int32 [M', B, N, N]) after each batch.
    total: number of batches for the progress bar.
  """
  if len(models) != len(variables) or not models:
    raise ValueError(f"run_evaluation: {len(models)} models and {len(variables)} variables")
  names = list(names or [f"member_{i}" for i in range(len(models))])
  if len(models) > 1:
    names.append("ensemble")
  n_classes = int(config.model.n_classes)
  class_ids = class_ids_of(config)
  edges = distance_edges(config)
  rings = jnp.asarray(ring_ids(config))
  step = _jitted_step(tuple(models), n_classes)
  shape = (len(names), len(edges) + 1, n_classes + 1, n_classes)
  cms, host = jnp.zeros(shape, jnp.int32), np.zeros(shape, np.int64)
  frames, since_flush, batch_size = 0, 0, None
  t0 = t_first = time.perf_counter()
  first_frames = 0
  bar = tqdm(batches, total=total, desc="eval", unit="batch", disable=not progress)
  for i, raw in enumerate(bar):
    batch_size = batch_size or int(np.shape(raw["label"])[0])
    batch = pad_batch(raw, batch_size)
    cms, preds = step(cms, tuple(variables), _device_batch(batch), rings)
    n_valid = int(batch["valid"].sum())
    frames += n_valid
    since_flush += batch["label"][0].size * batch_size
    if since_flush >= _INT32_SAFE // 2:
      host += np.asarray(cms, np.int64)
      cms, since_flush = jnp.zeros(shape, jnp.int32), 0
    if on_batch is not None:
      on_batch(batch, np.asarray(preds))
    if i == 0:
      jax.block_until_ready(cms)
      t_first, first_frames = time.perf_counter(), frames
    bar.set_postfix(frames=frames)
  host += np.asarray(cms, np.int64)
  t_end = time.perf_counter()
  steady = t_end - t_first
  fps = ((frames - first_frames) / steady if frames > first_frames and steady > 0
         else frames / max(t_end - t0, 1e-9))
  return EvalResult(names, host, edges, class_ids, frames, t_end - t0, fps)


# ----------------------------------------------------------------------------- metrics


def tp_fp_fn(cm: np.ndarray):
  """Per-class TP, FP, FN (int64 [C]) of a confusion matrix [C+1, C] (or [C, C])."""
  cm = np.asarray(cm, np.int64)
  c = cm.shape[1]
  tp = np.diagonal(cm[:c, :c]).copy()
  fp = cm.sum(0) - tp
  fn = cm[:c].sum(1) - tp
  return tp, fp, fn


def iou_per_class(cm: np.ndarray) -> np.ndarray:
  """float64 [C] IoU = TP / (TP + FP + FN); NaN where TP + FP + FN = 0."""
  tp, fp, fn = tp_fp_fn(cm)
  den = tp + fp + fn
  with np.errstate(invalid="ignore", divide="ignore"):
    return np.where(den > 0, tp / np.maximum(den, 1), np.nan)


def named_metrics(cm: np.ndarray, class_ids: Mapping[str, int]) -> dict:
  """The table row of one confusion matrix: mIoU over the named classes, per-class IoU.

  Undefined classes (never in ground truth nor predicted inside the mask) count as 0, as in
  the authors' code. Returns {'miou', 'iou': {name: v}, 'tp'/'fp'/'fn': {name: n},
  'undefined': [names], 'cells': n}.
  """
  iou = iou_per_class(cm)
  tp, fp, fn = tp_fp_fn(cm)
  per = {n: float(np.nan_to_num(iou[i], nan=0.0)) for n, i in class_ids.items()}
  return {"miou": float(np.mean(list(per.values()))), "iou": per,
          "tp": {n: int(tp[i]) for n, i in class_ids.items()},
          "fp": {n: int(fp[i]) for n, i in class_ids.items()},
          "fn": {n: int(fn[i]) for n, i in class_ids.items()},
          "undefined": [n for n, i in class_ids.items() if np.isnan(iou[i])],
          "cells": int(np.asarray(cm).sum())}


def flat_metrics(cm: np.ndarray, class_ids: Mapping[str, int], prefix: str = "") -> dict:
  """{'<prefix>miou': v, '<prefix>iou/<name>': v}: the form a metric writer wants."""
  m = named_metrics(cm, class_ids)
  out = {f"{prefix}miou": m["miou"]}
  out.update({f"{prefix}iou/{n}": v for n, v in m["iou"].items()})
  return out


def distance_curves(ring_cm: np.ndarray, edges: np.ndarray, class_ids: Mapping[str, int]) -> dict:
  """IoU over cells within d (distance <= d) and beyond d (distance > d), for each edge d.

  Args: ring_cm int [R, C+1, C] with R = len(edges) + 1.
  Returns {'d': [...], 'within'/'beyond': {'miou': [...], 'iou': {name: [...]},
    'cells': [...]}}; here a class with no cell on either side is NaN (null in JSON) and mIoU
    is the mean over the classes defined at that d.
  """
  ring_cm = np.asarray(ring_cm, np.int64)
  out = {"d": [float(d) for d in edges]}
  for side in ("within", "beyond"):
    rows = {"miou": [], "iou": {n: [] for n in class_ids}, "cells": []}
    for k in range(len(edges)):
      cm = ring_cm[:k + 1].sum(0) if side == "within" else ring_cm[k + 1:].sum(0)
      iou = iou_per_class(cm)
      vals = [iou[i] for i in class_ids.values()]
      for n, v in zip(class_ids, vals):
        rows["iou"][n].append(None if np.isnan(v) else float(v))
      defined = [v for v in vals if not np.isnan(v)]
      rows["miou"].append(float(np.mean(defined)) if defined else None)
      rows["cells"].append(int(cm.sum()))
    out[side] = rows
  return out


def evaluate_model(model, variables, batches: Iterable, config, *, progress: bool = False,
                   total: int | None = None, prefix: str = "") -> dict:
  """Periodic evaluation for training: flat metrics of one model over `batches`.

  Returns {'miou', 'iou/<name>' (fractions in [0, 1]), 'frames', 'frames_per_s'}, keys
  prefixed with `prefix` (e.g. 'eval/').
  """
  res = run_evaluation([model], [variables], batches, config, progress=progress, total=total)
  out = flat_metrics(res.split_confusion(0), res.class_ids, prefix)
  out[f"{prefix}frames"] = res.frames
  out[f"{prefix}frames_per_s"] = res.frames_per_s
  return out


# ----------------------------------------------------------------------------- ensembles


_GRID_FIELDS = ("xmin", "xmax", "ymin", "ymax", "n_hmap", "camera_ext_x", "camera_ext_y",
                "image_w", "image_h")


def check_compatible(configs: Sequence[Any], names: Sequence[str]) -> None:
  """Raises ValueError naming the member and field when members differ in BEV grid or classes."""
  ref, ref_name = configs[0], names[0]
  for cfg, name in zip(configs[1:], names[1:]):
    for f in _GRID_FIELDS:
      a, b = ref.geometry[f], cfg.geometry[f]
      if not math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-9):
        raise ValueError(f"ensemble members differ in the BEV grid: {ref_name} has "
                         f"geometry.{f}={a}, {name} has geometry.{f}={b}")
    if int(ref.model.n_classes) != int(cfg.model.n_classes):
      raise ValueError(f"ensemble members differ in classes: {ref_name} has model.n_classes="
                       f"{ref.model.n_classes}, {name} has {cfg.model.n_classes}")
    if class_ids_of(ref) != class_ids_of(cfg):
      raise ValueError(f"ensemble members differ in classes: {ref_name} has eval.class_ids="
                       f"{class_ids_of(ref)}, {name} has {class_ids_of(cfg)}")


# ----------------------------------------------------------------------------- reports


def report(res: EvalResult) -> dict:
  """JSON-ready summary: per-model rows, seed mean/std, ensemble and its gain, curves."""
  rows = {n: named_metrics(res.split_confusion(i), res.class_ids) for i, n in enumerate(res.names)}
  members = [n for n in res.names if n != "ensemble"]
  out = {"class_ids": dict(res.class_ids), "models": rows, "members": members,
         "frames": res.frames, "seconds": res.seconds, "frames_per_s": res.frames_per_s,
         "protocol": "argmax over all classes; cells inside the mask; TP/FP/FN summed over the "
                     "split; IoU=TP/(TP+FP+FN); mIoU = mean over the named classes"}
  if len(members) > 1:
    keys = ["miou"] + [f"iou/{n}" for n in res.class_ids]
    vals = np.array([[rows[m]["miou"]] + [rows[m]["iou"][n] for n in res.class_ids]
                     for m in members])
    out["seed_mean"] = dict(zip(keys, vals.mean(0).tolist()))
    out["seed_std"] = dict(zip(keys, vals.std(0, ddof=1).tolist()))
    ens = rows["ensemble"]
    ens_vals = np.array([ens["miou"]] + [ens["iou"][n] for n in res.class_ids])
    out["ensemble_gain"] = dict(zip(keys, (ens_vals - vals.mean(0)).tolist()))
  out["distance_curves"] = {n: distance_curves(res.confusion[i], res.edges, res.class_ids)
                            for i, n in enumerate(res.names)}
  return out


def markdown_table(rep: Mapping) -> str:
  """The paper-style table (percent, 2 decimals): one row per model, seed mean +- std,
  ensemble, ensemble gain."""
  names = list(rep["class_ids"])
  lines = ["| method | mIoU | " + " | ".join(names) + " |",
           "|---" * (len(names) + 2) + "|"]

  def row(label, vals):
    lines.append(f"| {label} | " + " | ".join(vals) + " |")

  for m in rep["members"]:
    r = rep["models"][m]
    row(m, [f"{100 * r['miou']:.2f}"] + [f"{100 * r['iou'][n]:.2f}" for n in names])
  if "seed_mean" in rep:
    mean, std, gain = rep["seed_mean"], rep["seed_std"], rep["ensemble_gain"]
    keys = ["miou"] + [f"iou/{n}" for n in names]
    row(f"mean ± std ({len(rep['members'])} seeds)",
        [f"{100 * mean[k]:.2f} ± {100 * std[k]:.2f}" for k in keys])
    e = rep["models"]["ensemble"]
    row(f"ensemble ({len(rep['members'])})",
        [f"{100 * e['miou']:.2f}"] + [f"{100 * e['iou'][n]:.2f}" for n in names])
    row("ensemble gain", [f"{100 * gain[k]:+.2f}" for k in keys])
  return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- run directories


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
        raise FileNotFoundError(f"--ensemble {p!r}: no directory matches")
      out += hits
    else:
      out.append(p)
  return out


def load_members(run_dirs: Sequence[str], step: int | None = None):
  """Rebuilds every member from its saved config: (names, configs, models, variables).

  Raises ValueError when the members do not share the BEV grid and classes.
  """
  from sbevnet_jax import checkpoints, models
  if not run_dirs:
    raise ValueError("no checkpoint directory given (--ensemble DIR [DIR ...])")
  run_dirs = expand_dirs(run_dirs)
  names = member_names(run_dirs)
  configs, mods, variables = [], [], []
  for d in run_dirs:
    config, v = checkpoints.restore_for_inference(d, step)
    configs.append(config)
    mods.append(models.build_model(config))
    variables.append(v)
  check_compatible(configs, names)
  return names, configs, mods, variables


class _Head:
  """The first `n` samples of a random-access source (picklable, for grain workers)."""

  def __init__(self, source, n: int):
    self.source, self.n = source, min(int(n), len(source))

  def __len__(self):
    return self.n

  def __getitem__(self, i):
    if not 0 <= int(i) < self.n:
      raise IndexError(i)
    return self.source[i]


def dataset_batches(config, split: str, batch_size: int, limit: int | None = None):
  """(eval batches, number of batches) of `config.data.dataset_json`'s split.

  Read by the data package's grain eval pipeline: every sample once, in order, the last batch
  padded with `valid = False` samples. A synthetic dataset that is missing is rendered first
  when `config.data.generate_if_missing` is set.
  """
  from sbevnet_jax.data import authors_format, pipeline
  from sbevnet_jax.data.synthetic import writer
  if not config.data.dataset_json:
    raise ValueError("config.data.dataset_json is empty: pass --dataset_json=PATH/dataset.json")
  writer.ensure_dataset(config)
  src = authors_format.AuthorsDataset.from_config(config, split)
  if limit is not None:
    src = _Head(src, limit)
  ds = pipeline.eval_dataset(src, batch_size=batch_size, num_workers=int(config.data.num_workers),
                             prefetch=int(config.data.prefetch), shard_index=0, shard_count=1)
  return ds, pipeline.num_eval_batches(len(src), batch_size=batch_size)


class PredictionWriter:
  """`on_batch` callback: per sample the raw id PNG (authors' orientation, file[X, Y]), the
  colourised top view, and side-by-side panels for the first `n_panels` samples."""

  def __init__(self, out_dir: str, class_ids: Mapping[str, int], n_panels: int = 8):
    from sbevnet_jax import viz
    self.viz, self.class_ids, self.n_panels = viz, dict(class_ids), int(n_panels)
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
      pred = preds[-1, b]                              # the ensemble when there are several
      v.save_png(os.path.join(self.pred_dir, f"{idx:06d}.png"), v.to_authors_png(pred))
      v.save_png(os.path.join(self.pred_dir, f"{idx:06d}_color.png"), v.colorize(pred, self.palette))
      if len(self.panels) < self.n_panels:
        ipm = batch["ipm_rgb"][b] if "ipm_rgb" in batch else None
        pic = v.panel(batch["left"][b], ipm, batch["label"][b], pred, batch["mask"][b],
                      self.class_ids, self.palette, title=f"sample {idx}")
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
  from sbevnet_jax import viz
  os.makedirs(out_dir, exist_ok=True)
  paths = output_paths(out_dir)
  with open(paths["metrics"], "w") as f:
    json.dump({k: v for k, v in rep.items() if k != "distance_curves"}, f, indent=2)
  with open(paths["table"], "w") as f:
    f.write(markdown_table(rep))
  with open(paths["curves_json"], "w") as f:
    json.dump(rep["distance_curves"], f, indent=2)
  viz.plot_distance_curves(rep["distance_curves"], paths["curves_png"])
  return paths


def evaluate_run_dirs(run_dirs: Sequence[str], *, split: str = "test", out_dir: str | None = None,
                      dataset_json: str | None = None, batch_size: int | None = None,
                      save_predictions: bool = False, num_panels: int = 8,
                      max_samples: int | None = None, step: int | None = None,
                      batches=None, progress: bool = True) -> dict:
  """`evaluate.py`: every member, their ensemble, the table, curves and pictures.

  The dataset is the first member's `config.data.dataset_json` (or `dataset_json`), read with
  the members' shared geometry; `batches` (an iterable of batch dicts) replaces it in tests.
  Returns the report (`report`) with `outputs` (written paths) added.
  """
  run_dirs = expand_dirs(run_dirs)
  names, configs, mods, variables = load_members(run_dirs, step)
  config = configs[0]
  if dataset_json:
    config.data.dataset_json = dataset_json
  bs = int(batch_size or config.eval.batch_size)
  total = None
  if batches is None:
    batches, total = dataset_batches(config, split, bs, max_samples)
  out_dir = out_dir or os.path.join(os.path.dirname(os.path.abspath(run_dirs[0])), f"eval_{split}")
  writer = (PredictionWriter(out_dir, class_ids_of(config), num_panels)
            if save_predictions else None)
  res = run_evaluation(mods, variables, batches, config, names=names, on_batch=writer,
                       total=total, progress=progress)
  rep = report(res)
  rep.update(split=split, dataset_json=config.data.dataset_json, run_dirs=list(run_dirs),
             outputs=output_paths(out_dir))
  if writer is not None:
    rep["outputs"].update(predictions=writer.pred_dir, panels=writer.panels,
                          legend=os.path.join(out_dir, "legend.png"))
  write_outputs(rep, out_dir)
  return rep
