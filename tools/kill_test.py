"""Kills a training run at random moments and checks it still ends bitwise equal.

usage:
  python tools/kill_test.py --kills 10 [--config configs/synthetic.py:smoke] [--seed 0]
      [--overrides=--config.optim.num_epochs=6,--config.train.checkpoint_every=2]
      [--out /tmp/kill_test] [--nosave_kill] [--signal KILL|TERM|INT]
  python tools/kill_test.py --fake --kills 3           # the fake model (tests/fakes.py), fast
  python tools/kill_test.py --fake --kills 3 --signal TERM --nosave_kill   # preemption

Runs the training command once uninterrupted (the reference) and once under fire: each launch
of the same command (`python train.py --config=CONFIG --workdir=DIR OVERRIDES`) is killed with
SIGKILL (its whole process group) at a random moment after it resumed training (uniform over
a window sized from the reference's step time, so a kill can land in a step, an evaluation or
a checkpoint save), then started again, `--kills` times; the first kill is made inside a
checkpoint save (`SBEVNET_FAULT=kill_during_save:STEP`, the process kills itself while Orbax
writes that step) unless --nosave_kill. The last launch runs to the end. Then it checks:

* both runs finished (exit 0) at the same final step;
* the final parameters, BatchNorm statistics and optimizer state are bitwise equal;
* the per-step training losses in metrics.jsonl are bitwise equal (every step saw the same
  batch: the data order survived the kills), and every checkpoint step both runs kept holds
  the same grain iterator state;
* nothing corrupt was left (no Orbax temporary folder, nothing moved to corrupt_checkpoints/).

With `--signal TERM` (or INT) the random stops are that signal, sent to the training process
alone (as Kubernetes and a preemptible VM send it), instead of SIGKILL to its process group;
each stopped launch must then also exit within `STOP_LIMIT_S` seconds with status 143 (130)
having saved the step it logged last (nothing lost).

Prints a table of the kills (when, the latest committed step before and after, whether a
half-written step was left behind) and writes OUT/kill_test.json. Exit 0 when every check
passes, 1 otherwise. `tests/test_faults.py` runs `run_kill_test` with the fake model and 3
kills; docs/reliability.md has the result of 10 kills on the smoke config.
"""
from __future__ import annotations

import glob
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
from absl import app, flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT]

from sbevnet_jax import checkpoints, cli  # noqa: E402

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_integer("kills", 10, "SIGKILLs before the last, uninterrupted launch", **_F)
flags.DEFINE_string("config", "configs/synthetic.py:smoke", "train.py's --config", **_F)
flags.DEFINE_list("overrides", ["--config.optim.num_epochs=6",
                                "--config.train.checkpoint_every=2"],
                  "extra train.py arguments (comma-separated)", **_F)
flags.DEFINE_boolean("fake", False, "train the fake model of tests/fakes.py instead of "
                     "train.py (seconds per launch instead of a compile)", **_F)
flags.DEFINE_integer("seed", 0, "seed of the kill times", **_F)
flags.DEFINE_string("out", "/tmp/kill_test", "working folder (emptied first)", **_F)
flags.DEFINE_boolean("save_kill", True, "make the first kill inside a checkpoint save", **_F)
flags.DEFINE_integer("timeout", 1800, "seconds one launch may take", **_F)
flags.DEFINE_enum("signal", "KILL", ["KILL", "TERM", "INT"], "the signal of the random stops "
                  "(KILL: to the process group; TERM, INT: to the training process)", **_F)
flags.DEFINE_string("worker", None, "internal: train the fake model into this run directory",
                    **_F)
flags.DEFINE_integer("worker_epochs", 6, "internal: the fake worker's epochs (4 steps each)",
                     **_F)
flags.DEFINE_float("worker_delay", 0.02, "internal: seconds the fake worker's source takes per "
                   "sample (so that steps last long enough to be killed in)", **_F)


# ----------------------------------------------------------------------------- the fake worker


