"""tools/ship_checkpoint.py on a tiny real model: the shipped run directory (variables only, a
config that works on a fresh clone), the examples and reference.npz, the refusals; and the
checks of tests/test_shipped_model.py on what it shipped (they pass, and fail on perturbed
weights), so they are exercised before the repository ships a checkpoint."""
import importlib.util
import json
import os
import shutil
import subprocess
import sys

import fakes
import jax
import numpy as np
import pytest
import shipped as shipped_checks
from helpers import ROOT

import predict
from sbevnet_jax import checkpoints, cli, eval_runs
from sbevnet_jax.predict import predictor, runner

TOOL = os.path.join(ROOT, "tools", "ship_checkpoint.py")


def load_tool():
  spec = importlib.util.spec_from_file_location("ship_checkpoint", TOOL)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


tool = load_tool()


def tiny_config(**synthetic):
  """The tiny real model with the generator options `fakes.tiny_runs` renders its split with."""
  c = fakes.tiny_run_config()
  c.data.synthetic = dict(num_train=0, num_test=3, seed=0, supersample=1, workers=0,
                          progress=False, **synthetic)
  return c


@pytest.fixture(scope="module")
def run(tmp_path_factory):
  """A repository-like root holding a tiny run and its dataset (absolute paths in its config,
  generate_if_missing off, an init_from), shipped once into root/checkpoints/tiny."""
  with fakes.fast_compile():
    root = tmp_path_factory.mktemp("repo")
    c = tiny_config()
    c.workdir_root = str(root / "runs")
    c.init_from = str(root / "runs" / "pretrained")
    variables, (run_dir,) = fakes.tiny_runs(root, c)
    logs = []
    rep = tool.ship(run_dir, str(root / "checkpoints" / "tiny"), str(root / "examples"),
                    num_examples=2, root=str(root), log=logs.append)
    yield dict(root=root, config=c, variables=variables, run_dir=run_dir, rep=rep, logs=logs)


@pytest.mark.slow
def test_ships_the_variables_only_with_a_config_that_works_on_a_fresh_clone(run):
  rep = run["rep"]
  out = rep["checkpoint"]
  saved = json.load(open(os.path.join(out, "config.json")))
  assert saved["data"]["dataset_json"] == "data/dataset.json"     # relative to the root
  assert saved["data"]["generate_if_missing"] is True
  assert saved["workdir_root"] == "runs" and saved["init_from"] == ""
  assert saved["data"]["synthetic"]["num_test"] == 3
  assert checkpoints.load_config(out).model.to_dict() == run["config"].model.to_dict()
  assert any("generate_if_missing" in n for n in rep["config_notes"])
  assert any("init_from" in n for n in rep["config_notes"])
  # one step, no optimizer state, the run's weights exactly
  assert os.listdir(checkpoints.checkpoint_dir(out)) == ["0"]
  assert "train" not in os.listdir(os.path.join(checkpoints.checkpoint_dir(out), "0"))
  got, step = checkpoints.restore_variables(out)
  want = jax.tree.map(np.asarray, run["variables"])
  assert step == 0 and jax.tree.structure(got) == jax.tree.structure(want)
  for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
    np.testing.assert_array_equal(a, b)
  n_bytes = 4 * sum(np.size(x) for x in jax.tree.leaves(want))
  assert rep["size_bytes"] == tool.tree_size(out) < n_bytes + 300_000     # weights + metadata
  assert tool.empty_dirs(out) == []
  assert any(f"{rep['n_params'] / 1e6:.2f}M parameters" in line for line in run["logs"])


