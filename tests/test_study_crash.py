"""The study runner's crash consistency: atomic outputs in order, damaged files redone, the
per-call part files that carry a run's wall time and provenance."""
import json
import os

import pytest

from sbevnet_jax import eval_runs, fileio, probe
from sbevnet_jax.studies import runner

IOU = {"road": 0.5, "sidewalk": 0.25, "car": 0.5, "building": 0.25, "vegetation": 0.5}


def _report(name="ckpt_0"):
  return {"members": [name], "models": {name: {"miou": 0.4, "iou": dict(IOU)}}}


def _evaluated(run):
  os.makedirs(os.path.join(run, "eval"), exist_ok=True)
  fileio.atomic_write_json(os.path.join(run, "eval", "distance_curves.json"), {})
  fileio.atomic_write_json(os.path.join(run, "eval", "metrics.json"), _report())


def _part(run, name, wall, **prov):
  p = {"commit": "c1", "dirty": False, "cpu": "AMD EPYC, 2 CPUs, AVX2", "accelerator": None,
       "jax": "0.10.2", "date": "2026-12-24T00:00:00Z", **prov}
  fileio.atomic_write_json(os.path.join(run, runner.PARTS_DIR, name),
                           {"provenance": p, "wall_s": wall})


def test_the_evaluation_writes_its_done_marker_last_and_atomically(tmp_path, monkeypatch):
  order = []
  real_json, real_text = fileio.atomic_write_json, fileio.atomic_write
  monkeypatch.setattr(fileio, "atomic_write_json",
                      lambda p, *a, **k: order.append(os.path.basename(p)) or real_json(p, *a, **k))
  monkeypatch.setattr(fileio, "atomic_write",
                      lambda p, *a, **k: order.append(os.path.basename(p)) or real_text(p, *a, **k))
  monkeypatch.setattr(eval_runs.charts, "plot_distance_curves", lambda *a: order.append("png"))
  monkeypatch.setattr(eval_runs.eval_lib, "markdown_table", lambda rep: "table")
  eval_runs.write_outputs(dict(_report(), distance_curves={}), str(tmp_path))
  assert order[-1] == "metrics.json"
  assert {"table.md", "distance_curves.json"} <= set(order[:-1])


@pytest.mark.parametrize("damage", ["truncated metrics", "no curves", "empty metrics"])
def test_a_damaged_evaluation_is_redone_not_a_crash(tmp_path, monkeypatch, damage):
  run = str(tmp_path / "run" / "ckpt_0")
  _evaluated(run)
  metrics = os.path.join(run, "eval", "metrics.json")
  if damage == "truncated metrics":
    text = open(metrics).read()
    open(metrics, "w").write(text[: len(text) // 2])
  elif damage == "no curves":
    os.remove(os.path.join(run, "eval", "distance_curves.json"))
  else:
    open(metrics, "w").close()
  assert runner.harvest(run, "h") is None
  _evaluated(run)                            # what evaluating again writes
  rec = runner.harvest(run, "h")
  assert rec["miou"] == 0.4 and rec["config_hash"] == "h"


def test_parts_give_the_wall_time_and_the_provenance(tmp_path):
  run = str(tmp_path / "ckpt_0")
  _evaluated(run)
  assert runner.run_parts(run) == (None, None)
  assert "provenance" not in runner.harvest(run, "h")       # not trained by the study
  _part(run, "part_1.json", 100.0)
  _part(run, "part_2.json", None, date="2026-12-25T00:00:00Z")   # killed during training
  _part(run, "part_3.json", 50.0, date="2026-12-26T00:00:00Z")
  wall, prov = runner.run_parts(run)
  assert wall == 150.0 and prov["commit"] == "c1" and prov["date"] == "2026-12-26T00:00:00Z"
  assert "parts" not in prov
  _part(run, "part_4.json", 10.0, commit="c2", dirty=True)
  wall, prov = runner.run_parts(run)
  assert wall == 160.0 and prov["commit"] == "c2"
  assert [p["commit"] for p in prov["parts"]] == ["c1", "c1", "c1", "c2"]
  rec = runner.harvest(run, "h")
  assert rec["wall_s"] == 160.0 and rec["provenance"]["parts"]
  # a half-written part file is skipped; an older run's single wall total still counts
  with open(os.path.join(run, runner.PARTS_DIR, "part_5.json"), "w") as f:
    f.write('{"provenance": {"comm')
  fileio.atomic_write_json(os.path.join(run, "eval", "study_wall_s.json"), {"wall_s": 1.0})
  assert runner.run_parts(run)[0] == 161.0


def test_an_unreadable_probe_is_probed_again_with_its_provenance(tmp_path, monkeypatch):
  run = str(tmp_path / "ckpt_0")
  _evaluated(run)
  os.makedirs(os.path.join(run, "probe"))
  with open(os.path.join(run, "probe", probe.PROBE_FILE), "w") as f:
    f.write('{"epe": 1.')
  calls = []

  def fake_probe(run_dir, steps, out_dir):
    calls.append(run_dir)
    assert os.path.exists(os.path.join(out_dir, runner.PROBE_PROVENANCE_FILE))  # before
    fileio.atomic_write_json(os.path.join(out_dir, probe.PROBE_FILE),
                             {"epe": 1.5, "bad3_pct": 10.0, "d1_pct": 9.0, "steps": steps})

  monkeypatch.setattr(runner.probe, "run_probe", fake_probe)
  monkeypatch.setattr(runner, "_is_finished", lambda *a: True)

  class Task:
    row = type("Row", (), {"name": "stereo"})()
    seed, config, run_dir, chash = 0, None, run, "h"

  plan = type("Plan", (), {"study": "probe"})()
  rec = runner._do_probe(Task, "finished", 7, plan, lambda m: None, ("c9", False))
  assert calls == [run] and rec["bad3_pct"] == 10.0 and rec["steps"] == 7
  assert rec["provenance"]["commit"] == "c9"
  again = runner._do_probe(Task, "finished", 7, plan, lambda m: None, ("c10", False))
  assert calls == [run] and again["provenance"]["commit"] == "c9"   # read back, not redone
  assert json.load(open(os.path.join(run, "probe", probe.PROBE_FILE)))["epe"] == 1.5
