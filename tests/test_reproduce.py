"""The study runner (reproduce.py / sbevnet_jax.studies): run identity, results schema, skip and
resume, a second invocation that trains nothing, dry runs, the statistics."""
import json
import math
import os
import subprocess
import sys

import fakes
import numpy as np
import pytest
from helpers import ROOT

from sbevnet_jax import checkpoints, config_lib, errors, provenance, studies, training
from sbevnet_jax.studies import condition, page, report, runner, verify

CLASSES = ("road", "sidewalk", "car", "building", "vegetation")
COND = {"common": {"geometry.tx": {"ours": 0.8, "paper": 0.2}}, "rows": {}}


def smoke_config(tmp):
  """The smoke config for the runner's mechanics, which do not depend on the depth signal
  (`fakes.label_smoke_config`), its data in `tmp`."""
  c = fakes.label_smoke_config("full")
  c.data.dataset_json = str(tmp / "data" / "dataset.json")
  c.train.log_images = 0
  return c


def test_run_identity_ignores_seed_and_logging_but_not_training_fields():
  c = config_lib.base_config()
  h = studies.config_hash(c)
  assert studies.config_hash(studies.apply_overrides(c, {"seed": 4, "train.log_every": 1,
                                                         "data.num_workers": 3})) == h
  assert studies.config_hash(studies.apply_overrides(c, {"optim.lr": 2e-3})) != h
  a = studies.run_dir("r", studies.apply_overrides(c, {"model.variant": "stereo"}), 0)
  b = studies.run_dir("r", studies.apply_overrides(c, {"model.variant": "stereo",
                                                       "model.exact_geometry": True}), 0)
  assert a != b and a.startswith("r/stereo-") and a.endswith("ckpt_0")
  # the data-amount 1.0 row and the ablation's full are the same runs
  full = dict(studies.STUDIES["ablation"][3].overrides)
  frac1 = dict(studies.STUDIES["data_amount"][-1].overrides)
  assert studies.run_dir("r", studies.apply_overrides(c, full), 1) == studies.run_dir(
      "r", studies.apply_overrides(c, frac1), 1)
  with pytest.raises(KeyError, match="no field 'nope'"):
    studies.apply_overrides(c, {"model.nope": 1})


def test_plan_refuses_unknown_studies_and_rows():
  c = config_lib.base_config()
  with pytest.raises(ValueError, match="--study='nope'"):
    studies.make_plan(c, "nope", seeds=[0])
  with pytest.raises(ValueError, match=r"--variants: \['fancy'\] are not rows"):
    studies.make_plan(c, "ablation", seeds=[0], variants=["fancy"])


def test_compare_decides_by_the_seed_spread():
  row = lambda vals: {"seeds": {str(i): {"miou": v} for i, v in enumerate(vals)}}
  assert studies.compare(row([0.30, 0.31, 0.29]), row([0.40, 0.41, 0.39]))["verdict"] == "higher"
  assert studies.compare(row([0.40, 0.41, 0.39]), row([0.30, 0.31, 0.29]))["verdict"] == "lower"
  out = studies.compare(row([0.30, 0.40, 0.35]), row([0.36, 0.30, 0.40]))
  assert out["verdict"] == "unresolved" and out["diff"] == pytest.approx(0.0033, abs=1e-3)
  assert studies.compare(row([0.3]), row([0.5]))["verdict"] == "unresolved"   # one seed each


def test_summaries_and_table_against_hand_values():
  seeds = {"0": {"miou": 0.2, "iou": dict.fromkeys(CLASSES, 0.2)},
           "1": {"miou": 0.4, "iou": dict.fromkeys(CLASSES, 0.4)},
           "2": {"failed": "TrainingCollapsed: ..."}}
  mean, std = studies.summarise(seeds)
  assert mean["miou"] == pytest.approx(0.3) and std["miou"] == pytest.approx(np.std([.2, .4],
                                                                                    ddof=1))
  res = {"study": "ablation", "rows": [
      {"name": "stereo", "seeds": seeds, "mean": mean, "std": std, "ensemble": None},
      {"name": "full", "seeds": seeds, "mean": {"miou": 0.5, "iou": dict.fromkeys(CLASSES, .5)},
       "std": std, "ensemble": None}], "paper": {"stereo": studies.PAPER["stereo"],
                                                 "full": studies.PAPER["full"]},
         "condition": COND}
  table = studies.markdown_table(res)
  full_line = next(line for line in table.splitlines() if line.startswith("| full |"))
  # ours: +20.00 over stereo; the paper's CARLA: 44.36 - 36.10 = +8.26; KITTI +1.35
  assert "+20.00" in full_line and "44.36" in full_line and "+8.26" in full_line
  assert "+1.35" in full_line and "| 2 |" in full_line           # the failed seed not counted


