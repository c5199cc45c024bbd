"""The study runner's library (`reproduce.py`): the paper's comparisons as resumable studies.

A study is a list of rows (`Row`: a name and config overrides on top of the base config);
every row is trained and evaluated once per seed. The studies:

  ablation     the paper's variants (stereo, stereo+rgb_ipm, stereo+feat_ipm, full, cmd,
               ipm_unet) and the Pseudo-LiDAR baselines; seed ensembles; distance curves
  data_amount  `full` at train_fraction 0.1, 0.25, 0.5, 1.0
  geometry     faithful vs `model.exact_geometry` (full and stereo), with distance curves
  probe        the disparity probe (`probe.run_probe`) of the ablation's stereo and cmd runs
  parallax     what makes the stereo branch use parallax: the stereo gain (IoU with parallax
               minus with right = left) against baseline, schedule, image size, disparity
               levels, texture, geometry, the disparity loss (`levers`)

Run identity. A run is its resolved config minus the seed and the fields that do not change
training (`_NEUTRAL`): it lives in `<runs_root>/<variant>-<hash of that config>/ckpt_<seed>`,
so two rows (or two studies) with the same config share their runs (the data-amount 1.0 row
is the ablation's `full`), and any change, including a `--config.X=...` override, gives new
directories: runs never collide.

Done. A (row, seed) is done when `results.json` in the output folder records it under the
same config hash (a clean clone with committed results has nothing to do), or when its run
directory holds the final checkpoint and its evaluation (`eval/metrics.json`), which is then
harvested. Anything else is trained (an interrupted run resumes from its last checkpoint)
and evaluated; `results.json` is rewritten after every run, atomically. `max_runs` stops after
that many new runs.

Outputs: `results.json` (schema in `write_outputs`; metrics as fractions), `table.md` (the
paper's format, percent, with the paper's numbers beside ours), and pictures.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import os
import time
from typing import Any, Callable, Mapping, Sequence

from absl import logging
import jax
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

from sbevnet_jax import (checkpoints, errors, eval_lib, fileio, metrics, probe,  # noqa: E402
                         train_lib, validate)
from sbevnet_jax.data import pipeline  # noqa: E402

CLASSES = metrics.NAMED_ORDER
RESULTS_FILE = "results.json"
# Fields that do not change what a run computes (logging, I/O, parallelism of the reader).
_NEUTRAL = ("seed", "workdir_root", "data.num_workers", "data.prefetch", "data.read_threads",
            "train.log_every", "train.log_images", "train.checkpoint_every",
            "train.keep_checkpoints", "eval.batch_size")


@dataclasses.dataclass(frozen=True)
class Row:
  """One line of a study: `overrides` (dotted config paths -> values) on the base config.
  `kind` 'train' trains and evaluates; 'probe' probes the runs of `overrides`' config."""
  name: str
  overrides: Mapping[str, Any]
  kind: str = "train"


ABLATION_VARIANTS = ("stereo", "stereo+rgb_ipm", "stereo+feat_ipm", "full", "cmd", "ipm_unet",
                     "pseudo_lidar_unet", "pseudo_lidar_seg")
FRACTIONS = (0.1, 0.25, 0.5, 1.0)


def _variant(v: str, **more) -> dict:
  return {"model.variant": v, **more}


# The rendering and training levers of the embedded default (configs/synthetic.py; a test
# checks they agree): a 0.8 m baseline and the disparity loss on the cost volume.
DEFAULT_LEVERS = dict(tx=0.8, max_disp=32, width=192, epochs=3, exact=False,
                      disparity_weight=1.0, photometric_weight=0.0, texture=1.0,
                      pitch_jitter=0.0)


def levers(variant: str = "stereo", **changes) -> dict:
  """Absolute overrides of everything the parallax study varies, `DEFAULT_LEVERS` with
  `changes` (so a row does not depend on the base config's values of them): the synthetic
  rig's baseline `tx` (m), the disparity range `max_disp` (px: max_disp/4 cost-volume
  levels), the image `width` (CARLA's field of view, the camera scaled, height 112/192 of
  it), the schedule (`epochs`), `exact` geometry, the `disparity_weight` of the disparity
  loss, the `texture` amplitude of the rendered towns and the vehicle's `pitch_jitter`
  (horizon shift, with 0.1 m of bounce). Each distinct rendering gets its own dataset folder;
  the default's is data/synthetic."""
  unknown = set(changes) - set(DEFAULT_LEVERS)
  if unknown:
    raise KeyError(f"levers: unknown {sorted(unknown)}; known {sorted(DEFAULT_LEVERS)}")
  v = dict(DEFAULT_LEVERS, **changes)
  width = int(v["width"])
  height = int(round(width * 112 / 192 / 4)) * 4
  s = width / 512
  render_keys = ("tx", "max_disp", "width", "texture", "pitch_jitter")
  data = "data/synthetic"
  if any(v[k] != DEFAULT_LEVERS[k] for k in render_keys):
    data = (f"data/synthetic_tx{v['tx']:g}_d{v['max_disp']}_w{width}_tex{v['texture']:g}"
            + (f"_pitch{v['pitch_jitter']:g}" if v["pitch_jitter"] else ""))
  return {"model.variant": variant, "geometry.tx": float(v["tx"]),
          "geometry.max_disp": int(v["max_disp"]), "geometry.image_w": width,
          "geometry.image_h": height, "geometry.f": 179.2531 * s, "geometry.cx": width / 2,
          "geometry.cy": height / 2, "optim.num_epochs": int(v["epochs"]),
          "model.exact_geometry": bool(v["exact"]),
          "loss.disparity_weight": float(v["disparity_weight"]),
          **({"loss.photometric_weight": float(v["photometric_weight"])}
             if v["photometric_weight"] else {}),
          "data.synthetic.texture": float(v["texture"]),
          "data.synthetic.pitch_jitter": float(v["pitch_jitter"]),
          "data.synthetic.height_jitter": 0.1 if v["pitch_jitter"] else 0.0,
          "data.dataset_json": f"{data}/dataset.json"}


FIRST = dict(tx=0.2, disparity_weight=0.0)      # the first embedded default (no stereo gain)
PARALLAX = (
    Row("stereo, first default (0.2 m, no disparity loss)", levers(**FIRST)),
    Row("full, first default", levers("full", **FIRST)),
    Row("stereo, first default, 10 epochs", levers(**FIRST, epochs=10)),
    Row("stereo, first default, 320 px images", levers(**FIRST, width=320)),
    Row("stereo, first default, 16 disparity levels", levers(**FIRST, max_disp=64)),
    Row("stereo, first default, texture x2", levers(**FIRST, texture=2.0)),
    Row("stereo, first default, exact geometry", levers(**FIRST, exact=True)),
    Row("stereo, first default, disparity loss", levers(tx=0.2)),
    Row("stereo, 0.8 m baseline", levers(disparity_weight=0.0)),
    Row("stereo, 1.0 m baseline, 16 levels", levers(tx=1.0, max_disp=64, disparity_weight=0.0)),
    Row("stereo, 0.8 m, pitch and bounce", levers(disparity_weight=0.0, pitch_jitter=0.03)),
    Row("stereo, 0.8 m, pitch and bounce, disparity loss", levers(pitch_jitter=0.03)),
    Row("stereo, default (0.8 m + disparity loss)", levers()),
    Row("full, default (0.8 m + disparity loss)", levers("full")),
)


