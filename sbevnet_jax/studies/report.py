"""The studies' report: the paper-style tables (headed by their training condition,
`condition`), the paper's claims with our verdicts, and the files they are written to."""
from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from sbevnet_jax import fileio, metrics, provenance
from sbevnet_jax.studies import plots, stats
from sbevnet_jax.studies.condition import condition_text, paper_probe_error
from sbevnet_jax.studies.rows import PAPER
from sbevnet_jax.studies.stats import compare

# A claim's verdict from `stats.verdict` of (ours - the baseline): where higher is better, and
# where lower is (a probe's error, IoU with distance).
VERDICT_WORDS = {"higher": "supports", "lower": "contradicts", "unresolved": "cannot resolve"}
LOWER_VERDICT_WORDS = {"lower": "supports", "higher": "contradicts",
                       "unresolved": "cannot resolve"}

CLASSES = metrics.NAMED_ORDER
RESULTS_FILE = "results.json"


def row_entry(results: Mapping, name: str) -> dict:
  """The results.json row called `name` ({} when absent)."""
  for r in results.get("rows", []):
    if r["name"] == name:
      return r
  return {}


def _pct(x) -> str:
  return "–" if x is None else f"{100 * x:.2f}"


def _pm(mean, std, key=None, n: int = 2) -> str:
  """mean ± std in percent; the bare value for one seed (a spread of one run is not 0)."""
  if mean is None:
    return "–"
  m = mean["miou"] if key is None else mean["iou"].get(key)
  s = std["miou"] if key is None else std["iou"].get(key)
  return f"{100 * m:.2f}" if n < 2 else f"{100 * m:.2f} ± {100 * s:.2f}"


def _with_condition(results: Mapping, body: str) -> str:
  if not results.get("condition"):
    raise ValueError(f"results of study {results.get('study')!r} carry no training condition "
                     "(the runner writes it: python reproduce.py --study=NAME)")
  return condition_text(results["condition"]) + "\n\n" + body


def markdown_table(results: Mapping) -> str:
  """The paper-style table, headed by the training condition (`condition_text`): mean ± std
  over seeds (percent), ensembles, stereo gain, and the paper's CARLA / KITTI mIoU with each
  row's difference to stereo-only, ours and theirs."""
  return _with_condition(results, _table(results))


def _without(cells: list, cut: slice) -> list:
  del cells[cut]
  return cells


def _probe_cell(p: Mapping | None) -> str:
  if not p:
    return "–"
  return f"{p['mean']:.2f}" if p["n"] < 2 else f"{p['mean']:.2f} ± {p['std']:.2f} ({p['n']})"


def _table(results: Mapping) -> str:
  rows = results["rows"]
  if any("bad3_pct" in r.get("mean", {}) or {} for r in rows if r.get("mean")):
    return _probe_table(results)
  base = next((r for r in rows if r["name"] == "stereo" and r.get("mean")), None)
  head = ("| row | seeds | mIoU | " + " | ".join(CLASSES) + " | stereo gain | Δ vs stereo | "
          "paper CARLA | Δ CARLA | paper KITTI | Δ KITTI |")
  lines = [head, "|" + "---|" * (len(CLASSES) + 9)]
  probed = any(r.get("probe") for r in rows)
  if probed:                          # the probe of each row's runs (the probe study's records)
    lines = [lines[0][:-1] + "| probe 3-px error (%) |", lines[1] + "---|"]
  lines = [lines[0] + " trained on |", lines[1] + "---|"]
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
        dk] + ([_probe_cell(r.get("probe"))] if probed else []) + [machines_cell(r)]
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
             if "kitti_ensemble" in pe else "–")] + (["–"] if probed else []) + ["–"]
        lines.append("| " + " | ".join(cells) + " |")
  if not any(r["name"] in paper for r in rows):   # a study the paper has no rows of
    cut = slice(-7, -3) if probed else slice(-6, -2)          # the four paper columns
    lines = ["|".join(_without(line.split("|"), cut)) for line in lines]
  failed = [f"{r['name']} seed {k}" for r in rows for k, v in r.get("seeds", {}).items()
            if "failed" in v]
  if results.get("study") == "self_supervised":
    lines += [""] + depth_signal_summary(results)
  lines += ["", _wall_line(results)] + ([f"Failed (left out): {', '.join(failed)}."]
                                         if failed else [])
  return "\n".join(lines) + "\n"


