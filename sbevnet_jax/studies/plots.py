"""The studies' pictures: seed means with their spreads and each seed, the paper's values,
the probe's errors, distance curves and the data-amount curve, drawn from a study's
results.json (rows with per-seed records, the seed mean / std and the ensemble; metrics are
fractions). The drawing helpers they share with the other pictures are `sbevnet_jax.viz`'s.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from sbevnet_jax import charts, metrics
from sbevnet_jax.studies import condition
from sbevnet_jax.studies.rows import FRACTIONS, PAPER, data_amount_row


def _done_rows(results: Mapping) -> list:
  return [r for r in results["rows"] if r.get("mean") and "miou" in r["mean"]]


def _seed_values(r: Mapping, metric: str) -> list:
  """Percent values of `metric` ('miou' or 'stereo_gain') over a row's recorded seeds."""
  if metric == "stereo_gain":
    return [100 * s["stereo_gain"]["miou"] for s in r["seeds"].values() if "stereo_gain" in s]
  return [100 * s["miou"] for s in r["seeds"].values() if "miou" in s]


def plot_study_rows(results: Mapping, path, paper: Mapping = {}, title: str | None = None,
                    metric: str = "miou") -> bool:
  """`metric` per row ('miou', or 'stereo_gain': mIoU with parallax minus with right = left)
  as seed mean ± std bars, one dot per seed, the ensembles (stars) and, for mIoU, the paper's
  CARLA / KITTI values of rows named as in `paper`. False when no row has a value."""
  rows = [r for r in _done_rows(results) if _seed_values(r, metric)]
  if not rows:
    return False
  fig = Figure(figsize=(max(6, 1.1 * len(rows) + 2), 4.2))
  ax = fig.subplots()
  x = np.arange(len(rows))
  vals = [_seed_values(r, metric) for r in rows]
  stat = [metrics.seed_mean_std(v) for v in vals]
  ax.bar(x, [m for m, _ in stat], capsize=4, color="#6a9fd4", yerr=[s for _, s in stat],
         label="ours: seed mean ± std")
  first_ensemble = True
  for i, (r, v) in enumerate(zip(rows, vals)):
    ax.scatter(np.full(len(v), i) + np.linspace(-0.15, 0.15, len(v)), v, s=12, color="#1b3b6f",
               zorder=3)
    ens = r.get("ensemble") or {}
    y = (100 * ens["miou"] if metric == "miou" and "miou" in ens else
         100 * ens["stereo_gain"]["miou"] if metric == "stereo_gain" and "stereo_gain" in ens
         else None)
    if y is not None:
      ax.scatter([i], [y], marker="*", s=120, color="#e08a1e", zorder=4,
                 label="ours: ensemble" if first_ensemble else None)
      first_ensemble = False
  for key, marker, color in (("carla", "D", "#c0392b"), ("kitti", "s", "#27ae60")):
    pts = [(i, paper.get(r["name"], {}).get(key, {}).get("miou")) for i, r in enumerate(rows)]
    pts = [(i, p) for i, p in pts if p is not None and metric == "miou"]
    if pts:
      ax.scatter(*zip(*pts), marker=marker, color=color, zorder=5, label=f"paper, {key.upper()}")
  ax.set_xticks(x, [r["name"] for r in rows], rotation=25, ha="right")
  ax.set_ylabel("mIoU (%)" if metric == "miou" else "stereo gain (mIoU points)")
  counts = sorted({len(v) for v in vals})
  n = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
  ax.set_title(title or f"{results['study']}: synthetic test town, {n} "
               f"seed{'s' if counts[-1] > 1 else ''} per row")
  ax.legend(fontsize=8, loc="best")
  ax.grid(axis="y", alpha=0.3)
  fig.tight_layout()
  fig.savefig(str(path), dpi=120)
  return True


def probe_label(results: Mapping, r: Mapping, n: int) -> str:
  """A probed row's label: its name (unique in the study), the depth signal that trained its
  volume where the name does not name a loss, and its seed count."""
  name = r["name"]
  if "loss" not in name:
    name = f"{name}: {condition.depth_signal(results, name)}"
  return f"{name} ({n} seed{'s' if n > 1 else ''})"