# Depth signals of the stereo branch at the default rig (0.8 m): none (the paper), the
# self-supervised photometric loss, the ground-truth disparity loss (the default).
DEPTH_SIGNALS = {"no depth loss": dict(disparity_weight=0.0),
                 "photometric loss": dict(disparity_weight=0.0, photometric_weight=1.0),
                 "disparity loss": dict()}
SELF_SUPERVISED = tuple(
    Row(f"{v} ({name})", levers(v, **signal)) for v in ("stereo", "full")
    for name, signal in DEPTH_SIGNALS.items()) + tuple(
    Row(f"stereo ({name}, texture x2)", levers(texture=2.0, **signal))
    for name, signal in DEPTH_SIGNALS.items() if name != "disparity loss")


STUDIES: dict[str, tuple[Row, ...]] = {
    "ablation": tuple(Row(v, _variant(v)) for v in ABLATION_VARIANTS),
    # Below 100% the authors' collapse check (after every epoch) is off: at 10% an epoch is 20
    # steps, too early to judge. It does not change a run that completes, so the 100% row
    # keeps it and is the ablation's `full`.
    "data_amount": tuple(Row(f"full, {int(f * 100)}% of the data",
                             _variant("full", train_fraction=f,
                                      **({} if f == 1.0 else {"train.check_degenerate": False})))
                         for f in FRACTIONS),
    "geometry": (Row("stereo", _variant("stereo")),
                 Row("stereo + exact geometry", _variant("stereo", **{"model.exact_geometry": True})),
                 Row("full", _variant("full")),
                 Row("full + exact geometry", _variant("full", **{"model.exact_geometry": True}))),
    "probe": (Row("stereo", _variant("stereo"), kind="probe"),
              Row("cmd", _variant("cmd"), kind="probe"),
              Row("stereo, no disparity loss", _variant("stereo", **{"loss.disparity_weight": 0.0}),
                  kind="probe"),
              Row("cmd, no disparity loss", _variant("cmd", **{"loss.disparity_weight": 0.0}),
                  kind="probe"),
              Row("stereo, photometric loss", levers(**DEPTH_SIGNALS["photometric loss"]),
                  kind="probe"),
              Row("full, no disparity loss", levers("full", **DEPTH_SIGNALS["no depth loss"]),
                  kind="probe"),
              Row("full, photometric loss", levers("full", **DEPTH_SIGNALS["photometric loss"]),
                  kind="probe"),
              Row("full", _variant("full"), kind="probe")),
    "parallax": PARALLAX,
    "self_supervised": SELF_SUPERVISED,
}

# The paper's numbers (percent): CARLA (Table 1) and KITTI (Table 2), disparity probe 3-px
# error (Sec. 4.6.2) and data amount (Sec. 4.6.4). Rows the paper does not have are absent.
_P = lambda miou, road, sidewalk, car, building, vegetation: dict(
    miou=miou, iou=dict(road=road, sidewalk=sidewalk, car=car, building=building,
                        vegetation=vegetation))
PAPER = {
    "stereo": {"carla": _P(36.10, 64.74, 30.01, 39.76, 14.14, 31.85),
               "kitti": _P(50.01, 78.41, 40.16, 41.96, 30.45, 59.05),
               "probe_carla_bad3_pct": 7.92},
    "stereo+rgb_ipm": {"carla": _P(39.77, 65.01, 33.24, 47.88, 19.53, 33.20),
                       "kitti": _P(49.56, 78.37, 39.83, 42.47, 28.34, 58.80)},
    "stereo+feat_ipm": {"carla": _P(42.29, 71.29, 38.46, 51.97, 19.95, 29.79),
                        "kitti": _P(50.60, 80.16, 41.08, 43.64, 29.19, 58.92)},
    "full": {"carla": _P(44.36, 72.82, 40.69, 55.32, 20.78, 32.07),
             "kitti": _P(51.36, 80.23, 41.86, 42.81, 31.35, 59.43),
             "carla_ensemble": _P(47.92, 75.36, 44.25, 60.17, 24.47, 35.33),
             "kitti_ensemble": _P(53.85, 82.22, 45.70, 44.97, 34.54, 61.83)},
    "cmd": {"carla": _P(40.10, 69.07, 35.16, 45.45, 18.08, 32.71),
            "kitti": _P(50.73, 80.59, 41.67, 43.16, 29.13, 59.37),
            "probe_carla_bad3_pct": 6.84},
    "ipm_unet": {"carla": _P(32.30, 66.36, 32.77, 41.37, 5.78, 15.24),
                 "kitti": _P(34.93, 68.40, 26.65, 28.49, 4.53, 46.57)},
    "pseudo_lidar_unet": {"carla": _P(36.61, 63.55, 29.97, 45.64, 12.01, 31.87),
                          "kitti": _P(28.97, 61.83, 21.36, 5.55, 12.74, 43.38)},
    "pseudo_lidar_seg": {"carla": _P(25.63, 37.64, 25.44, 35.15, 13.50, 16.40),
                         "kitti": _P(18.69, 35.51, 14.56, 13.50, 12.64, 17.26)},
    "full, 10% of the data": {"carla": {"miou": 26.10}},
    "full, 100% of the data": {"carla": {"miou": 44.36}},
}


# ----------------------------------------------------------------------------- configs, runs


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """A copy of `config` with dotted-path overrides; an unknown path is an error."""
  out = ml_collections.ConfigDict(copy.deepcopy(config.to_dict()))
  for path, value in overrides.items():
    *parents, leaf = path.split(".")
    node = out
    for p in parents:
      if p not in node:
        raise KeyError(f"study override {path!r}: config has no section {p!r}")
      node = node[p]
    if leaf not in node:
      raise KeyError(f"study override {path!r}: config has no field {leaf!r}")
    node[leaf] = value
  return out


def _drop(d: dict, path: str) -> None:
  *parents, leaf = path.split(".")
  for p in parents:
    d = d.get(p, {})
  d.pop(leaf, None)


# Optional features: while the switch has its off value, the switch and its options change
# nothing and are left out of the hash (so a new optional feature renames no existing run).
_OPTIONAL = {"loss.photometric_weight": (0.0, ("loss.photometric_ssim",
                                               "loss.photometric_automask",
                                               "loss.smoothness_weight"))}


def _get_path(d: dict, path: str, default=None):
  for p in path.split("."):
    if not isinstance(d, dict) or p not in d:
      return default
    d = d[p]
  return d


