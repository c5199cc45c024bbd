"""Subprocess body for tests/test_study_kills.py: a study of three rows x two seeds of the fake
model (tests/fakes.py) run by the real study runner, so that it can be killed at any moment.

  python tests/study_worker.py OUT_DIR RUNS_ROOT

Only the model and the evaluation are stand-ins: training is `training.train_and_evaluate` of
the fake model (real checkpoints, resume and part files), and a run's evaluation is a score
computed from its final parameters, written the way the evaluator writes (curves first,
`metrics.json` last, each atomically). Everything else (done markers, records, summaries,
outputs) is `studies.runner`; ensembles are left out (they evaluate SBEVNet members).
"""
import os
import sys
import types

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import fakes
import jax
import numpy as np

from sbevnet_jax import checkpoints, fileio, training
from sbevnet_jax.studies import runner
from sbevnet_jax.studies.rows import Row

STUDY = {"fake": (Row("slow", {"optim.lr": 1e-2}), Row("fast", {"optim.lr": 3e-2}),
                  Row("long", {"optim.num_epochs": 3}))}
CLASSES = ("road", "sidewalk", "car", "building", "vegetation")


def _score(run_dir: str) -> float:
  _, variables = checkpoints.restore_for_inference(run_dir)
  total = sum(float(np.abs(np.asarray(x, np.float64)).sum())
              for x in jax.tree.leaves(variables["params"]))
  return total % 1.0


def evaluate_run_dirs(run_dirs, out_dir, parallax_control=False, progress=False):
  """A deterministic report of the runs' final parameters, written as eval_runs writes."""
  names = [os.path.basename(d) for d in run_dirs]
  scores = [_score(d) for d in run_dirs]
  if len(run_dirs) > 1:
    names, scores = names + ["ensemble"], scores + [float(np.mean(scores))]
  models = {n: {"miou": s, "iou": dict.fromkeys(CLASSES, s)} for n, s in zip(names, scores)}
  curves = {n: {"d": [10.0], "within": {"miou": [s]}, "beyond": {"miou": [s / 2]}}
            for n, s in zip(names, scores)}
  rep = {"members": names[:len(run_dirs)], "models": models}
  os.makedirs(out_dir, exist_ok=True)
  fileio.atomic_write_json(os.path.join(out_dir, "distance_curves.json"), curves)
  fileio.atomic_write_json(os.path.join(out_dir, "metrics.json"), rep)
  return dict(rep, distance_curves=curves)


def main(out_dir: str, runs_root: str) -> None:
  runner.training = types.SimpleNamespace(             # the runner's view of training only
      train_and_evaluate=lambda config, run_dir: fakes.train_fake(config, run_dir),
      TrainingCollapsed=training.TrainingCollapsed, NonFiniteError=training.NonFiniteError)
  runner.evaluate_run = lambda run_dir, config: evaluate_run_dirs(
      [run_dir], os.path.join(run_dir, "eval"))
  runner._ensemble = lambda plan, row, log: row.setdefault("ensemble", None)   # no SBEVNet here
  runner.check_datasets = lambda configs: None          # the fake sources need no dataset
  # the plan as make_plan builds it, without its check of an SBEVNet config
  plan = runner.Plan("fake", list(STUDY["fake"]), [0, 1], fakes.fake_train_config(), runs_root,
                     out_dir)
  runner.execute(plan, log=lambda m: print(m, flush=True))


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2])
