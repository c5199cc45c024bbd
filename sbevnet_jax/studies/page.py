"""The results page, docs/results.md (`reproduce.py --report`): every study's table and claims
as the runner wrote them (`report`), with its pictures and where its seeds were trained.
"""
from __future__ import annotations

import os
from collections.abc import Mapping

from sbevnet_jax import provenance
from sbevnet_jax.studies import condition, plots, report

TITLES = {
    "ablation": ("The paper's ablation",
                 "Every variant of the paper and the two Pseudo-LiDAR baselines, with the paper's "
                 "CARLA and KITTI numbers beside ours."),
    "self_supervised": ("Depth without labels",
                        "The stereo branch's depth signal: none (the paper), the "
                        "self-supervised photometric loss, the ground-truth disparity loss, the "
                        "disparity loss on a classical matcher's confident pixels (the proxy, "
                        "no label read), proxy + photometric. "
                        "The stereo gain is mIoU with parallax minus mIoU with the right image "
                        "replaced by the left one."),
    "probe": ("The disparity probe",
              "A disparity head trained on each run's frozen cost volume: how much depth the "
              "volume holds (3-px error: percent of pixels off by more than 3 px)."),
    "parallax": ("Does the stereo branch use parallax?",
                 "The stereo gain against the rig and training levers; one seed per lever row."),
    "data_amount": ("Data amount", "`full` trained on a seeded fraction of the training split."),
    "geometry": ("Exact geometry",
                 "The reference's sampling against `model.exact_geometry` (docs/geometry.md)."),
}


def machines_line(studies: list[tuple[str, Mapping, str]]) -> str:
  """How many seed records of all the studies each machine family made
  (`provenance.family`), most first, and how many name no provenance."""
  counts: dict[str, int] = {}
  for _, results, _ in studies:
    for r in results.get("rows", []):
      for rec in r.get("seeds", {}).values():
        if isinstance(rec, Mapping) and "failed" not in rec:
          fam = provenance.family(rec.get("provenance"))
          counts[fam] = counts.get(fam, 0) + 1
  if not counts:
    return "No seed record yet."
  n = sum(counts.values())
  return (f"The {n} seed records: " + "; ".join(
      f"{k} {fam}" for fam, k in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))
      + " (the records without provenance name neither their commit nor their CPU).")


def results_page(studies: list[tuple[str, Mapping, str]], page_dir: str) -> str:
  """docs/results.md: for each (study, results, its output folder), the table and claims the
  runner wrote and the study's pictures (linked relative to `page_dir`). The base config's
  training condition is stated once when every study shares it; each study then says only how
  its rows differ from it."""
  bases = {condition.base_condition_text(r.get("condition") or {}) for _, r, _ in studies}
  shared = len(bases) == 1
  out = ["# Results", "",
         "Written by `python reproduce.py --report` from the committed `results/` (every table "
         "and claim below is the runner's own). Metrics in percent on the synthetic test town; "
         "mean ± std over seeds. Training is deterministic on one CPU family and library "
         "version, not across them: a rerun elsewhere gives other numbers within the seed "
         "spreads; each table's *trained on* column says where its seeds ran. "
         + machines_line(studies) + " A record's `config_hash` and `run_dir` in results.json "
         "name its run.", ""]
  if shared:
    out += ["**Training condition of every table below.** Every row is its study's base "
            "config except where its name (and its study's list) says otherwise; the base "
            f"differs from the paper's CARLA setup in: {bases.pop()}.", ""]
  for study, results, folder in studies:
    title, what = TITLES.get(study, (study, ""))
    record = os.path.relpath(os.path.join(folder, report.RESULTS_FILE), page_dir)
    out += [f"## {title}", "", what, "", f"`python reproduce.py --study={study}` · "
            f"[results.json]({record})", ""]
    table = report.markdown_table(results).rstrip()
    claims = report.claims_table(results)
    if shared:                        # drop the repeated condition; keep the rows' own part
      rows = condition.rows_condition_text(results.get("condition") or {})
      table = table.split("\n\n", 1)[1]
      out += [rows, ""] if rows else []
    out += [table, ""]
    if claims:
      out += [claims.split("\n\n", 1)[1].rstrip(), ""]
    for name in plots.PLOTS.get(study, {}):
      if os.path.exists(os.path.join(folder, name)):
        out += [f"![{study}: {name}]({os.path.relpath(os.path.join(folder, name), page_dir)})",
                ""]
  return "\n".join(out)
