"""One way to say each thing on every command line of the project.

Every tool's --help (its flags and doc, called in-process) and three bad invocations of each
(an unexpected positional argument, an unknown flag, a missing required input), checked for
the project's forms: a tool that reads a trained model (one run directory, or the authors'
PyTorch checkpoint) takes --checkpoint, one that reads a dataset --dataset_json, one that
writes --out; no tool takes positional arguments; flag names and usage lines are
spelled with underscores; help texts are lower case, without a final period, with
"(default: X)"; every refusal is one `PROG: error: ...` line (PROG: the script's file name, or
the module's dotted name for `python -m`). The command lines the README and docs/ show are
checked against the flags of their tool. One test runs two refusals as real processes.
"""
import glob
import importlib
import importlib.util
import os
import re
import subprocess
import sys

import pytest
from helpers import ROOT

from sbevnet_jax import cli, config_lib


def _script(path):
  """A script of the repository (tools/x.py) as a module."""
  name = "cli_forms_" + os.path.basename(path)[:-3]
  if name not in sys.modules:
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, path))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    sys.modules[name] = mod
  return sys.modules[name]


# tool -> (module, what a refusal starts with, a missing required input: args, words)
TOOLS = {
    "train.py": ("train", "train.py", None),
    "evaluate.py": ("evaluate", "evaluate.py", ([], "--checkpoint DIR")),
    "predict.py": ("predict", "predict.py", ([], "--checkpoint DIR")),
    "reproduce.py": ("reproduce", "reproduce.py", ([], "--study")),
    "sbevnet_jax.predict.export": ("sbevnet_jax.predict.export", None, ([], "--checkpoint DIR")),
    "sbevnet_jax.probe": ("sbevnet_jax.probe", None, ([], "--checkpoint DIR")),
    "sbevnet_jax.convert_torch": ("sbevnet_jax.convert_torch", None, ([], "--checkpoint IN.pth")),
    "sbevnet_jax.data.check": ("sbevnet_jax.data.check", None, ([], "--dataset_json PATH")),
    "sbevnet_jax.parity": ("sbevnet_jax.parity", None, ([], "--fixture DIR")),
    "sbevnet_jax.data.synthetic": ("sbevnet_jax.data.synthetic.__main__", None,
                                   ([], "--out DIR")),
    "sbevnet_jax.data.proxy_disparity": ("sbevnet_jax.data.proxy_disparity", None, None),
    "tools/kill_test.py": ("tools/kill_test.py", "kill_test.py", None),
    "tools/ship_checkpoint.py": ("tools/ship_checkpoint.py", "ship_checkpoint.py",
                                 ([], "--checkpoint DIR")),
}
# a trained model to read: a run directory, or the authors' PyTorch checkpoint (convert_torch)
READS_A_CHECKPOINT = ("evaluate.py", "predict.py", "sbevnet_jax.predict.export",
                      "sbevnet_jax.probe", "tools/ship_checkpoint.py", "sbevnet_jax.convert_torch")
READS_A_DATASET = ("train.py", "evaluate.py", "reproduce.py", "sbevnet_jax.probe",
                   "sbevnet_jax.data.check", "sbevnet_jax.data.proxy_disparity")
GLOBAL_FLAGS = ("help", "helpfull", "helpshort", "verbose", "verbosity", "flagfile")
# argparse, not absl: its --help and refusals are argparse's own
ARGPARSE_TOOLS = {"tools/readme_tables.py": "readme_tables.py",
                  "tools/geometry_slips.py": "geometry_slips.py"}


def tool_module(name):
  path = TOOLS[name][0]
  return _script(path) if path.endswith(".py") else importlib.import_module(path)


def argv0(name):
  mod = tool_module(name)
  return os.path.join(ROOT, name) if name.endswith(".py") and "/" not in name else mod.__file__


def prog(name):
  return TOOLS[name][1] or name


def own_flags(mod):
  return [n for n in mod.FLAGS if "." not in n and n not in ("flagfile", "undefok")
          and mod.FLAGS[n].name == n]