def config_hash(config: ml_collections.ConfigDict) -> str:
  """12 hex digits of sha1 over the config without seed, the `_NEUTRAL` fields and the
  `_OPTIONAL` features that are off."""
  d = json.loads(config.to_json())
  for path in _NEUTRAL:
    _drop(d, path)
  for switch, (off, options) in _OPTIONAL.items():
    if _get_path(d, switch, off) == off:
      for path in (switch,) + options:
        _drop(d, path)
  return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def run_dir(runs_root: str, config: ml_collections.ConfigDict, seed: int) -> str:
  slug = str(config.model.variant).replace("+", "_")
  return os.path.join(runs_root, f"{slug}-{config_hash(config)}", f"ckpt_{seed}")


def with_seed(config: ml_collections.ConfigDict, seed: int) -> ml_collections.ConfigDict:
  return apply_overrides(config, {"seed": int(seed)})


def uses_stereo(config) -> bool:
  return str(config.model.variant) not in ("ipm_unet",)


# ----------------------------------------------------------------------------- one run


def _final_step(run_path: str) -> int | None:
  try:
    return checkpoints.latest_step(run_path)
  except Exception:   # a damaged directory: train_lib decides what to do with it
    return None


def _eval_file(run_path: str) -> str:
  return os.path.join(run_path, "eval", "metrics.json")


def _seed_record(rep: Mapping, name: str, run_path: str, chash: str, wall_s: float | None
                 ) -> dict:
  """The per-seed entry of results.json from an evaluation report."""
  row = rep["models"][name]
  rec = {"miou": row["miou"], "iou": dict(row["iou"]), "config_hash": chash,
         "run_dir": run_path}
  if "stereo_gain" in rep and name in rep["stereo_gain"]:
    rec["stereo_gain"] = rep["stereo_gain"][name]
    ctrl = rep["models"][name + eval_lib.NO_PARALLAX]
    rec["no_parallax"] = {"miou": ctrl["miou"], "iou": dict(ctrl["iou"])}
  curves = rep.get("distance_curves", {}).get(name)
  if curves:
    rec["distance"] = {"d": curves["d"], "within": curves["within"]["miou"],
                       "beyond": curves["beyond"]["miou"]}
  if wall_s is not None:
    rec["wall_s"] = float(wall_s)
  return rec


def evaluate_run(run_path: str, config) -> dict:
  """Scores one run on the test split (parallax control for stereo variants) into
  `<run>/eval/`; returns the report."""
  return eval_lib.evaluate_run_dirs([run_path], out_dir=os.path.join(run_path, "eval"),
                                    parallax_control=uses_stereo(config), progress=False)


def train_run(config, run_path: str) -> float:
  """Trains (or resumes) one run; returns the wall time of this call."""
  t0 = time.time()
  train_lib.train_and_evaluate(config, run_path)
  return time.time() - t0


def harvest(run_path: str, chash: str) -> dict | None:
  """The seed record of a finished run directory (final checkpoint + eval), else None."""
  path = _eval_file(run_path)
  if not os.path.exists(path):
    return None
  with open(path) as f:
    rep = json.load(f)
  name = rep["members"][0]
  rep["distance_curves"] = _load_curves(os.path.join(run_path, "eval"))
  wall = None
  timing = os.path.join(run_path, "eval", "study_wall_s.json")
  if os.path.exists(timing):
    with open(timing) as f:
      wall = json.load(f)["wall_s"]
  return _seed_record(rep, name, run_path, chash, wall)


def _load_curves(out_dir: str) -> dict:
  path = os.path.join(out_dir, "distance_curves.json")
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    return json.load(f)


def _is_finished(run_path: str, config) -> bool:
  """The run directory holds the final step (its config's total) and its evaluation."""
  if not os.path.exists(_eval_file(run_path)):
    return False
  step = _final_step(run_path)
  meta = os.path.join(checkpoints.checkpoint_dir(run_path), str(step), "meta", "metadata")
  if step is None:
    return False
  if os.path.exists(meta):
    with open(meta) as f:
      total = json.load(f).get("total_steps")
    return total is None or int(total) == int(step)
  return True


# ----------------------------------------------------------------------------- statistics


def _vec(rec: Mapping) -> np.ndarray:
  return np.array([rec["miou"]] + [rec["iou"].get(c, np.nan) for c in CLASSES], np.float64)


def _unvec(v: np.ndarray) -> dict:
  return {"miou": float(v[0]), "iou": {c: float(x) for c, x in zip(CLASSES, v[1:])}}


def summarise(seeds: Mapping[str, Mapping]) -> tuple[dict | None, dict | None]:
  """(mean, std over seeds (ddof 1; 0 with one seed)) of the successful seeds' metrics."""
  ok = [r for r in seeds.values() if "miou" in r]
  if not ok:
    return None, None
  vals = np.stack([_vec(r) for r in ok])
  std = vals.std(0, ddof=1) if len(ok) > 1 else np.zeros(vals.shape[1])
  return _unvec(vals.mean(0)), _unvec(std)


def compare(a: Mapping, b: Mapping, key: str = "miou", beyond: float | None = None) -> dict:
  """`b - a` on the seed means of two rows, its standard error (Welch, from the seed spreads)
  and a verdict: 'higher' / 'lower' when |diff| > 2 SE (about 95% with few seeds), else
  'unresolved'. Rows are results.json rows. `beyond=d` compares the mIoU of the cells beyond
  d metres (a distance of the seeds' `distance` curves) instead of the whole grid's."""
  def values(row):
    out = []
    for r in row["seeds"].values():
      if beyond is not None:
        c = r.get("distance")
        v = c["beyond"][c["d"].index(beyond)] if c and beyond in c["d"] else None
        if v is not None:
          out.append(v)
      elif key == "miou" and "miou" in r:
        out.append(r["miou"])
      elif key == "stereo_gain" and "stereo_gain" in r:
        out.append(r["stereo_gain"]["miou"])
    return np.asarray(out, np.float64)

  va, vb = values(a), values(b)
  if len(va) == 0 or len(vb) == 0:
    return {"diff": None, "se": None, "verdict": "missing"}
  diff = float(vb.mean() - va.mean())
  var = (va.var(ddof=1) / len(va) if len(va) > 1 else 0.0) + (
      vb.var(ddof=1) / len(vb) if len(vb) > 1 else 0.0)
  if len(va) < 2 or len(vb) < 2:           # one run has no spread: no standard error
    se, verdict = None, "unresolved"
  else:
    se = float(math.sqrt(var))
    verdict = "higher" if diff > 2 * se else "lower" if diff < -2 * se else "unresolved"
  return {"diff": diff, "se": se, "verdict": verdict, "n": [len(va), len(vb)]}


# ----------------------------------------------------------------------------- the runner


