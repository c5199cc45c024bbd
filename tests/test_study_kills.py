"""The study runner survives kill -9: a study killed at random moments (SIGKILL to its process
group, seeded) and started again each time ends with the same records as one never
interrupted, and no run is trained again once its training has finished."""
import json
import os
import random
import signal
import subprocess
import sys
import time

import pytest
from helpers import ROOT, child_env

WORKER = os.path.join(ROOT, "tests", "study_worker.py")
KILLS = 10
METRICS = ("miou", "iou", "distance", "config_hash")


def _launch(out, runs):
  return subprocess.Popen([sys.executable, WORKER, str(out), str(runs)], cwd=ROOT,
                          env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, start_new_session=True)


def _records(out):
  with open(os.path.join(out, "results.json")) as f:
    rows = json.load(f)["rows"]
  return {(r["name"], s): {k: rec.get(k) for k in METRICS} for r in rows
          for s, rec in r["seeds"].items()}


def _finished_parts(runs):
  """run directory -> the number of its training calls that finished (a wall time)."""
  out = {}
  for dirpath, _, names in os.walk(runs):
    if os.path.basename(dirpath) == "study_parts":
      parts = [json.load(open(os.path.join(dirpath, n))) for n in names if n.endswith(".json")]
      out[os.path.dirname(dirpath)] = sum(1 for p in parts if p.get("wall_s") is not None)
  return out


@pytest.mark.slow
def test_a_study_killed_at_random_moments_ends_with_the_records_of_an_uninterrupted_one(
    tmp_path):
  # separate folders: a study borrows the records of the studies beside its output folder
  ref = _launch(tmp_path / "ref" / "fake", tmp_path / "ref" / "runs")
  ref_out, _ = ref.communicate(timeout=900)
  assert ref.returncode == 0, ref_out[-3000:]
  want = _records(tmp_path / "ref" / "fake")
  assert len(want) == 6

  rng, kills = random.Random(0), 0
  out, runs = tmp_path / "killed" / "fake", tmp_path / "killed" / "runs"
  while kills < KILLS:
    p = _launch(out, runs)
    for line in p.stdout:                     # the first run this launch works on has begun
      if "[fake]" in line and "training in" in line:
        break
    else:                                     # nothing left to train: the study is done
      assert p.wait(timeout=60) == 0
      break
    time.sleep(rng.uniform(0.0, 4.0))         # in the training, the evaluation or a write
    if p.poll() is None:
      os.killpg(p.pid, signal.SIGKILL)
      kills += 1
    p.communicate(timeout=60)
  assert kills == KILLS, f"the study finished after {kills} kills; make it longer"
  last = _launch(out, runs)
  last_out, _ = last.communicate(timeout=900)
  assert last.returncode == 0, last_out[-3000:]
  assert _records(out) == want
  # no run trained again once its training had finished (0: killed between the end of its
  # training and the line that records its wall time)
  parts = _finished_parts(runs)
  assert len(parts) == 6 and max(parts.values()) == 1