# The tests of the `study` fixture run in one pytest-xdist worker, so that its trainings
# happen once, not once per worker, with the other tests of its stereo row's program.
ON_THE_STUDY = fakes.same_program(fakes.LABEL_SMOKE_STEREO)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
  """Two smoke variants x two seeds, run twice; the first pass is interrupted after 1 run."""
  tmp = tmp_path_factory.mktemp("study")
  c = smoke_config(tmp)
  plan = studies.make_plan(c, "ablation", seeds=[0, 1], variants=["stereo", "ipm_unet"],
                           runs_root=str(tmp / "runs"), out_dir=str(tmp / "out"))
  logs = []
  # (no fakes.fast_compile: XLA without optimisations gives NaN U-Net gradients)
  # An interrupted run: stereo seed 1 was killed after its step-2 checkpoint.
  t = next(t for t in studies.tasks(plan) if t.row.name == "stereo" and t.seed == 1)
  training.train_and_evaluate(t.config, t.run_dir, stop_after_steps=2)
  assert {x.seed: s for x, s, _ in studies.status(plan, {})
          if x.row.name == "stereo"}[1] == "partial"
  studies.execute(plan, max_runs=1, log=logs.append)         # stops after one new run
  first = studies.load_results(plan.out_dir)
  studies.execute(plan, log=logs.append)                    # the rest; resumes seed 1
  done = json.dumps(studies.load_results(plan.out_dir), sort_keys=True)
  logs.append("--- second invocation ---")
  studies.execute(plan, log=logs.append)                    # nothing left to do
  return plan, first, done, logs, t


@pytest.mark.slow
@ON_THE_STUDY
def test_first_invocation_stops_after_max_runs(study):
  plan, first, done, logs, t = study
  got = [(r["name"], s) for r in first["rows"] for s in r["seeds"]]
  assert got == [("stereo", "0")]
  order = [(t.row.name, t.seed) for t in studies.tasks(plan)]
  assert order == [("stereo", 0), ("ipm_unet", 0), ("stereo", 1), ("ipm_unet", 1)]


@pytest.mark.slow
@ON_THE_STUDY
def test_results_schema(study):
  plan, first, done, logs, t = study
  res = json.loads(done)
  assert res["study"] == "ablation" and res["config"]["name"] == "synthetic_smoke"
  assert [r["name"] for r in res["rows"]] == ["stereo", "ipm_unet"]
  for r in res["rows"]:
    assert r["overrides"] == {"model.variant": r["name"]}
    assert set(r["seeds"]) == {"0", "1"}
    for rec in r["seeds"].values():
      assert 0.0 <= rec["miou"] <= 1.0 and set(rec["iou"]) == set(CLASSES)
      assert os.path.exists(rec["run_dir"]) and rec["wall_s"] > 0
      assert ("stereo_gain" in rec) == (r["name"] == "stereo")     # the parallax control
      prov = rec["provenance"]                                        # where and when trained
      assert len(prov["commit"]) == 40 or prov["commit"] == "unknown"
      assert prov["cpu"] and prov["date"].endswith("Z")
    assert set(r["mean"]) == {"miou", "iou"} and set(r["std"]["iou"]) == set(CLASSES)
    assert r["mean"]["miou"] == pytest.approx(np.mean([s["miou"] for s in r["seeds"].values()]))
    assert r["ensemble"]["seeds"] == ["0", "1"] and 0.0 <= r["ensemble"]["miou"] <= 1.0
  assert set(res["paper"]) == {"stereo", "ipm_unet"}
  assert res["paper"]["stereo"]["carla"]["miou"] == 36.10
  for name in ("results.json", "table.md", "ablation.png", "distance.png"):
    assert os.path.exists(os.path.join(plan.out_dir, name)), name


@pytest.mark.slow
@ON_THE_STUDY
def test_interrupted_run_resumed_and_second_invocation_trains_nothing(study):
  plan, first, done, logs, t = study
  i = logs.index("--- second invocation ---")
  assert not any("training in" in line for line in logs[i:])
  assert json.dumps(studies.load_results(plan.out_dir), sort_keys=True) == done
  resumed = [line for line in logs[:i] if "stereo seed 1: training in" in line]
  assert len(resumed) == 1 and "resuming" in resumed[0]
  assert checkpoints.latest_step(t.run_dir) == 4                  # trained to the end


@pytest.mark.slow
@ON_THE_STUDY
def test_done_from_results_alone_and_dry_run(study, tmp_path):
  plan, first, done, logs, t = study
  # A clean clone: the committed results, no run directories at all.
  clone = studies.Plan(plan.study, plan.rows, plan.seeds, plan.base, str(tmp_path / "none"),
                       plan.out_dir)
  states = {s for _, s, _ in studies.status(clone, json.loads(done))}
  assert states == {"recorded"}
  text = studies.describe(clone, json.loads(done))
  assert "4 done, 0 remaining: nothing to do" in text
  more = studies.make_plan(plan.base, "ablation", seeds=[0, 1, 2],
                           variants=["stereo", "ipm_unet"], runs_root=plan.runs_root,
                           out_dir=plan.out_dir)
  assert "4 done, 2 remaining: about" in studies.describe(more, json.loads(done))


