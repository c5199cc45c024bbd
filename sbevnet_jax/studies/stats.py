"""Seed statistics of study rows: the mean and spread over seeds (`summarise`) and the
difference of two rows with its standard error and a verdict (`compare`)."""
from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from sbevnet_jax import metrics

CLASSES = metrics.NAMED_ORDER


def _vec(rec: Mapping) -> np.ndarray:
  return np.array([rec["miou"]] + [rec["iou"].get(c, np.nan) for c in CLASSES], np.float64)


def _unvec(v: np.ndarray) -> dict:
  return {"miou": float(v[0]), "iou": {c: float(x) for c, x in zip(CLASSES, v[1:])}}


def summarise(seeds: Mapping[str, Mapping]) -> tuple[dict | None, dict | None]:
  """(mean, std over seeds (ddof 1; 0 with one seed)) of the successful seeds' metrics."""
  ok = [r for r in seeds.values() if "miou" in r]
  if not ok:
    return None, None
  mean, std = metrics.seed_mean_std(np.stack([_vec(r) for r in ok]))
  return _unvec(mean), _unvec(std)


def compare(a: Mapping, b: Mapping, key: str = "miou", beyond: float | None = None) -> dict:
  """`b - a` on the seed means of two rows, its standard error (Welch, from the seed spreads)
  and a verdict: 'higher' / 'lower' when |diff| > 2 SE (about 95% with few seeds), else
  'unresolved'. Rows are results.json rows; `key` is 'miou', 'stereo_gain' or a number each
  seed record holds (a probe's 'bad3_pct'). `beyond=d` compares the mIoU of the cells beyond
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
      elif key not in ("miou", "stereo_gain") and isinstance(r.get(key), (int, float)):
        out.append(r[key])                 # a probe's score, e.g. 'bad3_pct'

    return np.asarray(out, np.float64)

  va, vb = values(a), values(b)
  if len(va) == 0 or len(vb) == 0:
    return {"diff": None, "se": None, "verdict": "missing"}
  diff, se = welch(va, vb)
  return {"diff": diff, "se": se, "verdict": verdict(diff, se), "n": [len(va), len(vb)]}


def welch(a, b) -> tuple[float, float | None]:
  """(mean(b) - mean(a), its Welch standard error sqrt(var_a / n_a + var_b / n_b), sample
  variances), the one standard error of a difference of seed means; the error is None when
  either side has a single value (one run has no spread)."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  diff = float(b.mean() - a.mean())
  if len(a) < 2 or len(b) < 2:
    return diff, None
  return diff, float(math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b)))


def mean_se(values) -> float | None:
  """The standard error of a seed mean, std (ddof 1) / sqrt(n); None for a single value."""
  v = np.asarray(values, np.float64)
  return float(np.std(v, ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else None


def verdict(diff: float, se: float | None) -> str:
  """'higher' / 'lower' when |diff| exceeds two standard errors (about 95% with few seeds),
  else 'unresolved' (also without a standard error): the one verdict of every claim."""
  if se is None:
    return "unresolved"
  return "higher" if diff > 2 * se else "lower" if diff < -2 * se else "unresolved"

