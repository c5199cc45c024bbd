"""Segmentation metrics, pure maths: confusion matrices, IoU, mIoU, distance rings.

Protocol (the authors' `sbevnet/evaluate.py`, `EvaluateIOU` with `mask_key='mask'`):
arg-max over ALL output classes; only cells inside the visibility mask count; true/false
positives and false negatives are summed over the whole split (not averaged per image);
IoU = TP / (TP + FP + FN) per class; mIoU = mean over the five named classes of
`config.eval.class_ids` (name -> raw label id). A named class with TP + FP + FN = 0 over the
split has IoU 0 in the table (the authors add 1e-12 to the denominator), and is listed under
`undefined`.

The accumulator is a ring-resolved confusion matrix [R, C + 1, C] (R distance rings,
ground-truth row, predicted column; row C collects ground-truth ids outside [0, C), which can
only be false positives of the predicted class). Summing over rings gives the split's
confusion matrix; summing rings up to / after a distance gives the distance curves.
`confusion_matrix` / `confusion_step` are jittable (jnp); the rest is numpy on host totals.
Metrics are fractions in [0, 1]; tables print percent.
"""
from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from sbevnet_jax import geometry

NAMED_ORDER = ("road", "sidewalk", "car", "building", "vegetation")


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


def counted_mask(batch):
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


def class_histogram(pred: np.ndarray, valid: np.ndarray, n_classes: int) -> np.ndarray:
  """int64 [C]: predicted-class counts over all cells of the valid samples of `pred` [B, N, N]."""
  pred = np.asarray(pred)[np.asarray(valid, bool)]
  return np.bincount(pred.reshape(-1), minlength=n_classes)[:n_classes].astype(np.int64)


def is_collapsed(pred_hist: np.ndarray, threshold: float = 0.85) -> tuple[bool, int, float]:
  """The authors' check: does one class take more than `threshold` of the predicted cells?
  Returns (collapsed, that class, its fraction)."""
  hist = np.asarray(pred_hist, np.float64)
  frac = float(hist.max() / max(hist.sum(), 1.0))
  return frac > threshold, int(hist.argmax()), frac


def seed_mean_std(values, ignore_nan: bool = False) -> tuple[np.ndarray, np.ndarray]:
  """Mean and standard deviation over seeds (axis 0) of per-seed metric rows [n_seeds, ...]:
  the sample deviation (ddof 1), 0 with a single seed (one run has no spread to estimate);
  `ignore_nan`: NaN entries (a distance bin a seed has no cell in) are left out.
  The one seed statistic of the project: the evaluator's report, the studies and their
  pictures use it."""
  vals = np.asarray(values, np.float64)
  if vals.shape[0] == 0:
    raise ValueError("seed_mean_std: no seeds")
  mean, std = (np.nanmean, np.nanstd) if ignore_nan else (np.mean, np.std)
  spread = std(vals, 0, ddof=1) if vals.shape[0] > 1 else np.zeros(vals.shape[1:])
  return mean(vals, 0), spread