@pytest.mark.slow
def test_the_examples_are_the_dataset_pairs_and_the_reference_its_prediction(run):
  root = run["root"]
  examples = str(root / "examples")
  assert sorted(os.listdir(examples)) == ["README.md", "left", "reference.npz", "right"]
  assert sorted(os.listdir(os.path.join(examples, "left"))) == ["000000.png", "000001.png"]
  config, variables = checkpoints.restore_for_inference(run["run_dir"])
  pred = predictor.Predictor(config, variables)
  ref = shipped_checks.load_reference(examples)
  assert list(ref["examples"]) == ["000000.png", "000001.png"]
  for i, (name, (label, cam)) in enumerate(ref["examples"].items()):
    pair = [str(root / "data" / "test" / k / f"{i:06d}.png") for k in ("rgb_left", "rgb_right")]
    for side, src in zip(("left", "right"), pair):
      np.testing.assert_array_equal(runner.load_rgb(os.path.join(examples, side, name)),
                                    runner.load_rgb(src))
    # the run's own weights on the dataset's own files, through the numpy API
    want = pred(runner.load_rgb(pair[0]), runner.load_rgb(pair[1])).label
    assert cam is None and label.dtype == np.uint8 and label.shape == (16, 16)
    np.testing.assert_array_equal(label, want)
  info = ref["info"]
  assert info["step"] == 0 and info["split"] == "test" and info["variant"] == "full"
  assert info["command"].startswith("python tools/ship_checkpoint.py --checkpoint runs/ckpt_0 "
                                    "--out checkpoints/tiny --examples examples --num_examples 2")
  readme = open(os.path.join(examples, "README.md")).read()
  assert info["command"] in readme
  assert ("python predict.py --checkpoint checkpoints/tiny --left examples/left/000000.png "
          "--right examples/right/000000.png") in readme


@pytest.mark.slow
def test_the_shipped_model_checks_pass_on_it_and_fail_on_perturbed_weights(run):
  out, examples = run["rep"]["checkpoint"], str(run["root"] / "examples")
  with fakes.fast_compile():
    assert set(shipped_checks.agreement(out, examples).values()) == {1.0}
    _, variables = checkpoints.restore_for_inference(out)
    rng = np.random.default_rng(0)
    noisy = jax.tree.map(lambda x: x + 0.3 * float(np.std(x)) * rng.standard_normal(x.shape),
                         variables["params"])
    agree = shipped_checks.agreement(out, examples, dict(variables, params=noisy))
  assert min(agree.values()) < shipped_checks.MIN_AGREEMENT, agree


@pytest.mark.slow
def test_a_fresh_clone_evaluates_and_predicts_with_the_shipped_files(run, tmp_path, monkeypatch,
                                                                      capsys):
  """Only the shipped files (as git stores them: no empty folder), no dataset: evaluate renders
  the test data from the shipped config, predict.py runs on an example pair."""
  clone = tmp_path / "clone"
  for rel in ("checkpoints", "examples"):
    for d, _, files in os.walk(run["root"] / rel):
      for f in files:
        dst = clone / os.path.relpath(os.path.join(d, f), run["root"])
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(d, f), dst)
  monkeypatch.chdir(clone)
  with fakes.fast_compile():
    rep = eval_runs.evaluate_run_dirs(["checkpoints/tiny"], out_dir=str(tmp_path / "eval"),
                                     progress=False)
    assert rep["frames"] == 3 and len(rep["members"]) == 1
    assert np.isfinite(rep["models"][rep["members"][0]]["miou"])
    assert os.path.exists(clone / "data" / "dataset.json")
    rendered = clone / "data" / "test" / "rgb_left" / "000001.png"
    np.testing.assert_array_equal(runner.load_rgb(str(rendered)), runner.load_rgb(
        str(run["root"] / "data" / "test" / "rgb_left" / "000001.png")))
    rest = cli.parse_flags(predict.FLAGS, [
        "predict.py", "--checkpoint", "checkpoints/tiny", "--left", "examples/left/000000.png",
        "--right", "examples/right/000000.png", "--out", "out"], predict.__doc__)
    try:
      assert predict.main(rest) == 0
    finally:
      predict.FLAGS.unparse_flags()
  assert "1 frame in" in capsys.readouterr().out
  want = shipped_checks.load_reference("examples")["examples"]["000000.png"][0]
  shipped_checks.assert_layout_written("out", "000000.png", want)


