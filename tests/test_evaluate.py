"""evaluate.py and eval_runs (the run-directory driver) end to end: a tiny real model saved as
run dirs, a tiny synthetic split on disk; members, globs and names of run directories."""
import json
import os
import subprocess
import sys

import fakes
import numpy as np
import pytest
from PIL import Image

import evaluate
from sbevnet_jax import checkpoints, cli, config_lib, eval_lib, eval_runs, models, viz
from sbevnet_jax.data import pipeline


def tiny_config():
  c = fakes.tiny_run_config()
  c.eval.batch_size = 2
  return c


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  with fakes.fast_compile():
    root = tmp_path_factory.mktemp("eval")
    c = tiny_config()
    variables, dirs = fakes.tiny_runs(root, c, seeds=(0, 1))   # two copies of one model
    yield c, models.build_model(c), variables, dirs, root


def test_normalise_argv():
  argv = ["evaluate.py", "--ensemble", "a/ckpt_0", "a/ckpt_1", "--split", "test",
          "--save-predictions", "--out=o"]
  assert cli.normalise_argv(argv, evaluate.FLAGS) == [
      "evaluate.py", "--ensemble=a/ckpt_0,a/ckpt_1", "--split", "test", "--save_predictions",
      "--out=o"]
  assert cli.normalise_argv(["e", "--ensemble=x,y"], evaluate.FLAGS) == ["e", "--ensemble=x,y"]


@pytest.fixture(scope="module")
def cli_run(setup):
  """`python evaluate.py --ensemble ckpt_0 ckpt_1 --save_predictions` (in-process)."""
  c, model, variables, dirs, root = setup
  out = str(root / "out")
  argv = cli.normalise_argv(["evaluate.py", "--ensemble", *dirs, "--out", out,
                             "--save_predictions", "--num_panels", "2"], evaluate.FLAGS)
  evaluate.FLAGS.unparse_flags()
  evaluate.FLAGS(argv)
  try:
    rep = eval_runs.evaluate_run_dirs(
        evaluate.FLAGS.ensemble, out_dir=evaluate.FLAGS.out, progress=False,
        save_predictions=evaluate.FLAGS.save_predictions, num_panels=evaluate.FLAGS.num_panels)
  finally:
    evaluate.FLAGS.unparse_flags()
  return out, rep


@pytest.mark.slow
def test_cli_writes_table_curves_and_pictures(cli_run, capsys):
  out, _ = cli_run
  rep = json.load(open(os.path.join(out, "metrics.json")))
  assert rep["frames"] == 3 and rep["members"] == ["ckpt_0", "ckpt_1"]
  table = open(os.path.join(out, "table.md")).read()
  assert "| ckpt_1 |" in table and "| mean ± std (2 seeds) |" in table
  assert "| ensemble (2) |" in table and "| ensemble gain | +0.00 |" in table
  for f in ("distance_curves.png", "legend.png"):
    assert os.path.getsize(os.path.join(out, f)) > 0
  curves = json.load(open(os.path.join(out, "distance_curves.json")))
  assert set(curves) == {"ckpt_0", "ckpt_1", "ensemble"} and curves["ensemble"]["d"] == [10, 20, 30]
  # the distance picture's legend names each model's variant and config, and the ensemble
  assert rep["outputs"]["curves_legend"] == ["ckpt_0 (full, tiny)", "ckpt_1 (full, tiny)",
                                             "ensemble of the 2 runs"]
  assert sorted(os.listdir(os.path.join(out, "panels"))) == ["000000.png", "000001.png"]
  assert len(os.listdir(os.path.join(out, "predictions"))) == 6   # raw + colour per sample


@pytest.mark.slow
def test_ensemble_of_two_copies_equals_the_single_model(setup, cli_run):
  c, model, variables, dirs, root = setup
  out, ens_rep = cli_run
  names, configs, mods, var = eval_runs.load_members(dirs[:1])
  batches, total = pipeline.eval_batches(configs[0], pipeline.open_split(configs[0], "test"), 2)
  preds = {}

  def keep(batch, p):
    for b in np.flatnonzero(batch["valid"]):
      preds[int(batch["index"][b])] = p[-1, b]
  res = eval_lib.run_evaluation(mods, var, batches, configs[0], names=names, on_batch=keep,
                                total=total, progress=False)
  assert total == 2 and sorted(preds) == [0, 1, 2]
  single_rep = eval_lib.report(res)
  single = single_rep["models"]["ckpt_0"]
  table = eval_lib.markdown_table(single_rep).splitlines()
  assert len(table) == 3 and table[2].startswith("| ckpt_0 | ")     # one model: one row
  ens = ens_rep["models"]["ensemble"]
  assert single["tp"] == ens["tp"] and single["fp"] == ens["fp"] and single["fn"] == ens["fn"]
  assert ens_rep["ensemble_gain"]["miou"] == 0.0 and ens_rep["seed_std"]["miou"] == 0.0
  # The raw PNG is the arg-max in the authors' orientation (file rows = depth X).
  for i, pred in preds.items():
    raw = np.asarray(Image.open(os.path.join(out, "predictions", f"{i:06d}.png")))
    np.testing.assert_array_equal(raw.T, pred)
    colour = np.asarray(Image.open(os.path.join(out, "predictions", f"{i:06d}_color.png")))
    np.testing.assert_array_equal(colour, viz.colorize(pred))