def _gain_text(r: Mapping | None) -> str:
  if not r:
    return "not run"
  gains = [100 * s["stereo_gain"]["miou"] for s in r["seeds"].values() if "stereo_gain" in s]
  if not gains:
    return "not run"
  mean, std = metrics.seed_mean_std(gains)
  spread = f" ± {float(std):.2f}" if len(gains) > 1 else ""
  return f"{float(mean):+.2f}{spread} ({len(gains)} seed{'s' if len(gains) > 1 else ''})"


def depth_signal_summary(results: Mapping) -> list[str]:
  """One line per variant of the self-supervised study: its stereo gain without a depth loss,
  with the photometric loss and with the disparity loss, and the share of the disparity
  loss's gain (seed means) the photometric loss reaches; then, when the texture x2 rows are
  recorded, one line with their stereo gains and each seed's."""
  out = []
  for v in ("stereo", "full"):
    none, photo, gt = (row_entry(results, f"{v} ({k})") for k in
                       ("no depth loss", "photometric loss", "disparity loss"))
    line = (f"- `{v}`: stereo gain {_gain_text(none)} without a depth loss, {_gain_text(photo)} "
            f"with the photometric loss, {_gain_text(gt)} with the disparity loss")
    if photo.get("stereo_gain_mean") is not None and gt.get("stereo_gain_mean"):
      share = photo["stereo_gain_mean"] / gt["stereo_gain_mean"]
      car = (photo.get("mean") or {}).get("iou", {}).get("car")
      line += (f": the photometric loss, reading no label, reaches {100 * share:.0f}% of the "
               "disparity loss's gain" + (f" (car IoU {100 * car:.2f})" if car else ""))
    out.append(line + ".")
    proxy, both = (row_entry(results, f"{v} ({k})") for k in PROXY_SIGNALS)
    if proxy or both:
      out.append(f"- `{v}` with no label read: stereo gain {_gain_text(proxy)} with the proxy "
                 f"disparity loss ({_seed_gains(proxy)}), {_gain_text(both)} with proxy + "
                 f"photometric ({_seed_gains(both)}).")
  rule = default_rule(results)
  if rule:
    out.append("- " + rule["text"])
  none, photo = (row_entry(results, f"stereo ({k}, texture x2)")
                 for k in ("no depth loss", "photometric loss"))
  if none or photo:
    out.append(f"- `stereo` at texture x2: stereo gain {_gain_text(none)} without a depth loss "
               f"({_seed_gains(none)}), {_gain_text(photo)} with the photometric loss "
               f"({_seed_gains(photo)}).")
  return out


PROXY_SIGNALS = ("proxy disparity loss", "proxy + photometric loss")
RULE_MIN_GAIN = 0.10      # the stereo gain (a fraction of mIoU) the proxy must reach for stereo
RULE_SEEDS = 3            # seeds a row the rule is decided on


def default_rule(results: Mapping) -> dict | None:
  """The rule that decides the synthetic default's depth signal, stated before the proxy rows
  were trained: if `stereo` with the proxy (alone or with the photometric loss, whichever has
  the higher mean stereo gain) reaches a stereo gain of at least +10 and `full`'s mIoU with
  that signal is not below its mIoU with the ground-truth loss by more than two Welch standard
  errors (a 'contradicts' verdict), the default is to train with no depth label. It is decided on
  `RULE_SEEDS` seeds a row: before that, 'switch' is None and the text says so. Returns
  {'signal', 'gain', 'full', 'switch', 'text'}, or None while a row it needs has no seed."""
  gains = {k: row_entry(results, f"stereo ({k})").get("stereo_gain_mean") for k in PROXY_SIGNALS}
  if any(v is None for v in gains.values()):
    return None
  names = ([f"stereo ({k})" for k in PROXY_SIGNALS] + ["full (disparity loss)"]
           + [f"full ({k})" for k in PROXY_SIGNALS])
  fewest = min(sum(1 for s in row_entry(results, n).get("seeds", {}).values() if "miou" in s)
               for n in names)
  signal = max(PROXY_SIGNALS, key=lambda k: gains[k])
  full = _pair_claim(results, "", "full (disparity loss)", f"full ({signal})")
  if full is None:
    return None
  gain_ok = gains[signal] >= RULE_MIN_GAIN
  full_ok = full["verdict"] != "contradicts"
  c = full["ours"]
  se = "no SE" if c["se"] is None else f"SE {100 * c['se']:.2f}"
  switch = (gain_ok and full_ok) if fewest >= RULE_SEEDS else None
  text = (f"The default's rule: `stereo`'s better proxy signal ({signal}) gives a stereo gain "
          f"of {100 * gains[signal]:+.2f} ({'at least' if gain_ok else 'below'} +10), and "
          f"`full`'s mIoU with it differs from the ground-truth loss's by "
          f"{100 * c['diff']:+.2f} ({se}, {full['verdict']})")
  if switch is None:
    text += (f": not decided yet (it is decided on {RULE_SEEDS} seeds a row; the rows it reads "
             f"have {fewest} so far).")
  else:
    text += (f": switch the synthetic default to no depth label (the {signal})." if switch
             else ": keep the ground-truth disparity in the synthetic default.")
  return {"signal": signal, "gain": gains[signal], "full": full, "switch": switch, "text": text}