def invoke(name, args, capsys):
  """`python TOOL ARGS` in-process: its flags parsed (then reset), its main guarded as
  cli.run guards it. Returns (exit status, stdout, stderr)."""
  mod = tool_module(name)
  code = None
  try:
    rest = cli.parse_flags(mod.FLAGS, [argv0(name), *args], mod.__doc__)
    code = cli.guard(mod.main)(rest)
  except SystemExit as e:
    code = e.code
  finally:
    mod.FLAGS.unparse_flags()
  out = capsys.readouterr()
  return code, out.out, out.err


@pytest.fixture(autouse=True)
def _at_the_root(monkeypatch):
  monkeypatch.chdir(ROOT)               # the tools' default configs are relative paths


# ----------------------------------------------------------------------------- help texts


def help_style_problems(text: str) -> list[str]:
  """What breaks the help-text style in one flag's help."""
  text = re.sub(r"^<[^>]*>: ", "", text or "")        # absl puts an enum's values first
  bad = []
  if not text:
    return ["no help"]
  first = text.split()[0]
  if text[0].isupper() and not any(c.isupper() or c.isdigit() for c in first[1:]):
    bad.append("starts with a capital (help texts are lower case)")
  if text.rstrip().endswith("."):
    bad.append("ends with a period")
  for m in re.finditer(r"\bdefault\b", text):
    if text[m.end():m.end() + 2] != ": ":
      bad.append(f"'default' not as '(default: X)' at {text[max(0, m.start() - 10):m.end() + 8]!r}")
  if "required" in text and not text.endswith("; required"):
    bad.append("'required' not as '...; required' at the end")
  if re.search(r"--[a-z0-9]+-[a-z]", text):
    bad.append("a flag spelled with dashes")
  return bad


def test_help_style_rules_catch_the_old_forms():
  assert help_style_problems("Which study: a, b.") == [
      "starts with a capital (help texts are lower case)", "ends with a period"]
  assert help_style_problems("BEV cells per side (default 48)")[0].startswith("'default' not")
  assert help_style_problems("progress bar (--no-progress: off)") == [
      "a flag spelled with dashes"]
  assert help_style_problems("KITTI-style calibration file") == []
  assert help_style_problems("<auto|compute>: auto: use a stored IPM (default: auto)") == []
  assert help_style_problems("output folder; required") == []


@pytest.mark.parametrize("name", list(TOOLS))
def test_help_has_one_style(name, capsys):
  mod = tool_module(name)
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(mod.FLAGS, [argv0(name), "--help"], mod.__doc__)
  assert e.value.code == 0
  out = capsys.readouterr().out
  first = out.splitlines()[0]
  assert first.endswith(".") and len(first) < 100, first          # one line: what it does
  assert not re.findall(r"(?<![\w-])--(?:no)?[a-z0-9]+-[a-z0-9]", out), (
      f"{name}: a flag spelled with dashes in --help")
  assert "dashes" not in out.lower(), name
  problems = {n: help_style_problems(mod.FLAGS[n].help) for n in own_flags(mod)}
  assert not {n: p for n, p in problems.items() if p}, f"{name}: {problems}"
  entries = [e.replace("\n      ", " ") for e in out.split("\n  --")[1:]]
  for n in own_flags(mod):
    (line,) = [e for e in entries if e.startswith((n + ":", "[no]" + n + ":"))]
    line = line.replace(" [a list: comma- or space-separated]", "")
    assert "default: " in line or line.endswith("; required"), f"{name}: --{n}: {line}"


@pytest.mark.parametrize("name", list(TOOLS))
def test_one_flag_for_a_run_directory_and_one_for_a_dataset(name):
  names = set(own_flags(tool_module(name)))
  assert not names & {"run", "run_dir", "ckpt", "model_dir", "checkpoint_dir", "weights_dir"}
  if name in READS_A_CHECKPOINT:
    assert "checkpoint" in names, name
  if name in READS_A_DATASET:
    assert "dataset_json" in names, name
  assert not {n for n in names if "dataset" in n} - {"dataset_json"}, name
  assert all("-" not in n for n in names)


