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
  ref_out, begun = [], None
  for line in ref.stdout:
    ref_out.append(line)
    if begun is None and "[fake]" in line and "training in" in line:
      begun = time.monotonic()
  assert ref.wait(timeout=900) == 0, "".join(ref_out)[-3000:]
  # a kill lands within one run's time (as the uninterrupted study took it) after a launch's
  # first training begins: in that run's setup, training, evaluation or writes
  window = (time.monotonic() - begun) / 6
  want = _records(tmp_path / "ref" / "fake")
  assert len(want) == 6

  rng, kills, attempt = random.Random(0), 0, 0
  while kills < KILLS:          # a study that ends before the tenth kill: a fresh one goes on
    attempt += 1
    out = tmp_path / f"killed{attempt}" / "fake"
    runs = tmp_path / f"killed{attempt}" / "runs"
    kills += _kill_until_done(out, runs, rng, window, KILLS - kills)
    assert _records(out) == want
    # no run trained again once its training had finished (0: killed between the end of its
    # training and the line that records its wall time)
    parts = _finished_parts(runs)
    assert len(parts) == 6 and max(parts.values()) == 1
  assert attempt <= 3, f"{attempt} studies for {KILLS} kills: the kill window is too wide"


def _kill_until_done(out, runs, rng, window, most):
  """Launch the study at `out` and SIGKILL it at a random moment, at most `most` times, then let
  a last launch finish it; returns the number of kills."""
  kills = 0
  while kills < most:
    p = _launch(out, runs)
    for line in p.stdout:                     # the first run this launch works on has begun
      if "[fake]" in line and "training in" in line:
        break
    else:                                     # nothing left to train: the study is done
      assert p.wait(timeout=60) == 0
      return kills
    time.sleep(rng.uniform(0.0, window))
    if p.poll() is None:
      os.killpg(p.pid, signal.SIGKILL)
      kills += 1
    p.communicate(timeout=60)
  last = _launch(out, runs)
  last_out, _ = last.communicate(timeout=900)
  assert last.returncode == 0, last_out[-3000:]
  return kills