def plot_probe_rows(results: Mapping, path, paper: Mapping = {}) -> dict[str, float | None]:
  """The disparity probe's 3-px error per probed row (lower: the frozen cost volume holds more
  depth) as seed mean ± std bars, one dot per seed, and the paper's CARLA value of the row's
  variant (`paper[variant]['probe_carla_bad3_pct']`) beside the rows trained as the paper
  trained (no depth loss). Returns {label: the paper's value drawn beside it, or None}, top
  to bottom (empty, and nothing written, when no row is probed)."""
  rows = [(r, [s["bad3_pct"] for s in r.get("seeds", {}).values() if "bad3_pct" in s])
          for r in results["rows"]]
  rows = [(r, v) for r, v in rows if v]
  if not rows:
    return {}
  fig = Figure(figsize=(9, 0.45 * len(rows) + 1.6))
  ax = fig.subplots()
  y = np.arange(len(rows))[::-1]
  stat = [metrics.seed_mean_std(v) for _, v in rows]
  ax.barh(y, [m for m, _ in stat], color="#6a9fd4", capsize=4, xerr=[s for _, s in stat],
          label="ours: seed mean ± std")
  first, drawn = True, {}
  for yi, (r, v) in zip(y, rows):
    ax.scatter(v, np.full(len(v), yi) + np.linspace(-0.15, 0.15, len(v)), s=12,
               color="#1b3b6f", zorder=3)
    p = condition.paper_probe_error(results, r, paper)
    drawn[probe_label(results, r, len(v))] = p
    if p is not None:
      ax.scatter([p], [yi], marker="D", color="#c0392b", zorder=5,
                 label="paper, CARLA (no depth loss)" if first else None)
      first = False
  labels = [probe_label(results, r, len(v)) for r, v in rows]
  ax.set_yticks(y, labels)
  ax.set_xlabel("3-px disparity error of the probe (%), lower is better")
  fig.suptitle("disparity probe: the depth in each frozen cost volume")
  ax.legend(fontsize=8, loc="upper right")
  ax.grid(axis="x", alpha=0.3)
  fig.tight_layout()
  fig.savefig(str(path), dpi=120)
  return {label: drawn[label] for label in labels}


def plot_study_distance(results: Mapping, path, names: Sequence[str] = ("stereo", "full")
                        ) -> bool:
  """IoU within / beyond d of the rows in `names`: seed mean (band: ± std) and ensembles."""
  rows = {r["name"]: r for r in _done_rows(results)}
  series = []
  for name in (n for n in names if n in rows):
    r = rows[name]
    curves = [s["distance"] for s in r["seeds"].values() if "distance" in s]
    if not curves:
      continue
    stat = []
    for side in ("within", "beyond"):
      vals = np.array([[np.nan if v is None else v for v in c[side]] for c in curves], float)
      stat.append(metrics.seed_mean_std(vals, ignore_nan=True))
    series.append((f"{name} ({len(curves)} seed{'s' if len(curves) > 1 else ''})",
                   curves[0]["d"], list(stat[0][0]), list(stat[1][0]),
                   (stat[0][1], stat[1][1]), False))
    ens = r.get("ensemble")
    if ens and "distance" in ens:
      series.append((f"{name} ensemble", ens["distance"]["d"], ens["distance"]["within"],
                     ens["distance"]["beyond"], None, True))
  if not series:
    return False
  fig = Figure(figsize=(10, 3.8))
  charts.distance_axes(fig, series)
  fig.tight_layout()
  fig.savefig(str(path), dpi=120)
  return True


def plot_data_amount(results: Mapping, path) -> bool:
  """`full`'s mIoU against the fraction of the training data used (seed mean ± std, seeds as
  dots), with the paper's CARLA points (`PAPER`'s data-amount rows)."""
  pts = sorted(((r["overrides"].get("train_fraction", 1.0), r) for r in _done_rows(results)),
               key=lambda p: p[0])
  if not pts:
    return False
  fig = Figure(figsize=(6, 4))
  ax = fig.subplots()
  f = [100 * p[0] for p in pts]
  ax.errorbar(f, [100 * p[1]["mean"]["miou"] for p in pts],
              yerr=[100 * p[1]["std"]["miou"] for p in pts], marker="o", capsize=4,
              label="ours (full): seed mean ± std")
  for x, (_, r) in zip(f, pts):
    vals = [100 * v["miou"] for v in r["seeds"].values() if "miou" in v]
    ax.scatter([x] * len(vals), vals, s=10, color="#1b3b6f")
  paper = [(100 * f, PAPER[data_amount_row(f)]["carla"]["miou"]) for f in FRACTIONS
           if data_amount_row(f) in PAPER]
  ax.scatter([x for x, _ in paper], [m for _, m in paper], marker="D", color="#c0392b",
             zorder=5, label=f"paper, CARLA ({', '.join(f'{x:g}%' for x, _ in paper)})")
  ax.set_title("full (SBEVNet): mIoU against the training data used", fontsize=10)
  ax.set_xscale("log")
  ax.set_xticks(f, [f"{v:g}%" for v in f])
  ax.set_xlabel("training data used")
  ax.set_ylabel("mIoU (%)")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(str(path), dpi=120)
  return True


def _distance_plot(names):
  return lambda results, path: plot_study_distance(results, path, names)


# The pictures of each study: file name -> writer(results, path) -> bool (False: nothing to draw).
PLOTS = {
    "ablation": {"ablation.png": lambda r, p: plot_study_rows(r, p, PAPER),
                 "distance.png": _distance_plot(("stereo", "full"))},
    "data_amount": {"data_amount.png": plot_data_amount},
    "probe": {"probe.png": lambda r, p: plot_probe_rows(r, p, PAPER)},
    "geometry": {"geometry.png": lambda r, p: plot_study_rows(r, p, PAPER),
                 "distance.png": _distance_plot(("stereo", "stereo + exact geometry", "full",
                                                 "full + exact geometry"))},
    "self_supervised": {"self_supervised.png": lambda r, p: plot_study_rows(r, p, PAPER),
                        "stereo_gain.png": lambda r, p: plot_study_rows(
                            r, p, metric="stereo_gain")},
}