@pytest.mark.slow
def test_an_example_with_its_own_camera_is_predicted_with_it(tmp_path):
  """Per-sample cameras (`confs` unlike the checkpoint's): the reference is the prediction
  with the example's camera, and the README's command passes it."""
  from sbevnet_jax.data import synthetic
  with fakes.fast_compile():
    c = tiny_config(jitter_camera=True)
    c.data.dataset_json = synthetic.generate(str(tmp_path / "data"), num_train=0, num_test=3,
                                             geometry=c.geometry, workers=0, progress=False,
                                             supersample=1, jitter_camera=True)
    variables = jax.tree.map(np.asarray, checkpoints.restore_variables(
        _tiny_run(tmp_path, c))[0])
    tool.ship(str(tmp_path / "runs" / "ckpt_0"), str(tmp_path / "ckpt"), str(tmp_path / "ex"),
              num_examples=1, root=str(tmp_path), log=lambda s: None)
    (name, (label, cam)), = shipped_checks.load_reference(str(tmp_path / "ex"))["examples"].items()
    confs = np.load(tmp_path / "data" / "test" / "confs" / "000000.npy")
    np.testing.assert_allclose(cam, confs)
    left, right = (runner.load_rgb(str(tmp_path / "ex" / s / name)) for s in ("left", "right"))
    pred = predictor.Predictor(c, variables)
    with_cam = pred(left, right, cam)
    np.testing.assert_array_equal(label, with_cam.label)
    # the camera matters here: the checkpoint's one gives other probabilities
    assert not np.array_equal(pred(left, right).probs, with_cam.probs)
  readme = open(tmp_path / "ex" / "README.md").read()
  assert f"--camera {tool.camera_arg(cam)}" in readme


def _tiny_run(root, c):
  from sbevnet_jax import models
  v = models.init_variables(models.build_model(c), jax.random.key(0), c)
  return checkpoints.save_for_inference(str(root / "runs" / "ckpt_0"), c, v)


@pytest.mark.slow
def test_refuses_what_a_fresh_clone_could_not_use(run, tmp_path):
  root, run_dir = run["root"], run["run_dir"]
  ship = lambda **kw: tool.ship(run_dir, str(tmp_path / "o"), str(tmp_path / "e"),
                                log=lambda s: None, **{"root": str(root), **kw})
  with pytest.raises(tool.ShipError, match=r"data.dataset_json=.* lies outside the repository"):
    ship(root=str(tmp_path))                           # the dataset is not under this root
  with pytest.raises(tool.ShipError, match="--dataset_json=.*relative to the repository root"):
    ship(root=str(tmp_path), dataset_json="/abs/dataset.json")
  with pytest.raises(tool.ShipError, match="--num_examples=4: split 'test' .* has 3 samples"):
    ship(num_examples=4)
  with pytest.raises(tool.ShipError, match="no split 'val'"):
    ship(split="val")
  # generator options that would render other data than the run used
  c = checkpoints.load_config(run_dir)
  c.data.synthetic.num_test = 100
  other = checkpoints.save_for_inference(str(tmp_path / "other_run"), c, run["variables"])
  with pytest.raises(tool.ShipError, match=r"data.synthetic .*'num_test': \(3, 100\)"):
    tool.ship(other, str(tmp_path / "o"), str(tmp_path / "e"), root=str(root),
              log=lambda s: None)
  assert not os.path.exists(tmp_path / "o") and not os.path.exists(tmp_path / "e")


@pytest.mark.slow
def test_overwrite_replaces_the_shipped_files_and_nothing_else(run, tmp_path):
  root, run_dir = run["root"], run["run_dir"]
  out, ex = str(tmp_path / "o"), str(tmp_path / "e")
  ship = lambda n, **kw: tool.ship(run_dir, out, ex, num_examples=n, root=str(root),
                                   log=lambda s: None, **kw)
  with fakes.fast_compile():
    ship(3)
    open(os.path.join(ex, "notes.txt"), "w").write("mine")
    with pytest.raises(tool.ShipError, match="exist; pass --overwrite"):
      ship(1)
    ship(1, overwrite=True)
  assert os.listdir(os.path.join(ex, "left")) == ["000000.png"]       # no stale pairs
  assert open(os.path.join(ex, "notes.txt")).read() == "mine"
  assert len(shipped_checks.load_reference(ex)["examples"]) == 1
  os.remove(os.path.join(out, "config.json"))                          # not a run dir any more
  with pytest.raises(tool.ShipError, match="not a run directory .* refusing to delete"):
    ship(1, overwrite=True)


@pytest.mark.slow
def test_help_documents_every_flag():
  r = subprocess.run([sys.executable, TOOL, "--help"], cwd=ROOT, capture_output=True, text=True,
                     timeout=300)
  assert r.returncode == 0, r.stderr[-2000:]
  first = r.stdout.splitlines()[0]
  assert first.endswith(".") and len(first) < 100
  for name in ("checkpoint", "out", "examples", "num_examples", "split", "step", "dataset_json",
               "overwrite"):
    assert tool.FLAGS[name].help
    (line,) = [l for l in r.stdout.split("\n  --") if l.startswith((name + ":", "[no]" + name))]
    assert "default" in line or "required" in line, line