@pytest.mark.slow
def test_main_prints_table_and_throughput(setup, cli_run, capsys, monkeypatch):
  out, rep = cli_run
  seen = []
  monkeypatch.setattr(eval_runs, "evaluate_run_dirs", lambda dirs, **k: seen.append(dirs) or rep)
  for args in (["--ensemble=x,y"], ["--checkpoint", "x"]):     # several run dirs, or one
    evaluate.FLAGS(["evaluate.py", *args])
    try:
      evaluate.main(["evaluate.py"])
    finally:
      evaluate.FLAGS.unparse_flags()
    printed = capsys.readouterr().out
    assert "| ensemble (2) |" in printed and "frames/s" in printed and "table.md" in printed
  assert seen == [["x", "y"], ["x"]]


def test_members_with_another_grid_are_refused(setup):
  c, model, variables, dirs, root = setup
  other = tiny_config()
  other.geometry.n_hmap = 32
  bad = checkpoints.save_for_inference(str(root / "runs" / "ckpt_9"), other, variables)
  with pytest.raises(ValueError, match="geometry.n_hmap=16, ckpt_9 has geometry.n_hmap=32"):
    eval_runs.evaluate_run_dirs([dirs[0], bad], out_dir=str(root / "bad"), progress=False)


@pytest.mark.slow
def test_two_devices_give_the_one_device_counts(setup, cli_run, tmp_path):
  """evaluate.py shards each batch over every local device (2 forced host devices here) and
  counts exactly what one device counts (the last batch of the 3-sample split is padded)."""
  c, model, variables, dirs, root = setup
  out1, rep1 = cli_run
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
             JAX_PLATFORMS="cpu")
  out2 = str(tmp_path / "two")
  r = subprocess.run([sys.executable, "evaluate.py", "--ensemble", *dirs, "--out", out2,
                      "--batch_size", "1"], cwd=os.path.dirname(os.path.dirname(__file__)),
                     env=env, capture_output=True, text=True, timeout=600)
  assert r.returncode == 0, r.stderr[-2000:]
  rep2 = json.load(open(os.path.join(out2, "metrics.json")))
  assert rep2["frames"] == rep1["frames"] == 3
  assert rep2["devices"] == 2 and rep1["devices"] == 1
  for name in ("ckpt_0", "ckpt_1", "ensemble"):
    for k in ("tp", "fp", "fn"):
      assert rep2["models"][name][k] == rep1["models"][name][k], (name, k)


# ----------------------------------------------------------------------------- run directories


def _grid_config():
  c = config_lib.base_config()
  c.geometry.n_hmap = 4
  return c


def test_members_must_share_grid_and_classes():
  a, b = _grid_config(), _grid_config()
  b.geometry.n_hmap = 8
  with pytest.raises(ValueError, match="geometry.n_hmap=4, ckpt_1 has geometry.n_hmap=8"):
    eval_runs.check_compatible([a, b], ["ckpt_0", "ckpt_1"])
  b = _grid_config()
  b.eval.class_ids = dict(config_lib.KITTI_CLASSES)
  with pytest.raises(ValueError, match="eval.class_ids"):
    eval_runs.check_compatible([a, b], ["ckpt_0", "ckpt_1"])
  b = _grid_config()
  b.model.n_classes = 12
  with pytest.raises(ValueError, match="model.n_classes"):
    eval_runs.check_compatible([a, b], ["ckpt_0", "ckpt_1"])
  eval_runs.check_compatible([a, _grid_config()], ["ckpt_0", "ckpt_1"])


def test_expand_dirs_globs_in_natural_order(tmp_path):
  for s in (10, 2, 1):
    (tmp_path / f"ckpt_{s}").mkdir()
  got = eval_runs.expand_dirs([str(tmp_path / "ckpt_*"), "plain/dir"])
  assert [p.rsplit("/", 1)[-1] for p in got] == ["ckpt_1", "ckpt_2", "ckpt_10", "dir"]
  with pytest.raises(FileNotFoundError, match="no directory matches"):
    eval_runs.expand_dirs([str(tmp_path / "run_*")])
  assert eval_runs.member_names(["a/x/ckpt_0", "b/y/ckpt_0"]) == ["x/ckpt_0", "y/ckpt_0"]