def _seed_gains(r: Mapping) -> str:
  """A row's stereo gain per seed ('seed 0 +6.24, seed 1 +9.56'), or 'no seeds'."""
  gains = [f"seed {k} {100 * v['stereo_gain']['miou']:+.2f}"
           for k, v in (r.get("seeds") or {}).items() if "stereo_gain" in v]
  return ", ".join(gains) or "no seeds"


def machines_cell(row: Mapping) -> str:
  """Where a row's seeds ran: each CPU family (`provenance.family`) with its seed count, e.g.
  "AVX2 (2), AVX-512 + BF16 (1)"; "provenance not recorded (3)" for records made before
  records carried it; ", dirty tree (k)" when k of them ran on uncommitted code."""
  seeds = [s for s in row.get("seeds", {}).values() if isinstance(s, Mapping) and "failed" not in s]
  if not seeds:
    return "–"
  counts: dict[str, int] = {}
  for s in seeds:
    fam = provenance.family(s.get("provenance"))
    counts[fam] = counts.get(fam, 0) + 1
  text = ", ".join(f"{k} ({n})" for k, n in sorted(counts.items(), key=lambda kv: -kv[1]))
  dirty = sum(1 for s in seeds if (s.get("provenance") or {}).get("dirty"))
  return text + (f", dirty tree ({dirty})" if dirty else "")


def claim_machines(results: Mapping, names) -> str:
  """The one CPU family every seed of the rows `names` ran on, or "mixed" (with "provenance
  not recorded" as a family of its own: records without it cannot be shown to match)."""
  fams = {provenance.family(s.get("provenance")) for n in names
          for s in row_entry(results, n).get("seeds", {}).values()
          if isinstance(s, Mapping) and "failed" not in s}
  return fams.pop() if len(fams) == 1 else "mixed"


def _wall_line(results: Mapping) -> str:
  walls = [v["wall_s"] for r in results["rows"] for v in r.get("seeds", {}).values()
           if isinstance(v, Mapping) and v.get("wall_s")]
  if not walls:
    return "No run time recorded."
  return (f"{len(walls)} runs, {sum(walls) / 3600:.1f} h of training and evaluation in all "
          f"({np.median(walls) / 60:.1f} min median per run) on the machine that ran them.")


def _probe_table(results: Mapping) -> str:
  lines = ["| probed run | seeds | EPE (px) | 3-px error (%) | KITTI D1 (%) | paper 3-px error, "
           "CARLA, no depth loss (%) | trained on |", "|---|---|---|---|---|---|---|"]
  for r in results["rows"]:
    m, s = r.get("mean") or {}, r.get("std") or {}
    n = sum(1 for x in r.get("seeds", {}).values() if "bad3_pct" in x)
    def cell(k, m=m, s=s, n=n):
      return "–" if k not in m else f"{m[k]:.2f}" if n < 2 else f"{m[k]:.2f} ± {s.get(k, 0):.2f}"
    p = paper_probe_error(results, r)
    lines.append(f"| {r['name']} | {n} | {cell('epe')} | {cell('bad3_pct')} | {cell('d1_pct')} "
                 f"| {p if p is not None else '–'} | {machines_cell(r)} |")
  lines += ["", "Probe wall times: " + _wall_line(results)]
  return "\n".join(lines) + "\n"