@dataclasses.dataclass
class Plan:
  """What a study has to do: one entry per (row, seed)."""
  study: str
  rows: list[Row]
  seeds: list[int]
  base: ml_collections.ConfigDict
  runs_root: str
  out_dir: str

  def row_config(self, row: Row) -> ml_collections.ConfigDict:
    return apply_overrides(self.base, row.overrides)


def make_plan(base, study: str, *, seeds: Sequence[int], variants: Sequence[str] | None = None,
              runs_root: str | None = None, out_dir: str | None = None,
              studies: Mapping[str, Sequence[Row]] | None = None) -> Plan:
  studies = STUDIES if studies is None else studies
  if study not in studies:
    raise errors.UserInputError(f"--study={study!r} is not one of {sorted(studies)}")
  rows = list(studies[study])
  if variants:
    names = {r.name for r in rows}
    unknown = [v for v in variants if v not in names]
    if unknown:
      raise errors.UserInputError(f"--variants: {unknown} are not rows of study {study!r} "
                       f"(rows: {[r.name for r in rows]})")
    rows = [r for r in rows if r.name in variants]
  if not seeds:
    raise errors.UserInputError("--seeds is empty")
  for r in rows:                      # every override names a real field, before any work
    try:                              # and every row's config can train (validate.py)
      validate.check_config(apply_overrides(base, r.overrides), training=True)
    except errors.ConfigError as e:
      raise errors.ConfigError(f"study {study!r}, row {r.name!r}: {e}") from e
  name = str(base.name)
  return Plan(study, rows, [int(s) for s in seeds], base,
              runs_root or os.path.join("runs", name, "studies"),
              out_dir or os.path.join("results", name, study))


def load_results(out_dir: str) -> dict:
  path = os.path.join(out_dir, RESULTS_FILE)
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    return json.load(f)


def _row_entry(results: Mapping, name: str) -> dict:
  for r in results.get("rows", []):
    if r["name"] == name:
      return r
  return {}


@dataclasses.dataclass
class Task:
  row: Row
  seed: int
  config: ml_collections.ConfigDict     # with the seed
  run_dir: str
  chash: str


def tasks(plan: Plan) -> list[Task]:
  """Every (row, seed), seed by seed (all rows of the first seed first, so a partial study
  already covers every row)."""
  configs = [(row, rc, config_hash(rc)) for row in plan.rows for rc in [plan.row_config(row)]]
  out = []
  for s in plan.seeds:
    for row, rc, chash in configs:
      out.append(Task(row, s, with_seed(rc, s), run_dir(plan.runs_root, rc, s), chash))
  return out


def _recorded(results: Mapping, task: Task) -> dict | None:
  rec = _row_entry(results, task.row.name).get("seeds", {}).get(str(task.seed))
  if rec and rec.get("config_hash") == task.chash:
    return rec
  return None


def recorded_elsewhere(plan: Plan) -> dict[tuple[str, str], dict]:
  """(config hash, seed) -> the trained run's record in the other studies' results next to
  this study's output folder (the same run under another row name: the data-amount 1.0 row
  is the ablation's `full`; the geometry study's faithful rows are the ablation's). Probe
  records are not runs and are never borrowed."""
  parent = os.path.dirname(os.path.abspath(plan.out_dir))
  own = os.path.abspath(plan.out_dir)
  out = {}
  if not os.path.isdir(parent):
    return out
  for name in sorted(os.listdir(parent)):
    d = os.path.join(parent, name)
    if d == own or not os.path.isfile(os.path.join(d, RESULTS_FILE)):
      continue
    for row in load_results(d).get("rows", []):
      for seed, rec in row.get("seeds", {}).items():
        if isinstance(rec, Mapping) and "miou" in rec and rec.get("config_hash"):
          out.setdefault((rec["config_hash"], seed), {**rec, "recorded_in": name})
  return out


def status(plan: Plan, results: Mapping) -> list[tuple[Task, str, dict | None]]:
  """(task, 'recorded' | 'finished' | 'partial' | 'todo', record or None) per task; a run
  recorded by another study (same configuration and seed) counts as recorded."""
  out = []
  elsewhere = recorded_elsewhere(plan)
  for t in tasks(plan):
    rec = _recorded(results, t)
    if rec is None and t.row.kind != "probe":
      rec = elsewhere.get((t.chash, str(t.seed)))
    if rec is not None:
      out.append((t, "recorded", rec))
    elif t.row.kind == "probe":
      p = os.path.join(t.run_dir, "probe", probe.PROBE_FILE)
      out.append((t, "finished" if os.path.exists(p) else "todo", None))
    elif _is_finished(t.run_dir, t.config):
      out.append((t, "finished", None))
    elif _final_step(t.run_dir) is not None:
      out.append((t, "partial", None))
    else:
      out.append((t, "todo", None))
  return out


def estimate_s(results: Mapping, plan: Plan) -> float | None:
  """Mean wall time of the runs already finished (any row of this study's results)."""
  walls = [r["wall_s"] for row in results.get("rows", []) for r in row.get("seeds", {}).values()
           if isinstance(r, Mapping) and r.get("wall_s")]
  return float(np.mean(walls)) if walls else None


def _probe_record(task: Task, out: Mapping, chash: str, wall: float | None) -> dict:
  keys = ("epe", "bad3_pct", "d1_pct")
  rec = {k: float(out[k]) for k in keys if k in out}
  rec.update(config_hash=chash, run_dir=task.run_dir)
  if wall is not None:
    rec["wall_s"] = wall
  return rec


def check_datasets(configs: Sequence[ml_collections.ConfigDict]) -> None:
  """Before any run of a study starts: every dataset the runs read opens and lists only
  present, readable files (`pipeline.open_split`, what each run checks again at its start),
  so a bad file stops the study before its first run, not in its tenth."""
  seen = set()
  for c in configs:
    key = (str(c.data.dataset_json), bool(c.data.get("allow_outside_paths", False)))
    if key not in seen:
      seen.add(key)
      for split in ("train", "test"):
        pipeline.open_split(c, split)


