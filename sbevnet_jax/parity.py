"""Checks numerical parity with the authors' PyTorch SBEVNet on a recorded fixture.

usage:
  python -m sbevnet_jax.parity --fixture DIR [--save OUT.npz] [--tol 1e-3]

The fixture folder holds `fixture.json` (network args, weight recipe with per-entry sha256,
storage modes) and `fixture.npz` (inputs, intermediates, outputs in PyTorch layout), as the
README that comes with the fixture describes (the fixture is not part of this repository;
`STAGES` below lists what is compared). The weights are rebuilt from the recipe, converted with
`models.torch_port`, and our model runs in inference mode on the stored inputs. Every stored
stage is compared (whole tensors, a single batch element `NAME__b0`, or a checksum sample
`NAME__sample_idx/val`); the exit status is 1 when the final log-probabilities differ by more
than `--tol` (absolute), 2 on a malformed fixture.
"""
from __future__ import annotations

import hashlib
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from sbevnet_jax import cli, config_lib, errors, models
from sbevnet_jax.models import torch_port

FLAGS = flags.FlagValues()
flags.DEFINE_string("fixture", None, "fixture folder (fixture.json, fixture.npz); required",
                    flag_values=FLAGS)
flags.DEFINE_string("save", None, "write our log-probabilities as top_seg (B, C, Y, X) to this "
                    ".npz (default: not written)", flag_values=FLAGS)
flags.DEFINE_float("tol", 1e-3, "absolute tolerance on top_seg (the pass bound)",
                   flag_values=FLAGS)

# (our aux key, fixture key, transpose from channels-last to PyTorch layout)
_NCHW = (0, 3, 1, 2)
STAGES = (
    ("feat_left", "feat_left", _NCHW),
    ("feat_right", "feat_right", _NCHW),
    ("cost_volume", "cost_volume", (0, 4, 1, 2, 3)),
    ("cost_refined", "cost_refined", (0, 4, 1, 2, 3)),
    ("bev_stereo_prewarp_lowres", "bev_stereo_prewarp_lowres", _NCHW),
    ("bev_stereo_prewarp_up", "bev_stereo_prewarp_up", _NCHW),
    ("bev_stereo_prewarp", "bev_stereo_prewarp", _NCHW),
    ("bev_stereo", "bev_stereo", _NCHW),
    ("bev_ipm_feats", "bev_ipm_feats", _NCHW),
    ("bev_concat", "bev_concat", _NCHW),
    ("unet_out", "unet_out", _NCHW),
    ("seg_head_pre_classify", "seg_head_pre_classify", _NCHW),
    ("logits", "logits", _NCHW),
    ("top_seg", "top_seg", _NCHW),
)


class FixtureError(errors.UserInputError):
  """A parity fixture that is missing or malformed."""


def load_fixture(fixture_dir: str):
  jpath = os.path.join(fixture_dir, "fixture.json")
  if not os.path.exists(jpath):
    raise FixtureError(f"{jpath}: not found (a fixture directory holds fixture.json + fixture.npz)")
  with open(jpath) as f:
    meta = json.load(f)
  npz_path = os.path.join(fixture_dir, meta.get("npz_file", "fixture.npz"))
  if not os.path.exists(npz_path):
    raise FixtureError(f"{npz_path}: not found (named by {jpath} field 'npz_file')")
  return meta, dict(np.load(npz_path))


def rebuild_weights(recipe: dict, verify: bool = True) -> dict:
  """The reference state_dict from the fixture's recipe (numpy), checking each sha256."""
  state = {}
  for e in recipe["entries"]:
    rng = np.random.default_rng(recipe["seed_base"] + e["i"])
    shape, p = tuple(e["shape"]), e["params"]
    if e["kind"] == "normal":
      a = (rng.standard_normal(size=shape) * p["std"] + p["mean"]).astype(np.float32)
    elif e["kind"] == "uniform":
      a = rng.uniform(p["low"], p["high"], size=shape).astype(np.float32)
    elif e["kind"] == "zero_int":
      a = np.zeros(shape, np.int64)
    else:
      raise FixtureError(f"weights.entries[{e['i']}] ({e['name']}): unknown kind {e['kind']!r}")
    if verify and "sha256" in e and hashlib.sha256(a.tobytes()).hexdigest() != e["sha256"]:
      raise FixtureError(f"weights.entries[{e['i']}] ({e['name']}): sha256 mismatch; numpy's "
                         "Generator stream differs from the one the fixture was made with")
    state[e["name"]] = a
  return state


def config_from_fixture(meta: dict):
  """Our config for the fixture's `network_args` (reference widths)."""
  a = meta["network_args"]
  c = config_lib.base_config()
  c.name = f"parity_{meta.get('config_name', 'fixture')}"
  g = c.geometry
  for key in ("image_w", "image_h", "max_disp", "n_hmap", "xmin", "xmax", "ymin", "ymax",
              "camera_ext_x", "camera_ext_y"):
    setattr(g, key, type(getattr(g, key))(a[key]))
  cams = meta.get("cameras_f_cx_cy_tx") or [[a["f"], a["cx"], a["cy"], a["tx"]]]
  for key, v in zip(("f", "cx", "cy", "tx"), cams[0]):
    setattr(g, key, float(a[key]) if a.get(key) is not None else float(v))
  g.fixed_cam = bool(a.get("fixed_cam_confs", True))
  if "camera_height_m" in meta:
    g.camera_height = float(meta["camera_height_m"])
  rgb, feats = bool(a.get("do_ipm_rgb", True)), bool(a.get("do_ipm_feats", True))
  c.model.variant = {(True, True): "full", (True, False): "stereo+rgb_ipm",
                     (False, True): "stereo+feat_ipm", (False, False): "stereo"}[(rgb, feats)]
  c.model.n_classes = int(a.get("n_classes_seg", 25))
  c.model.reduce_mode = str(a.get("reduce_mode", "concat"))
  return c