def fake_worker(workdir: str, epochs: int = 6, delay: float = 0.02) -> None:
  """Trains tests/fakes.py's model (checkpoint every 2 steps, a loss record every step)."""
  sys.path.insert(0, os.path.join(ROOT, "tests"))
  import fakes

  from sbevnet_jax import preemption, training

  class SlowSource(fakes.FakeSource):
    def __getitem__(self, i):
      time.sleep(delay)
      return super().__getitem__(i)

  c = fakes.fake_config()
  c.data.num_workers = 0
  c.optim.num_epochs = int(epochs)
  c.train.checkpoint_every = 2
  c.train.keep_checkpoints = 3
  try:
    training.train_and_evaluate(c, workdir, model=fakes.FakeSBEVNet(),
                                 sources=(SlowSource(16), fakes.FakeSource(4, seed=1)))
  finally:
    preemption.ignore_from_now()       # as train.py: a signal while it exits changes nothing


def fake_command(epochs: int = 6, delay: float = 0.02) -> Callable[[str], list[str]]:
  return lambda workdir: [sys.executable, os.path.abspath(__file__), f"--worker={workdir}",
                          f"--worker_epochs={epochs}", f"--worker_delay={delay}"]


def train_command(config: str, overrides: Sequence[str]) -> Callable[[str], list[str]]:
  return lambda workdir: [sys.executable, os.path.join(ROOT, "train.py"), f"--config={config}",
                          f"--workdir={workdir}", *overrides]


# ----------------------------------------------------------------------------- reading runs