@pytest.mark.slow
@ON_THE_STUDY
def test_a_run_recorded_by_another_study_is_not_trained_again(study, tmp_path, monkeypatch):
  plan, first, done, logs, t = study
  # another study next to the ablation's output folder, one row with the same run as
  # `stereo` (as the data-amount 1.0 row is the ablation's `full`) and one probe row
  other = {"other": [studies.Row("same as stereo", {"model.variant": "stereo"}),
                     studies.Row("probe of stereo", {"model.variant": "stereo"}, kind="probe")]}
  out_dir = os.path.join(os.path.dirname(plan.out_dir), "other")
  p2 = studies.make_plan(plan.base, "other", seeds=[0, 1], runs_root=str(tmp_path / "none"),
                         out_dir=out_dir, studies=other)
  st = {(x.row.name, x.seed): (s, rec) for x, s, rec in studies.status(p2, {})}
  ref = next(r for r in json.loads(done)["rows"] if r["name"] == "stereo")["seeds"]
  for seed in (0, 1):
    state, rec = st[("same as stereo", seed)]
    assert state == "recorded" and rec["miou"] == ref[str(seed)]["miou"]
    assert rec["recorded_in"] == os.path.basename(plan.out_dir)
    assert st[("probe of stereo", seed)][0] == "todo"     # a probe is not the run's record
  assert "(recorded in out)" in studies.describe(p2, {})
  p3 = studies.Plan("other", other["other"][:1], [0, 1], plan.base, str(tmp_path / "none"),
                    out_dir)
  log = []
  res = studies.execute(p3, log=log.append)
  assert not any("training in" in line for line in log)
  assert {s: r["miou"] for s, r in res["rows"][0]["seeds"].items()} == {
      s: ref[s]["miou"] for s in ("0", "1")}
  # a stale record of this row (another config) gives way to the other study's record
  stale = studies.load_results(out_dir)
  stale["rows"][0]["seeds"]["0"].update(config_hash="stale", miou=0.5)
  runner._save(p3, stale)
  res = studies.execute(p3, log=log.append)
  assert res["rows"][0]["seeds"]["0"]["miou"] == ref["0"]["miou"]
  # recorded by the other study only after this plan was made (a second process): each
  # task's state is taken again before it runs, so the record is borrowed, not retrained
  calls, real = [], runner.recorded_elsewhere

  def not_at_first(p):
    calls.append(p.study)
    return {} if len(calls) == 1 else real(p)
  monkeypatch.setattr(runner, "recorded_elsewhere", not_at_first)
  p4 = studies.Plan("late", other["other"][:1], [0, 1], plan.base, str(tmp_path / "none"),
                    os.path.join(os.path.dirname(plan.out_dir), "late"))
  log = []
  res = studies.execute(p4, log=log.append)
  assert len(calls) == 3 and not any("training in" in line for line in log), log
  assert {s: r["miou"] for s, r in res["rows"][0]["seeds"].items()} == {
      s: ref[s]["miou"] for s in ("0", "1")}


@pytest.mark.slow
@ON_THE_STUDY
def test_ensemble_over_the_seeds_whose_runs_are_here(study, tmp_path):
  plan, first, done, logs, t = study
  row = next(r for r in json.loads(done)["rows"] if r["name"] == "stereo")
  orig = row["ensemble"]["miou"]
  kept = row["ensemble"] = dict(row["ensemble"], miou=0.123)   # a marker a re-evaluation loses
  row["seeds"]["2"] = dict(row["seeds"]["0"], run_dir=str(tmp_path / "gone"), miou=0.9)
  p2 = studies.Plan(plan.study, plan.rows, plan.seeds, plan.base, plan.runs_root,
                    str(tmp_path / "o"))
  runner._ensemble(p2, row, print)           # seeds 0,1 here, 2 gone: the recorded one stays
  assert row["ensemble"] == kept
  row["ensemble"] = dict(kept, seeds=["0", "7"])   # it averaged a seed no longer recorded:
  runner._ensemble(p2, row, print)                 # dropped, and the two seeds here evaluated
  ens = row["ensemble"]
  assert ens["seeds"] == ["0", "1"] and ens["miou"] == pytest.approx(orig) != 0.123
  assert ens["gain_over_mean"] == pytest.approx(
      ens["miou"] - np.mean([row["seeds"][s]["miou"] for s in ("0", "1")]))
  line = next(x for x in studies.markdown_table({"rows": [row], "condition": COND}).splitlines()
              if "ensemble" in x)
  assert line.startswith("| stereo ensemble (seeds 0,1) | 2 |")


