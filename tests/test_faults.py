"""Faults: nothing lost to a kill, a corrupt newest checkpoint, a full disk, a file
that goes bad mid-epoch. The fake model of tests/fakes.py keeps each run to seconds.

* SIGKILL at random moments and inside a checkpoint save (tools/kill_test.py, 3 kills): the
  restarted run ends bitwise equal to an uninterrupted one, step by step.
* A truncated newest checkpoint: resume falls back to the previous step with a warning naming
  the bad one (moved to corrupt_checkpoints/), never a crash or a silent fresh start.
* ENOSPC while saving: the previous checkpoint stays intact and the run stops with a message.
* A bad file met mid-epoch: the run stops naming split, index, key and file; the checkpoint
  before it stays the latest, and a rerun after the fix ends equal to the uninterrupted run.
"""
import errno
import importlib.util
import json
import os

import fakes
import helpers
import pytest
from helpers import ROOT

from sbevnet_jax import checkpoints, errors
from sbevnet_jax.data import authors_format

_c = fakes.fake_train_config   # each call a fresh config


def _logged_steps(run_dir):
  with open(os.path.join(run_dir, "metrics.jsonl")) as f:
    return [json.loads(l)["step"] for l in f if "train/loss" in l]


@pytest.mark.slow
def test_sigkill_at_random_moments_and_inside_a_save_ends_bitwise_equal(tmp_path):
  spec = importlib.util.spec_from_file_location("kill_test", os.path.join(ROOT, "tools",
                                                                          "kill_test.py"))
  kill_test = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(kill_test)
  lines = []
  rep = kill_test.run_kill_test(kill_test.fake_command(epochs=4), str(tmp_path / "k"), kills=3,
                                seed=3, timeout=300, log=lines.append)
  assert rep["ok"], rep["problems"]
  assert rep["kills"] == 3 and rep["final_step"] == 16 and rep["steps_compared"] == 16
  assert rep["grain_states_compared"] >= 1
  first = rep["events"][0]
  assert first["rc"] == -9 and first["half_written_step_left"] and first["latest_after"] == 2
  assert all(e["rc"] == -9 for e in rep["events"])
  assert "bitwise equal to the uninterrupted run" in lines[-1]


@pytest.mark.slow
def test_truncated_newest_checkpoint_falls_back_to_the_previous_step(straight, tmp_path, caplog):
  part = fakes.train_fake(_c(), tmp_path / "run", stop_after_steps=6)
  run_dir = part["run_dir"]
  assert checkpoints.latest_step(run_dir) == 6
  helpers.truncate_files(checkpoints.step_dir(run_dir, 6))
  caplog.clear()
  with caplog.at_level("WARNING"):
    resumed = fakes.train_fake(_c(), tmp_path / "run")
  assert resumed["how"] == "resumed from step 4"
  (w,) = [r.getMessage() for r in caplog.records if "cannot be read" in r.getMessage()]
  assert not [r for r in caplog.records if "orbax" in r.pathname]   # its noise is dropped
  assert checkpoints.step_dir(run_dir, 6) in w and "falling back to step 4" in w
  assert os.path.isdir(os.path.join(run_dir, "corrupt_checkpoints", "6"))
  fakes.assert_same_state(resumed["state"], straight["state"])
  assert _logged_steps(run_dir) == list(range(1, 9))     # the records of 5, 6 replaced once


@pytest.mark.slow
def test_no_readable_checkpoint_is_an_error_never_a_fresh_start(tmp_path):
  run_dir = fakes.train_fake(_c(), tmp_path / "run", stop_after_steps=2)["run_dir"]
  helpers.truncate_files(checkpoints.step_dir(run_dir, 2))
  with pytest.raises(errors.CheckpointError, match=r"no checkpoint of .* can be read"):
    fakes.train_fake(_c(), tmp_path / "run")
  with pytest.raises(errors.CheckpointError, match="corrupt_checkpoints.*remove"):
    fakes.train_fake(_c(), tmp_path / "run")       # the bad step was moved aside: still refused
  assert checkpoints.latest_step(run_dir) is None