def _records(run_dir: str) -> list[dict]:
  path = os.path.join(run_dir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  out = []
  with open(path) as f:
    for line in f:
      try:
        out.append(json.loads(line))
      except json.JSONDecodeError:
        pass
  return out


def step_losses(run_dir: str) -> dict[int, float]:
  return {int(r["step"]): r["train/loss"] for r in _records(run_dir) if "train/loss" in r}


def _item(run_dir: str, step: int, item: str):
  """One item of a step as host numpy arrays (any device topology)."""
  import jax
  import orbax.checkpoint as ocp
  path = os.path.join(checkpoints.checkpoint_dir(run_dir), str(step), item)
  with checkpoints.quiet_orbax():
    if item == "meta":
      with open(os.path.join(path, "metadata")) as f:
        return json.load(f)
    ckptr = ocp.PyTreeCheckpointer()
    meta = ckptr.metadata(path)
    tree = getattr(meta, "item_metadata", meta)
    tree = getattr(tree, "tree", tree)
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    return ckptr.restore(path, args=ocp.args.PyTreeRestore(restore_args=args))


def _flat(tree) -> dict:
  import jax
  return {jax.tree_util.keystr(k): np.asarray(v)
          for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _steps(run_dir: str) -> list[int]:
  root = checkpoints.checkpoint_dir(run_dir)
  if not os.path.isdir(root):
    return []
  return sorted(int(d) for d in os.listdir(root) if d.isdigit())


def _tmp_dirs(run_dir: str) -> list[str]:
  return glob.glob(os.path.join(checkpoints.checkpoint_dir(run_dir), "*orbax-checkpoint-tmp*"))


def compare_runs(ref_dir: str, run_dir: str) -> dict:
  """The checks of the module docstring; {'ok': bool, 'problems': [...], ...}."""
  problems = []
  ref_steps, steps = _steps(ref_dir), _steps(run_dir)
  final = ref_steps[-1] if ref_steps else None
  if not steps or steps[-1] != final:
    problems.append(f"final steps differ: reference {ref_steps}, killed run {steps}")
  else:
    for item in ("variables", "train"):
      a, b = _flat(_item(ref_dir, final, item)), _flat(_item(run_dir, final, item))
      if set(a) != set(b):
        problems.append(f"{item}: different arrays")
        continue
      diff = [k for k in a if a[k].dtype != b[k].dtype or not np.array_equal(a[k], b[k])]
      if diff:
        problems.append(f"{item}: {len(diff)} of {len(a)} arrays differ, e.g. {diff[:3]}")
  la, lb = step_losses(ref_dir), step_losses(run_dir)
  if la != lb:
    bad = sorted(s for s in set(la) | set(lb) if la.get(s) != lb.get(s))
    problems.append(f"per-step losses differ at steps {bad[:10]}")
  common = sorted(set(ref_steps) & set(steps))
  for s in common:
    ga = _item(ref_dir, s, "meta").get("data", {}).get("grain_state")
    gb = _item(run_dir, s, "meta").get("data", {}).get("grain_state")
    if ga != gb:
      problems.append(f"step {s}: the saved grain iterator states differ")
  if _tmp_dirs(run_dir):
    problems.append(f"temporary checkpoint folders left: {_tmp_dirs(run_dir)}")
  if os.path.isdir(os.path.join(run_dir, checkpoints.CORRUPT_SUBDIR)):
    problems.append("a checkpoint was moved to corrupt_checkpoints/")
  return {"ok": not problems, "problems": problems, "final_step": final,
          "steps_compared": len(la), "grain_states_compared": len(common)}


# ----------------------------------------------------------------------------- the harness


def _env(extra: dict | None = None) -> dict:
  env = {k: v for k, v in os.environ.items() if k != checkpoints.FAULT_ENV}
  env.setdefault("JAX_PLATFORMS", "cpu")
  env.update(extra or {})
  return env


def _launch(cmd: list[str], log_path: str, env: dict) -> subprocess.Popen:
  log = open(log_path, "ab")
  return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                          start_new_session=True)


STOP_LIMIT_S = 30.0      # a stop signal other than SIGKILL: the run must be gone by then


def _kill(p: subprocess.Popen, signum: int = signal.SIGKILL) -> float:
  """Sends `signum` (SIGKILL: to the process group) and waits; returns the seconds to exit. A
  process that outlives `STOP_LIMIT_S` after another signal is SIGKILLed."""
  t0 = time.time()
  try:
    if signum == signal.SIGKILL:
      os.killpg(p.pid, signal.SIGKILL)
    else:
      os.kill(p.pid, signum)
  except ProcessLookupError:
    pass
  try:
    p.wait(timeout=None if signum == signal.SIGKILL else 3 * STOP_LIMIT_S)
  except subprocess.TimeoutExpired:
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
  return time.time() - t0


def _step_time(run_dir: str) -> float:
  recs = [r for r in _records(run_dir) if "train/loss" in r]
  if len(recs) < 2:
    return 0.5
  return max((recs[-1]["time"] - recs[0]["time"]) / (len(recs) - 1), 1e-3)


def run_kill_test(command: Callable[[str], list[str]], out_dir: str, *, kills: int,
                  seed: int = 0, save_kill: bool = True, checkpoint_every: int = 2,
                  timeout: float = 1800, signum: int = signal.SIGKILL,
                  log: Callable[[str], None] = print) -> dict:
  """The procedure of the module docstring; returns the report (also OUT/kill_test.json)."""
  sig = signal.Signals(signum).name
  shutil.rmtree(out_dir, ignore_errors=True)
  os.makedirs(out_dir)
  ref_dir, run_dir = os.path.join(out_dir, "reference"), os.path.join(out_dir, "killed")
  rng = random.Random(seed)
  t0 = time.time()
  ref = _launch(command(ref_dir), os.path.join(out_dir, "reference.log"), _env())
  events, n = [], 0
  if save_kill and kills > 0:                 # in parallel with the reference
    step = 2 * checkpoint_every
    p = _launch(command(run_dir), os.path.join(out_dir, "killed.log"),
                _env({checkpoints.FAULT_ENV: f"kill_during_save:{step}"}))
    rc = p.wait(timeout=timeout)
    events.append({"kill": 1, "how": f"inside the save of step {step}", "rc": rc,
                   "latest_after": (_steps(run_dir) or [None])[-1],
                   "half_written_step_left": bool(_tmp_dirs(run_dir))})
    if rc != -signal.SIGKILL:
      raise RuntimeError(f"the save-kill launch ended with {rc}, not SIGKILL; see "
                         f"{out_dir}/killed.log")
    n = 1
  if ref.wait(timeout=timeout) != 0:
    raise RuntimeError(f"the reference run failed; see {out_dir}/reference.log")
  ref_s = time.time() - t0
  total = max(step_losses(ref_dir), default=0)
  dt = _step_time(ref_dir)
  while n < kills:
    latest = (_steps(run_dir) or [0])[-1]
    t_launch = time.time()
    p = _launch(command(run_dir), os.path.join(out_dir, "killed.log"), _env())
    while p.poll() is None:         # training resumed: this launch logged a step past `latest`
      if any(r.get("time", 0) > t_launch and r["step"] > latest for r in _records(run_dir)
             if "train/loss" in r) or time.time() - t_launch > timeout:
        break
      time.sleep(0.02)
    if p.poll() is not None:
      raise RuntimeError(f"launch {n + 1} ended ({p.returncode}) before it was killed; see "
                         f"{out_dir}/killed.log")
    remaining = max(total - latest, 1)
    delay = rng.uniform(0.0, 2.0 * remaining * dt / (kills - n + 1))
    time.sleep(delay)
    alive = p.poll() is None
    t_kill = time.time() - t_launch
    exit_s = _kill(p, signum)
    n += 1
    after = step_losses(run_dir)
    events.append({"kill": n, "how": f"{sig} {t_kill:.2f} s after launch, "
                   f"{delay:.2f} s into training" + ("" if alive else " (it had finished)"),
                   "rc": p.returncode, "latest_before": latest,
                   "latest_after": (_steps(run_dir) or [None])[-1],
                   "steps_logged": max(after, default=0), "exit_s": round(exit_s, 2),
                   "alive": alive, "half_written_step_left": bool(_tmp_dirs(run_dir))})
    if not alive:
      break
  p = _launch(command(run_dir), os.path.join(out_dir, "killed.log"), _env())
  rc = p.wait(timeout=timeout)
  if rc != 0:
    raise RuntimeError(f"the last launch failed ({rc}); see {out_dir}/killed.log")
  report = {"kills": n, "events": events, "reference_s": round(ref_s, 1),
            "total_s": round(time.time() - t0, 1), "step_s": round(dt, 4), "seed": seed}
  report.update(compare_runs(ref_dir, run_dir))
  if signum != signal.SIGKILL:
    report["problems"] += _stop_problems(events, signum, report["final_step"])
    report["ok"] = not report["problems"]
  with open(os.path.join(out_dir, "kill_test.json"), "w") as f:
    json.dump(report, f, indent=1)
  for e in events:
    log(f"kill {e['kill']:2d}: {e['how']}; latest committed step {e.get('latest_before', '-')} "
        f"-> {e['latest_after']}" + (f"; exit {e['rc']} after {e['exit_s']:.2f} s"
                                     if "exit_s" in e and signum != signal.SIGKILL else "")
        + ("; a half-written step was left" if e["half_written_step_left"] else ""))
  log(f"{n} kills; final step {report['final_step']}; {report['steps_compared']} per-step "
      f"losses and {report['grain_states_compared']} grain states compared; "
      + ("bitwise equal to the uninterrupted run" if report["ok"] else
         "PROBLEMS: " + "; ".join(report["problems"]))
      + f" ({report['total_s']:.0f} s in all)")
  return report


def _stop_problems(events: Sequence[dict], signum: int, final_step: int | None) -> list[str]:
  """A launch stopped by a signal other than SIGKILL must exit with 128 + its number within
  `STOP_LIMIT_S`, having saved the last step it logged (status 0 if the signal came after the
  last step: the run had finished)."""
  out = []
  for e in events:
    if "exit_s" not in e or not e["alive"]:
      continue
    finished = e["rc"] == 0 and e["latest_after"] == final_step
    if e["rc"] != 128 + signum and not finished:
      out.append(f"stop {e['kill']}: exit status {e['rc']}, not {128 + signum}")
    if e["exit_s"] > STOP_LIMIT_S:
      out.append(f"stop {e['kill']}: exited {e['exit_s']:.1f} s after the signal")
    if e["latest_after"] != e["steps_logged"]:
      out.append(f"stop {e['kill']}: logged step {e['steps_logged']} but saved "
                 f"{e['latest_after']}")
    if e["half_written_step_left"]:
      out.append(f"stop {e['kill']}: a half-written step was left")
  return out


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if FLAGS.worker:
    fake_worker(FLAGS.worker, FLAGS.worker_epochs, FLAGS.worker_delay)
    return 0
  if FLAGS.fake:
    command, every = fake_command(), 2
  else:
    command = train_command(FLAGS.config, FLAGS.overrides)
    every = next((int(o.split("=")[1]) for o in FLAGS.overrides
                  if o.startswith("--config.train.checkpoint_every=")), None)
    if every is None:
      from sbevnet_jax import config_lib
      every = int(config_lib.load_config(FLAGS.config).train.checkpoint_every)
  report = run_kill_test(command, FLAGS.out, kills=FLAGS.kills, seed=FLAGS.seed,
                         save_kill=FLAGS.save_kill, checkpoint_every=every,
                         timeout=FLAGS.timeout, signum=signal.Signals["SIG" + FLAGS.signal])
  return 0 if report["ok"] else 1


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
