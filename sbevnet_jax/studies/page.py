"""The results page, docs/results.md (`reproduce.py --report`): every study's table and claims
as the runner wrote them (`report`), with its pictures and where its seeds were trained.
"""
from __future__ import annotations

import os
from collections.abc import Mapping

from sbevnet_jax import provenance
from sbevnet_jax.studies import report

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
  """Where the studies' seeds were trained: the project's AVX2 AMD EPYC unless a seed record's
  `provenance.cpu` names other vector units (`provenance.recorded_units`), counted per CPU."""
  other: dict[str, int] = {}
  for _, results, _ in studies:
    for r in results.get("rows", []):
      for rec in r.get("seeds", {}).values():
        cpu = (rec.get("provenance") or {}).get("cpu", "") if isinstance(rec, Mapping) else ""
        if provenance.recorded_units(cpu) not in ("", "AVX2"):
          other[cpu] = other.get(cpu, 0) + 1
  line = ("Every run here was trained and evaluated in December 2026 with jax 0.10 on a 2-core "
          "AMD EPYC CPU with AVX2 (no AVX-512, no AMX)")
  if not other:
    return line + "."
  n = sum(other.values())
  return (line + f", except the {n} seed record{'s' if n > 1 else ''} whose `provenance.cpu` "
          "names other vector units: " + "; ".join(f"{k} on `{cpu}`" for cpu, k in
                                                  sorted(other.items())) + ".")


def results_page(studies: list[tuple[str, Mapping, str]], page_dir: str) -> str:
  """docs/results.md: for each (study, results, its output folder), the table and claims the
  runner wrote, each headed by its training condition, and the study's pictures (linked
  relative to `page_dir`)."""
  out = ["# Results", "",
         "Written by `python reproduce.py --report` from the committed `results/` (every table "
         "and claim below is the runner's own, headed by how its rows were trained). Metrics in "
         "percent on the synthetic test town; mean ± std over seeds. Training is deterministic on "
         "one CPU and library version, not across CPUs: a rerun elsewhere gives other numbers "
         "within the seed spreads. " + machines_line(studies) + " A record's `config_hash` and "
         "`run_dir` in results.json name its run.", ""]
  for study, results, folder in studies:
    title, what = TITLES.get(study, (study, ""))
    record = os.path.relpath(os.path.join(folder, report.RESULTS_FILE), page_dir)
    out += [f"## {title}", "", what, "", f"`python reproduce.py --study={study}` · "
            f"[results.json]({record})", ""]
    out += [report.markdown_table(results).rstrip(), ""]
    claims = report.claims_table(results)
    if claims:
      out += [claims.split("\n\n", 1)[1].rstrip(), ""]
    for name in report.PLOTS.get(study, {}):
      if os.path.exists(os.path.join(folder, name)):
        out += [f"![{study}: {name}]({os.path.relpath(os.path.join(folder, name), page_dir)})",
                ""]
  return "\n".join(out)