@pytest.mark.slow
def test_disk_full_during_a_save_keeps_the_previous_checkpoint(straight, tmp_path, monkeypatch):
  def full(step):
    if step == 4:
      raise OSError(errno.ENOSPC, "No space left on device")

  monkeypatch.setattr(checkpoints, "save_hook", full)
  with pytest.raises(errors.CheckpointSaveError) as e:
    fakes.train_fake(_c(), tmp_path / "run")
  msg = str(e.value)
  assert "saving step 4" in msg and "No space left on device" in msg
  assert "the previous checkpoint, step 2, is intact" in msg and "free some disk space" in msg
  run_dir = str(tmp_path / "run")
  assert checkpoints.latest_step(run_dir) == 2
  monkeypatch.setattr(checkpoints, "save_hook", None)        # space freed: the same command
  resumed = fakes.train_fake(_c(), tmp_path / "run")
  assert resumed["how"] == "resumed from step 2"
  fakes.assert_same_state(resumed["state"], straight["state"])


class _GoesBad(fakes.FakeSource):
  """Sample 13 (in the 4th batch of epoch 0) fails to decode while `marker` exists (a file
  that went bad mid-run)."""

  def __init__(self, marker):
    super().__init__(16)
    self.marker = marker

  def __getitem__(self, i):
    if int(i) == 13 and os.path.exists(self.marker):
      raise authors_format.DatasetError("unreadable image (truncated PNG)", split="train",
                                        index=13, key="rgb_left", path="/data/rgb_left/13.png")
    return super().__getitem__(i)


@pytest.mark.slow
def test_bad_file_mid_epoch_stops_naming_it_and_keeps_the_last_checkpoint(straight, tmp_path):
  marker = tmp_path / "bad"
  marker.write_text("x")
  with pytest.raises(authors_format.DatasetError) as e:
    fakes.train_fake(_c(), tmp_path / "run", source=_GoesBad(str(marker)))
  err = e.value
  assert isinstance(err, errors.UserInputError)          # the CLI prints it, exit 2
  assert (err.split, err.index, err.key, err.path) == ("train", 13, "rgb_left",
                                                      "/data/rgb_left/13.png")
  msg = str(err)
  assert msg.startswith("train[13] rgb_left: /data/rgb_left/13.png: unreadable image")
  assert "training stopped before step" in msg
  stopped = int(msg.split("training stopped before step ")[1].split()[0])
  run_dir = str(tmp_path / "run")
  latest = checkpoints.latest_step(run_dir)
  # every step before the bad batch ran and its checkpoints are complete; none after it
  assert latest == (stopped - 1) // 2 * 2 and f"the latest checkpoint is step {latest}" in msg
  assert stopped == 4 and latest == 2
  marker.unlink()                                        # the file fixed: the same command
  resumed = fakes.train_fake(_c(), tmp_path / "run", source=_GoesBad(str(marker)))
  assert resumed["how"] == f"resumed from step {latest}"
  fakes.assert_same_state(resumed["state"], straight["state"])


class _FailingManager:
  """What Orbax's manager does when a background write hits a full disk: the error surfaces
  in wait_until_finished (and the next save); the earlier step stays on disk."""

  def __init__(self, directory):
    self.directory = directory
    self.calls = 0

  def wait_until_finished(self):
    self.calls += 1
    if self.calls == 1:
      raise ValueError("Error writing local file: [errno 28] No space left on device")

  def reload(self):
    pass

  def all_steps(self):
    return [2, 4]


def test_a_background_write_that_fills_the_disk_is_a_clean_save_error(tmp_path):
  os.makedirs(tmp_path / "4.orbax-checkpoint-tmp")
  with pytest.raises(errors.CheckpointSaveError) as e:
    checkpoints.wait(_FailingManager(str(tmp_path)), 4)
  msg = str(e.value)
  assert "saving step 4" in msg and "No space left on device" in msg
  assert "the previous checkpoint, step 2, is intact" in msg
  assert not os.path.exists(tmp_path / "4.orbax-checkpoint-tmp")      # its space is freed
  class Buggy(_FailingManager):
    def wait_until_finished(self):
      raise RuntimeError("not the disk")

  with pytest.raises(RuntimeError, match="not the disk"):             # anything else: as is
    checkpoints.wait(Buggy(str(tmp_path)), 4)
