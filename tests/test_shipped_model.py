"""The model that ships with the repository (checkpoints/synthetic) still predicts what it
predicted when it was shipped (examples/reference.npz), and predict.py runs on its examples.

Both were written by `tools/ship_checkpoint.py` (docs/shipped_model.md). A change that silently
breaks old checkpoints (a renamed parameter, a changed default in a config field, a moved
sampling offset) changes the arg-max on the examples and fails here. Skipped, with the reason,
only while the repository ships no checkpoint.

Other locations (a smoke run shipped into a temporary folder while developing):
  SBEVNET_SHIPPED_CHECKPOINT=DIR SBEVNET_SHIPPED_EXAMPLES=DIR \
      python -m pytest tests/test_shipped_model.py
The checks are tests/shipped.py's, which tests/test_ship_checkpoint.py also runs on a tiny
model the tool ships into a temporary folder.
"""
import os

import fakes
import numpy as np
import pytest
from helpers import ROOT
from shipped import (
  MIN_AGREEMENT,
  agreement,
  assert_layout_written,
  load_reference,
  reset_batch_stats,
  run_predict_py,
)

from sbevnet_jax import checkpoints

CHECKPOINT = os.environ.get("SBEVNET_SHIPPED_CHECKPOINT",
                            os.path.join(ROOT, "checkpoints", "synthetic"))
EXAMPLES = os.environ.get("SBEVNET_SHIPPED_EXAMPLES", os.path.join(ROOT, "examples"))
# ----------------------------------------------------------------------------- the tests

needs_shipped = pytest.mark.skipif(
    not os.path.isdir(CHECKPOINT),
    reason=f"no shipped checkpoint at {CHECKPOINT} yet (ship one with tools/ship_checkpoint.py, "
           "docs/shipped_model.md)")


@pytest.mark.slow
@fakes.same_program("shipped_model")   # with the docs' examples: one compiled predictor
@needs_shipped
def test_the_shipped_model_still_predicts_its_reference():
  ref = load_reference(EXAMPLES)
  for name, (want, _) in ref["examples"].items():
    assert len(np.unique(want)) > 1, f"reference.npz: {name} is one class: a degenerate model"
  agree = agreement(CHECKPOINT, EXAMPLES)
  bad = {n: a for n, a in agree.items() if a < MIN_AGREEMENT}
  assert not bad, (f"{CHECKPOINT} no longer predicts examples/reference.npz: arg-max agreement "
                   f"{bad} (need {MIN_AGREEMENT:.0%} of the cells); the code changed what an old "
                   "checkpoint computes")


@needs_shipped
def test_the_reference_notices_a_model_run_without_its_batchnorm_statistics():
  _, variables = checkpoints.restore_for_inference(CHECKPOINT)
  agree = agreement(CHECKPOINT, EXAMPLES, reset_batch_stats(variables))
  assert min(agree.values()) < MIN_AGREEMENT, agree


@pytest.mark.slow
@fakes.same_program("shipped_model")   # with the docs' examples: one compiled predictor
@needs_shipped
def test_predict_py_writes_the_layout_of_a_shipped_example(tmp_path):
  out = str(tmp_path / "predict")
  proc, name, want = run_predict_py(CHECKPOINT, EXAMPLES, out)
  assert proc.returncode == 0, f"predict.py exited {proc.returncode}:\n{proc.stderr[-3000:]}"
  assert "1 frame in" in proc.stdout, proc.stdout[-2000:]
  assert_layout_written(out, name, want)
