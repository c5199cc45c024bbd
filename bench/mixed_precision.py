"""Mixed-precision forward error on the parity fixture: `model.dtype` against float32.

  python bench/mixed_precision.py [FIXTURE_DIR] [--dtype bfloat16] [--json OUT.json]

Runs the model twice on the fixture's inputs and weights (the reference weights rebuilt and
converted exactly as `python -m sbevnet_jax.parity` does): once in float32, once with
`model.dtype` = DTYPE (convolutions and activations in DTYPE, parameters float32, the
log-softmax in float32). Reports, for each stage the model returns, the max |DTYPE - float32|
and that difference relative to the stage's max |float32|, and for the output log-probabilities
also the error against the fixture and how often the argmax class agrees. Matmul precision is
'highest' for both runs, so the float32 run is the parity run.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sbevnet_jax import parity  # noqa: E402  (applies the CPU XLA flags before jax)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

STAGES = ("feat_left", "cost_refined", "bev_stereo", "bev_ipm_feats", "unet_out",
          "seg_head_pre_classify", "logits")


def _forward(config, variables, batch):
  from sbevnet_jax import models
  model = models.build_model(config)
  fn = jax.jit(lambda v, b: model.apply(v, b, train=False))
  out = jax.block_until_ready(fn(variables, batch))        # compile + run once
  t0 = time.perf_counter()
  log_probs, aux = jax.block_until_ready(fn(variables, batch))
  dt = time.perf_counter() - t0
  host = {k: np.asarray(aux[k], np.float32) for k in STAGES if k in aux}
  host["top_seg"] = np.asarray(log_probs, np.float32)
  del out
  return host, dt


def forward_error(fixture_dir: str, dtype: str = "bfloat16") -> dict:
  """{stage: {max_abs, rel}} of the DTYPE forward against the float32 one, + output metrics."""
  from sbevnet_jax import models
  from sbevnet_jax.models import torch_port
  meta, arrays = parity.load_fixture(fixture_dir)
  config = parity.config_from_fixture(meta)
  model = models.build_model(config)
  template = jax.eval_shape(lambda: models.init_variables(model, 0, config))
  variables = torch_port.torch_to_flax(parity.rebuild_weights(meta["weights"]), template)
  batch = {k: jnp.asarray(v) for k, v in parity.inputs_from_fixture(meta, arrays).items()}
  low = copy.deepcopy(config)
  low.model.dtype = dtype
  with jax.default_matmul_precision("highest"):
    ref, t_ref = _forward(config, variables, batch)
    got, t_low = _forward(low, variables, batch)
  stages = {}
  for k in ref:
    d = np.abs(got[k].astype(np.float64) - ref[k])
    stages[k] = {"max_abs": float(d.max()), "mean_abs": float(d.mean()),
                 "rel": float(d.max() / max(float(np.abs(ref[k]).max()), 1e-12))}
  fixture_top = np.transpose(arrays["top_seg"], (0, 2, 3, 1))
  agree = float(np.mean(got["top_seg"].argmax(-1) == ref["top_seg"].argmax(-1)))
  return {"dtype": dtype, "stages": stages,
          "top_seg_max_abs_vs_float32": stages["top_seg"]["max_abs"],
          "top_seg_max_abs_vs_fixture": float(np.abs(got["top_seg"] - fixture_top).max()),
          "float32_top_seg_max_abs_vs_fixture": float(np.abs(ref["top_seg"] - fixture_top).max()),
          "argmax_agreement": agree, "forward_s_float32": round(t_ref, 3),
          "forward_s_low": round(t_low, 3), "platform": jax.devices()[0].platform}


def main(argv=None) -> int:
  here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("fixture_dir", nargs="?",
                 default=os.path.join(here, "..", "shared", "parity", "carla"))
  p.add_argument("--dtype", default="bfloat16")
  p.add_argument("--json", default=None)
  a = p.parse_args(argv)
  rec = forward_error(a.fixture_dir, a.dtype) | {"load_avg": list(os.getloadavg())}
  print(f"{'stage':24s} {'max_abs':>10s} {'mean_abs':>10s} {'rel':>9s}")
  for k, v in rec["stages"].items():
    print(f"{k:24s} {v['max_abs']:10.3e} {v['mean_abs']:10.3e} {v['rel']:9.2e}")
  print(f"top_seg vs fixture: {a.dtype} {rec['top_seg_max_abs_vs_fixture']:.3e}, float32 "
        f"{rec['float32_top_seg_max_abs_vs_fixture']:.3e}; argmax agreement "
        f"{rec['argmax_agreement']:.4f}; forward float32 {rec['forward_s_float32']} s, "
        f"{a.dtype} {rec['forward_s_low']} s ({rec['platform']})")
  if a.json:
    with open(a.json, "w") as f:
      json.dump(rec, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