def execute(plan: Plan, *, max_runs: int | None = None, probe_steps: int = 1000,
            log: Callable[[str], None] = print) -> dict:
  """Runs what is not done (at most `max_runs` new runs), recording after each; then seed
  summaries, ensembles and outputs. Returns the results dict."""
  results = load_results(plan.out_dir)
  results = _skeleton(plan, results)
  new = 0
  t_start = time.time()
  todo = status(plan, results)
  remaining = sum(1 for _, s, _ in todo if s not in ("recorded",))
  check_datasets([t.config for t, s, _ in todo if s in ("todo", "partial")
                  and t.row.kind != "probe"])
  for task, state, rec in todo:
    entry = _row_entry(results, task.row.name)
    if state == "recorded":
      if _recorded(results, task) is None:          # another study's record of this run
        entry.setdefault("seeds", {})[str(task.seed)] = dict(rec)
        log(f"[{plan.study}] {task.row.name} seed {task.seed}: the same run as in "
            f"{rec['recorded_in']}, mIoU {100 * rec['miou']:.2f}")
      continue
    if task.row.kind == "probe":
      record = _do_probe(task, state, probe_steps, plan, log)
    else:
      if state != "finished":
        if max_runs is not None and new >= max_runs:
          continue
        new += 1
        log(f"[{plan.study}] {task.row.name} seed {task.seed}: training in {task.run_dir} "
            f"({'resuming' if state == 'partial' else 'new'}; {remaining} not done)")
        try:
          wall = train_run(task.config, task.run_dir)
          evaluate_run(task.run_dir, task.config)
        except (train_lib.TrainingCollapsed, train_lib.NonFiniteError) as e:
          entry.setdefault("seeds", {})[str(task.seed)] = {
              "failed": f"{type(e).__name__}: {e}", "config_hash": task.chash,
              "run_dir": task.run_dir}
          _save(plan, results)
          log(f"[{plan.study}] {task.row.name} seed {task.seed}: FAILED ({e})")
          continue
        _write_wall(task.run_dir, wall)
      record = harvest(task.run_dir, task.chash)
      if record is None:
        record = _seed_record(evaluate_run(task.run_dir, task.config),
                              os.path.basename(task.run_dir), task.run_dir, task.chash, None)
    entry.setdefault("seeds", {})[str(task.seed)] = record
    remaining -= 1
    _save(plan, results)
    score = (f"mIoU {100 * record['miou']:.2f}" if "miou" in record else
             f"3-px error {record.get('bad3_pct', float('nan')):.2f}%")
    gain = (f", stereo gain {100 * record['stereo_gain']['miou']:+.2f}"
            if "stereo_gain" in record else "")
    log(f"[{plan.study}] {task.row.name} seed {task.seed}: {score}{gain} "
        f"(run {record.get('wall_s', 0) / 60:.1f} min; {(time.time() - t_start) / 60:.1f} min "
        f"so far, {remaining} left)")
  finalize(plan, results, log=log)
  return results


def _do_probe(task: Task, state: str, steps: int, plan: Plan, log) -> dict:
  """Trains the probed run when it is missing, then probes it."""
  out_dir = os.path.join(task.run_dir, "probe")
  path = os.path.join(out_dir, probe.PROBE_FILE)
  wall = None
  if state != "finished":
    if not _is_finished(task.run_dir, task.config):
      log(f"[{plan.study}] {task.row.name} seed {task.seed}: training the probed run first")
      _write_wall(task.run_dir, train_run(task.config, task.run_dir))
      evaluate_run(task.run_dir, task.config)
    t0 = time.time()
    probe.run_probe(task.run_dir, steps=steps, out_dir=out_dir)
    wall = time.time() - t0
  with open(path) as f:
    return _probe_record(task, json.load(f), task.chash, wall)


def _write_wall(run_path: str, wall: float) -> None:
  os.makedirs(os.path.join(run_path, "eval"), exist_ok=True)
  path = os.path.join(run_path, "eval", "study_wall_s.json")
  prev = 0.0
  if os.path.exists(path):            # a resumed run adds to its earlier part
    with open(path) as f:
      prev = json.load(f)["wall_s"]
  with open(path, "w") as f:
    json.dump({"wall_s": prev + float(wall)}, f)


def _skeleton(plan: Plan, results: Mapping) -> dict:
  """results with this plan's rows present (earlier rows of other selections kept)."""
  out = dict(results)
  out["study"] = plan.study
  out["config"] = json.loads(plan.base.to_json())
  rows = list(out.get("rows", []))
  have = {r["name"] for r in rows}
  for row in plan.rows:
    if row.name not in have:
      rows.append({"name": row.name, "overrides": dict(row.overrides), "seeds": {}})
  order = [r.name for r in STUDIES.get(plan.study, plan.rows)]
  rows.sort(key=lambda r: order.index(r["name"]) if r["name"] in order else len(order))
  for r in rows:
    r["overrides"] = dict(next((x.overrides for x in plan.rows if x.name == r["name"]),
                               r.get("overrides", {})))
  out["rows"] = rows
  out["paper"] = {r["name"]: PAPER[r["name"]] for r in rows if r["name"] in PAPER}
  return out


def _save(plan: Plan, results: Mapping) -> None:
  fileio.atomic_write_json(os.path.join(plan.out_dir, RESULTS_FILE), results, indent=1)


def finalize(plan: Plan, results: dict, *, log=print) -> dict:
  """Seed means/stds, the seed ensembles (rows with >= 2 seeds whose run directories are
  here), and the outputs."""
  for row in results["rows"]:
    seeds = row.get("seeds", {})
    if any("bad3_pct" in r for r in seeds.values()):
      vals = {k: [r[k] for r in seeds.values() if k in r] for k in ("epe", "bad3_pct", "d1_pct")}
      row["mean"] = {k: float(np.mean(v)) for k, v in vals.items() if v}
      row["std"] = {k: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
                    for k, v in vals.items() if v}
      row.setdefault("ensemble", None)
      continue
    row["mean"], row["std"] = summarise(seeds)
    gains = [r["stereo_gain"]["miou"] for r in seeds.values() if "stereo_gain" in r]
    if gains:
      row["stereo_gain_mean"] = float(np.mean(gains))
      row["stereo_gain_std"] = float(np.std(gains, ddof=1)) if len(gains) > 1 else 0.0
    _ensemble(plan, row, log)
  _save(plan, results)
  write_outputs(plan, results)
  return results


def _ensemble(plan: Plan, row: dict, log) -> None:
  """Evaluates the seed ensemble of a row over the recorded seeds whose run directories are
  here, when that is more seeds than the recorded ensemble has (a clean clone has no run
  directories and keeps the committed ensemble; a checkout that lost some keeps the larger
  one). The ensemble's gain is over the mean of its own seeds."""
  ok = {s: r for s, r in row.get("seeds", {}).items() if "miou" in r}
  row.setdefault("ensemble", None)
  if len(ok) < 2:
    row["ensemble"] = None
    return
  prev = row.get("ensemble")
  if prev and not set(prev["seeds"]) <= set(ok):
    prev = row["ensemble"] = None         # a seed it averaged is no longer recorded
  seeds = sorted((s for s in ok if os.path.exists(ok[s]["run_dir"])), key=int)
  if len(seeds) < 2 or (prev and len(prev["seeds"]) >= len(seeds)):
    return
  dirs = [ok[s]["run_dir"] for s in seeds]
  out_dir = os.path.join(os.path.dirname(os.path.dirname(dirs[0])),
                         f"ensemble_{os.path.basename(os.path.dirname(dirs[0]))}")
  config = checkpoints.load_config(dirs[0])
  rep = eval_lib.evaluate_run_dirs(dirs, out_dir=out_dir, progress=False,
                                   parallax_control=uses_stereo(config))
  rec = _seed_record(rep, "ensemble", out_dir, ok[seeds[0]]["config_hash"], None)
  rec.pop("run_dir")
  rec["seeds"] = seeds
  rec["gain_over_mean"] = rec["miou"] - float(np.mean([ok[s]["miou"] for s in seeds]))
  row["ensemble"] = rec
  log(f"[{plan.study}] {row['name']} ensemble of seeds {','.join(seeds)}: mIoU "
      f"{100 * rec['miou']:.2f} ({100 * rec['gain_over_mean']:+.2f} over the seed mean)")


