"""Every bad input is refused cleanly before work starts.

A table of crafted bad inputs (broken datasets, configs, checkpoints, cameras, calibration
files, image pairs, weights files), each run as the real command line (`python train.py ...`,
`python -m sbevnet_jax.data.check ...`) in a subprocess: exit status 2, no Python traceback,
one `TOOL: error: ...` message on stderr that names the culprit (file, field, value).

The cases share one subprocess (tests/cli_cases.py runs each tool's `__main__` afresh, in
turn), so the interpreter and jax start once; the refusals come before any compilation, which
is what keeps the table fast. The two-device batch check needs its own device count and runs
as a separate `python train.py`, as does one case that checks the in-process runner against a
real separate process.
"""
import argparse
import glob
import json
import os
import shutil
import subprocess
import sys

import fakes
import helpers
import numpy as np
import pytest
from helpers import ROOT

from sbevnet_jax import checkpoints, models
from sbevnet_jax.data.synthetic import writer

RUNNER = os.path.join(ROOT, "tests", "cli_cases.py")

CONFIG_TEMPLATE = '''"""A tiny config for tests/test_bad_inputs.py: tests/fakes.py's, one epoch."""
from tests import fakes


def get_config(arg=None):
  c = fakes.tiny_run_config()
  c.data.dataset_json = {dataset!r}
  c.optim.batch_size = 1
  c.optim.num_epochs = 1
  c.train.check_degenerate = False
  c.train.log_images = 0
  if arg:
    raise ValueError(f"tiny.py: unknown variant {{arg!r}} (known: none)")
  return c
'''


def _copy_dataset(src_json, dst_dir, edit=None, files=None):
  """A copy of the dataset folder of `src_json` in `dst_dir`; `edit(index)` may change the
  index (written back), `files(dst_dir)` may break files. Returns the new dataset.json."""
  shutil.copytree(os.path.dirname(src_json), dst_dir)
  path = os.path.join(dst_dir, "dataset.json")
  if edit is not None:
    with open(path) as f:
      index = json.load(f)
    edit(index)
    with open(path, "w") as f:
      json.dump(index, f)
  if files is not None:
    files(dst_dir)
  return path


def _write(path, text, mode="w"):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, mode) as f:
    f.write(text)
  return path