def inputs_from_fixture(meta: dict, arrays: dict) -> dict:
  """The model batch (channels-last) from the fixture's `in_*` tensors."""
  nhwc = lambda t: np.ascontiguousarray(np.transpose(t, (0, 2, 3, 1)))
  b = arrays["in_left"].shape[0]
  batch = {"left": nhwc(arrays["in_left"]), "right": nhwc(arrays["in_right"])}
  batch["ipm_rgb"] = (nhwc(arrays["in_ipm_rgb"]) if "in_ipm_rgb" in arrays else None)
  batch["ipm_m"] = arrays.get("in_ipm_feats_m")
  if "in_cam_confs" in arrays:
    batch["cam"] = arrays["in_cam_confs"].astype(np.float32)
  else:
    a = meta["network_args"]
    cams = meta.get("cameras_f_cx_cy_tx") or [[a["f"], a["cx"], a["cy"], a["tx"]]] * b
    batch["cam"] = np.asarray(cams, np.float32).reshape(-1, 4)[:b]
  n = meta["network_args"]["n_hmap"]
  if batch["ipm_rgb"] is None:
    batch["ipm_rgb"] = np.zeros((b, n, n, 3), np.float32)
  if batch["ipm_m"] is None:
    batch["ipm_m"] = np.zeros((b, 11), np.float32)
  return batch


def compare(name: str, ours_torch_layout: np.ndarray, arrays: dict):
  """(max_abs, max_rel, count, mode) of our tensor against whatever the fixture stored.

  max_rel is max |ours - ref| / max |ref|: the error relative to the tensor's own scale.
  """
  if name in arrays:
    ref, got, mode = arrays[name], ours_torch_layout, "full"
  elif f"{name}__b0" in arrays:
    ref = arrays[f"{name}__b0"]
    got, mode = ours_torch_layout[:1].reshape(ref.shape), "b0"
  elif f"{name}__sample_idx" in arrays:
    idx = arrays[f"{name}__sample_idx"]
    ref, got, mode = arrays[f"{name}__sample_val"], ours_torch_layout.reshape(-1)[idx], "sample"
  else:
    return None
  if mode == "full" and got.shape != ref.shape:
    raise FixtureError(f"{name}: our tensor is {got.shape}, the fixture's {ref.shape}")
  diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
  scale = float(np.abs(ref).max()) or 1.0
  return float(diff.max()), float(diff.max()) / scale, int(ref.size), mode


def run(fixture_dir: str, save: str | None = None, tol: float = 1e-3, verbose: bool = True):
  """Runs the parity check; returns {stage: (max_abs, max_rel, n, mode)} and our top_seg."""
  meta, arrays = load_fixture(fixture_dir)
  config = config_from_fixture(meta)
  model = models.build_model(config)
  batch = inputs_from_fixture(meta, arrays)
  t0 = time.perf_counter()
  state = rebuild_weights(meta["weights"])
  template = models.variable_shapes(model)
  variables = torch_port.torch_to_flax(state, template)
  t_weights = time.perf_counter() - t0

  fwd = jax.jit(lambda v, b: model.apply(v, b, train=False))
  jbatch = {k: jnp.asarray(v) for k, v in batch.items()}
  t0 = time.perf_counter()
  compiled = fwd.lower(variables, jbatch).compile()
  t_compile = time.perf_counter() - t0
  t0 = time.perf_counter()
  log_probs, aux = jax.block_until_ready(compiled(variables, jbatch))
  t_run = time.perf_counter() - t0
  aux = dict(aux, top_seg=log_probs)
  results = {}
  for ours, ref_key, perm in STAGES:
    if ours not in aux:
      continue
    got = np.transpose(np.asarray(aux[ours], np.float32), perm)
    r = compare(ref_key, got, arrays)
    if r is not None:
      results[ref_key] = r
  top = np.transpose(np.asarray(log_probs, np.float32), _NCHW)
  if save:
    np.savez_compressed(save, top_seg=top)
  if verbose:
    print(f"fixture {fixture_dir}: config {meta.get('config_name')}, variant "
          f"{config.model.variant}, batch {top.shape[0]}, {jax.devices()[0].platform}")
    print(f"weights rebuilt+converted {t_weights:.1f} s, compile {t_compile:.1f} s, "
          f"forward {t_run:.2f} s")
    print(f"{'stage':28s} {'mode':7s} {'n':>9s} {'max_abs':>10s} {'max_rel':>10s}")
    for k, (a, r, n, mode) in results.items():
      print(f"{k:28s} {mode:7s} {n:9d} {a:10.3e} {r:10.3e}")
  if "top_seg" not in results:
    raise FixtureError("the fixture stores no top_seg to compare with")
  ok = results["top_seg"][0] <= tol
  if verbose:
    print(f"top_seg max |diff| {results['top_seg'][0]:.3e} {'<=' if ok else '>'} tol {tol:g}: "
          f"{'PASS' if ok else 'FAIL'}")
  return results, top, ok


def main(argv) -> int:
  """`python -m sbevnet_jax.parity --fixture DIR [--save OUT.npz] [--tol T]`: 0 = PASS, 1 =
  a difference above the tolerance; a malformed fixture is refused (FixtureError: exit 2)."""
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not FLAGS.fixture:
    raise app.UsageError("--fixture DIR is required (a folder with fixture.json, fixture.npz)")
  with jax.default_matmul_precision("highest"):
    _, _, ok = run(FLAGS.fixture, FLAGS.save, FLAGS.tol)
  return 0 if ok else 1


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
