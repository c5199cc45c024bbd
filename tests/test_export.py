"""sbevnet_jax.predict.export: the serialized predict function equals make_predict_fn, its sidecar
describes the call, the docs' consumer snippet runs without sbevnet_jax, and the CLI."""
import json
import os
import re
import subprocess
import sys
import textwrap
import types

import jax
import numpy as np
import pytest
from helpers import ROOT

from sbevnet_jax import checkpoints, config_lib, geometry, models
from sbevnet_jax.data import authors_format
from sbevnet_jax.predict import export, inference, predictor


def _config(name: str):
  return config_lib.load_config(os.path.join(ROOT, "configs", f"{name}.py:smoke"))


def _variables(config, seed: int = 0) -> dict:
  """Initial variables with non-trivial BatchNorm statistics (so that using batch statistics,
  or dropping batch_stats, would change the output) and a classifier scaled up so that the
  class probabilities are far from uniform (the comparisons below then mean something)."""
  variables = models.init_variables(models.build_model(config), seed, config)
  head = variables["params"]["bev_seg_head"]["classify_seg"]
  head["kernel"] = head["kernel"] * np.float32(100.0)
  rng = np.random.default_rng(seed + 100)

  def perturb(path, v):
    name = path[-1].key
    if name == "mean":
      return (rng.standard_normal(v.shape) * 0.1).astype(np.float32)
    if name == "var":
      return rng.uniform(0.5, 1.5, v.shape).astype(np.float32)
    return v
  variables["batch_stats"] = jax.tree_util.tree_map_with_path(perturb, variables["batch_stats"])
  return variables


def _random_batch(config, b: int, seed: int = 0) -> dict:
  spec = models.spec_from_config(config)
  batch = models.dummy_batch(spec, b)
  rng = np.random.default_rng(seed)
  for k in ("left", "right", "ipm_rgb"):
    batch[k] = rng.standard_normal(batch[k].shape).astype(np.float32)
  return {k: batch[k] for k in export.INPUT_NAMES}


@pytest.fixture(scope="module")
def carla_run(tmp_path_factory):
  """A tiny CARLA-geometry run directory exported with the defaults (symbolic batch,
  platforms cpu,cuda)."""
  config = _config("carla")
  run = str(tmp_path_factory.mktemp("export_run"))
  checkpoints.save_for_inference(run, config, _variables(config))
  out = os.path.join(run, "model.jax")
  out, json_path, meta = export.export_checkpoint(run, out)
  config, variables = checkpoints.restore_for_inference(run)
  return types.SimpleNamespace(run=run, out=out, json=json_path, meta=meta, config=config,
                               variables=variables)


@pytest.mark.slow
def test_deserialized_function_equals_make_predict_fn(carla_run):
  with open(carla_run.out, "rb") as f:
    exported = jax.export.deserialize(f.read())
  predict = inference.make_predict_fn(carla_run.config)
  for b in (1, 3):                                   # one file, two batch sizes
    batch = _random_batch(carla_run.config, b, seed=b)
    got = np.asarray(exported.call(*[batch[k] for k in export.INPUT_NAMES]))
    want = np.asarray(predict(carla_run.variables, batch))
    assert got.shape == want.shape == (b, 32, 32, 25)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)
    # the samples of a batch are different inputs, so their outputs differ
    if b > 1:
      assert np.abs(got[0] - got[1]).max() > 1e-4