# ----------------------------------------------------------------------------- outputs


def _pct(x) -> str:
  return "–" if x is None else f"{100 * x:.2f}"


def _pm(mean, std, key=None, n: int = 2) -> str:
  """mean ± std in percent; the bare value for one seed (a spread of one run is not 0)."""
  if mean is None:
    return "–"
  m = mean["miou"] if key is None else mean["iou"].get(key)
  s = std["miou"] if key is None else std["iou"].get(key)
  return f"{100 * m:.2f}" if n < 2 else f"{100 * m:.2f} ± {100 * s:.2f}"


def markdown_table(results: Mapping) -> str:
  """The paper-style table: mean ± std over seeds (percent), ensembles, stereo gain, and the
  paper's CARLA / KITTI mIoU with each row's difference to stereo-only, ours and theirs."""
  rows = results["rows"]
  if any("bad3_pct" in r.get("mean", {}) or {} for r in rows if r.get("mean")):
    return _probe_table(results)
  base = next((r for r in rows if r["name"] == "stereo" and r.get("mean")), None)
  head = ("| row | seeds | mIoU | " + " | ".join(CLASSES) + " | stereo gain | Δ vs stereo | "
          "paper CARLA | Δ CARLA | paper KITTI | Δ KITTI |")
  lines = [head, "|" + "---|" * (len(CLASSES) + 9)]
  paper = results.get("paper", {})
  p_st = PAPER.get("stereo", {})
  for r in rows:
    mean, std = r.get("mean"), r.get("std")
    n = sum(1 for s in r.get("seeds", {}).values() if "miou" in s)
    n_gain = sum(1 for s in r.get("seeds", {}).values() if "stereo_gain" in s)
    gain = ("–" if "stereo_gain_mean" not in r else
            f"{100 * r['stereo_gain_mean']:+.2f}" if n_gain < 2 else
            f"{100 * r['stereo_gain_mean']:+.2f} ± {100 * r['stereo_gain_std']:.2f}")
    delta = (f"{100 * (mean['miou'] - base['mean']['miou']):+.2f}"
             if base is not None and mean is not None and r is not base else "–")
    pc, pk = paper.get(r["name"], {}).get("carla"), paper.get(r["name"], {}).get("kitti")
    dc = (f"{pc['miou'] - p_st['carla']['miou']:+.2f}" if pc and r["name"] != "stereo"
          and "carla" in p_st and "iou" in pc else "–")
    dk = (f"{pk['miou'] - p_st['kitti']['miou']:+.2f}" if pk and r["name"] != "stereo" else "–")
    cells = [r["name"], str(n), _pm(mean, std, n=n)] + [_pm(mean, std, c, n) for c in CLASSES] + [
        gain, delta, f"{pc['miou']:.2f}" if pc else "–", dc, f"{pk['miou']:.2f}" if pk else "–",
        dk]
    lines.append("| " + " | ".join(cells) + " |")
    ens = r.get("ensemble")
    if ens:
        pe = paper.get(r["name"], {})
        subset = ("" if len(ens["seeds"]) == n else
                  f" (seeds {','.join(ens['seeds'])})")     # the others' runs were not here
        cells = [f"{r['name']} ensemble{subset}", str(len(ens["seeds"])), _pct(ens["miou"])] + [
            _pct(ens["iou"].get(c)) for c in CLASSES] + [
            f"{100 * ens['stereo_gain']['miou']:+.2f}" if "stereo_gain" in ens else "–",
            f"{100 * ens['gain_over_mean']:+.2f} over its seeds",
            f"{pe['carla_ensemble']['miou']:.2f}" if "carla_ensemble" in pe else "–",
            (f"{pe['carla_ensemble']['miou'] - pe['carla']['miou']:+.2f} over the model"
             if "carla_ensemble" in pe else "–"),
            f"{pe['kitti_ensemble']['miou']:.2f}" if "kitti_ensemble" in pe else "–",
            (f"{pe['kitti_ensemble']['miou'] - pe['kitti']['miou']:+.2f} over the model"
             if "kitti_ensemble" in pe else "–")]
        lines.append("| " + " | ".join(cells) + " |")
  if not any(r["name"] in paper for r in rows):   # a study the paper has no rows of
    lines = ["|".join(line.split("|")[:-5]) + "|" for line in lines]
  failed = [f"{r['name']} seed {k}" for r in rows for k, v in r.get("seeds", {}).items()
            if "failed" in v]
  lines += ["", _wall_line(results)] + ([f"Failed (left out): {', '.join(failed)}."]
                                         if failed else [])
  return "\n".join(lines) + "\n"


def _wall_line(results: Mapping) -> str:
  walls = [v["wall_s"] for r in results["rows"] for v in r.get("seeds", {}).values()
           if isinstance(v, Mapping) and v.get("wall_s")]
  if not walls:
    return "No run time recorded."
  return (f"{len(walls)} runs, {sum(walls) / 3600:.1f} h of training and evaluation in all "
          f"({np.median(walls) / 60:.1f} min median per run) on the machine that ran them.")


def _probe_table(results: Mapping) -> str:
  lines = ["| probed run | seeds | EPE (px) | 3-px error (%) | KITTI D1 (%) | paper 3-px error, "
           "CARLA (%) |", "|---|---|---|---|---|---|"]
  for r in results["rows"]:
    m, s = r.get("mean") or {}, r.get("std") or {}
    n = sum(1 for x in r.get("seeds", {}).values() if "bad3_pct" in x)
    cell = lambda k: ("–" if k not in m else f"{m[k]:.2f}" if n < 2 else
                      f"{m[k]:.2f} ± {s.get(k, 0):.2f}")
    variant = r.get("overrides", {}).get("model.variant", r["name"])
    p = PAPER.get(variant, {}).get("probe_carla_bad3_pct")
    lines.append(f"| {r['name']} | {n} | {cell('epe')} | {cell('bad3_pct')} | {cell('d1_pct')} "
                 f"| {p if p is not None else '–'} |")
  lines += ["", "Probe wall times: " + _wall_line(results)]
  return "\n".join(lines) + "\n"


