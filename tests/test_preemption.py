"""Training on a cluster: SIGTERM / SIGINT save the step in flight, a changed config never
silently resumes an old run, one run per workdir.

Fast (in-process logic, nothing trained): the config comparison (refused fields named, more
epochs, neutral fields, optional features a saved config lacks, --accept_changes), the
lock (busy, stale takeover, without flock), the signal handlers. Slow (they train the fake
model of tests/fakes.py or start processes): SIGTERM at a random step and during an
evaluation, resumed, bitwise equal to an uninterrupted run; SIGTERM to a training subprocess
(tools/kill_test.py); two processes stopping at the same step; more epochs resuming.
"""
import importlib.util
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time

import fakes
import helpers
import numpy as np
import pytest
from helpers import ROOT

from sbevnet_jax import (
  checkpoints,
  config_diff,
  config_lib,
  errors,
  preemption,
  run_lock,
  training,
)
from sbevnet_jax.data import pipeline


def _saved_run(tmp_path, config=None, step=4):
  """A run directory with `config` saved and one (variables-only) checkpoint at `step`."""
  config = config or fakes.fake_config()
  run_dir = str(tmp_path / "run")
  variables = {"params": {"w": np.zeros((2,), np.float32)}, "batch_stats": {}}
  checkpoints.save_for_inference(run_dir, config, variables, step=step)
  return run_dir


def _sources():
  return fakes.FakeSource(16), fakes.FakeSource(4, seed=1)


# ----------------------------------------------------------------------------- config changes


@pytest.mark.slow
def test_a_changed_seed_and_learning_rate_are_refused_naming_both(tmp_path):
  run_dir = _saved_run(tmp_path)
  before = open(os.path.join(run_dir, "config.json")).read()
  c = fakes.fake_config()
  c.seed, c.optim.lr = 1, 0.5
  with pytest.raises(config_diff.ConfigChangedError) as e:       # through the real entry
    training.train_and_evaluate(c, run_dir, model=fakes.FakeSBEVNet(), sources=_sources())
  msg = str(e.value)
  assert isinstance(e.value, errors.UserInputError)              # train.py: error: ..., exit 2
  assert "optim.lr 0.01 -> 0.5" in msg and "seed 0 -> 1" in msg
  assert f"{run_dir} holds a run trained to step 4" in msg
  assert "--workdir=NEW_DIR" in msg and "--accept_changes=optim.lr,seed" in msg
  assert open(os.path.join(run_dir, "config.json")).read() == before      # nothing written
  assert not os.path.exists(os.path.join(run_dir, run_lock.LOCK_FILE))     # lock released


def test_more_epochs_resume_with_a_log_line_and_fewer_past_the_step_are_refused(tmp_path):
  run_dir = _saved_run(tmp_path)
  c = fakes.fake_config()
  c.optim.num_epochs = 4
  check = config_diff.check_resume(run_dir, c, step=8, saved_total_steps=8)
  assert check.of_kind("schedule") == {"optim.num_epochs": (2, 4)}
  assert check.log_lines() == ["the schedule is extended: optim.num_epochs 2 -> 4; resuming "
                               "from step 8"]
  c.optim.num_epochs = 1
  assert config_diff.check_resume(run_dir, c, step=4, saved_total_steps=8).changes
  with pytest.raises(config_diff.ConfigChangedError, match=r"step 8, past the end of the "
                     r"schedule of optim.num_epochs=1 \(4 steps"):
    config_diff.check_resume(run_dir, c, step=8, saved_total_steps=8)


def test_fields_that_do_not_change_training_are_accepted_in_one_line(tmp_path):
  run_dir = _saved_run(tmp_path)
  c = fakes.fake_config()
  c.train.log_every, c.data.num_workers, c.eval.batch_size = 5, 2, 4      # neutral
  c.train.checkpoint_every, c.workdir_root = 7, "/elsewhere"
  c.eval.max_samples, c.name = 2, "renamed"                               # monitoring
  check = config_diff.check_resume(run_dir, c, step=4)
  assert set(check.changes) == {"train.log_every", "data.num_workers", "eval.batch_size",
                                "train.checkpoint_every", "workdir_root", "eval.max_samples",
                                "name"}
  (line,) = check.log_lines()
  assert line.startswith("config changes that do not alter what is trained: ")
  assert "train.log_every 1 -> 5" in line and 'name "fake" -> "renamed"' in line
  check.record()
  (rec,) = json.load(open(os.path.join(run_dir, config_diff.CHANGES_FILE)))
  assert set(rec["changes"]) == {"eval.max_samples", "name"}   # neutral ones are not recorded
  assert set(config_lib.NEUTRAL_FIELDS) >= {"train.log_every", "data.num_workers"}
  assert "seed" not in config_lib.NEUTRAL_FIELDS