@pytest.mark.slow
def test_sidecar_describes_the_call(carla_run):
  meta, config = carla_run.meta, carla_run.config
  with open(carla_run.json) as f:
    assert json.load(f) == meta
  assert carla_run.json.endswith("model.json")
  exported, _ = export.load(carla_run.out)
  assert [i["name"] for i in meta["inputs"]] == ["left", "right", "ipm_rgb", "ipm_m", "cam"]
  shapes = {i["name"]: i["shape"] for i in meta["inputs"]}
  assert shapes == {"left": ["B", 72, 128, 3], "right": ["B", 72, 128, 3],
                    "ipm_rgb": ["B", 32, 32, 3], "ipm_m": ["B", 11], "cam": ["B", 4]}
  # the sidecar's shapes are the exported function's
  for item, aval in zip(meta["inputs"], exported.in_avals):
    assert [str(d) for d in aval.shape] == [str(d) for d in item["shape"]]
    assert item["dtype"] == str(aval.dtype) == "float32"
  reads = {i["name"]: i["read"] for i in meta["inputs"]}
  assert reads == {"left": True, "right": True, "ipm_rgb": True, "ipm_m": True, "cam": False}
  assert meta["output"]["shape"] == ["B", 32, 32, 25] and meta["output"]["dtype"] == "float32"
  assert meta["batch"] is None and meta["batch_dim"] == "B"
  assert meta["platforms"] == ["cpu", "cuda"] == list(exported.platforms)
  assert meta["class_ids"] == config_lib.CARLA_CLASSES and meta["n_classes"] == 25
  assert meta["image"] == {"h": 72, "w": 128, "normalisation": meta["image"]["normalisation"]}
  np.testing.assert_allclose(meta["image"]["normalisation"]["mean"], authors_format.IMAGENET_MEAN)
  np.testing.assert_allclose(meta["image"]["normalisation"]["std"], authors_format.IMAGENET_STD)
  g = config.geometry
  grid = meta["bev_grid"]
  assert (grid["n"], grid["xmin"], grid["xmax"], grid["ymin"], grid["ymax"]) == (
      32, g.xmin, g.xmax, g.ymin, g.ymax)
  assert grid["cell_x_m"] == pytest.approx((g.xmax - g.xmin) / 32)
  assert (grid["camera_ext_x"], grid["camera_ext_y"]) == (g.camera_ext_x, g.camera_ext_y)
  assert meta["defaults"]["cam"] == pytest.approx([g.f, g.cx, g.cy, g.tx])
  cam = geometry.Camera(g.f, g.cx, g.cy, g.tx)
  want_m = geometry.ipm_m_vector(
      geometry.ground_homography(cam, geometry.BEVGrid.from_config(g), g.camera_height), 72, 128)
  np.testing.assert_allclose(meta["defaults"]["ipm_m"], want_m, rtol=1e-6)
  assert meta["checkpoint"] == {"path": os.path.abspath(carla_run.run), "step": 0}
  assert meta["model"]["variant"] == "full" and meta["model"]["dtype"] == "float32"


def _doc_snippet() -> str:
  """The python block of docs/export.md, as written."""
  with open(os.path.join(ROOT, "docs", "export.md")) as f:
    text = f.read()
  blocks = re.findall(r"```python\n(.*?)```", text, re.S)
  assert len(blocks) == 1, "docs/export.md needs one python block"
  return blocks[0]


_RUNNER = """
import importlib.abc, sys

class _Block(importlib.abc.MetaPathFinder):
  def find_spec(self, name, path=None, target=None):
    if name.split(".")[0] in ("sbevnet_jax", "flax"):
      raise ImportError(f"the consumer must not import {name}")
    return None

sys.meta_path.insert(0, _Block())
"""


