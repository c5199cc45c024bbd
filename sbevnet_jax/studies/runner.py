"""The study runner: plans a study's (row, seed) runs, trains and evaluates what is not done,
records every run as it finishes, then the seed summaries, the ensembles and the outputs.

Done. A (row, seed) is done when `results.json` in the output folder records it under the
same config hash (a clean clone with committed results has nothing to do), when another
study's results beside it record the same run, or when its run directory holds the final
checkpoint and its evaluation (`eval/metrics.json`), which is then harvested. A run whose
training finished but whose evaluation did not is only evaluated. Anything else is trained
(an interrupted run resumes from its last checkpoint) and evaluated;
`results.json` is rewritten after every run. `max_runs` stops after that many new runs.
`describe` is the dry run: what is done and what remains, with a time estimate.

Crash consistency. Every file the runner or the evaluator reads back is written atomically
(`fileio`), and the evaluation's `metrics.json` after its curves, so it marks a complete
evaluation; a run's evaluation or probe that is missing or unreadable is redone, never a
crash. Each training call writes its own part file (`study_parts/part_*.json`: the
provenance of the code that trains, before it starts, then its wall time), so nothing is
read, changed and written back, and a run's record says what trained it even when the study
was killed between the training and its record.

Outputs (`report.write_outputs`): `results.json` (metrics as fractions; each row's config
overrides, records per seed, mean and std over seeds, ensemble; the training condition),
`table.md`, `claims.md` and pictures.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Mapping, Sequence

import ml_collections
import numpy as np

from sbevnet_jax import (
  checkpoints,
  errors,
  eval_lib,
  eval_runs,
  fileio,
  metrics,
  models,
  probe,
  provenance,
  training,
  validate,
)
from sbevnet_jax.config_lib import apply_overrides, with_seed
from sbevnet_jax.data import pipeline
from sbevnet_jax.studies import condition, report
from sbevnet_jax.studies.identity import config_hash, run_dir
from sbevnet_jax.studies.rows import DEFAULT_SEEDS, PAPER, SEEDS, STUDIES, Row
from sbevnet_jax.studies.stats import summarise

RESULTS_FILE = report.RESULTS_FILE


def _final_step(run_path: str) -> int | None:
  try:
    return checkpoints.latest_step(run_path)
  except Exception:  # noqa: BLE001 (a damaged directory: training decides what to do with it)
    return None


def _eval_file(run_path: str) -> str:
  return os.path.join(run_path, "eval", "metrics.json")


PARTS_DIR = "study_parts"            # in a run directory: one file per training call
SAME_CODE = ("commit", "dirty", "cpu", "accelerator", "jax")   # what makes parts differ


def _read_json(path: str) -> dict | None:
  """The JSON object in `path`, or None when it is missing, truncated or not an object."""
  try:
    with open(path) as f:
      out = json.load(f)
  except (OSError, ValueError):
    return None
  return out if isinstance(out, dict) else None


def run_parts(run_path: str) -> tuple[float | None, dict | None]:
  """(wall time, provenance) of a run trained by the study: the sum of its training calls'
  wall times (`study_parts/`, and the single total older runs kept in
  `eval/study_wall_s.json`), and the provenance of its last call, with every call's under
  'parts' when they differ in commit, tree state, CPU, device or jax. (None, None) for a run
  the study did not train."""
  folder = os.path.join(run_path, PARTS_DIR)
  names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
  parts = [p for p in (_read_json(os.path.join(folder, n)) for n in names) if p]
  walls = [float(p["wall_s"]) for p in parts if p.get("wall_s") is not None]
  legacy = _read_json(os.path.join(run_path, "eval", "study_wall_s.json"))
  if legacy and legacy.get("wall_s") is not None:
    walls.append(float(legacy["wall_s"]))
  provs = [p["provenance"] for p in parts if isinstance(p.get("provenance"), dict)]
  prov = None
  if provs:
    prov = dict(provs[-1])
    if len({tuple(str(q.get(k)) for k in SAME_CODE) for q in provs}) > 1:
      prov["parts"] = provs
  return (sum(walls) if walls else None), prov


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
  return eval_runs.evaluate_run_dirs([run_path], out_dir=os.path.join(run_path, "eval"),
                                    parallax_control=models.spec_from_config(config).uses_stereo,
                                    progress=False)


def train_run(config, run_path: str, code: tuple[str, bool | None] | None = None) -> float:
  """Trains (or resumes) one run; returns the wall time of this call. Its part file
  (`run_parts`) records the provenance (`code`: the process's `git_commit()`) before the
  training starts and the wall time after it ends."""
  t0 = time.time()
  prov = provenance.provenance(code=code)
  part = os.path.join(run_path, PARTS_DIR,
                      f"part_{time.strftime('%Y%m%dT%H%M%S', time.gmtime(t0))}_{os.getpid()}.json")
  fileio.atomic_write_json(part, {"provenance": prov, "wall_s": None}, indent=1)
  training.train_and_evaluate(config, run_path)
  wall = time.time() - t0
  fileio.atomic_write_json(part, {"provenance": prov, "wall_s": wall}, indent=1)
  return wall


def harvest(run_path: str, chash: str) -> dict | None:
  """The seed record of a finished run directory (final checkpoint + eval), with the wall
  time and provenance of its training (`run_parts`); None when its evaluation (metrics.json
  and distance_curves.json) is missing or unreadable, so that it is evaluated again."""
  rep = _read_json(_eval_file(run_path))
  curves = _read_json(os.path.join(run_path, "eval", "distance_curves.json"))
  if rep is None or curves is None or not rep.get("members"):
    return None
  rep["distance_curves"] = curves
  wall, prov = run_parts(run_path)
  try:
    record = _seed_record(rep, rep["members"][0], run_path, chash, wall)
  except (KeyError, TypeError):          # an evaluation of another schema: evaluate again
    return None
  if prov is not None:
    record["provenance"] = prov
  return record


def _is_trained(run_path: str) -> bool:
  """The run directory holds its final step (the total its checkpoint's metadata records)."""
  step = _final_step(run_path)
  if step is None:
    return False
  meta = os.path.join(checkpoints.checkpoint_dir(run_path), str(step), "meta", "metadata")
  if os.path.exists(meta):
    total = (_read_json(meta) or {}).get("total_steps")
    return total is None or int(total) == int(step)
  return True


def _is_finished(run_path: str, config) -> bool:
  """The run directory holds the final step (its config's total) and its evaluation."""
  return os.path.exists(_eval_file(run_path)) and _is_trained(run_path)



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


def make_plan(base, study: str, *, seeds: Sequence[int] | None = None,
              variants: Sequence[str] | None = None,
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
  if seeds is None:
    seeds = DEFAULT_SEEDS.get(study, SEEDS)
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
  rec = report.row_entry(results, task.row.name).get("seeds", {}).get(str(task.seed))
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
  elsewhere = recorded_elsewhere(plan)
  return [(t, *task_state(t, results, elsewhere)) for t in tasks(plan)]


def task_state(t: Task, results: Mapping, elsewhere: Mapping) -> tuple[str, dict | None]:
  """One task's (state, record) as `status` gives it, from the files as they are now."""
  rec = _recorded(results, t)
  if rec is None and t.row.kind != "probe":
    rec = elsewhere.get((t.chash, str(t.seed)))
  if rec is not None:
    return "recorded", rec
  if t.row.kind == "probe":
    p = os.path.join(t.run_dir, "probe", probe.PROBE_FILE)
    return ("finished" if os.path.exists(p) else "todo"), None
  if _is_finished(t.run_dir, t.config):
    return "finished", None
  if _is_trained(t.run_dir):        # killed between its training and its evaluation
    return "trained", None
  if _final_step(t.run_dir) is not None:
    return "partial", None
  return "todo", None


def estimate_s(results: Mapping, plan: Plan) -> float | None:
  """Mean wall time of the runs already finished (any row of this study's results)."""
  walls = [r["wall_s"] for row in results.get("rows", []) for r in row.get("seeds", {}).values()
           if isinstance(r, Mapping) and r.get("wall_s")]
  return float(np.mean(walls)) if walls else None


def _probe_record(task: Task, out: Mapping, chash: str, wall: float | None) -> dict:
  keys = ("epe", "bad3_pct", "d1_pct")
  rec = {k: float(out[k]) for k in keys if k in out}
  rec.update(config_hash=chash, run_dir=task.run_dir)
  if "steps" in out:
    rec["steps"] = int(out["steps"])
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


def execute(plan: Plan, *, max_runs: int | None = None, probe_steps: int = 600,
            log: Callable[[str], None] = print) -> dict:
  """Runs what is not done (at most `max_runs` new runs), recording after each; then seed
  summaries, ensembles and outputs. Returns the results dict."""
  results = load_results(plan.out_dir)
  results = _skeleton(plan, results)
  new = 0
  t_start = time.time()
  code = provenance.git_commit()        # the code this process runs, whatever HEAD is later
  todo = status(plan, results)
  remaining = sum(1 for _, s, _ in todo if s not in ("recorded",))
  check_datasets([t.config for t, s, _ in todo if s in ("todo", "partial", "trained")
                  and t.row.kind != "probe"])
  for task, state, rec in todo:
    if state != "recorded":     # another process (another seed's or study's) may have
      state, rec = task_state(task, results, recorded_elsewhere(plan))   # done it since
    entry = report.row_entry(results, task.row.name)
    if state == "recorded":
      if _recorded(results, task) is None:          # another study's record of this run
        entry.setdefault("seeds", {})[str(task.seed)] = dict(rec)
        log(f"[{plan.study}] {task.row.name} seed {task.seed}: the same run as in "
            f"{rec['recorded_in']}, mIoU {100 * rec['miou']:.2f}")
      continue
    if task.row.kind == "probe":
      record = _do_probe(task, state, probe_steps, plan, log, code)
    else:
      if state not in ("finished", "trained"):    # (a trained run is only evaluated below)
        if max_runs is not None and new >= max_runs:
          continue
        new += 1
        log(f"[{plan.study}] {task.row.name} seed {task.seed}: training in {task.run_dir} "
            f"({'resuming' if state == 'partial' else 'new'}; {remaining} not done)")
        try:
          train_run(task.config, task.run_dir, code)
          evaluate_run(task.run_dir, task.config)
        except (training.TrainingCollapsed, training.NonFiniteError) as e:
          entry.setdefault("seeds", {})[str(task.seed)] = {
              "failed": f"{type(e).__name__}: {e}", "config_hash": task.chash,
              "run_dir": task.run_dir}
          _save(plan, results)
          log(f"[{plan.study}] {task.row.name} seed {task.seed}: FAILED ({e})")
          continue
      record = harvest(task.run_dir, task.chash)
      if record is None:                # no evaluation, or a damaged one: evaluate again
        evaluate_run(task.run_dir, task.config)
        record = harvest(task.run_dir, task.chash)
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


def _probe_of(plan: Plan, seeds: Mapping[str, Mapping]) -> dict | None:
  """The probe study's 3-px error of these seeds' runs (same config hash and seed), from
  its results beside this study's: {'mean', 'std', 'n'}, or None when none is probed."""
  probes = load_results(os.path.join(os.path.dirname(os.path.abspath(plan.out_dir)), "probe"))
  found = {(rec.get("config_hash"), s): rec["bad3_pct"] for row in probes.get("rows", [])
           for s, rec in row.get("seeds", {}).items() if "bad3_pct" in rec}
  vals = [found[(r.get("config_hash"), s)] for s, r in seeds.items()
          if (r.get("config_hash"), s) in found]
  if not vals:
    return None
  mean, std = metrics.seed_mean_std(vals)
  return {"mean": float(mean), "std": float(std), "n": len(vals)}


def rewrite_outputs(plan: Plan, *, log: Callable[[str], None] = print) -> dict:
  """The study's summaries, tables and pictures from what its results (and the other studies'
  beside it) record; nothing is trained, evaluated or probed."""
  results = _skeleton(plan, load_results(plan.out_dir))
  for task, state, rec in status(plan, results):
    if state == "recorded" and _recorded(results, task) is None:
      report.row_entry(results, task.row.name).setdefault("seeds", {})[str(task.seed)] = dict(rec)
  return finalize(plan, results, log=log, ensembles=False)


def _do_probe(task: Task, state: str, steps: int, plan: Plan, log,
              code: tuple[str, bool | None]) -> dict:
  """Trains the probed run when it is missing, then probes it."""
  out_dir = os.path.join(task.run_dir, "probe")
  path = os.path.join(out_dir, probe.PROBE_FILE)
  prov_path = os.path.join(out_dir, PROBE_PROVENANCE_FILE)
  wall = None
  result = _read_json(path) if state == "finished" else None
  if result is None:                  # not probed, or its probe.json is unreadable: probe
    if not _is_finished(task.run_dir, task.config):
      if not _is_trained(task.run_dir):
        log(f"[{plan.study}] {task.row.name} seed {task.seed}: training the probed run first")
        train_run(task.config, task.run_dir, code)
      evaluate_run(task.run_dir, task.config)
    # written before probe.json (the done marker), so a probe that finished has it
    fileio.atomic_write_json(prov_path, provenance.provenance(code=code), indent=1)
    t0 = time.time()
    probe.run_probe(task.run_dir, steps=steps, out_dir=out_dir)
    wall = time.time() - t0
    result = _read_json(path)
  record = _probe_record(task, result, task.chash, wall)
  prov = _read_json(prov_path)
  if prov is not None:
    record["provenance"] = prov
  return record


PROBE_PROVENANCE_FILE = "provenance.json"   # beside probe.json: the code that probed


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
  every = STUDIES.get(plan.study, plan.rows)
  common, per_row = condition.study_condition(plan.base,
                                              {r.name: plan.row_config(r) for r in every})
  out["condition"] = {"common": common,
                      "rows": {n: d for n, d in per_row.items() if n in have | {
                          r.name for r in plan.rows}}}
  return out


def _save(plan: Plan, results: Mapping) -> None:
  fileio.atomic_write_json(os.path.join(plan.out_dir, RESULTS_FILE), results, indent=1)


def finalize(plan: Plan, results: dict, *, log=print, ensembles: bool = True) -> dict:
  """Seed means/stds, the seed ensembles (rows with >= 2 seeds whose run directories are
  here; `ensembles=False` keeps the recorded ones), and the outputs."""
  for row in results["rows"]:
    seeds = row.get("seeds", {})
    if any("bad3_pct" in r for r in seeds.values()):
      vals = {k: [r[k] for r in seeds.values() if k in r] for k in ("epe", "bad3_pct", "d1_pct")}
      stat = {k: metrics.seed_mean_std(v) for k, v in vals.items() if v}
      row["mean"] = {k: float(m) for k, (m, _) in stat.items()}
      row["std"] = {k: float(s) for k, (_, s) in stat.items()}
      row.setdefault("ensemble", None)
      continue
    row["mean"], row["std"] = summarise(seeds)
    if plan.study == "self_supervised":
      row["probe"] = _probe_of(plan, seeds)
    gains = [r["stereo_gain"]["miou"] for r in seeds.values() if "stereo_gain" in r]
    if gains:
      mean, std = metrics.seed_mean_std(gains)
      row["stereo_gain_mean"], row["stereo_gain_std"] = float(mean), float(std)
    if ensembles:
      _ensemble(plan, row, log)
  _save(plan, results)
  report.write_outputs(plan, results)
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
  rep = eval_runs.evaluate_run_dirs(dirs, out_dir=out_dir, progress=False,
                                   parallax_control=models.spec_from_config(config).uses_stereo)
  rec = _seed_record(rep, "ensemble", out_dir, ok[seeds[0]]["config_hash"], None)
  rec.pop("run_dir")
  rec["seeds"] = seeds
  rec["gain_over_mean"] = rec["miou"] - float(np.mean([ok[s]["miou"] for s in seeds]))
  row["ensemble"] = rec
  log(f"[{plan.study}] {row['name']} ensemble of seeds {','.join(seeds)}: mIoU "
      f"{100 * rec['miou']:.2f} ({100 * rec['gain_over_mean']:+.2f} over the seed mean)")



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
  n_todo = sum(1 for _, s, _ in st if s in ("todo", "partial", "trained"))
  n_done = len(st) - n_todo
  est = estimate_s(results, plan)
  eta = (f"about {n_todo * est / 3600:.1f} h at {est / 60:.1f} min per run (the mean of the "
         "finished runs)" if est and n_todo else "no estimate (no finished run records a wall "
         "time)" if n_todo else "nothing to do")
  untrained = [t for t, s, _ in st if s == "todo" and t.row.kind == "probe"
               and not _is_finished(t.run_dir, t.config)]
  if untrained and est:
    train_walls = [r["wall_s"] for r in recorded_elsewhere(plan).values() if r.get("wall_s")]
    train_s = float(np.mean(train_walls)) if train_walls else est
    eta = (f"about {(n_todo * est + len(untrained) * train_s) / 3600:.1f} h: {n_todo} probes at "
           f"{est / 60:.1f} min, and {len(untrained)} of their runs to train first at "
           f"{train_s / 60:.1f} min (the means of the finished ones)")
  lines.append(f"{n_done} done, {n_todo} remaining: {eta}")
  return "\n".join(lines)