def write_outputs(plan: Plan, results: Mapping) -> dict:
  """table.md and the study's pictures in the output folder."""
  os.makedirs(plan.out_dir, exist_ok=True)
  paths = {"results": os.path.join(plan.out_dir, RESULTS_FILE),
           "table": os.path.join(plan.out_dir, "table.md")}
  with open(paths["table"], "w") as f:
    f.write(markdown_table(results))
  text = claims_table(results)
  if text:
    paths["claims"] = os.path.join(plan.out_dir, "claims.md")
    with open(paths["claims"], "w") as f:
      f.write(text)
  if plan.study in PLOTS:
    for name, fn in PLOTS[plan.study].items():
      path = os.path.join(plan.out_dir, name)
      if fn(results, path):
        paths[name] = path
  return paths


# ----------------------------------------------------------------------------- claims


def _row(results: Mapping, name: str) -> Mapping | None:
  r = _row_entry(results, name)
  return r if r and any("miou" in s for s in r.get("seeds", {}).values()) else None


def _paper_delta(low: str, high: str) -> str:
  """The paper's mIoU of `high` minus `low` on each dataset it reports both for (`PAPER`)."""
  out = [f"{PAPER[high][k]['miou'] - PAPER[low][k]['miou']:+.2f} {k.upper()}"
         for k in ("carla", "kitti") if k in PAPER.get(low, {}) and k in PAPER.get(high, {})]
  return ", ".join(out) or "not in the paper"


def _pair_claim(results, claim: str, low: str, high: str,
                beyond: float | None = None) -> dict | None:
  """'`high` above `low`': ours (difference of seed means, SE, verdict) and the paper's;
  `beyond=d`: on the cells beyond d metres only."""
  a, b = _row(results, low), _row(results, high)
  if a is None or b is None:
    return None
  c = compare(a, b, beyond=beyond)
  if c["diff"] is None:
    return None
  paper = _paper_delta(low, high)
  verdict = {"higher": "supports", "lower": "contradicts"}.get(c["verdict"], "cannot resolve")
  return {"claim": claim, "ours": c, "paper": paper, "verdict": verdict}


def _ensemble_claim(results) -> dict | None:
  r = _row(results, "full")
  if r is None or not r.get("ensemble"):
    return None
  seeds = [s["miou"] for s in r["seeds"].values() if "miou" in s]
  gain = r["ensemble"]["gain_over_mean"]
  sd = float(np.std(seeds, ddof=1)) if len(seeds) > 1 else None
  # an ensemble gain is resolved when it exceeds the standard error of the seed mean twice
  se = sd / math.sqrt(len(seeds)) if sd else None
  verdict = ("cannot resolve" if se is None else "supports" if gain > 2 * se else
             "contradicts" if gain < -2 * se else "cannot resolve")
  return {"claim": "an ensemble of seeds beats the seed mean (full)",
          "ours": {"diff": gain, "se": se, "n": [len(seeds)]},
          "paper": "+3.56 (CARLA, 8 seeds), +2.49 (KITTI)", "verdict": verdict}


def _distance_claim(results, name: str = "full") -> dict | None:
  r = _row(results, name)
  if r is None:
    return None
  curves = [s["distance"] for s in r["seeds"].values() if "distance" in s]
  if not curves:
    return None
  near = [c["within"][0] for c in curves if c["within"][0] is not None]
  far = [c["beyond"][-1] for c in curves if c["beyond"][-1] is not None]
  if not near or not far:
    return None
  d0, d1 = curves[0]["d"][0], curves[0]["d"][-1]
  diff = float(np.mean(far) - np.mean(near))
  sd = np.sqrt(np.var(near, ddof=1) / len(near) + np.var(far, ddof=1) / len(far)) if min(
      len(near), len(far)) > 1 else None
  verdict = ("cannot resolve" if sd is None else "supports" if diff < -2 * sd else
             "contradicts" if diff > 2 * sd else "cannot resolve")
  return {"claim": f"IoU falls with distance ({name}: cells beyond {d1:g} m vs within {d0:g} m)",
          "ours": {"diff": diff, "se": None if sd is None else float(sd), "n": [len(near)]},
          "paper": "falls for every method (Sec. 4.6.1)", "verdict": verdict}


def claims(results: Mapping) -> list[dict]:
  """The paper's comparative claims this study's results can speak to, each with our
  difference of seed means, its standard error and a verdict (`compare`: resolved when the
  difference exceeds two standard errors)."""
  study = results.get("study")
  out = []
  if study == "ablation":
    pairs = [("stereo + RGB IPM above stereo only", "stereo", "stereo+rgb_ipm"),
             ("stereo + feature IPM above stereo only", "stereo", "stereo+feat_ipm"),
             ("full above stereo + RGB IPM", "stereo+rgb_ipm", "full"),
             ("full above stereo + feature IPM", "stereo+feat_ipm", "full"),
             ("full above stereo only", "stereo", "full"),
             ("CMD above stereo only", "stereo", "cmd"),
             ("full above CMD", "cmd", "full"),
             ("full above IPM + BEV U-Net", "ipm_unet", "full"),
             ("stereo only above IPM + BEV U-Net", "ipm_unet", "stereo"),
             ("full above Pseudo-LiDAR + BEV U-Net", "pseudo_lidar_unet", "full"),
             ("Pseudo-LiDAR + BEV U-Net above Pseudo-LiDAR + segmentation", "pseudo_lidar_seg",
              "pseudo_lidar_unet")]
    out += [c for c in (_pair_claim(results, *p) for p in pairs) if c]
    out += [c for c in (_ensemble_claim(results), _distance_claim(results, "full"),
                        _distance_claim(results, "stereo")) if c]
  elif study == "data_amount":
    c = _pair_claim(results, "100% of the data above 10%", "full, 10% of the data",
                    "full, 100% of the data")
    out += [c] if c else []
  elif study == "geometry":
    out += [c for c in (
        _pair_claim(results, "exact geometry above faithful (full)", "full",
                    "full + exact geometry"),
        _pair_claim(results, "exact geometry above faithful (stereo)", "stereo",
                    "stereo + exact geometry"),
        _pair_claim(results, "exact geometry above faithful beyond 20 m (full)", "full",
                    "full + exact geometry", beyond=20.0),
        _pair_claim(results, "exact geometry above faithful beyond 20 m (stereo)", "stereo",
                    "stereo + exact geometry", beyond=20.0)) if c]
  return out


def claims_table(results: Mapping) -> str:
  rows = claims(results)
  if not rows:
    return ""
  lines = ["| claim (paper) | paper | ours: difference ± SE (mIoU points) | seeds | verdict |",
           "|---|---|---|---|---|"]
  for c in rows:
    o = c["ours"]
    se = "" if o.get("se") is None else f" ± {100 * o['se']:.2f}"
    lines.append(f"| {c['claim']} | {c['paper']} | {100 * o['diff']:+.2f}{se} | "
                 f"{'/'.join(str(n) for n in o.get('n', []))} | {c['verdict']} |")
  lines.append("")
  lines.append("A verdict is *supports* / *contradicts* when our difference exceeds two standard "
               "errors (from the seed spreads, Welch), else *cannot resolve*; a row with one "
               "seed on either side has no standard error and cannot resolve.")
  return "\n".join(lines) + "\n"