def write_outputs(plan: Any, results: Mapping) -> dict:
  """table.md, claims.md and the study's pictures in the output folder; a claims file or
  picture that the results no longer give (no row to compare or draw) is removed, so the
  folder never shows what its results.json does not hold."""
  os.makedirs(plan.out_dir, exist_ok=True)
  paths = {"results": os.path.join(plan.out_dir, RESULTS_FILE),
           "table": os.path.join(plan.out_dir, "table.md")}
  fileio.atomic_write(paths["table"], markdown_table(results))
  text = claims_table(results)
  claims_path = os.path.join(plan.out_dir, "claims.md")
  if text:
    paths["claims"] = fileio.atomic_write(claims_path, text)
  elif os.path.exists(claims_path):
    os.remove(claims_path)
  for name, fn in plots.PLOTS.get(plan.study, {}).items():
    path = os.path.join(plan.out_dir, name)
    if fn(results, path):
      paths[name] = path
    elif os.path.exists(path):
      os.remove(path)
  return paths



def _row(results: Mapping, name: str) -> Mapping | None:
  r = row_entry(results, name)
  return r if r and any("miou" in s for s in r.get("seeds", {}).values()) else None


def _paper_delta(low: str, high: str) -> str:
  """The paper's mIoU of `high` minus `low` on each dataset it reports both for (`PAPER`)."""
  out = [f"{PAPER[high][k]['miou'] - PAPER[low][k]['miou']:+.2f} {k.upper()}"
         for k in ("carla", "kitti") if k in PAPER.get(low, {}) and k in PAPER.get(high, {})]
  return ", ".join(out) or "not in the paper"


def _pair_claim(results, claim: str, low: str, high: str,
                beyond: float | None = None, key: str = "miou") -> dict | None:
  """'`high` above `low`': ours (difference of seed means, SE, verdict) and the paper's;
  `beyond=d`: on the cells beyond d metres only; `key`: 'miou' or 'stereo_gain'."""
  a, b = _row(results, low), _row(results, high)
  if a is None or b is None:
    return None
  c = compare(a, b, beyond=beyond, key=key)
  if c["diff"] is None:
    return None
  paper = _paper_delta(low, high)
  verdict = VERDICT_WORDS.get(c["verdict"], "cannot resolve")
  return {"claim": claim, "ours": c, "paper": paper, "verdict": verdict,
          "machines": claim_machines(results, (low, high))}


def _ensemble_claim(results) -> dict | None:
  r = _row(results, "full")
  if r is None or not r.get("ensemble"):
    return None
  seeds = [s["miou"] for s in r["seeds"].values() if "miou" in s]
  gain = r["ensemble"]["gain_over_mean"]
  # an ensemble gain is resolved when it exceeds the standard error of the seed mean twice
  se = stats.mean_se(seeds) or None
  verdict = VERDICT_WORDS[stats.verdict(gain, se)]
  return {"claim": "an ensemble of seeds beats the seed mean (full)",
          "ours": {"diff": gain, "se": se, "n": [len(seeds)]},
          "paper": _paper_ensemble_gain(), "verdict": verdict}


def _paper_ensemble_gain() -> str:
  """The paper's ensemble gain over its model, from `PAPER['full']`: "+3.56 (CARLA, 8 seeds),
  +2.49 (KITTI)"."""
  p = PAPER["full"]
  gain = lambda k: p[f"{k}_ensemble"]["miou"] - p[k]["miou"]
  return (f"{gain('carla'):+.2f} (CARLA, {p['ensemble_seeds']} seeds), "
          f"{gain('kitti'):+.2f} (KITTI)")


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
  diff, sd = stats.welch(near, far)
  verdict = LOWER_VERDICT_WORDS[stats.verdict(diff, sd)]
  return {"claim": f"IoU falls with distance ({name}: cells beyond {d1:g} m vs within {d0:g} m)",
          "ours": {"diff": diff, "se": None if sd is None else float(sd), "n": [len(near)]},
          "paper": "falls for every method (Sec. 4.6.1)", "verdict": verdict}


def _signal_claims(results) -> list[dict]:
  """The self-supervised study's claims on the proxy disparity: its stereo gain against the
  ground-truth loss's and the photometric loss's, alone and with the photometric loss, for
  stereo and full, and full's mIoU against the ground-truth loss's."""
  out = []
  for v in ("stereo", "full"):
    for proxy, name in zip(PROXY_SIGNALS, ("the proxy disparity loss", "proxy + photometric")):
      for other, other_name in (("disparity loss", "the ground-truth disparity loss"),
                                ("photometric loss", "the photometric loss")):
        out.append(_pair_claim(results, f"{v}: stereo gain with {name} above {other_name}",
                               f"{v} ({other})", f"{v} ({proxy})", key="stereo_gain"))
    for proxy, name in zip(PROXY_SIGNALS, ("the proxy disparity loss", "proxy + photometric")):
      if v == "full":
        out.append(_pair_claim(results, f"full: mIoU with {name} above the ground-truth "
                               "disparity loss", "full (disparity loss)", f"full ({proxy})"))
  return [c for c in out if c]