def test_dataset_json_overrides_the_config_of_train_and_reproduce(tmp_path):
  for name in ("train.py", "reproduce.py"):
    mod = tool_module(name)
    cli.parse_flags(mod.FLAGS, [name, f"--dataset_json={tmp_path}/d.json"], mod.__doc__)
    try:
      assert mod.FLAGS.config.data.dataset_json == f"{tmp_path}/d.json", name
    finally:
      mod.FLAGS.unparse_flags()


# ----------------------------------------------------------------------------- refusals


def assert_one_error_line(name, code, err, *words):
  assert code == 2, f"{name}: exit {code}\n{err}"
  assert "Traceback" not in err, err
  heads = [l for l in err.splitlines() if ": error: " in l]
  assert len(heads) == 1, f"{name}: {err}"
  assert heads[0].startswith(f"{prog(name)}: error: "), heads[0]
  for w in words:
    assert w in heads[0], f"{name}: {w!r} not in {heads[0]!r}"


@pytest.mark.parametrize("name", list(TOOLS))
def test_every_refusal_is_prog_error(name, capsys):
  code, _, err = invoke(name, ["stray_argument"], capsys)
  assert_one_error_line(name, code, err, "unexpected arguments", "stray_argument")
  code, _, err = invoke(name, ["--no_such_flag=1"], capsys)
  assert_one_error_line(name, code, err, "no_such_flag")
  missing = TOOLS[name][2]
  if missing is not None:
    code, out, err = invoke(name, missing[0], capsys)
    assert_one_error_line(name, code, err, missing[1])
    assert not out.strip(), f"{name} worked before refusing: {out}"


def test_prog_is_the_script_or_the_dotted_module():
  assert cli.prog_name(os.path.join(ROOT, "train.py")) == "train.py"
  assert cli.prog_name(os.path.join(ROOT, "sbevnet_jax", "predict", "export.py")) == (
      "sbevnet_jax.predict.export")
  assert cli.prog_name(os.path.join(ROOT, "sbevnet_jax", "data", "synthetic", "__main__.py")) == (
      "sbevnet_jax.data.synthetic")
  assert cli.prog_name("tool") == "tool"


@pytest.mark.parametrize("name", list(ARGPARSE_TOOLS))
def test_argparse_tools_refuse_in_the_same_form(name, capsys, monkeypatch):
  mod = _script(name)
  monkeypatch.setattr(sys, "argv", [os.path.join(ROOT, name)])
  with pytest.raises(SystemExit) as e:
    mod.main(["--no_such_flag"])
  err = capsys.readouterr().err
  assert e.value.code == 2 and f"{ARGPARSE_TOOLS[name]}: error: " in err
  with pytest.raises(SystemExit) as e:
    mod.main(["--help"])
  out = capsys.readouterr().out
  assert e.value.code == 0 and not re.findall(r"--[a-z0-9]+-[a-z]", out)


@pytest.mark.slow
def test_refusals_of_real_processes():
  """Two refusals as `python -m` and as a script really print them (a child process each)."""
  env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
  for cmd, head in (([sys.executable, "-m", "sbevnet_jax.predict.export", "--batch_size=-1",
                      "--checkpoint=x"], "sbevnet_jax.predict.export: error: --batch_size=-1"),
                    ([sys.executable, "evaluate.py", "stray"],
                     "evaluate.py: error: unexpected arguments ['stray']")):
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    (line,) = [l for l in r.stderr.splitlines() if ": error: " in l]
    assert line.startswith(head), line


# ----------------------------------------------------------------------------- the docs

DOC_TOOLS = {**{n: n for n in TOOLS if n.endswith(".py")},
             **{f"-m {n}": n for n in TOOLS if not n.endswith(".py")}}
# the benchmarks' command lines in the docs are checked against their flags too
BENCH_TOOLS = {f"bench/{os.path.basename(p)}": f"bench/{os.path.basename(p)}"
               for p in glob.glob(os.path.join(ROOT, "bench", "*.py"))
               if "flags.FlagValues()" in open(p).read()}
COMMAND = re.compile(r"python3? (-m [\w.]+|[\w/]+\.py)")