def test_optional_features_a_saved_config_lacks_are_no_change(tmp_path):
  run_dir = _saved_run(tmp_path)
  path = os.path.join(run_dir, "config.json")
  saved = json.load(open(path))
  for k in ("photometric_weight", "photometric_ssim", "photometric_automask",
            "smoothness_weight"):
    del saved["loss"][k]                   # a run saved before the feature existed
  del saved["train"]["transfer_guard"]
  with open(path, "w") as f:
    json.dump(saved, f)
  c = fakes.fake_config()
  assert config_diff.check_resume(run_dir, c, step=4).changes == {}
  c.loss.photometric_ssim, c.loss.smoothness_weight = 0.5, 0.1     # options of an off feature
  assert config_diff.check_resume(run_dir, c, step=4).changes == {}
  c.loss.photometric_weight = 1.0                                  # the feature switched on
  with pytest.raises(config_diff.ConfigChangedError) as e:
    config_diff.check_resume(run_dir, c, step=4)
  assert "loss.photometric_weight 0.0 -> 1.0" in str(e.value)
  assert "loss.photometric_ssim 0.85 -> 0.5" in str(e.value)


def test_accept_changes_lets_the_named_fields_through_and_records_them(tmp_path):
  run_dir = _saved_run(tmp_path)
  c = fakes.fake_config()
  c.seed, c.optim.lr = 1, 0.5
  with pytest.raises(config_diff.ConfigChangedError) as e:       # both must be named
    config_diff.check_resume(run_dir, c, step=4, accept=["optim.lr"])
  assert "seed 0 -> 1" in str(e.value) and "--accept_changes=seed" in str(e.value)
  assert "also different, and accepted: optim.lr" in str(e.value)
  check = config_diff.check_resume(run_dir, c, step=4, accept=["optim.lr", "seed", "model.x"])
  assert check.accepted == ("optim.lr", "seed") and check.unused == ("model.x",)
  lines = check.log_lines()
  assert "accepted by --accept_changes: optim.lr 0.01 -> 0.5, seed 0 -> 1" in lines[0]
  assert "named model.x, which did not change" in lines[-1]
  check.record()
  (rec,) = json.load(open(os.path.join(run_dir, config_diff.CHANGES_FILE)))
  assert rec["accepted"] == ["optim.lr", "seed"] and rec["resumed_from_step"] == 4
  assert rec["changes"]["seed"] == {"saved": 0, "given": 1}


def test_field_kinds():
  assert config_diff.kind("seed") == config_diff.kind("optim.lr") == "trained"
  assert config_diff.kind("model.variant") == config_diff.kind("data.dataset_json") == "trained"
  assert config_diff.kind("data.synthetic.num_train") == "trained"
  assert config_diff.kind("geometry.tx") == config_diff.kind("loss.cmd_l1_weight") == "trained"
  assert config_diff.kind("optim.num_epochs") == "schedule"
  assert config_diff.kind("eval.class_ids.road") == "monitoring"
  assert config_diff.kind("train.keep_checkpoints") == "neutral"
  assert config_diff.kind("train.some_new_field") == "trained"     # undeclared: not harmless


# ----------------------------------------------------------------------------- the lock


@pytest.mark.slow
def test_a_second_start_into_a_busy_workdir_is_refused_naming_the_holder(tmp_path):
  run_dir = str(tmp_path / "run")
  with run_lock.RunLock(run_dir) as held:
    assert json.load(open(held.path))["pid"] == os.getpid()
    with pytest.raises(run_lock.WorkdirBusyError) as e:
      training.train_and_evaluate(fakes.fake_config(), run_dir, model=fakes.FakeSBEVNet(),
                                   sources=_sources())
    msg = str(e.value)
    assert isinstance(e.value, errors.UserInputError)
    assert f"{run_dir} is in use by another training run" in msg
    assert f"host {socket.gethostname()}, pid {os.getpid()}" in msg and "it holds the lock" in msg
    assert not os.path.exists(os.path.join(run_dir, "config.json"))   # refused before writing
  assert not os.path.exists(held.path)                    # a clean release removes the file
  assert not os.path.exists(run_dir)                      # and the folder it made, still empty
  run_lock.RunLock(run_dir).acquire().release()           # the directory is free again


def _dead_pid():
  p = subprocess.Popen([sys.executable, "-c", "pass"])
  p.wait()
  return p.pid


def _write_record(path, **record):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(record, f)