@pytest.mark.slow
def test_consumer_snippet_runs_without_sbevnet_jax(carla_run, tmp_path):
  for name in ("model.jax", "model.json"):
    os.symlink(os.path.join(carla_run.run, name), tmp_path / name)
  script = _RUNNER + _doc_snippet() + textwrap.dedent("""
      assert not any(m.split(".")[0] in ("sbevnet_jax", "flax") for m in sys.modules)
      np.savez("out.npz", left=left_u8, right=right_u8, log_probs=log_probs,
               ipm=ipm_picture(left_u8, ipm_m, N), top_view=top_view)
  """)
  (tmp_path / "consumer.py").write_text(script)
  env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "XLA_FLAGS")}
  proc = subprocess.run([sys.executable, "consumer.py"], cwd=tmp_path, env=env,
                        capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = np.load(tmp_path / "out.npz")
  pred = predictor.Predictor(carla_run.config, carla_run.variables)(out["left"], out["right"])
  # the snippet's IPM picture is the one the numpy API computes (uint8 rounding aside)
  ours = authors_format.denormalize_rgb(pred.ipm_rgb).astype(int)
  diff = np.abs(out["ipm"].astype(int) - ours)
  assert diff.max() <= 1 and np.mean(diff > 0) < 0.01
  assert np.mean(ours > 0) > 0.3                     # most cells see the image
  probs = np.exp(out["log_probs"][0])
  assert probs.max() > 0.5                           # far from uniform (see _variables)
  np.testing.assert_allclose(probs, pred.probs, atol=1e-3)
  assert np.mean(probs.argmax(-1) == pred.label) > 0.99
  np.testing.assert_array_equal(out["top_view"], out["log_probs"][0].argmax(-1).T[::-1])


@pytest.mark.slow
def test_per_sample_cameras_are_inputs():
  """KITTI geometry (geometry.fixed_cam = False): `cam` is read per sample."""
  config = _config("kitti")
  variables = _variables(config, seed=1)
  exported = jax.export.deserialize(export.export_predict(config, variables).serialize())
  meta = export.metadata(config, exported, model_file="k.jax")
  assert {i["name"]: i["read"] for i in meta["inputs"]}["cam"] is True
  batch = _random_batch(config, 2, seed=5)
  batch["left"][1], batch["right"][1] = batch["left"][0], batch["right"][0]
  batch["ipm_rgb"][1] = batch["ipm_rgb"][0]
  batch["cam"][1] = batch["cam"][0] * np.array([1.1, 1.0, 1.0, 1.5], np.float32)
  got = np.asarray(exported.call(*[batch[k] for k in export.INPUT_NAMES]))
  want = np.asarray(inference.make_predict_fn(config)(
      jax.tree.map(np.asarray, variables), batch))
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)
  assert np.abs(got[0] - got[1]).max() > 1e-4       # same images, another camera


def _cli(*args, timeout=600):
  return subprocess.run([sys.executable, "-m", "sbevnet_jax.predict.export", *args], cwd=ROOT,
                        capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_cli_fixed_batch(carla_run, tmp_path):
  out = str(tmp_path / "b2.jax")
  proc = _cli("--checkpoint", carla_run.run, "--out", out, "--batch_size", "2",
              "--platforms", "cpu")
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "b2.json" in proc.stdout
  exported, meta = export.load(out)
  assert [a.shape[0] for a in exported.in_avals] == [2] * 5
  assert meta["batch"] == 2 and meta["platforms"] == ["cpu"]
  assert meta["inputs"][0]["shape"] == [2, 72, 128, 3]
  batch = _random_batch(carla_run.config, 2, seed=7)
  got = np.asarray(exported.call(*[batch[k] for k in export.INPUT_NAMES]))
  want = np.asarray(inference.make_predict_fn(carla_run.config)(carla_run.variables, batch))
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)
  one = _random_batch(carla_run.config, 1)
  with pytest.raises(Exception, match="shape"):
    exported.call(*[one[k] for k in export.INPUT_NAMES])


@pytest.mark.slow
def test_cli_help_and_errors(tmp_path):
  proc = _cli("--help")
  assert proc.returncode == 0, proc.stderr[-2000:]
  first = proc.stdout.splitlines()[0]
  assert first == ("Exports a checkpoint's inference function as one jax.export file plus a "
                   "JSON sidecar.")
  entries = proc.stdout.split("\n  --")[1:]
  for flag in ("checkpoint", "out", "batch_size", "step", "platforms"):
    (line,) = [e for e in entries if e.startswith(flag + ":")]
    assert "default" in line or "required" in line, line
  missing = str(tmp_path / "nope")
  proc = _cli("--checkpoint", missing)
  assert proc.returncode == 2
  (line,) = [l for l in proc.stderr.splitlines() if ": error: " in l]
  assert line.startswith("sbevnet_jax.predict.export: error: ")
  assert f"--checkpoint={missing!r}" in line
  with pytest.raises(export.ExportError, match=r"--platforms='cpu,gpu'.*unknown: \['gpu'\]"):
    export.parse_platforms("cpu,gpu")
  with pytest.raises(export.ExportError, match="--platforms"):
    export.parse_platforms("cpu,cpu")
  assert export.parse_platforms(" CPU, cuda ") == ("cpu", "cuda")
  with pytest.raises(export.ExportError, match="--batch_size=-1"):
    export.input_specs(_config("carla"), -1)
  assert export.sidecar_path("a/m.jax") == "a/m.json"
  assert export.sidecar_path("a/m.bin") == "a/m.bin.json"