def doc_tool_flags(tool):
  """The FlagValues of a documented tool (a tool of TOOLS, or a benchmark script)."""
  if tool in BENCH_TOOLS:
    bench = os.path.join(ROOT, "bench")
    if bench not in sys.path:
      sys.path.insert(0, bench)                # bench scripts import bench/common.py
    return _script(BENCH_TOOLS[tool]).FLAGS
  return tool_module(DOC_TOOLS[tool]).FLAGS


def documented_commands():
  """(file, line number, tool, the command's text) of every command line of a tool in the
  README and docs/ (code blocks, continuation lines joined; inline code)."""
  out = []
  for path in [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(ROOT, "docs",
                                                                                 "*.md"))):
    lines = open(path).read().splitlines()
    i = 0
    while i < len(lines):
      start, text = i, lines[i]
      while text.endswith("\\") and i + 1 < len(lines):
        i += 1
        text = text[:-1] + " " + lines[i]
      i += 1
      for m in COMMAND.finditer(text):
        tool = m.group(1)
        if tool.startswith("-m ") and not tool.startswith("-m sbevnet_jax"):
          continue
        if tool.startswith("-m ") or tool in DOC_TOOLS or tool in BENCH_TOOLS:
          rest = re.split(r"`|\s#|\s\|", text[m.end():])[0]
          out.append((os.path.relpath(path, ROOT), start + 1, tool, rest))
  return out


def test_documented_command_lines_use_their_tools_flags():
  cmds = documented_commands()
  assert len(cmds) > 30
  assert {t for _, _, t, _ in cmds} & set(BENCH_TOOLS)        # the benchmarks are read too
  fields = config_lib.base_config().to_dict()
  bad = []
  for path, line, tool, rest in cmds:
    where = f"{path}:{line}: python {tool}{rest}"
    if tool not in DOC_TOOLS and tool not in BENCH_TOOLS:
      bad.append(f"{where}: no such tool")
      continue
    fv = doc_tool_flags(tool)
    for field in re.findall(r"--config\.([A-Za-z][\w.]*)", rest):
      if config_lib.get_path(fields, field.rstrip("."), KeyError) is KeyError:
        bad.append(f"{where}: --config.{field}: no such config field")
    first = rest.split()[0] if rest.split() else ""
    if first and not first.startswith(("--", "[", "\\", "...", "$", "<", ">", "&", ";", ")")):
      bad.append(f"{where}: a positional argument {first!r}")
    for name in re.findall(r"(?<![\w-])--([A-Za-z][\w.-]*)", rest):
      name = name.rstrip(".,;:)")
      if name.startswith("config.") or name in GLOBAL_FLAGS:
        continue
      plain = name[2:] if name.startswith("no") and name[2:] in fv else name
      if "-" in name or plain not in fv:
        bad.append(f"{where}: --{name}")
  assert not bad, "\n".join(bad)


@pytest.mark.slow
def test_exports_default_outside_the_source_tree():
  from sbevnet_jax.predict import export
  out = export.FLAGS["out"].default
  r = subprocess.run(["git", "check-ignore", "-q", out], cwd=ROOT)
  assert r.returncode == 0, f"the default export {out} is not ignored by git"
  r = subprocess.run(["git", "check-ignore", "-q", "model.jax"], cwd=ROOT)
  assert r.returncode == 0, "an export written as model.jax into the root is not ignored"


def test_documented_argparse_command_lines_parse():
  """The README's and docs' command lines of the argparse tools parse with their parsers."""
  seen = 0
  for path in [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(ROOT, "docs",
                                                                                 "*.md"))):
    for text in open(path).read().splitlines():
      for name in ARGPARSE_TOOLS:
        m = re.search(rf"python3? {re.escape(name)}((?: --[\w=./:-]+| \[--[\w=./:.-]+\])*)", text)
        if m:
          args = [a.strip("[]") for a in m.group(1).split()]
          mod = _script(name)
          parser = getattr(mod, "parser", None)
          if parser is None:
            continue
          parser().parse_args(args)
          seen += 1
  assert seen >= 1
