"""cli: argv spelling, --help of every tool (one-line description, help and default on every
flag), the config flag; and the small CLIs (convert_torch, parity, the synthetic generator)."""
import importlib.util
import json
import os
import subprocess
import sys

import fakes
import helpers
import numpy as np
import pytest
from absl import flags
from helpers import ROOT

import predict
from sbevnet_jax import checkpoints, cli, convert_torch, models, parity
from sbevnet_jax.data import check
from sbevnet_jax.data.synthetic import __main__ as synthetic_cli
from sbevnet_jax.models import torch_port


def bench_module(name):
  """bench/NAME.py as a module (bench/ is not a package)."""
  sys.path.insert(0, os.path.join(ROOT, "bench"))
  spec = importlib.util.spec_from_file_location(f"bench_{name}",
                                                os.path.join(ROOT, "bench", f"{name}.py"))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


run_tool = helpers.run_tool
def _flags():
  fv = flags.FlagValues()
  flags.DEFINE_list("ensemble", [], "run dirs", flag_values=fv)
  flags.DEFINE_boolean("save_predictions", False, "write pictures", flag_values=fv)
  flags.DEFINE_string("out", None, "output", flag_values=fv)
  return fv


def test_normalise_argv_dashes_negated_booleans_and_space_separated_lists():
  fv = _flags()
  argv = ["e", "--ensemble", "a", "b-c", "--save-predictions", "--out", "x-y", "pos",
          "--no-save-predictions", "--left-dir=a-b", "--", "--keep-me"]
  assert cli.normalise_argv(argv, fv) == [
      "e", "--ensemble=a,b-c", "--save_predictions", "--out", "x-y", "pos",
      "--nosave_predictions", "--left_dir=a-b", "--", "--keep-me"]
  assert cli.normalise_argv(["e", "--ensemble=x,y"], fv) == ["e", "--ensemble=x,y"]
  # without FlagValues only the spelling changes
  assert cli.normalise_argv(["p", "--left-dir", "a-b", "--camera-height=1.5"]) == [
      "p", "--left_dir", "a-b", "--camera_height=1.5"]
  rest = cli.parse_flags(fv, argv[:8], "doc")
  assert fv.ensemble == ["a", "b-c"] and fv.save_predictions and fv.out == "x-y"
  assert rest == ["e", "pos"]
  fv.unparse_flags()


def test_help_text_has_a_one_line_description_and_every_default(capsys):
  fv = _flags()
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(fv, ["e", "--help"], "Evaluates things.\n\nusage:\n  e --ensemble A B\n")
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert out.splitlines()[0] == "Evaluates things." and "usage:" in out
  assert "--ensemble: run dirs (default: empty) [a list: comma- or space-separated]" in out
  assert "--[no]save_predictions: write pictures (default: false)" in out
  assert "--out: output (default: none)" in out


def test_help_into_a_reader_that_stops_early_exits_0_without_a_traceback(monkeypatch):
  read, write = os.pipe()
  os.close(read)                                   # `--help | head`: head has gone
  pipe = os.fdopen(write, "w", buffering=1)
  monkeypatch.setattr(sys, "stdout", pipe)
  try:
    with pytest.raises(SystemExit) as e:
      cli.parse_flags(_flags(), ["e", "--help"], "Evaluates things.\n" + "more\n" * 20000)
    assert e.value.code == 0
    print("later output goes nowhere", file=pipe, flush=True)   # no BrokenPipeError either
  finally:
    monkeypatch.undo()
    pipe.close()


def test_a_bad_flag_exits_naming_it(capsys):
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(_flags(), ["e", "--bogus", "1"], "doc")
  assert e.value.code == 2
  err = capsys.readouterr().err
  assert "bogus" in err and "--help" in err and err.startswith("e: error: ")


TOOLS = {"predict.py": lambda: predict, "data.check": lambda: check,
         "convert_torch": lambda: convert_torch, "parity": lambda: parity,
         "data.synthetic": lambda: synthetic_cli}
BENCH = ("speed", "datagen", "pipeline", "stage_times", "profile_ops", "bf16_forms")


@pytest.mark.parametrize("name", list(TOOLS) + [f"bench/{b}.py" for b in BENCH])
def test_every_tool_has_help_with_a_description_and_every_flag_documented(name, capsys):
  mod = TOOLS[name]() if name in TOOLS else bench_module(name[len("bench/"):-3])
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(mod.FLAGS, [name, "--help"], mod.__doc__)
  assert e.value.code == 0
  out = capsys.readouterr().out
  first = out.splitlines()[0]
  assert first and first.endswith(".") and len(first) < 100, first   # one line: what it does
  own = [n for n in mod.FLAGS if "." not in n and n not in ("flagfile", "undefok")]
  assert own, name
  for n in own:
    assert mod.FLAGS[n].help, f"{name}: --{n} has no help"
    (line,) = [l for l in out.split("\n  --") if l.startswith((n + ":", "[no]" + n + ":"))]
    assert "default" in line or "required" in line, f"{name}: --{n}: {line}"