@pytest.mark.slow
def test_a_stale_lock_of_a_dead_process_is_taken_over_with_a_log_line(tmp_path):
  run_dir = str(tmp_path / "run")
  path = os.path.join(run_dir, run_lock.LOCK_FILE)
  pid = _dead_pid()
  _write_record(path, host=socket.gethostname(), pid=pid, started="earlier")
  lines = []
  lock = run_lock.RunLock(run_dir, log=lines.append).acquire()
  try:
    (line,) = lines
    assert "taking over the stale training lock" in line
    assert f"host {socket.gethostname()}, pid {pid}" in line and f"process {pid} is gone" in line
    assert json.load(open(path))["pid"] == os.getpid()
  finally:
    lock.release()


def test_without_flock_the_record_decides(tmp_path, monkeypatch):
  monkeypatch.setattr(run_lock.RunLock, "_try_flock", staticmethod(lambda fd: None))
  run_dir = str(tmp_path / "run")
  path = os.path.join(run_dir, run_lock.LOCK_FILE)
  host, parent = socket.gethostname(), os.getppid()
  live = dict(host=host, pid=parent, start_ticks=run_lock.process_start_ticks(parent))
  _write_record(path, **live)
  with pytest.raises(run_lock.WorkdirBusyError, match=f"pid {parent}.*process {parent} is "
                     "running"):
    run_lock.RunLock(run_dir).acquire()
  lines = []
  _write_record(path, **dict(live, start_ticks=live["start_ticks"] + 1))   # a reused pid
  run_lock.RunLock(run_dir, log=lines.append).acquire().release()
  assert "now belongs to another process" in lines[-1]
  _write_record(path, host="elsewhere", pid=1)                             # another host
  with pytest.raises(run_lock.WorkdirBusyError, match="host elsewhere, pid 1.*heartbeat"):
    run_lock.RunLock(run_dir).acquire()
  old = time.time() - run_lock.STALE_S - 10
  os.utime(path, (old, old))
  run_lock.RunLock(run_dir, log=lines.append).acquire().release()
  assert "host elsewhere" in lines[-1] and "stale after" in lines[-1]


# ----------------------------------------------------------------------------- the signals


def test_the_first_signal_requests_a_stop_and_later_ones_change_nothing():
  before = signal.getsignal(signal.SIGTERM)
  lines = []
  with preemption.StopSignals(process_count=1, log=lines.append) as stops:
    assert not stops.requested and not stops.should_stop(1)
    stops.interrupt_point()                              # nothing requested: no-op
    os.kill(os.getpid(), signal.SIGTERM)
    assert stops.requested and stops.should_stop(2) and stops.signal_name == "SIGTERM"
    os.kill(os.getpid(), signal.SIGINT)                  # a second signal: logged only
    assert stops.signum == signal.SIGTERM and stops.count == 2
    with pytest.raises(preemption.EvalInterrupted):
      stops.interrupt_point()
  assert signal.getsignal(signal.SIGTERM) == before       # the previous handlers are back
  assert "SIGTERM received: finishing the step in flight" in lines[0]
  assert "SIGINT received again: still saving" in lines[1]
  e = preemption.Preempted(signal.SIGTERM, 5, "saved step 5")
  assert isinstance(e, SystemExit) and e.code == 143 and str(e) == "saved step 5"
  assert preemption.exit_status(signal.SIGINT) == 130


def test_after_the_run_a_signal_is_ignored_and_the_process_goes_on():
  before = {s: signal.getsignal(s) for s in preemption.SIGNALS}
  try:
    preemption.ignore_from_now()
    assert all(signal.getsignal(s) == signal.SIG_IGN for s in preemption.SIGNALS)
    os.kill(os.getpid(), signal.SIGTERM)       # the default action would end pytest here
    os.kill(os.getpid(), signal.SIGINT)        # and KeyboardInterrupt here
  finally:
    for s, h in before.items():
      signal.signal(s, h)


# ----------------------------------------------------------------------------- slow: training


class _Signalling(fakes.FakeSource):
  """Sends SIGTERM to this process the first time sample `index` is read after `armed`
  reads of it (the start-up reads sample 0 before the loop's handlers exist)."""

  def __init__(self, n, index, seed=0, armed=0):
    super().__init__(n, seed=seed)
    self.index, self.reads, self.armed = index, 0, armed

  def __getitem__(self, i):
    if int(i) == self.index:
      self.reads += 1
      if self.reads == self.armed + 1:
        os.kill(os.getpid(), signal.SIGTERM)
    return super().__getitem__(i)