def _done_rows(results):
  return [r for r in results["rows"] if r.get("mean") and "miou" in r["mean"]]


def plot_rows(results: Mapping, path: str, title: str | None = None) -> bool:
  """mIoU per row (mean ± std over seeds, dots = seeds), ensembles, the paper's values."""
  rows = _done_rows(results)
  if not rows:
    return False
  fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(rows) + 2), 4.2))
  x = np.arange(len(rows))
  means = [100 * r["mean"]["miou"] for r in rows]
  stds = [100 * r["std"]["miou"] for r in rows]
  ax.bar(x, means, yerr=stds, capsize=4, color="#6a9fd4", label="ours: seed mean ± std")
  for i, r in enumerate(rows):
    vals = [100 * s["miou"] for s in r["seeds"].values() if "miou" in s]
    ax.scatter(np.full(len(vals), i) + np.linspace(-0.15, 0.15, len(vals)), vals, s=12,
               color="#1b3b6f", zorder=3)
    if r.get("ensemble"):
      ax.scatter([i], [100 * r["ensemble"]["miou"]], marker="*", s=120, color="#e08a1e",
                 zorder=4, label="ours: ensemble" if i == next(
                     j for j, q in enumerate(rows) if q.get("ensemble")) else None)
  for key, marker, color in (("carla", "D", "#c0392b"), ("kitti", "s", "#27ae60")):
    pts = [(i, PAPER.get(r["name"], {}).get(key, {}).get("miou")) for i, r in enumerate(rows)]
    pts = [(i, v) for i, v in pts if v is not None]
    if pts:
      ax.scatter(*zip(*pts), marker=marker, color=color, zorder=5, label=f"paper, {key.upper()}")
  ax.set_xticks(x, [r["name"] for r in rows], rotation=25, ha="right")
  ax.set_ylabel("mIoU (%)")
  counts = sorted({sum(1 for v in r["seeds"].values() if "miou" in v) for r in rows})
  n = (f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}")
  ax.set_title(title or f"{results['study']}: synthetic test town, {n} "
               f"seed{'s' if counts[-1] > 1 else ''} per row")
  ax.legend(fontsize=8, loc="best")
  ax.grid(axis="y", alpha=0.3)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return True


def plot_distance(results: Mapping, path: str, names: Sequence[str] = ("stereo", "full")
                  ) -> bool:
  """IoU within / beyond d: the rows in `names` (seed mean ± std) and their ensembles."""
  rows = {r["name"]: r for r in _done_rows(results)}
  rows = {n: rows[n] for n in names if n in rows}
  if not rows:
    return False
  fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
  for side, ax in zip(("within", "beyond"), axes):
    for name, r in rows.items():
      curves = [s["distance"] for s in r["seeds"].values() if "distance" in s]
      if not curves:
        continue
      d = curves[0]["d"]
      vals = np.array([[np.nan if v is None else 100 * v for v in c[side]] for c in curves])
      m, s = np.nanmean(vals, 0), (np.nanstd(vals, 0, ddof=1) if len(vals) > 1
                                   else np.zeros(vals.shape[1]))
      line = ax.plot(d, m, marker="o", label=f"{name} ({len(curves)} seed{'s' if len(curves) > 1 else ''})")[0]
      ax.fill_between(d, m - s, m + s, alpha=0.2, color=line.get_color())
      ens = r.get("ensemble")
      if ens and "distance" in ens:
        ax.plot(ens["distance"]["d"], [np.nan if v is None else 100 * v
                                       for v in ens["distance"][side]],
                linestyle="--", color=line.get_color(), label=f"{name} ensemble")
    ax.set_xlabel("d (m from the camera)")
    ax.set_title(f"cells {'within' if side == 'within' else 'beyond'} d")
    ax.grid(alpha=0.3)
  axes[0].set_ylabel("mIoU (%)")
  axes[1].legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return True


def plot_data_amount(results: Mapping, path: str) -> bool:
  rows = _done_rows(results)
  pts = [(r["overrides"].get("train_fraction", 1.0), r) for r in rows]
  if not pts:
    return False
  pts.sort(key=lambda p: p[0])
  fig, ax = plt.subplots(figsize=(6, 4))
  f = [100 * p[0] for p in pts]
  m = [100 * p[1]["mean"]["miou"] for p in pts]
  s = [100 * p[1]["std"]["miou"] for p in pts]
  ax.errorbar(f, m, yerr=s, marker="o", capsize=4, label="ours: seed mean ± std")
  for x, (_, r) in zip(f, pts):
    vals = [100 * v["miou"] for v in r["seeds"].values() if "miou" in v]
    ax.scatter([x] * len(vals), vals, s=10, color="#1b3b6f")
  ax.scatter([10, 100], [26.10, 44.36], marker="D", color="#c0392b", zorder=5,
             label="paper, CARLA (10%, 100%)")
  ax.set_xscale("log")
  ax.set_xticks(f, [f"{v:g}%" for v in f])
  ax.set_xlabel("training data used")
  ax.set_ylabel("mIoU (%)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)
  return True


PLOTS = {
    "ablation": {"ablation.png": plot_rows, "distance.png": plot_distance},
    "data_amount": {"data_amount.png": plot_data_amount},
    "geometry": {"geometry.png": plot_rows,
                 "distance.png": lambda res, p: plot_distance(
                     res, p, ("stereo", "stereo + exact geometry", "full",
                              "full + exact geometry"))},
}


# ----------------------------------------------------------------------------- dry run


def describe(plan: Plan, results: Mapping) -> str:
  """What is done and what remains, with a time estimate from the finished runs."""
  st = status(plan, results)
  lines = [f"study {plan.study}: {len(plan.rows)} rows x seeds {plan.seeds}; runs under "
           f"{plan.runs_root}, results in {plan.out_dir}"]
  for t, s, rec in st:
    score = ""
    if rec and "miou" in rec:
      score = f" mIoU {100 * rec['miou']:.2f}"
    elif rec and "bad3_pct" in rec:
      score = f" 3-px error {rec['bad3_pct']:.2f}%"
    elif rec and "failed" in rec:
      score = f" FAILED: {rec['failed'][:80]}"
    if rec and "recorded_in" in rec and _recorded(results, t) is None:
      score += f" (recorded in {rec['recorded_in']})"
    lines.append(f"  {t.row.name:28s} seed {t.seed}: {s:9s}{score}  ({t.run_dir})")
  n_todo = sum(1 for _, s, _ in st if s in ("todo", "partial"))
  n_done = len(st) - n_todo
  est = estimate_s(results, plan)
  eta = (f"about {n_todo * est / 3600:.1f} h at {est / 60:.1f} min per run (the mean of the "
         "finished runs)" if est and n_todo else "no estimate (no finished run records a wall "
         "time)" if n_todo else "nothing to do")
  lines.append(f"{n_done} done, {n_todo} remaining: {eta}")
  return "\n".join(lines)