@pytest.fixture(scope="module")
def fx(tmp_path_factory):
  """Every file the cases need: a tiny dataset and its broken copies, a tiny run directory
  and its broken copies, images, calibration and weights files."""
  root = tmp_path_factory.mktemp("bad_inputs")
  c = fakes.tiny_run_config()
  data = writer.generate(str(root / "data"), num_train=3, num_test=2, geometry=c.geometry,
                         workers=0, progress=False, supersample=1)
  config_py = _write(str(root / "tiny.py"), CONFIG_TEMPLATE.format(dataset=data))
  f = {"root": str(root), "data": data, "config": config_py}

  def drop_rel(split, key, i):
    return lambda d: os.remove(os.path.join(d, writer.rel_path(split, key, i)))

  f["missing_left"] = _copy_dataset(data, str(root / "missing_left"),
                                    files=drop_rel("train", "rgb_left", 1))
  f["missing_left_file"] = os.path.join(os.path.dirname(f["missing_left"]),
                                        writer.rel_path("train", "rgb_left", 1))
  f["empty_mask"] = _copy_dataset(data, str(root / "empty_mask"), files=lambda d: open(
      os.path.join(d, writer.rel_path("train", "mask", 2)), "w").close())
  f["bad_json"] = _write(str(root / "bad_json" / "dataset.json"), '{"train": {"rgb_left": [')
  f["lengths"] = _copy_dataset(data, str(root / "lengths"),
                               edit=lambda ix: ix["train"]["mask"].pop())
  f["climbs"] = _copy_dataset(data, str(root / "climbs"), edit=lambda ix: ix["train"][
      "rgb_left"].__setitem__(0, "../../../../etc/passwd"))
  f["absolute"] = _copy_dataset(data, str(root / "absolute"), edit=lambda ix: ix["test"][
      "rgb_right"].__setitem__(1, "/etc/hostname"))
  f["no_mask"] = _copy_dataset(data, str(root / "no_mask"), edit=lambda ix: ix["test"].pop("mask"))
  f["singular_ipm"] = _copy_dataset(data, str(root / "singular_ipm"), files=lambda d: np.save(
      os.path.join(d, writer.rel_path("train", "top_ipm_m", 0)), np.zeros(11, np.float32)))
  f["bad_png"] = _copy_dataset(data, str(root / "bad_png"), files=lambda d: _write(
      os.path.join(d, writer.rel_path("test", "top_seg", 0)), b"\x89PNG garbage", "wb"))

  # run directories
  c.data.dataset_json = data
  variables = models.init_variables(models.build_model(c), 0, c)
  f["run"] = checkpoints.save_for_inference(str(root / "runs" / "ok"), c, variables)
  f["empty_run"] = str(root / "runs" / "empty")
  os.makedirs(f["empty_run"])
  trunc = str(root / "runs" / "truncated")
  shutil.copytree(f["run"], trunc)
  helpers.truncate_files(os.path.join(trunc, "checkpoints"))
  f["truncated"], f["truncated_step"] = trunc, os.path.join(trunc, "checkpoints", "0")
  flipped = str(root / "runs" / "flipped")
  shutil.copytree(f["run"], flipped)
  for p in glob.glob(os.path.join(flipped, "checkpoints", "0", "variables", "d", "*")):
    data_bytes = bytearray(open(p, "rb").read())
    for i in range(len(data_bytes) // 2, len(data_bytes) // 2 + 16):
      data_bytes[i] ^= 0xFF                        # bit rot in the middle of the array data
    with open(p, "wb") as fh:
      fh.write(bytes(data_bytes))
  f["flipped"], f["flipped_step"] = flipped, os.path.join(flipped, "checkpoints", "0")
  bad_cfg = str(root / "runs" / "bad_config_json")
  shutil.copytree(f["run"], bad_cfg)
  with open(os.path.join(bad_cfg, "config.json"), "r+") as fh:
    fh.truncate(100)
  f["bad_config_json"] = bad_cfg
  foreign = str(root / "runs" / "foreign")
  shutil.copytree(f["run"], foreign)
  _write(os.path.join(foreign, "config.json"), json.dumps({"lr": 0.1, "epochs": 3}))
  f["foreign"] = foreign
  other = fakes.tiny_run_config()
  other.geometry.n_hmap = 32
  f["other_grid"] = checkpoints.save_for_inference(str(root / "runs" / "other_grid"), other,
                                                   variables)
  wide = fakes.tiny_run_config()
  wide.model.bev_channels = 24                    # the config no longer fits the variables
  f["misfit"] = checkpoints.save_for_inference(str(root / "runs" / "misfit"), wide, variables)

  # images, calibration files, weights
  split = os.path.join(os.path.dirname(data), "test")
  f["left"] = os.path.join(split, "rgb_left", "000000.png")
  f["right"] = os.path.join(split, "rgb_right", "000000.png")
  from PIL import Image
  small = str(root / "small_right.png")
  Image.open(f["right"]).resize((32, 16)).save(small)
  f["small_right"] = small
  f["garbage_png"] = _write(str(root / "garbage.png"), b"not a png at all", "wb")
  p2 = "22.4 0 32 0 0 22.4 16 0 0 0 1 0"
  f["calib_no_p3"] = _write(str(root / "calib_no_p3.txt"), f"P0: {p2}\nP2: {p2}\n")
  f["calib_bad_numbers"] = _write(str(root / "calib_bad.txt"),
                                  f"P2: {p2}\nP3: 22.4 0 32 -4.48 0 22.4 16 zero 0 0 1 0\n")
  os.makedirs(root / "seq_left")
  os.makedirs(root / "seq_right")
  for i in range(2):
    shutil.copy(f["left"], root / "seq_left" / f"{i}.png")
  shutil.copy(f["right"], root / "seq_right" / "0.png")
  f["seq_left"], f["seq_right"] = str(root / "seq_left"), str(root / "seq_right")
  np.savez(str(root / "foreign_weights.npz"), **{"encoder.weight": np.zeros((3, 3), np.float32)})
  f["foreign_npz"] = str(root / "foreign_weights.npz")
  try:
    import torch
  except ImportError:
    f["pickle_pth"] = None
  else:
    f["pickle_pth"] = str(root / "with_args.pth")
    torch.save({"state_dict": {"w": torch.zeros(2)}, "args": argparse.Namespace(lr=0.1)},
               f["pickle_pth"])
  f["out"] = str(root / "out")
  return f


def _cases(f):
  """(name, tool, args, words stderr must contain)."""
  cfg, work = f["config"], os.path.join(f["out"], "work")
  train = lambda *a: ["--config", cfg, "--workdir", work, *a]
  data = lambda key: f"--dataset_json={f[key]}"
  pred = lambda *a: ["--checkpoint", f["run"], "--left", f["left"], "--right", f["right"],
                     "--out", os.path.join(f["out"], "pred"), *a]
  ev = lambda *a: ["--out", os.path.join(f["out"], "eval"), *a]
  cases = [
      # ---- datasets
      ("dataset.json missing", "train.py", train("--dataset_json=/no/such/dataset.json"),
       ["/no/such/dataset.json", "does not exist"]),
      ("dataset.json missing (config override)", "train.py",
       train("--config.data.dataset_json=/no/such/dataset.json"),
       ["/no/such/dataset.json", "does not exist"]),
      ("dataset.json not JSON", "train.py", train(data("bad_json")),
       [f["bad_json"], "not valid JSON"]),
      ("one missing left image", "train.py", train(data("missing_left")),
       ["train[1] rgb_left", f["missing_left_file"], "file not found"]),
      ("empty mask file", "train.py", train(data("empty_mask")),
       ["train[2] mask", "000002.png", "empty file"]),
      ("lists of different lengths", "train.py", train(data("lengths")),
       ["train", "different lengths", "'mask': 2"]),
      ("path climbing out of the dataset", "train.py", train(data("climbs")),
       ["train[0] rgb_left", "../../../../etc/passwd", "climbs out", "allow_outside_paths"]),
      ("absolute path (data.check)", "sbevnet_jax.data.check", ["--dataset_json", f["absolute"]],
       ["test[1] rgb_right", "/etc/hostname", "is absolute", "--allow_outside_paths"]),
      ("singular stored IPM homography", "train.py", train(data("singular_ipm")),
       ["train[0] top_ipm_m", "000000.npy", "homography is singular"]),
      ("undecodable label PNG", "evaluate.py",
       ev("--ensemble", f["run"], f"--dataset_json={f['bad_png']}"),
       ["test[0] top_seg", "000000.png", "unreadable image"]),
      ("split without a mask key", "evaluate.py",
       ev("--ensemble", f["run"], f"--dataset_json={f['no_mask']}"),
       ["test", "missing keys ['mask']"]),
      ("unknown split", "evaluate.py", ev("--ensemble", f["run"], "--split", "val"),
       ["val", "split not in dataset.json"]),
      ("study over a dataset with a missing file", "reproduce.py",
       ["--config", cfg, "--study", "ablation", "--seeds", "0", "--variants", "stereo",
        "--runs_root", os.path.join(f["out"], "study_runs"),
        "--out", os.path.join(f["out"], "study"), data("missing_left")],
       ["train[1] rgb_left", f["missing_left_file"], "file not found"]),
      # ---- configs
      ("config file missing", "train.py", ["--config=/no/such/config.py"],
       ["/no/such/config.py", "does not exist"]),
      ("unknown config variant", "train.py", ["--config", cfg + ":huge"],
       ["tiny.py:huge", "unknown variant 'huge'"]),
      ("unknown model variant", "train.py", train("--config.model.variant=bevformer"),
       ["model.variant='bevformer'", "stereo"]),
      ("batch size 0", "train.py", train("--config.optim.batch_size=0"),
       ["optim.batch_size=0", ">= 1"]),
      ("batch larger than the split", "train.py", train("--config.optim.batch_size=8"),
       ["optim.batch_size=8", "3 samples"]),
      ("image width not a multiple of 4", "train.py", train("--config.geometry.image_w=62"),
       ["geometry.image_w=62", "multiple of 4", "60 or 64"]),
      ("n_hmap too small for the U-Net", "train.py", train("--config.geometry.n_hmap=8"),
       ["geometry.n_hmap=8", "n_hmap >= 16"]),
      ("images too small for the feature maps", "train.py",
       train("--config.geometry.image_h=4", "--config.geometry.cy=2"),
       ["geometry.image_h=4", "image_h >= 8"]),
      ("max_disp not a multiple of 4", "train.py", train("--config.geometry.max_disp=6"),
       ["geometry.max_disp=6", "multiple of 4"]),
      ("checkpoint_every 0", "train.py", train("--config.train.checkpoint_every=0"),
       ["train.checkpoint_every=0", ">= 1"]),
      ("principal point outside the image", "train.py", train("--config.geometry.cx=500"),
       ["geometry.cx=500", "inside the image", "[0, 64]"]),
      ("baseline too short for one disparity level", "train.py",
       train("--config.geometry.tx=0.0001"),
       ["tx=0.0001", "below one disparity level", "px"]),
      ("bad study row config", "reproduce.py",
       ["--config", cfg, "--study", "ablation", "--seeds", "0", "--dry_run",
        "--config.optim.lr=-1", "--out", os.path.join(f["out"], "study2")],
       ["study 'ablation'", "optim.lr=-1.0"]),
      ("bad config for data.check", "sbevnet_jax.data.check",
       ["--dataset_json", f["data"], "--config", cfg + ":huge"], ["unknown variant 'huge'"]),
      # ---- checkpoints
      ("run dir missing", "evaluate.py", ev("--ensemble", "/no/such/run"),
       ["/no/such/run", "no such run directory"]),
      ("empty run dir", "evaluate.py", ev("--ensemble", f["empty_run"]),
       [f["empty_run"], "no config.json"]),
      ("truncated checkpoint files", "evaluate.py", ev("--ensemble", f["truncated"]),
       [f["truncated_step"], "cannot be read"]),
      ("corrupted checkpoint data", "evaluate.py", ev("--ensemble", f["flipped"]),
       [f["flipped_step"], "cannot be read", "checksum"]),
      ("truncated config.json", "evaluate.py", ev("--ensemble", f["bad_config_json"]),
       [os.path.join(f["bad_config_json"], "config.json"), "not valid JSON"]),
      ("foreign run dir", "evaluate.py", ev("--ensemble", f["foreign"]),
       [os.path.join(f["foreign"], "config.json"), "not a config of this project"]),
      ("ensemble members that disagree", "evaluate.py", ev("--ensemble", f["run"], f["other_grid"]),
       ["geometry.n_hmap=16", "other_grid has geometry.n_hmap=32"]),
      ("checkpoint that does not fit its config", "predict.py",
       ["--checkpoint", f["misfit"], "--left", f["left"], "--right", f["right"],
        "--out", os.path.join(f["out"], "pred_misfit")],
       [f["misfit"], "do not fit this model", "another config"]),
      ("step that does not exist", "evaluate.py", ev("--ensemble", f["run"], "--step", "7"),
       ["no step 7", "[0]"]),
      ("export of a truncated checkpoint", "sbevnet_jax.predict.export",
       ["--checkpoint", f["truncated"], "--out", os.path.join(f["out"], "m.jax")],
       [f["truncated_step"], "cannot be read"]),
      ("probe of a missing run dir", "sbevnet_jax.probe", ["--checkpoint", "/no/such/run"],
       ["/no/such/run", "no such run directory"]),
      # ---- cameras and calibration files
      ("a degenerate camera (f = 1 px, tx = 1 um)", "predict.py",
       pred("--camera", "1,0,0,0.000001", "--camera_height", "1.5"),
       ["--camera", "disparities", "below one disparity level"]),
      ("principal point outside the images", "predict.py", pred("--camera", "22.4,500,16,0.2"),
       ["principal point", "(500, 16)", "64x32"]),
      ("non-finite camera", "predict.py", pred("--camera", "nan,32,16,0.2"),
       ["--camera", "f", "not finite"]),
      ("camera beyond max_disp", "predict.py", pred("--camera", "22.4,32,16,40"),
       ["max_disp=16", "stereo table would be empty", "disparities"]),
      ("calibration without P3", "predict.py", pred("--calib", f["calib_no_p3"]),
       [f["calib_no_p3"], "no P3 / P_rect_03 line"]),
      ("calibration with unparsable numbers", "predict.py", pred("--calib", f["calib_bad_numbers"]),
       [f["calib_bad_numbers"], "line 2", "P3", "not numbers"]),
      ("calibration file missing", "predict.py", pred("--calib", "/no/such/calib.txt"),
       ["/no/such/calib.txt", "calibration file not found"]),
      # ---- image pairs
      ("images of different sizes", "predict.py",
       ["--checkpoint", f["run"], "--left", f["left"], "--right", f["small_right"],
        "--out", os.path.join(f["out"], "pred2")],
       [f["small_right"], "64x32", "32x16", "one size"]),
      ("unreadable left image", "predict.py",
       ["--checkpoint", f["run"], "--left", f["garbage_png"], "--right", f["right"],
        "--out", os.path.join(f["out"], "pred3")],
       [f["garbage_png"], "unreadable image"]),
      ("missing right image", "predict.py",
       ["--checkpoint", f["run"], "--left", f["left"], "--right", "/no/such/right.png",
        "--out", os.path.join(f["out"], "pred4")],
       ["/no/such/right.png", "image not found"]),
      ("folders of different lengths", "predict.py",
       ["--checkpoint", f["run"], "--left_dir", f["seq_left"], "--right_dir", f["seq_right"],
        "--out", os.path.join(f["out"], "pred5")],
       [f["seq_left"], "has 2 images", "has 1"]),
      # ---- weights files
      ("weights of another architecture", "sbevnet_jax.convert_torch",
       ["--checkpoint", f["foreign_npz"], "--out", os.path.join(f["out"], "converted"),
        "--config", cfg],
       [f["foreign_npz"], "does not match"]),
      ("weights file missing", "sbevnet_jax.convert_torch",
       ["--checkpoint", "/no/such/w.pth", "--out", os.path.join(f["out"], "converted2"),
        "--config", cfg],
       ["/no/such/w.pth", "no such file"]),
  ]
  if f["pickle_pth"]:
    cases.append(("weights that need full unpickling", "sbevnet_jax.convert_torch",
                  ["--checkpoint", f["pickle_pth"], "--out", os.path.join(f["out"], "converted3"),
                   "--config", cfg],
                  [f["pickle_pth"], "refused", "--trust_pickle", "run whatever code"]))
  return cases


def _run_cases(cases, tmp, env, timeout=600):
  spec = [{"name": n, "tool": t, "args": a, "timeout": 120} for n, t, a, _ in cases]
  cases_json, results_json = os.path.join(tmp, "cases.json"), os.path.join(tmp, "results.json")
  with open(cases_json, "w") as fh:
    json.dump(spec, fh)
  proc = subprocess.run([sys.executable, RUNNER, cases_json, results_json], env=env,
                        capture_output=True, text=True, timeout=timeout, cwd=ROOT)
  assert proc.returncode == 0, proc.stderr[-3000:]
  with open(results_json) as fh:
    return {r["name"]: r for r in json.load(fh)}


def _assert_refused(name, r, words):
  err = r["stderr"]
  assert r["code"] == 2, f"{name}: exit {r['code']}\n{err[-3000:]}"
  assert "Traceback" not in err, f"{name}: traceback\n{err[-3000:]}"
  lines = err.rstrip("\n").splitlines()
  heads = [i for i, l in enumerate(lines) if ": error: " in l]
  assert len(heads) == 1, f"{name}: expected one 'error:' line\n{err[-3000:]}"
  assert len(lines) <= 6, f"{name}: stderr is more than a few lines\n{err}"
  message = "\n".join(lines[heads[0]:])
  for w in words:
    assert w in message, f"{name}: {w!r} not in the message:\n{message}"


def _verbose_cases(f):
  work = os.path.join(f["out"], "work_verbose")
  base = ["--config", f["config"], "--workdir", work, "--config.optim.batch_size=0"]
  return [("--verbose", "train.py", base + ["--verbose"], None),
          ("--verbosity=1", "train.py", base + ["--verbosity=1"], None)]


@pytest.fixture(scope="module")
def results(fx, tmp_path_factory):
  """Every case of the table and the --verbose ones, run in one subprocess."""
  return _run_cases(_cases(fx) + _verbose_cases(fx), str(tmp_path_factory.mktemp("runner")),
                    helpers.child_env())


@pytest.mark.slow
def test_every_bad_input_is_refused_with_exit_2_and_no_traceback(fx, results):
  cases = _cases(fx)
  assert len(cases) >= 25 and len({n for n, *_ in cases}) == len(cases)
  for name, _, _, words in cases:
    _assert_refused(name, results[name], words)
  # refused before any work: no training run directory was started, nothing predicted
  assert not os.path.exists(os.path.join(fx["out"], "work", "checkpoints"))
  pred = os.path.join(fx["out"], "pred")
  assert not os.path.isdir(pred) or not any(p.endswith(".png") for p in os.listdir(pred))


@pytest.mark.slow
def test_verbose_adds_the_traceback(results):
  for name in ("--verbose", "--verbosity=1"):
    r = results[name]
    assert r["code"] == 2 and "Traceback" in r["stderr"], r["stderr"][-2000:]
    assert "ConfigError" in r["stderr"]
    assert "train.py: error: config: optim.batch_size=0" in r["stderr"]


@pytest.mark.slow
def test_a_genuine_bug_keeps_its_traceback(tmp_path):
  """cli.run catches the user-error types only: any other exception is printed as usual."""
  script = tmp_path / "buggy.py"
  script.write_text(
      '"""A tool with a bug."""\nfrom absl import flags\nfrom sbevnet_jax import cli, errors\n'
      "FLAGS = flags.FlagValues()\n"
      "def main(argv):\n  if len(argv) > 1:\n    raise errors.UserInputError('bad ' + argv[1])\n"
      "  return {}['missing']\n"
      "if __name__ == '__main__':\n  cli.run(main, FLAGS, __doc__)\n")
  bug = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       env=helpers.child_env(), timeout=120)
  assert bug.returncode == 1 and "Traceback" in bug.stderr and "KeyError" in bug.stderr
  user = subprocess.run([sys.executable, str(script), "thing"], capture_output=True, text=True,
                        env=helpers.child_env(), timeout=120)
  assert user.returncode == 2 and user.stderr.strip() == "buggy.py: error: bad thing"