@pytest.mark.slow
def test_sigterm_at_a_random_step_saves_it_and_the_resume_is_bitwise_equal(
    straight, tmp_path, monkeypatch, caplog):
  c = fakes.fake_train_config()
  c.train.checkpoint_every = 100          # no periodic save: the stop's save is the only one
  rng = random.Random(20240611)
  k = rng.randrange(3, 8)                 # a step of either epoch, read inside the loop
  order = [b["index"].tolist() for b in pipeline.train_dataset(fakes.FakeSource(16),
                                                               global_batch=4, seed=0,
                                                               num_steps=8)]
  index = next(i for i in order[k] if i != 0)
  armed = sum(b.count(index) for b in order[:k])   # its reads in earlier steps
  second = []
  monkeypatch.setattr(checkpoints, "save_hook",            # a second SIGTERM inside the save
                      lambda step: second.append(step) or os.kill(os.getpid(), signal.SIGTERM))
  with caplog.at_level("WARNING"), pytest.raises(preemption.Preempted) as e:
    fakes.train_fake(c, tmp_path / "run", source=_Signalling(16, index, armed=armed))
  stopped = e.value.step                  # the signal comes while batch k is read ahead
  assert e.value.code == 143 and k - 2 <= stopped <= k + 1 and second == [stopped]
  run_dir = str(tmp_path / "run")
  assert checkpoints.latest_step(run_dir) == stopped
  meta = checkpoints.read_meta(run_dir, stopped)
  assert meta["data"]["step"] == stopped and meta["data"]["grain_state"]
  msgs = [r.getMessage() for r in caplog.records]
  assert any("SIGTERM received again: still saving" in m for m in msgs)
  (line,) = [m for m in msgs if m.startswith("SIGTERM: saved step")]
  assert f"saved step {stopped} to {checkpoints.step_dir(run_dir, stopped)}" in line
  assert "exit status 143" in line and f"resume from step {stopped}" in line
  assert not os.path.exists(os.path.join(run_dir, run_lock.LOCK_FILE))
  monkeypatch.setattr(checkpoints, "save_hook", None)
  resumed = fakes.train_fake(c, tmp_path / "run")                       # the same command again
  assert resumed["how"] == f"resumed from step {stopped}"
  fakes.assert_same_state(resumed["state"], straight["state"])
  train = [r for r in fakes.records(run_dir) if "train/loss" in r]
  assert [r["step"] for r in train] == list(range(1, 9))
  ref = {r["step"]: r["train/loss"] for r in fakes.records(straight["run_dir"])
         if "train/loss" in r}
  assert {r["step"]: r["train/loss"] for r in train} == ref


@pytest.mark.slow
def test_sigterm_during_an_evaluation_saves_and_the_resume_runs_it_first(straight, tmp_path):
  c = fakes.fake_train_config()
  with pytest.raises(preemption.Preempted) as e:      # the test split is read by evaluations
    fakes.train_fake(c, tmp_path / "run", test_source=_Signalling(4, index=1, seed=1))
  assert e.value.step == 4                                 # the end of epoch 1
  run_dir = str(tmp_path / "run")
  assert json.load(open(os.path.join(run_dir, training.PENDING_FILE))) == {"step": 4}
  assert not [r for r in fakes.records(run_dir) if "eval/miou" in r]    # the evaluation was cut
  resumed = fakes.train_fake(c, tmp_path / "run")
  assert resumed["how"] == "resumed from step 4"
  assert not os.path.exists(os.path.join(run_dir, training.PENDING_FILE))
  fakes.assert_same_state(resumed["state"], straight["state"])
  evals = [r["step"] for r in fakes.records(run_dir) if "eval/miou" in r]
  assert evals == [4, 8]
  assert resumed["miou"] == straight["miou"]


@pytest.mark.slow
def test_more_epochs_extend_a_finished_run_bitwise(straight, tmp_path, caplog):
  c = fakes.fake_train_config()
  c.optim.num_epochs = 1
  short = fakes.train_fake(c, tmp_path / "run")
  assert short["step"] == 4
  c.optim.num_epochs = 2
  with caplog.at_level("INFO"):
    longer = fakes.train_fake(c, tmp_path / "run")
  assert longer["how"] == "resumed from step 4" and longer["step"] == 8
  assert any("the schedule is extended: optim.num_epochs 1 -> 2; resuming from step 4"
             in r.getMessage() for r in caplog.records)
  fakes.assert_same_state(longer["state"], straight["state"])
  c.seed, c.optim.lr = 1, 0.5                       # the finished run, another seed and lr
  with pytest.raises(config_diff.ConfigChangedError, match="optim.lr 0.01 -> 0.5, seed 0 -> 1"):
    fakes.train_fake(c, tmp_path / "run")


