"""The parity command on the shared fixture of the authors' forward pass (full CARLA size)."""
import os
import subprocess
import sys

import numpy as np
import pytest
from helpers import ROOT

FIXTURE = os.path.join(ROOT, "..", "shared", "parity", "carla")
pytestmark = pytest.mark.skipif(not os.path.exists(os.path.join(FIXTURE, "fixture.npz")),
                                reason="../shared/parity/carla not beside the checkout")

# README bounds for a float32 port (atol); stage -> bound
BOUNDS = {"feat_left": 1e-4, "feat_right": 1e-4, "cost_volume": 1e-4, "cost_refined": 1e-4,
          "bev_stereo_prewarp_lowres": 5e-4, "bev_stereo_prewarp_up": 5e-4,
          "bev_stereo_prewarp": 5e-4, "bev_stereo": 5e-4, "bev_ipm_feats": 5e-4,
          "bev_concat": 5e-4, "unet_out": 1e-3, "seg_head_pre_classify": 1e-3, "logits": 1e-3,
          "top_seg": 1e-3}


@pytest.mark.slow
def test_parity_command_passes_and_saves_top_seg(tmp_path):
  out = tmp_path / "ours.npz"
  r = subprocess.run([sys.executable, "-m", "sbevnet_jax.parity", "--fixture", FIXTURE,
                      "--save", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stdout + r.stderr
  assert "PASS" in r.stdout
  lines = {l.split()[0]: l.split() for l in r.stdout.splitlines()
           if l.split() and l.split()[0] in BOUNDS}
  assert set(lines) == set(BOUNDS), r.stdout               # every stored stage was compared
  for stage, cols in lines.items():
    assert float(cols[3]) <= BOUNDS[stage], (stage, cols)
  ours = np.load(out)["top_seg"]
  ref = np.load(os.path.join(FIXTURE, "fixture.npz"))["top_seg"]
  assert ours.shape == ref.shape and np.abs(ours - ref).max() < 1e-3


@pytest.mark.slow
def test_parity_fails_on_a_wrong_model(tmp_path, monkeypatch):
  """The check can fail: an eps of 1e-3 in every BatchNorm moves top_seg far past 1e-3."""
  from sbevnet_jax import parity
  from sbevnet_jax.models import layers
  monkeypatch.setattr(layers, "BN_EPS", 1e-3)
  results, _, ok = parity.run(FIXTURE, verbose=False)
  assert not ok and results["top_seg"][0] > 0.1
