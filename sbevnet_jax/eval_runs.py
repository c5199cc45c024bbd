"""Evaluating run directories: what `evaluate.py` and the study runner call.

`evaluate_run_dirs(run_dirs, split=..., out_dir=...)` rebuilds every member from its saved
config (`load_members`: every bad member refused, naming it, before any is restored; members
must share the BEV grid and classes, `check_compatible`), reads the split through the input
pipeline, scores the members and their ensemble with the one evaluator
(`eval_lib.run_evaluation`, the authors' protocol, optionally the parallax control) and
writes `metrics.json`, `table.md`, `distance_curves.{json,png}` and, with
`save_predictions`, per-sample PNGs and panels (`PredictionWriter`). Run directories come from
train.py or `checkpoints.save_for_inference` (converted authors' weights).
"""
from __future__ import annotations

import glob
import math
import os
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from sbevnet_jax import (
  charts,
  checkpoints,
  errors,
  eval_lib,
  fileio,
  geometry,
  metrics,
  models,
  validate,
  viz,
)
from sbevnet_jax.data import pipeline

_GRID_FIELDS = ("xmin", "xmax", "ymin", "ymax", "n_hmap", "camera_ext_x", "camera_ext_y",
                "image_w", "image_h")


def check_compatible(configs: Sequence[Any], names: Sequence[str]) -> None:
  """Raises errors.CheckpointError naming the member and field when members differ in BEV
  grid or classes."""
  Mismatch = errors.CheckpointError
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
    raise errors.UserInputError("no run directory given (--checkpoint DIR, or --ensemble DIR "
                                "[DIR ...] for several)")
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
      v.save_png(os.path.join(self.pred_dir, f"{idx:06d}_color.png"),
                 v.colorize(pred, self.palette))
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


def write_outputs(rep: Mapping, out_dir: str, labels: Mapping[str, str] | None = None) -> dict:
  """table.md, distance_curves.json and .png, then metrics.json in `out_dir`, each written
  atomically (`fileio`); metrics.json comes last, so its presence says the evaluation is
  complete (what the study runner reads back). `labels`: the picture's legend entry of each
  model name (default the name). Returns the paths."""
  os.makedirs(out_dir, exist_ok=True)
  paths = output_paths(out_dir)
  fileio.atomic_write(paths["table"], eval_lib.markdown_table(rep))
  fileio.atomic_write_json(paths["curves_json"], rep["distance_curves"], indent=2)
  curves = {(labels or {}).get(n, n): c for n, c in rep["distance_curves"].items()
            if not n.endswith(eval_lib.NO_PARALLAX)}
  charts.plot_distance_curves(curves, paths["curves_png"])
  fileio.atomic_write_json(paths["metrics"],
                           {k: v for k, v in rep.items() if k != "distance_curves"}, indent=2)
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
  dicts) replaces it in tests. Returns the report (`eval_lib.report`) with `outputs` (written
  paths).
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
  main = eval_lib.result_names(names, mods, False)[-1]   # the ensemble when there are several
  writer = (PredictionWriter(out_dir, metrics.class_ids_of(config), num_panels,
                             pred_index=len(names) if main == "ensemble" else 0,
                             grid=geometry.BEVGrid.from_config(config.geometry))
            if save_predictions else None)
  res = eval_lib.run_evaluation(mods, variables, batches, config, names=names, on_batch=writer,
                                total=total, progress=progress,
                                parallax_control=parallax_control)
  rep = eval_lib.report(res)
  rep.update(split=split, dataset_json=config.data.dataset_json, run_dirs=list(run_dirs),
             outputs=output_paths(out_dir))
  if writer is not None:
    rep["outputs"].update(predictions=writer.pred_dir, panels=writer.panels,
                          legend=os.path.join(out_dir, "legend.png"))
  labels = {n: f"{n} ({c.model.variant}, {c.name})" for n, c in zip(names, configs)}
  labels["ensemble"] = f"ensemble of the {len(names)} runs"
  rep["outputs"]["curves_legend"] = [labels.get(n, n) for n in rep["distance_curves"]
                                     if not n.endswith(eval_lib.NO_PARALLAX)]
  write_outputs(rep, out_dir, labels)
  return rep
