"""Checks of a shipped model against its examples (`tools/ship_checkpoint.py`): the reference
labels, the agreement of a checkpoint's predictions with them, and predict.py's layout files.
tests/test_shipped_model.py runs them on checkpoints/synthetic, tests/test_ship_checkpoint.py
on a tiny model the tool ships into a temporary folder (passing, and failing on perturbed
weights) before a checkpoint ships."""
import json
import os
import subprocess
import sys

import jax
import numpy as np
from helpers import ROOT
from PIL import Image

from sbevnet_jax import checkpoints, viz
from sbevnet_jax.predict import predictor, runner

MIN_AGREEMENT = 0.99           # share of BEV cells whose arg-max equals the reference


def load_reference(examples: str) -> dict:
  """reference.npz of `examples` as {name: (label uint8 [N, N], camera or None)}, in order."""
  path = os.path.join(examples, "reference.npz")
  assert os.path.exists(path), (
      f"{path} is missing but the checkpoint is there: ship both with tools/ship_checkpoint.py "
      "(docs/shipped_model.md)")
  with np.load(path) as ref:
    labels, names, cams = ref["label"], [str(n) for n in ref["names"]], ref["camera"]
    info = json.loads(str(ref["info"]))
  assert labels.ndim == 3 and labels.shape[0] == len(names) == len(cams) > 0, (
      f"{path}: label {labels.shape}, {len(names)} names, {len(cams)} cameras")
  return {"info": info, "examples": {
      n: (labels[i], None if np.isnan(cams[i]).all() else cams[i]) for i, n in enumerate(names)}}


def example_pair(examples: str, name: str) -> tuple[str, str]:
  pair = (os.path.join(examples, "left", name), os.path.join(examples, "right", name))
  for p in pair:
    assert os.path.exists(p), f"{p}: listed in {examples}/reference.npz but missing"
  return pair


def agreement(checkpoint: str, examples: str, variables=None) -> dict[str, float]:
  """{example name: share of BEV cells where the checkpoint's arg-max (through
  `predictor.Predictor`, as predict.py) equals reference.npz}. `variables` replaces the
  checkpoint's weights (a perturbed copy)."""
  ref = load_reference(examples)["examples"]
  config, restored = checkpoints.restore_for_inference(checkpoint)
  pred = predictor.Predictor(config, restored if variables is None else variables)
  out = {}
  for name, (want, cam) in ref.items():
    left, right = (runner.load_rgb(p) for p in example_pair(examples, name))
    got = pred(left, right, cam).label
    assert got.shape == want.shape, (
        f"{checkpoint}: predicts a {got.shape} BEV grid for {name}, reference.npz has {want.shape}")
    out[name] = float(np.mean(got == want))
  return out


def run_predict_py(checkpoint: str, examples: str, out_dir: str, timeout: float = 600):
  """`python predict.py` on the first example pair in a fresh interpreter (cwd: the repository
  root); returns (the finished process, the pair's name, its reference label)."""
  ref = load_reference(examples)["examples"]
  name, (want, cam) = next(iter(ref.items()))
  left, right = example_pair(examples, name)
  cmd = [sys.executable, "predict.py", "--checkpoint", checkpoint, "--left", left, "--right",
         right, "--out", out_dir]
  if cam is not None:
    cmd += ["--camera", ",".join(repr(float(v)) for v in cam)]
  proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
  return proc, name, want


def assert_layout_written(out_dir: str, name: str, want: np.ndarray) -> None:
  """predict.py wrote NAME_layout.png (a picture) and NAME_ids.png agreeing with the reference
  `want` on at least MIN_AGREEMENT of the cells."""
  stem = os.path.splitext(name)[0]
  layout = os.path.join(out_dir, f"{stem}_layout.png")
  assert os.path.exists(layout), f"predict.py wrote no {layout}"
  pic = np.asarray(Image.open(layout))
  assert pic.ndim == 3 and pic.shape[0] == runner.LAYOUT_HEIGHT and pic.std() > 0
  ids = viz.read_label_png(os.path.join(out_dir, f"{stem}_ids.png"))                 # [Y, X]
  assert ids.shape == want.shape
  assert np.mean(ids == want) >= MIN_AGREEMENT


def reset_batch_stats(variables):
  """The variables with every BatchNorm statistic at its initial value (mean 0, var 1): what a
  loader that silently dropped them would run."""
  def reset(path, x):
    return jax.numpy.ones_like(x) if jax.tree_util.keystr(path).endswith("['var']") \
        else jax.numpy.zeros_like(x)
  return dict(variables, batch_stats=jax.tree_util.tree_map_with_path(
      reset, variables["batch_stats"]))
