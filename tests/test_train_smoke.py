"""End to end with the real model: configs/synthetic.py:smoke (the default's depth signal, no
label) renders a tiny dataset, computes the matcher's proxy disparity, trains without reading
the ground truth, checkpoints, and `evaluate.py`'s loader rebuilds the model from the run
directory alone."""
import os

import cv2
import fakes
import jax
import numpy as np
import pytest

from configs import synthetic
from sbevnet_jax import checkpoints, eval_runs, training
from sbevnet_jax.data import proxy_disparity


@pytest.mark.slow
@fakes.same_program(fakes.SYNTHETIC_SMOKE)         # with bench/speed.py's test: one train step
def test_synthetic_smoke_trains_on_the_proxy_reading_no_label_and_evaluate_can_load_it(
    tmp_path, monkeypatch):
  c = synthetic.get_config("smoke")
  assert c.loss.disparity_key == "proxy_disparity" and c.loss.photometric_weight > 0
  c.data.dataset_json = str(tmp_path / "data" / "dataset.json")
  c.data.synthetic.num_train, c.data.synthetic.num_test = 6, 2
  c.data.synthetic.workers = 0
  c.workdir_root = str(tmp_path / "runs")
  opened = []
  real = cv2.imread
  monkeypatch.setattr(cv2, "imread", lambda p, *a: opened.append(str(p)) or real(p, *a))
  out = training.train_and_evaluate(c)
  run_dir = checkpoints.default_run_dir(c)
  assert out["run_dir"] == run_dir and out["step"] == 2
  assert np.isfinite(out["miou"]) and proxy_disparity.has_proxy(c.data.dataset_json)
  assert any(f"{os.sep}{proxy_disparity.FOLDER}{os.sep}" in p for p in opened)
  assert not [p for p in opened if f"{os.sep}disparity{os.sep}" in p]
  names, configs, models_, variables = eval_runs.load_members([run_dir])
  assert configs[0].to_dict() == c.to_dict()
  for a, b in zip(jax.tree.leaves(variables[0]["params"]), jax.tree.leaves(out["state"].params),
                  strict=True):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