@pytest.mark.slow
def test_two_devices_and_batch_3_is_one_line_with_the_batches_that_work(fx):
  env = helpers.child_env()
  env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
  proc = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--config", fx["config"],
                         "--workdir", os.path.join(fx["out"], "work_2dev"),
                         "--config.optim.batch_size=3"],
                        capture_output=True, text=True, env=env, timeout=300, cwd=ROOT)
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr
  (line,) = [l for l in proc.stderr.splitlines() if "error:" in l]
  assert line == ("train.py: error: config.optim.batch_size=3 is not divisible by the 2 devices "
                  "of the data mesh; use 2 or 4 (or fewer devices)")
  assert not os.path.exists(os.path.join(fx["out"], "work_2dev", "checkpoints"))


def test_outside_paths_are_read_only_when_allowed(fx):
  from sbevnet_jax.data import authors_format as af
  with pytest.raises(af.DatasetError, match="is absolute"):
    af.load_index(fx["absolute"])
  index = af.load_index(fx["absolute"], allow_outside_paths=True)
  assert index["test"]["rgb_right"][1] == "/etc/hostname"
  assert index["test"]["rgb_right"][0].startswith(os.path.dirname(fx["absolute"]) + os.sep)
  climbs = af.load_index(fx["climbs"], allow_outside_paths=True)["train"]["rgb_left"][0]
  assert climbs == os.path.normpath(os.path.join(os.path.dirname(fx["climbs"]),
                                                 "../../../../etc/passwd"))  # the json's folder


def test_trust_pickle_loads_what_the_safe_loader_refuses(fx, tmp_path):
  if not fx["pickle_pth"]:
    pytest.skip("torch is not installed")
  import torch

  from sbevnet_jax import convert_torch, errors
  safe = str(tmp_path / "safe.pth")
  torch.save({"state_dict": {"w": torch.arange(3.0)}}, safe)
  got = convert_torch.load_state_dict(safe)                 # tensors only: weights_only=True
  np.testing.assert_array_equal(got["state_dict"]["w"], [0.0, 1.0, 2.0])
  with pytest.raises(errors.InputFileError, match="argparse.Namespace.*--trust_pickle"):
    convert_torch.load_state_dict(fx["pickle_pth"])
  trusted = convert_torch.load_state_dict(fx["pickle_pth"], trust_pickle=True)
  assert trusted["args"].lr == 0.1 and trusted["state_dict"]["w"].shape == (2,)