@pytest.mark.slow
def test_a_signal_while_the_finished_run_closes_changes_nothing(straight, tmp_path, monkeypatch,
                                                                 caplog):
  close = training.MetricWriter.close
  def close_after_a_signal(self):               # the last thing the run closes
    os.kill(os.getpid(), signal.SIGTERM)
    close(self)
  monkeypatch.setattr(training.MetricWriter, "close", close_after_a_signal)
  before = signal.getsignal(signal.SIGTERM)
  with caplog.at_level("WARNING"):
    # returns: the signal found the run's handlers
    done = fakes.train_fake(fakes.fake_train_config(), tmp_path / "run")
  assert done["step"] == 8 and done["miou"] == straight["miou"]
  assert any("SIGTERM arrived after the last step of this run (step 8, saved)" in r.getMessage()
             for r in caplog.records)
  assert signal.getsignal(signal.SIGTERM) == before        # the run's handlers are gone


def _kill_test():
  spec = importlib.util.spec_from_file_location("kill_test", os.path.join(ROOT, "tools",
                                                                          "kill_test.py"))
  kill_test = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(kill_test)
  return kill_test


@pytest.mark.slow
def test_sigterm_to_a_training_process_exits_143_with_its_step_saved(tmp_path):
  kill_test = _kill_test()
  lines = []
  rep = kill_test.run_kill_test(kill_test.fake_command(epochs=3), str(tmp_path / "k"), kills=2,
                                seed=1, save_kill=False, timeout=300, signum=signal.SIGTERM,
                                log=lines.append)
  assert rep["ok"], rep["problems"]
  stops = [e for e in rep["events"] if e["alive"] and e["latest_after"] < 12]
  assert stops and all(e["rc"] == 143 and e["exit_s"] < kill_test.STOP_LIMIT_S for e in stops)
  assert all(e["latest_after"] == e["steps_logged"] for e in stops)       # nothing lost
  assert rep["final_step"] == 12 and "bitwise equal to the uninterrupted run" in lines[-1]


@pytest.mark.slow
@pytest.mark.parametrize("service", [True, False], ids=["jax_preemption_service", "all_gather"])
def test_two_processes_stop_at_the_same_step_when_one_gets_a_signal(tmp_path, service):
  """With JAX's service, SIGINT to one host (handed to JAX's SIGTERM handler, which also
  stands for SIGTERM itself); without it, SIGTERM to one host (the all-gather)."""
  kill_test = _kill_test()
  run_dir = str(tmp_path / "run")

  def launch(i, log, port):
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", kill_test.checkpoints.FAULT_ENV)}
    env.update(JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
               JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i),
               JAX_ENABLE_PREEMPTION_SERVICE=str(service).lower())
    return subprocess.Popen(kill_test.fake_command(epochs=6, delay=0.05)(run_dir), cwd=ROOT,
                            env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT)

  logs, port = [str(tmp_path / f"p{i}.log") for i in range(2)], helpers.free_port()
  procs = [launch(i, logs[i], port) for i in range(2)]
  deadline = time.time() + 240
  while max(kill_test.step_losses(run_dir), default=0) < 3 and time.time() < deadline:
    assert all(p.poll() is None for p in procs), open(logs[0]).read()[-3000:]
    time.sleep(0.05)
  sig = signal.SIGINT if service else signal.SIGTERM
  os.kill(procs[1].pid, sig)                            # one host is stopped
  rcs = [p.wait(timeout=120) for p in procs]
  out = [open(l).read() for l in logs]
  assert rcs == [143, 128 + sig], out[0][-2000:] + out[1][-2000:]
  saved = [int(o.split(f"{n}: saved step ")[1].split()[0])
           for o, n in zip(out, ("SIGTERM", sig.name))]
  assert saved[0] == saved[1] == checkpoints.latest_step(run_dir), saved
  assert 3 < saved[0] < 24
  assert f"{sig.name} received: finishing" in out[1] and " received: " not in out[0]
  if not service:
    return
  # JAX's C++ handler took it and the service told the other host; the same command resumes
  assert "SIGTERM caught" in out[1] and "Reached preemption sync point" in out[0]
  logs, port = [str(tmp_path / f"p{i}_again.log") for i in range(2)], helpers.free_port()
  procs = [launch(i, logs[i], port) for i in range(2)]   # the same command on both hosts
  assert [p.wait(timeout=240) for p in procs] == [0, 0], open(logs[0]).read()[-3000:]
  assert f"resumed from step {saved[0]}" in open(logs[0]).read()
  assert checkpoints.latest_step(run_dir) == 24