@pytest.mark.slow
def test_help_runs_as_a_command():
  r = subprocess.run([sys.executable, "-m", "sbevnet_jax.parity", "--help"], cwd=ROOT,
                     capture_output=True, text=True, timeout=300)
  assert r.returncode == 0, r.stderr[-2000:]
  assert r.stdout.startswith("Checks numerical parity") and "--tol" in r.stdout


# ----------------------------------------------------------------------------- config flag


def test_config_flag_reads_files_with_args_run_dirs_and_overrides(tmp_path, monkeypatch, capsys):
  fv = flags.FlagValues()
  holder = cli.DEFINE_config("config", os.path.join(ROOT, "configs", "carla.py"), "config",
                             flag_values=fv)
  assert fv["config"].value.name == "carla"              # the default, loaded at definition
  argv = ["t", f"--config={ROOT}/configs/carla.py:smoke", "--config.seed=3"]
  monkeypatch.setattr(sys, "argv", argv)                  # ml_collections reads overrides there
  cli.parse_flags(fv, argv, "doc")
  assert holder.value.name == "carla_smoke" and holder.value.seed == 3
  with pytest.raises(AttributeError):                     # locked: no new fields
    holder.value.new_field = 1
  fv.unparse_flags()
  c = fakes.tiny_run_config()
  run_dir = checkpoints.save_for_inference(
      str(tmp_path / "run"), c, models.init_variables(models.build_model(c), 0, c))
  argv = ["t", f"--config={run_dir}"]
  monkeypatch.setattr(sys, "argv", argv)
  cli.parse_flags(fv, argv, "doc")
  assert holder.value.name == "tiny" and holder.value.geometry.n_hmap == 16
  fv.unparse_flags()
  argv = ["t", "--config=no/such.py"]
  monkeypatch.setattr(sys, "argv", argv)
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(fv, argv, "doc")
  err = capsys.readouterr().err
  assert e.value.code == 2 and "no/such.py" in err and "does not exist" in err


# ----------------------------------------------------------------------------- small CLIs


def test_convert_torch_cli_with_a_run_dir_config(tmp_path, capsys):
  c = fakes.tiny_run_config()
  v = models.init_variables(models.build_model(c), 0, c)
  src = checkpoints.save_for_inference(str(tmp_path / "src"), c, v)
  np.savez(tmp_path / "w.npz", **torch_port.flax_to_torch(v))
  out = str(tmp_path / "out")
  assert run_tool(convert_torch, "--checkpoint", str(tmp_path / "w.npz"), "--out", out,
                  "--config", src) == 0
  assert f"wrote {out} (tiny, variant full)" in capsys.readouterr().out
  config2, v2 = checkpoints.restore_for_inference(out)
  assert config2.geometry.n_hmap == 16
  np.testing.assert_array_equal(v2["params"]["bev_seg_head"]["classify_seg"]["kernel"],
                                v["params"]["bev_seg_head"]["classify_seg"]["kernel"])
  assert run_tool(convert_torch, "--checkpoint", str(tmp_path / "missing.npz"), "--out", out,
                  "--config", src) == 2
  assert "missing.npz: no such file" in capsys.readouterr().err
  assert run_tool(convert_torch, "--checkpoint", str(tmp_path / "w.npz")) == 2      # no --out


def test_parity_cli_refuses_a_missing_fixture(tmp_path, capsys):
  assert run_tool(parity, "--fixture", str(tmp_path)) == 2
  assert "fixture.json: not found" in capsys.readouterr().err
  assert run_tool(parity) == 2


def test_synthetic_generator_cli(tmp_path, capsys):
  out = tmp_path / "syn"
  assert run_tool(synthetic_cli, "--out", str(out), "--num_train", "1", "--num_test", "1",
                  "--size", "32x24", "--n_hmap", "8", "--workers", "0", "--noprogress",
                  "--supersample", "1") == 0
  rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert rec["dataset_json"] == str(out / "dataset.json") and rec["num_train"] == 1
  index = json.loads((out / "dataset.json").read_text())
  assert len(index["train"]["rgb_left"]) == 1 and len(index["test"]["top_seg"]) == 1
  assert run_tool(synthetic_cli) == 2                     # --out is required
  assert run_tool(synthetic_cli, "--out", str(out), "--size", "32") == 2
  assert "--size='32': expected WxH" in capsys.readouterr().err


@pytest.mark.parametrize("module, old, new", [("sbevnet_jax.predict.export", "batch", "batch_size"),
                                              ("reproduce", "probe_steps", "steps"),
                                              ("bench.speed", "json", "out")])
def test_an_old_flag_name_is_refused_naming_the_new_one(module, old, new, capsys):
  import importlib
  import sys
  sys.path.insert(0, os.path.join(ROOT, "bench"))
  try:
    tool = importlib.import_module(module)
  finally:
    sys.path.remove(os.path.join(ROOT, "bench"))
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(tool.FLAGS, ["tool", f"--{old}=2"], tool.__doc__)
  assert e.value.code == 2
  assert f"--{old} is now --{new}" in capsys.readouterr().err
  assert old not in tool.FLAGS and new in tool.FLAGS