def _probe_claim(results, claim: str, base: str, other: str, paper: str) -> dict | None:
  """'`other`'s cost volume holds more depth than `base`'s': the difference of their seed
  means of the probe's 3-px error (`other` - `base`; negative supports), its SE, a verdict."""
  a, b = row_entry(results, base), row_entry(results, other)
  if not a or not b:
    return None
  c = compare(a, b, key="bad3_pct")
  if c["diff"] is None:
    return None
  ours = {k: (None if c.get(k) is None else c[k] / 100) for k in ("diff", "se")}  # fractions
  ours["n"] = c["n"]
  verdict = LOWER_VERDICT_WORDS.get(c["verdict"], "cannot resolve")
  return {"claim": claim, "ours": ours, "paper": paper, "verdict": verdict,
          "machines": claim_machines(results, (base, other))}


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
  elif study == "probe":
    paper = f"{PAPER['cmd']['probe_carla_bad3_pct'] - PAPER['stereo']['probe_carla_bad3_pct']:+.2f}"
    out += [c for c in (
        _probe_claim(results, "CMD's volume holds more depth than stereo only's, no depth loss "
                     "(the paper's condition)", "stereo, no disparity loss",
                     "cmd, no disparity loss", paper + " CARLA"),
        _probe_claim(results, "CMD's volume holds more depth than stereo only's, both with the "
                     "disparity loss", "stereo", "cmd", "not in the paper"),
        _probe_claim(results, "the photometric loss gives stereo only's volume more depth than "
                     "no depth loss", "stereo, no disparity loss", "stereo, photometric loss",
                     "not in the paper"),
        _probe_claim(results, "the disparity loss gives stereo only's volume more depth than the "
                     "photometric loss", "stereo, photometric loss", "stereo",
                     "not in the paper"),
        _probe_claim(results, "twice the texture gives the photometric loss's volume more depth",
                     "stereo, photometric loss", "stereo, photometric loss, texture x2",
                     "not in the paper"),
        *(_probe_claim(results, f"the ground-truth disparity loss gives {v}'s volume more depth "
                       "than the proxy disparity loss", f"{v}, proxy disparity loss",
                       "stereo" if v == "stereo" else "full", "not in the paper")
          for v in ("stereo", "full")),
        *(_probe_claim(results, f"the proxy disparity loss gives {v}'s volume more depth than "
                       "the photometric loss", f"{v}, photometric loss",
                       f"{v}, proxy disparity loss", "not in the paper")
          for v in ("stereo", "full"))) if c]
  elif study == "self_supervised":
    out += _signal_claims(results)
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
  """The claims (`claims`) as a markdown table headed by the training condition; "" when the
  study's results speak to none."""
  rows = claims(results)
  if not rows:
    return ""
  unit = "3-px error points" if results.get("study") == "probe" else "mIoU points"
  return _with_condition(results, _claims_lines(rows, unit))


def _claims_lines(rows: list[dict], unit: str = "mIoU points") -> str:
  lines = [f"| claim (paper) | paper | ours: difference ± SE ({unit}) | seeds | verdict | "
           "trained on |", "|---|---|---|---|---|---|"]
  for c in rows:
    o = c["ours"]
    se = "" if o.get("se") is None else f" ± {100 * o['se']:.2f}"
    lines.append(f"| {c['claim']} | {c['paper']} | {100 * o['diff']:+.2f}{se} | "
                 f"{'/'.join(str(n) for n in o.get('n', []))} | {c['verdict']} | "
                 f"{c.get('machines', '–')} |")
  lines.append("")
  lines.append("A verdict is *supports* / *contradicts* when our difference exceeds two standard "
               "errors (from the seed spreads, Welch), else *cannot resolve*; a row with one "
               "seed on either side has no standard error and cannot resolve. *Trained on*: "
               "the CPU family every seed of both rows ran on, or *mixed* (training is "
               "deterministic on one family only).")
  return "\n".join(lines) + "\n"
