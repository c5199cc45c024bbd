"""Measures the mixed-precision forward error on the parity fixture: model.dtype vs float32.

usage:
  python bench/mixed_precision.py [FIXTURE_DIR] [--dtype bfloat16] [--json OUT.json]

Runs the model twice on the fixture's inputs and weights (the reference weights rebuilt and
converted exactly as `python -m sbevnet_jax.parity` does): once in float32, once with
`model.dtype` = DTYPE (convolutions and activations in DTYPE, parameters float32, the
log-softmax in float32). Reports, for each stage the model returns, the max |DTYPE - float32|
and that difference relative to the stage's max |float32|, and for the output log-probabilities
also the error against the fixture and how often the argmax class agrees. Matmul precision is
'highest' for both runs, so the float32 run is the parity run. FIXTURE_DIR defaults to
../shared/parity/carla beside the checkout.
"""
from __future__ import annotations

import copy
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)       # bench/ is not a package: run as a script from anywhere

import sbevnet_jax  # noqa: E402,F401  (applies the CPU XLA flags before jax is imported)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from absl import flags  # noqa: E402

from sbevnet_jax import cli, models, parity  # noqa: E402
from sbevnet_jax.models import torch_port  # noqa: E402

STAGES = ("feat_left", "cost_refined", "bev_stereo", "bev_ipm_feats", "unet_out",
          "seg_head_pre_classify", "logits")
DEFAULT_FIXTURE = os.path.join(ROOT, "..", "shared", "parity", "carla")

FLAGS = flags.FlagValues()
flags.DEFINE_string("dtype", "bfloat16", "model.dtype compared with float32", flag_values=FLAGS)
flags.DEFINE_string("json", None, "write the record here (default: not written)",
                    flag_values=FLAGS)


def _forward(config, variables, batch):
  """Stage outputs (float32 numpy) of one inference forward, and its time after compiling."""
  model = models.build_model(config)
  fn = jax.jit(lambda v, b: model.apply(v, b, train=False))
  jax.block_until_ready(fn(variables, batch))              # compile + run once
  t0 = time.perf_counter()
  log_probs, aux = jax.block_until_ready(fn(variables, batch))
  dt = time.perf_counter() - t0
  host = {k: np.asarray(aux[k], np.float32) for k in STAGES if k in aux}
  host["top_seg"] = np.asarray(log_probs, np.float32)
  return host, dt


def compare_dtypes(config, variables, batch, dtype: str = "bfloat16",
                   reference_top: np.ndarray | None = None) -> dict:
  """{stages: {name: {max_abs, mean_abs, rel}}, argmax agreement, times} of the DTYPE forward
  against the float32 one (matmul precision 'highest'); with `reference_top` (log-probabilities
  [B, N, N, C]) also both forwards' max error against it."""
  low = copy.deepcopy(config)
  with low.unlocked():
    low.model.dtype = dtype
  with jax.default_matmul_precision("highest"):
    ref, t_ref = _forward(config, variables, batch)
    got, t_low = _forward(low, variables, batch)
  stages = {}
  for k in ref:
    d = np.abs(got[k].astype(np.float64) - ref[k])
    stages[k] = {"max_abs": float(d.max()), "mean_abs": float(d.mean()),
                 "rel": float(d.max() / max(float(np.abs(ref[k]).max()), 1e-12))}
  rec = {"dtype": dtype, "stages": stages,
         "top_seg_max_abs_vs_float32": stages["top_seg"]["max_abs"],
         "argmax_agreement": float(np.mean(got["top_seg"].argmax(-1) == ref["top_seg"].argmax(-1))),
         "forward_s_float32": round(t_ref, 3), "forward_s_low": round(t_low, 3),
         "platform": jax.devices()[0].platform}
  if reference_top is not None:
    rec["top_seg_max_abs_vs_fixture"] = float(np.abs(got["top_seg"] - reference_top).max())
    rec["float32_top_seg_max_abs_vs_fixture"] = float(np.abs(ref["top_seg"] - reference_top).max())
  return rec


def forward_error(fixture_dir: str, dtype: str = "bfloat16") -> dict:
  """`compare_dtypes` on the parity fixture's network, weights and inputs."""
  meta, arrays = parity.load_fixture(fixture_dir)
  config = parity.config_from_fixture(meta)
  model = models.build_model(config)
  template = jax.eval_shape(lambda: models.init_variables(model, 0, config))
  variables = torch_port.torch_to_flax(parity.rebuild_weights(meta["weights"]), template)
  batch = {k: jnp.asarray(v) for k, v in parity.inputs_from_fixture(meta, arrays).items()}
  return compare_dtypes(config, variables, batch, dtype,
                        np.transpose(arrays["top_seg"], (0, 2, 3, 1)))


def main(argv) -> int:
  if len(argv) > 2:
    print(f"expected at most one FIXTURE_DIR, got {argv[1:]} (see --help)", file=sys.stderr)
    return 2
  fixture_dir = argv[1] if len(argv) == 2 else DEFAULT_FIXTURE
  rec = forward_error(fixture_dir, FLAGS.dtype) | {"load_avg": list(os.getloadavg())}
  print(f"{'stage':24s} {'max_abs':>10s} {'mean_abs':>10s} {'rel':>9s}")
  for k, v in rec["stages"].items():
    print(f"{k:24s} {v['max_abs']:10.3e} {v['mean_abs']:10.3e} {v['rel']:9.2e}")
  print(f"top_seg vs fixture: {FLAGS.dtype} {rec['top_seg_max_abs_vs_fixture']:.3e}, float32 "
        f"{rec['float32_top_seg_max_abs_vs_fixture']:.3e}; argmax agreement "
        f"{rec['argmax_agreement']:.4f}; forward float32 {rec['forward_s_float32']} s, "
        f"{FLAGS.dtype} {rec['forward_s_low']} s ({rec['platform']})")
  if FLAGS.json:
    with open(FLAGS.json, "w") as f:
      json.dump(rec, f, indent=1)
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