@pytest.mark.slow
def test_cli_dry_run_on_a_clean_output_folder(tmp_path):
  out = subprocess.run([sys.executable, "reproduce.py", "--config=configs/synthetic.py:smoke",
                        "--study=data_amount", "--seeds=0,1,2", f"--out={tmp_path / 'o'}",
                        f"--runs_root={tmp_path / 'r'}", "--dry_run"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  assert "0 done, 12 remaining: no estimate" in out.stdout
  assert "full, 10% of the data" in out.stdout


def test_parallax_levers_match_the_embedded_default():
  c = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  signal = studies.DEPTH_SIGNALS["proxy + photometric loss"]
  default = studies.apply_overrides(c, studies.levers("full", **signal))
  assert studies.config_hash(default) == studies.config_hash(c)   # levers() of the default
  label = studies.apply_overrides(c, studies.levers("full"))       # the label: its own runs
  assert label.loss.disparity_key == "disparity" and label.loss.photometric_weight == 0.0
  assert studies.config_hash(label) != studies.config_hash(c)
  first = studies.apply_overrides(c, studies.levers(tx=0.2, disparity_weight=0.0))
  assert first.geometry.tx == 0.2 and first.loss.disparity_weight == 0.0
  assert first.data.dataset_json != c.data.dataset_json          # its own rendering
  wide = studies.levers(width=320)
  assert wide["geometry.image_h"] % 4 == 0 and wide["geometry.cx"] == 160.0
  with pytest.raises(KeyError, match="unknown"):
    studies.levers(baseline=1.0)
  rows = {r.name for r in studies.STUDIES["parallax"]}
  assert len(rows) == len(studies.STUDIES["parallax"])             # unique row names
  plan = studies.make_plan(c, "parallax", seeds=[0])              # every override is a field
  assert len(studies.tasks(plan)) == len(rows)


def test_claims_verdicts_from_seed_spreads():
  def row(name, vals, ens=None):
    r = {"name": name, "seeds": {str(i): {"miou": v, "iou": dict.fromkeys(CLASSES, v),
                                          "distance": {"d": [5, 35], "within": [v + .1, v],
                                                       "beyond": [v, v - .1]}}
                                 for i, v in enumerate(vals)}}
    r["ensemble"] = ens
    return r
  res = {"study": "ablation", "rows": [
      row("stereo", [0.30, 0.31, 0.29]), row("stereo+rgb_ipm", [0.30, 0.33, 0.28]),
      row("full", [0.40, 0.41, 0.39], ens={"gain_over_mean": 0.03})], "condition": COND}
  got = {c["claim"]: c for c in studies.claims(res)}
  assert got["full above stereo only"]["verdict"] == "supports"
  assert got["full above stereo only"]["ours"]["diff"] == pytest.approx(0.10)
  assert got["stereo + RGB IPM above stereo only"]["verdict"] == "cannot resolve"
  assert got["full above stereo + RGB IPM"]["verdict"] == "supports"
  assert "CMD above stereo only" not in got                       # no cmd row: no claim
  assert got["an ensemble of seeds beats the seed mean (full)"]["verdict"] == "supports"
  fall = next(c for k, c in got.items() if k.startswith("IoU falls with distance (full"))
  assert fall["verdict"] == "supports" and fall["ours"]["diff"] == pytest.approx(-0.2)
  res["rows"][0] = row("stereo", [0.50, 0.51, 0.49])
  assert {c["claim"]: c for c in studies.claims(res)}["full above stereo only"]["verdict"] == \
      "contradicts"
  table = studies.claims_table(res)
  assert "| full above stereo only | +8.26 CARLA, +1.35 KITTI | -10.00 ± " in table


def test_geometry_claims_on_the_whole_grid_and_beyond_20_m():
  def row(name, whole, far):                    # far: mIoU of the cells beyond 20 m per seed
    return {"name": name, "ensemble": None, "seeds": {
        str(i): {"miou": w, "iou": dict.fromkeys(CLASSES, w),
                 "distance": {"d": [5.0, 20.0, 35.0], "within": [w, w, w],
                              "beyond": [w, f, f - 0.05]}}
        for i, (w, f) in enumerate(zip(whole, far))}}
  res = {"study": "geometry", "rows": [
      row("full", [0.50, 0.52, 0.48], [0.30, 0.31, 0.29]),
      row("full + exact geometry", [0.50, 0.53, 0.47], [0.36, 0.37, 0.35]),
      row("stereo", [0.38, 0.39, 0.37], [0.20, 0.25, 0.15])]}
  got = {c["claim"]: c for c in studies.claims(res)}
  whole, far = (got["exact geometry above faithful (full)"],
                got["exact geometry above faithful beyond 20 m (full)"])
  assert whole["verdict"] == "cannot resolve" and whole["ours"]["diff"] == pytest.approx(0.0)
  assert far["verdict"] == "supports" and far["ours"]["diff"] == pytest.approx(0.06)
  assert far["ours"]["se"] == pytest.approx(math.sqrt(2 * 0.01 ** 2 / 3))
  assert not any("(stereo)" in k for k in got)           # no exact stereo row: no claims
  res["rows"][1]["seeds"]["0"]["distance"]["d"] = [5.0, 25.0, 35.0]   # 20 m missing in seed 0
  assert studies.claims(res)[1]["ours"]["n"] == [3, 2]


def test_table_shows_spreads_only_for_several_seeds_and_paper_columns_only_for_paper_rows():
  def row(name, vals):
    return {"name": name, "ensemble": None, "seeds": {
        str(i): {"miou": v, "iou": dict.fromkeys(CLASSES, v)} for i, v in enumerate(vals)}}
  res = {"study": "ablation", "rows": [row("stereo", [0.30]), row("full", [0.40, 0.42])],
         "paper": {k: studies.PAPER[k] for k in ("stereo", "full")}, "condition": COND}
  for r in res["rows"]:
    r["mean"], r["std"] = studies.summarise(r["seeds"])
  lines = studies.markdown_table(res).splitlines()
  stereo = next(line for line in lines if line.startswith("| stereo |"))
  full = next(line for line in lines if line.startswith("| full |"))
  assert "30.00 |" in stereo and "±" not in stereo                # one seed: no spread
  assert "41.00 ± 1.41" in full and "44.36" in full               # seeds' std; the paper's row
  res["rows"] = [dict(r, name=f"{r['name']}, a lever") for r in res["rows"]]
  res["paper"] = {}
  table = [ln for ln in studies.markdown_table(res).splitlines() if ln.startswith("|")]
  assert "paper CARLA" not in "\n".join(table) and "| Δ vs stereo |" in table[0]
  assert all(line.count("|") == table[0].count("|") for line in table[:4])
  res["rows"] = [row("stereo", [0.30]), row("full", [0.40])]
  claim = next(line for line in studies.claims_table(res).splitlines()
               if line.startswith("| full above stereo only"))
  assert "+10.00 |" in claim and "±" not in claim and "cannot resolve" in claim
  one = studies.compare(res["rows"][0], row("full", [0.40, 0.42]))
  assert one["se"] is None and one["verdict"] == "unresolved" and one["n"] == [1, 2]


def test_every_committed_table_and_claims_file_is_headed_by_its_training_condition():
  root = os.path.join(ROOT, "results", "synthetic")
  for study in sorted(os.listdir(root)):
    res = studies.load_results(os.path.join(root, study))
    cond = res.get("condition", {}).get("common", {})
    assert cond, f"{study}/results.json records no training condition"
    for name in ("table.md", "claims.md"):
      path = os.path.join(root, study, name)
      if os.path.exists(path):
        head = open(path).read().split("\n\n", 1)[0]
        assert head.startswith("**Training condition.**"), path
        assert head == condition.condition_text(res["condition"]), path
    # the base config the runner recorded agrees with the condition it states
    c = res["config"]
    assert cond.get("geometry.tx", {}).get("ours", 0.2) == c["geometry"]["tx"]
    assert cond.get("loss.disparity_weight", {}).get("ours", 0.0) == \
        c["loss"]["disparity_weight"]


def test_training_condition_names_what_differs_from_the_paper_and_each_rows_changes():
  base = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  cond = studies.training_condition(base)
  assert cond["geometry.tx"] == {"ours": 0.8, "paper": 0.2}
  assert cond["loss.disparity_weight"] == {"ours": 1.0, "paper": 0.0}
  assert cond["loss.disparity_key"] == {"ours": "a classical matcher's proxy (no label)",
                                        "paper": "none"}
  assert cond["loss.photometric_weight"] == {"ours": 1.0, "paper": 0.0}
  assert cond["optim.num_epochs"]["ours"] == 3 and cond["image"]["ours"] == "192x112"
  assert cond["data.dataset_json"]["ours"].startswith("synthetic towns (600 train")
  assert cond["model"]["ours"].startswith("reduced")
  assert "optim.batch_size" not in cond
  carla = config_lib.load_config(os.path.join(ROOT, "configs/carla.py"))
  assert set(studies.training_condition(carla)) == {"data.dataset_json"}   # PAPER_SETUP agrees
  rows = {r.name: studies.apply_overrides(base, r.overrides)
          for r in studies.STUDIES["self_supervised"]}
  common, per_row = condition.study_condition(base, rows)
  assert common == cond
  assert per_row["stereo (proxy + photometric loss)"] == {}       # the default
  assert per_row["stereo (photometric loss)"] == {"loss.disparity_weight": 0.0,
                                                  "loss.disparity_key": "none"}
  assert per_row["stereo (disparity loss)"] == {"loss.disparity_key": "ground truth",
                                                "loss.photometric_weight": 0.0}
  assert per_row["stereo (proxy disparity loss)"] == {"loss.photometric_weight": 0.0}
  with pytest.raises(ValueError, match="no training condition"):
    studies.markdown_table({"study": "x", "rows": []})


def test_report_rewrites_outputs_from_results_alone(tmp_path, monkeypatch):
  import shutil
  out = tmp_path / "results" / "synthetic"
  shutil.copytree(os.path.join(ROOT, "results", "synthetic", "ablation"), out / "ablation")
  base = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  plan = studies.make_plan(base, "ablation", seeds=[0, 1, 2], out_dir=str(out / "ablation"),
                           runs_root=str(tmp_path / "runs"))
  monkeypatch.setattr(runner, "train_run", lambda *a: pytest.fail("trained"))
  monkeypatch.setattr(runner, "evaluate_run", lambda *a: pytest.fail("evaluated"))
  res = runner.rewrite_outputs(plan, log=lambda _: None)
  committed = studies.load_results(os.path.join(ROOT, "results", "synthetic", "ablation"))
  assert [r["mean"] for r in res["rows"]] == [r["mean"] for r in committed["rows"]]
  assert open(out / "ablation" / "table.md").read() == open(
      os.path.join(ROOT, "results", "synthetic", "ablation", "table.md")).read()
  page = studies.results_page([("ablation", res, str(out / "ablation"))], str(tmp_path))
  assert "## The paper's ablation" in page
  assert "**Training condition of every table below.**" in page
  assert page.count("Training condition") == 1           # stated once
  assert "](results/synthetic/ablation/ablation.png)" in page


def test_the_results_page_counts_the_seed_records_of_each_machine_family():
  def rec(cpu):
    return {"miou": 0.4, "provenance": {"cpu": cpu}} if cpu else {"miou": 0.4}
  res = {"rows": [{"name": "a", "seeds": {"0": rec(None), "1": rec("AMD EPYC, 2 CPUs"),
                                          "2": rec("AMD EPYC, 2 CPUs, AVX2")}},
                  {"name": "b", "seeds": {"0": rec("AMD EPYC, 2 CPUs, AVX-512 + BF16"),
                                          "1": rec("Intel Xeon, 8 CPUs, AVX-512 + BF16 + AMX"),
                                          "2": rec("AMD EPYC, 2 CPUs, AVX-512 + BF16"),
                                          "3": {"failed": "collapsed"}}}]}
  line = page.machines_line([("x", res, "")])
  assert line.startswith("The 6 seed records: 2 AVX-512 + BF16; 1 AVX-512 + BF16 + AMX; 1 AVX2; "
                         "1 CPU with unnamed vector units; 1 provenance not recorded")
  assert page.machines_line([("x", {"rows": []}, "")]) == "No seed record yet."


FINISHED_STUDIES = ("ablation", "data_amount", "geometry", "parallax", "self_supervised")


@pytest.mark.parametrize("study", sorted(studies.STUDIES))
def test_a_clean_clone_finds_every_committed_record_and_nothing_to_train_in_finished_ones(
    study, tmp_path):
  base = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  out_dir = os.path.join(ROOT, "results", "synthetic", study)
  results = studies.load_results(out_dir)
  committed = {(r["name"], s) for r in results.get("rows", [])
               for s, rec in r.get("seeds", {}).items() if "failed" not in rec}
  plan = studies.make_plan(base, study, out_dir=out_dir, runs_root=str(tmp_path / "no_runs"),
                           seeds=sorted({int(s) for _, s in committed} | {0}))
  recorded = {(t.row.name, str(t.seed)) for t, s, _ in studies.status(plan, results)
              if s == "recorded"}
  assert committed <= recorded, sorted(committed - recorded)   # no record of a stale config
  if study in FINISHED_STUDIES:
    plan = studies.make_plan(base, study, out_dir=out_dir, runs_root=str(tmp_path / "no_runs"))
    assert {s for _, s, _ in studies.status(plan, results)} == {"recorded"}
    assert plan.seeds == ([0] if study == "parallax" else [0, 1, 2])


def test_the_self_supervised_summary_compares_the_three_depth_signals():
  def row(name, gains, car=0.3):
    seeds = {str(i): {"miou": 0.4, "iou": dict.fromkeys(CLASSES, car),
                      "stereo_gain": {"miou": g, "iou": {}}} for i, g in enumerate(gains)}
    r = {"name": name, "seeds": seeds, "ensemble": None}
    r["mean"], r["std"] = studies.summarise(seeds)
    r["stereo_gain_mean"] = float(np.mean(gains))
    r["stereo_gain_std"] = float(np.std(gains, ddof=1)) if len(gains) > 1 else 0.0
    return r
  res = {"study": "self_supervised", "condition": COND, "rows": [
      row("stereo (no depth loss)", [0.01]), row("stereo (photometric loss)", [0.06, 0.08]),
      row("stereo (disparity loss)", [0.10, 0.18, 0.14])]}
  lines = studies.report.depth_signal_summary(res)
  assert lines[0] == ("- `stereo`: stereo gain +1.00 (1 seed) without a depth loss, +7.00 ± 1.41 "
                      "(2 seeds) with the photometric loss, +14.00 ± 4.00 (3 seeds) with the "
                      "disparity loss: the photometric loss, reading no label, reaches 50% of the "
                      "disparity loss's gain (car IoU 30.00).")
  assert lines[1].startswith("- `full`: stereo gain not run") and "reaches" not in lines[1]
  assert len(lines) == 2                       # no texture x2 row: no texture line
  assert lines[0] in studies.markdown_table(res)
  res["rows"].append(row("stereo (photometric loss, texture x2)", [0.0624, -0.0022]))
  assert studies.report.depth_signal_summary(res)[2] == (
      "- `stereo` at texture x2: stereo gain not run without a depth loss (no seeds), "
      "+3.01 ± 4.57 (2 seeds) with the photometric loss (seed 0 +6.24, seed 1 -0.22).")


def test_a_probe_dry_run_counts_the_runs_it_must_train_first(tmp_path):
  # The committed probe results and their siblings give the times; seed 3 has no record and
  # no run directory: each of its probes needs its run trained first, and the estimate says so.
  base = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  plan = studies.make_plan(base, "probe", seeds=[3], runs_root=str(tmp_path / "none"),
                           out_dir=os.path.join(ROOT, "results/synthetic/probe"))
  results = studies.load_results(plan.out_dir)
  n = len(plan.rows)
  last = studies.describe(plan, results).splitlines()[-1]
  assert last.startswith(f"0 done, {n} remaining: about ")
  assert f"{n} probes at " in last and f"and {n} of their runs to train first" in last


def test_probe_claims_compare_3px_errors_lower_is_better():
  seeds = lambda *v: {str(i): {"bad3_pct": x} for i, x in enumerate(v)}
  res = {"study": "probe", "condition": COND, "rows": [
      {"name": "stereo, no disparity loss", "seeds": seeds(24.0, 25.0)},
      {"name": "cmd, no disparity loss", "seeds": seeds(30.0, 33.0)},
      {"name": "stereo, photometric loss", "seeds": seeds(11.0, 12.0, 10.0)}]}
  found = report.claims(res)
  assert len(found) == 2                     # the rows with a disparity loss are missing
  cmd = next(c for c in found if c["claim"].startswith("CMD"))
  # cmd - stereo = 31.5 - 24.5 = +7.0 points, SE sqrt(0.5 / 2 + 4.5 / 2): CMD is worse
  assert cmd["ours"]["diff"] == pytest.approx(0.07)
  assert cmd["ours"]["se"] == pytest.approx(math.sqrt(2.5) / 100)
  assert cmd["verdict"] == "contradicts" and cmd["paper"] == "-1.08 CARLA"
  photo = next(c for c in found if c["claim"].startswith("the photometric"))
  assert photo["ours"]["diff"] == pytest.approx(-0.135) and photo["verdict"] == "supports"
  table = report.claims_table(res)
  assert "difference ± SE (3-px error points)" in table and "| +7.00 ± 1.58 | 2/2 |" in table
  # the texture claim: x2 - x1 = 11.5 - 11.0 = +0.5 points, within 2 SE: cannot resolve
  res["rows"].append({"name": "stereo, photometric loss, texture x2", "seeds": seeds(9.0, 14.0)})
  tex = next(c for c in report.claims(res) if c["claim"].startswith("twice the texture"))
  assert tex["ours"]["diff"] == pytest.approx(0.005) and tex["verdict"] == "cannot resolve"


def test_every_probe_claim_names_rows_the_probe_study_has():
  # a claim whose row names drifted from the study's would silently drop out of claims.md
  res = {"study": "probe", "condition": COND, "rows": [
      {"name": r.name, "seeds": {"0": {"bad3_pct": 10.0 + i}, "1": {"bad3_pct": 11.0 + i}}}
      for i, r in enumerate(studies.STUDIES["probe"])]}
  assert len(report.claims(res)) == 9


def _gain_seeds(*pairs):
  """Seed records from (mIoU, stereo gain) pairs, percent."""
  return {str(i): {"miou": m / 100, "iou": dict.fromkeys(CLASSES, m / 100),
                   "stereo_gain": {"miou": g / 100}} for i, (m, g) in enumerate(pairs)}


def _signal_results(stereo_proxy, full_proxy, stereo_both=((30, 1), (31, 2), (32, 3))):
  rows = {"stereo (disparity loss)": ((38, 14), (39, 15), (37, 13)),
          "stereo (photometric loss)": ((36, 6), (36, 7), (37, 8)),
          "stereo (proxy disparity loss)": stereo_proxy,
          "stereo (proxy + photometric loss)": stereo_both,
          "full (disparity loss)": ((49, 6), (50, 6), (51, 6)),
          "full (photometric loss)": ((49, 1), (49, 1), (50, 1)),
          "full (proxy disparity loss)": full_proxy,
          "full (proxy + photometric loss)": full_proxy}
  res = {"study": "self_supervised", "condition": COND,
         "rows": [{"name": n, "seeds": _gain_seeds(*v)} for n, v in rows.items()]}
  for r in res["rows"]:
    gains = [s["stereo_gain"]["miou"] for s in r["seeds"].values()]
    r["stereo_gain_mean"] = float(np.mean(gains))
  return res


def test_the_proxy_claims_and_the_rule_that_decides_the_default():
  res = _signal_results(stereo_proxy=((38, 15), (39, 16), (37, 14)),
                        full_proxy=((49, 5), (50, 6), (51, 7)))
  found = {c["claim"]: c for c in report.claims(res)}
  assert len(found) == 10                    # 4 gain claims per variant, 2 mIoU claims of full
  gt = found["stereo: stereo gain with the proxy disparity loss above the ground-truth "
             "disparity loss"]
  assert gt["ours"]["diff"] == pytest.approx(0.01) and gt["verdict"] == "cannot resolve"
  photo = found["stereo: stereo gain with the proxy disparity loss above the photometric loss"]
  assert photo["ours"]["diff"] == pytest.approx(0.08) and photo["verdict"] == "supports"
  rule = report.default_rule(res)
  assert rule["signal"] == "proxy disparity loss" and rule["gain"] == pytest.approx(0.15)
  assert rule["switch"] and rule["text"].endswith(
      "switch the synthetic default to no depth label (the proxy disparity loss).")
  # below +10, or full's mIoU clearly lower with the proxy: the default keeps the label
  low = _signal_results(stereo_proxy=((38, 9), (39, 9.5), (37, 8)),
                        full_proxy=((49, 5), (50, 6), (51, 7)))
  assert not report.default_rule(low)["switch"]
  worse = _signal_results(stereo_proxy=((38, 15), (39, 16), (37, 14)),
                          full_proxy=((44, 5), (45, 6), (44.5, 7)))
  r = report.default_rule(worse)
  assert r["full"]["verdict"] == "contradicts" and not r["switch"]
  assert r["text"].endswith("keep the ground-truth disparity in the synthetic default.")
  # the better of the two proxy signals is the one the rule takes
  both = _signal_results(stereo_proxy=((38, 9), (39, 9.5), (37, 8)),
                         full_proxy=((49, 5), (50, 6), (51, 7)),
                         stereo_both=((38, 12), (39, 11), (37, 13)))
  assert report.default_rule(both)["signal"] == "proxy + photometric loss"
  assert report.default_rule({"study": "self_supervised", "rows": []}) is None
  # decided on three seeds a row only
  one = _signal_results(stereo_proxy=((38, 15),), full_proxy=((49, 5), (50, 6), (51, 7)))
  one["rows"][2]["stereo_gain_mean"] = 0.15
  r = report.default_rule(one)
  assert r["switch"] is None and "not decided yet" in r["text"] and "have 1 so far" in r["text"]


@pytest.mark.slow
@ON_THE_STUDY
def test_verify_retrains_a_recorded_seed_and_finds_it_bitwise_the_same(study, tmp_path):
  plan = study[0]
  out = verify.verify(plan, "stereo", 0, str(tmp_path), log=lambda m: None)
  assert out["same"], out["differences"]
  assert "cpu" not in out["provenance"] and "jax" not in out["provenance"]   # same machine
  assert out["record"]["miou"] == out["recorded"]["miou"]
  assert "bitwise the same record" in verify.verify_text("stereo", 0, out)
  with pytest.raises(errors.UserInputError, match="exists; give an empty scratch folder"):
    verify.verify(plan, "stereo", 0, str(tmp_path), log=lambda m: None)


def test_verify_says_which_fields_and_which_provenance_differ():
  out = {"same": False, "differences": {"miou": (0.4, 0.41)},
         "provenance": {"cpu": ("AMD EPYC, 2 CPUs, AVX2", "AMD EPYC, 2 CPUs, AVX-512")},
         "record": {"miou": 0.41}, "recorded": {"miou": 0.4}}
  text = verify.verify_text("full", 0, out)
  assert "the record differs" in text and "miou: recorded 0.4, now 0.41" in text
  assert "cpu recorded 'AMD EPYC, 2 CPUs, AVX2', now 'AMD EPYC, 2 CPUs, AVX-512'" in text


def test_tables_and_claims_say_where_each_rows_seeds_were_trained():
  avx2 = {"cpu": "AMD EPYC, 2 CPUs, AVX2", "dirty": False, "accelerator": None}
  avx512 = {"cpu": "AMD EPYC, 2 CPUs, AVX-512 + BF16", "dirty": True, "accelerator": None}
  rec = lambda p: {"miou": 0.4, "iou": dict.fromkeys(CLASSES, 0.4), **({"provenance": p} if p
                                                                      else {})}
  res = {"study": "ablation", "condition": COND, "rows": [
      {"name": "stereo", "seeds": {"0": rec(avx2), "1": rec(avx2)}},
      {"name": "full", "seeds": {"0": rec(avx2), "1": rec(avx512), "2": rec(None)}},
      {"name": "cmd", "seeds": {"0": rec(avx2), "1": rec(avx2)}}]}
  assert report.machines_cell(res["rows"][0]) == "AVX2 (2)"
  assert report.machines_cell(res["rows"][1]) == (
      "AVX2 (1), AVX-512 + BF16 (1), provenance not recorded (1), dirty tree (1)")
  assert report.claim_machines(res, ("stereo", "cmd")) == "AVX2"
  assert report.claim_machines(res, ("stereo", "full")) == "mixed"
  assert report.provenance.family({"cpu": "AMD EPYC, 2 CPUs", "accelerator": None}) == (
      "CPU with unnamed vector units")
  assert report.provenance.family({"cpu": "x", "accelerator": "NVIDIA H100"}) == "NVIDIA H100"
  for r in res["rows"]:
    r["mean"], r["std"] = studies.summarise(r["seeds"])
  table = report.markdown_table(res)
  assert "trained on |" in table.splitlines()[2] and "| AVX2 (2) |" in table
  claims = report.claims_table(res)
  assert "| cannot resolve | AVX2 |" in claims and "| mixed |" in claims


def test_the_ablations_full_seed_0_is_the_first_commands_training():
  first = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  plan = studies.make_plan(first, "ablation", seeds=[0])
  (full,) = [t for t in studies.tasks(plan) if t.row.name == "full"]
  assert full.config.to_dict() == first.to_dict()          # field for field, seed 0 included
  assert full.chash == studies.config_hash(first)


def test_the_probe_table_gives_the_papers_error_only_beside_rows_trained_as_the_paper():
  res = studies.load_results(os.path.join(ROOT, "results", "synthetic", "probe"))
  lines = [x for x in report.markdown_table(res).splitlines() if x.startswith("| ")][1:]
  cells = {x.split(" | ")[0][2:]: x.split(" | ")[5] for x in lines}
  with_paper = {name for name, p in cells.items() if p != "–"}
  assert with_paper and all("no disparity loss" in name for name in with_paper), with_paper
  assert cells["stereo"] == "–" and cells["stereo, no disparity loss"] == "7.92"


@pytest.mark.parametrize("study", ["ablation", "data_amount"])
def test_every_headline_record_has_clean_provenance_from_one_cpu_family(study):
  res = studies.load_results(os.path.join(ROOT, "results", "synthetic", study))
  recs = [rec for r in res["rows"] for rec in r.get("seeds", {}).values() if "miou" in rec]
  assert recs
  assert all(rec.get("provenance", {}).get("dirty") is False for rec in recs)
  assert len({provenance.family(rec["provenance"]) for rec in recs}) == 1


def test_write_outputs_removes_claims_and_pictures_the_results_no_longer_give(tmp_path):
  base = config_lib.load_config(os.path.join(ROOT, "configs/synthetic.py"))
  plan = studies.make_plan(base, "data_amount", out_dir=str(tmp_path / "out"),
                           runs_root=str(tmp_path / "runs"))
  committed = studies.load_results(os.path.join(ROOT, "results", "synthetic", "data_amount"))
  paths = report.write_outputs(plan, committed)
  assert {"claims", "data_amount.png"} <= set(paths)
  assert os.path.exists(paths["claims"]) and os.path.exists(paths["data_amount.png"])
  empty = runner._skeleton(plan, {})                         # no row recorded any more
  paths = report.write_outputs(plan, empty)
  assert not (tmp_path / "out" / "claims.md").exists()
  assert not (tmp_path / "out" / "data_amount.png").exists()
  assert os.path.exists(paths["table"])
