"""What every command-line tool of the project shares: argv spelling, --help, config flags.

    FLAGS = flags.FlagValues()                     # each tool has its own flags
    flags.DEFINE_string("out", "out/x", "output directory", flag_values=FLAGS)
    CONFIG = cli.DEFINE_config("config", "configs/carla.py", "model config", flag_values=FLAGS)
    ...
    if __name__ == "__main__":
      cli.run(main, FLAGS, __doc__)                # main(argv) -> exit status

* One way to say each thing: flag names are spelled with underscores (`--save_predictions`;
  dashes are read the same, `normalise_argv`, but no help text or doc uses them); a tool that
  reads one run directory takes `--checkpoint DIR`, one that reads a dataset `--dataset_json
  PATH` (`DEFINE_dataset_json`), one that writes `--out`; no tool takes positional arguments.
* `normalise_argv(argv, flag_values)`: dashes in flag names become underscores (`--no-x` is
  `--nox` for a boolean x), and a list flag takes space-separated values (`--ensemble a b c`
  = `--ensemble=a,b,c`). Values are left alone.
* `help_text(flag_values, doc)`: the tool's one-line description (the first line of `doc`),
  the rest of `doc` (usage), then every flag with its help and its default.
* `parse_flags(flag_values, argv, doc)`: prints that help and exits on --help / -h; parses the
  tool's flags, then absl's own (--verbosity, ...) on what is left; returns the positional
  arguments (argv[0] first). A bad flag exits with status 2 and `PROG: error: ...` naming it
  (PROG: the script's file name, or the module's dotted name for `python -m`).
  `run(main, flag_values, doc)` is `absl.app.run` with it, and turns a bad input
  (`errors.UserInputError`: a dataset, config, checkpoint, camera, ... that cannot be used;
  or an `app.UsageError`) into `PROG: error: MESSAGE` on stderr and exit status 2, with no
  traceback unless `--verbose` (or absl's `--verbosity=1`) is given. Any other exception is a
  bug and keeps its traceback.
* `DEFINE_config(name, default, help, flag_values)`: a config flag read by
  `config_lib.load_config` (`configs/x.py[:arg]` or a run directory), with ml_collections'
  field overrides (`--config.seed=3`).
* `DEFINE_dataset_json(help, flag_values, config=...)`: the `--dataset_json` flag; with
  `config` (the name of a config flag) its value replaces that config's `data.dataset_json`
  when the flags are parsed (as `--config.data.dataset_json=...` would).
"""
from __future__ import annotations

import functools
import os
import sys
import textwrap
import traceback
import weakref
from collections.abc import Callable, Sequence

from absl import app, flags
from ml_collections import config_flags

from sbevnet_jax import config_lib, errors, host_malloc

HELP_ARGS = ("--help", "-h", "-?", "--helpshort", "--helpfull")


def _flag(flag_values: flags.FlagValues | None, name: str):
  return flag_values[name] if flag_values is not None and name in flag_values else None


def normalise_argv(argv: Sequence[str], flag_values: flags.FlagValues | None = None) -> list[str]:
  """Rewrites argv into absl's spelling (argv[0] is kept as is).

  `--left-dir X` -> `--left_dir X`; `--no-save-probs` -> `--nosave_probs` for a boolean flag
  of `flag_values`; `--ensemble a b c` -> `--ensemble=a,b,c` for a list flag of `flag_values`
  (the values run up to the next argument that starts with '-'). Everything after a bare `--`
  is left alone.
  """
  out, i = [argv[0]], 1
  while i < len(argv):
    arg = argv[i]
    if arg == "--":
      out.extend(argv[i:])
      break
    if not (arg.startswith("--") and len(arg) > 2):
      out.append(arg)
      i += 1
      continue
    name, eq, value = arg[2:].partition("=")
    name = name.replace("-", "_")
    if name.startswith("no_") and getattr(_flag(flag_values, name[3:]), "boolean", False):
      name = "no" + name[3:]
    flag = _flag(flag_values, name)
    if not eq and flag is not None and isinstance(flag.parser, flags.BaseListParser):
      j = i + 1
      while j < len(argv) and not argv[j].startswith("-"):
        j += 1
      if j > i + 1:
        out.append(f"--{name}=" + ",".join(argv[i + 1:j]))
        i = j
        continue
    out.append("--" + name + eq + value)
    i += 1
  return out


def _default_text(flag) -> str:
  if flag.boolean:
    return "true" if flag.default else "false"
  if flag.default is None:
    return "none"
  if isinstance(flag.default, (list, tuple)):
    return ",".join(str(v) for v in flag.default) or "empty"
  return str(flag.default_as_str if flag.default_as_str is not None else flag.default).strip("'")


def flag_lines(flag_values: flags.FlagValues) -> list[str]:
  """One entry per flag of `flag_values` (sorted): `--name: help (default: X)`; a help text
  that already states its default ('default' in it) or says 'required' gets none."""
  lines = []
  for name in sorted(flag_values):
    flag = flag_values[name]
    if name in ("flagfile", "undefok") or "." in name:     # absl's own, config overrides
      continue
    if name != flag.name:                                   # a short alias
      continue
    head = f"--[no]{name}" if flag.boolean else f"--{name}"
    text = flag.help or ""                  # absl puts an enum's values at its start
    if not any(w in text.lower() for w in ("default", "required")):
      text += f" (default: {_default_text(flag)})"
    if isinstance(flag.parser, flags.BaseListParser):
      text += " [a list: comma- or space-separated]"
    lines.append(textwrap.fill(f"{head}: {text}", width=96, initial_indent="  ",
                               subsequent_indent="      "))
  return lines


def help_text(flag_values: flags.FlagValues, doc: str) -> str:
  """The tool's --help: the first line of `doc` (what the tool does), the rest of `doc`, the
  flags (`flag_lines`)."""
  doc = (doc or "").strip("\n")
  first, _, rest = doc.partition("\n")
  parts = [first.strip()]
  if rest.strip():
    parts.append(textwrap.dedent(rest).strip("\n"))
  parts.append("flags (--noNAME turns a boolean off):\n" + "\n".join(flag_lines(flag_values)))
  return "\n\n".join(parts) + "\n"


def _print_help(text: str) -> None:
  """Prints `text` and exits 0, also when the reader stops early (`--help | head`): the rest
  of the output goes nowhere instead of a BrokenPipeError traceback."""
  try:
    print(text)
    sys.stdout.flush()
  except BrokenPipeError:
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
  sys.exit(0)


# Flags that were renamed so that every tool spells a thing one way: old name -> new name. A
# tool that has the new flag (and not the old) refuses the old one, naming the new.
RENAMED = {"batch": "batch_size", "json": "out", "probe_steps": "steps"}


def renamed_flag(argv: Sequence[str], flag_values: flags.FlagValues) -> str | None:
  """The refusal of the first old flag name in `argv` (`RENAMED`) that `flag_values` knows
  under its new name, or None."""
  for arg in argv[1:]:
    if arg == "--":
      break
    name = arg[2:].partition("=")[0] if arg.startswith("--") else ""
    new = RENAMED.get(name)
    if new and name not in flag_values and new in flag_values:
      return f"--{name} is now --{new} (every tool spells it --{new})"
  return None


def parse_flags(flag_values: flags.FlagValues, argv: Sequence[str], doc: str) -> list[str]:
  """--help / -h: prints `help_text` and exits 0. Else parses the tool's flags (any order),
  then absl's global flags on the rest; returns the positional arguments with argv[0] first.
  A bad flag (or a config flag that cannot be loaded) exits with status 2 and a message
  naming it."""
  global _VERBOSE
  argv = normalise_argv(list(argv), flag_values)
  if any(a in HELP_ARGS for a in argv[1:]):
    _print_help(help_text(flag_values, doc))
  old = renamed_flag(argv, flag_values)
  if old:
    print(f"{_prog(argv)}: error: {old}\nPass --help to see the flags.", file=sys.stderr)
    sys.exit(2)
  try:
    rest = flag_values(argv, known_only=True)
    rest = flags.FLAGS(rest)
    _apply_dataset_json(flag_values)
  except flags.Error as e:
    print(f"{_prog(argv)}: error: {e}\nPass --help to see the flags.", file=sys.stderr)
    sys.exit(2)
  own = _flag(flag_values, "verbose")
  _VERBOSE = bool(own is not None and own.value) or flags.FLAGS["verbosity"].value >= 1
  return rest


_VERBOSE = False          # --verbose or --verbosity >= 1 as parsed (tools reset the verbosity)


_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


def prog_name(path: str) -> str:
  """The name a refusal starts with: a script's file name (`train.py`), or the dotted module
  name of a file of this package run with `python -m` (`sbevnet_jax.predict.export`)."""
  full = os.path.abspath(path)
  if full.startswith(_PACKAGE_DIR + os.sep) and full.endswith(".py"):
    rel = os.path.relpath(full[:-3], os.path.dirname(_PACKAGE_DIR)).split(os.sep)
    return ".".join(rel[:-1] if rel[-1] == "__main__" else rel)
  return os.path.basename(path)


def _prog(argv: Sequence[str]) -> str:
  return prog_name(argv[0]) if argv and argv[0] else "sbevnet_jax"


def guard(main: Callable[[list[str]], int | None]) -> Callable[[list[str]], int | None]:
  """`main` with bad inputs (`errors.UserInputError`, `app.UsageError`) turned into one
  message on stderr and exit status 2 (what `run` does; also for calling a main in-process)."""

  @functools.wraps(main)
  def guarded(argv):
    try:
      return main(argv)
    except (errors.UserInputError, app.UsageError) as e:
      sys.stdout.flush()
      if _VERBOSE:
        traceback.print_exc()
      hint = " (pass --help to see the flags)" if isinstance(e, app.UsageError) else ""
      print(f"{_prog(argv)}: error: {e}{hint}", file=sys.stderr)
      sys.stderr.flush()
      return 2

  return guarded


def run(main: Callable[[list[str]], int | None], flag_values: flags.FlagValues, doc: str,
        argv: Sequence[str] | None = None):
  """`absl.app.run(main)` with the tool's own flags (`parse_flags`) and a `--verbose` flag;
  main's return value is the exit status. An `errors.UserInputError` (or `app.UsageError`)
  from main prints `PROG: error: MESSAGE` on stderr and exits 2; `--verbose` (or
  `--verbosity=1`) prints its traceback first. Called with the process's own argv (`argv`
  None), the process first re-executes itself with tcmalloc preloaded when that is installed
  (`host_malloc.reexec_with_tcmalloc`; SBEVNET_MALLOC=system opts out)."""
  if argv is None:
    host_malloc.reexec_with_tcmalloc()     # once, before any work: see host_malloc
  if "verbose" not in flag_values:
    flags.DEFINE_boolean("verbose", False, "on a refused input also print the Python "
                         "traceback (as --verbosity=1 does)", flag_values=flag_values)
  app.run(guard(main), argv=list(sys.argv if argv is None else argv),
          flags_parser=functools.partial(parse_flags, flag_values, doc=doc))


class _ConfigSpecParser(flags.ArgumentParser):
  """Reads `--config` with `config_lib.load_config` (a file[:arg] or a run directory); put
  in place of the file parser of ml_collections' config flag, whose overrides then apply."""

  def __init__(self, lock_config: bool = True):
    self.lock = lock_config

  def parse(self, argument):
    config = config_lib.load_config(argument)
    if self.lock:
      config.lock()
    return config

  def flag_type(self):
    return "config object"


def DEFINE_config(name: str, default: str | None, help_string: str,   # noqa: N802 (absl style)
                  flag_values: flags.FlagValues = flags.FLAGS,
                  lock_config: bool = True) -> flags.FlagHolder:
  """A config flag: `--NAME=configs/x.py[:arg]` or `--NAME=RUN_DIR` (`config_lib.load_config`),
  fields overridable as `--NAME.section.field=value` (ml_collections' config_flags).
  `default` is loaded when the flag is not given (so make it a path that exists where the
  tool runs, or None)."""
  holder = config_flags.DEFINE_config_file(name, None, help_string, flag_values=flag_values,
                                           lock_config=lock_config)
  flag_values[name].parser = _ConfigSpecParser(lock_config)
  if default is not None:
    flag_values.set_default(name, default)
  return holder


_DATASET_CONFIG: weakref.WeakKeyDictionary[flags.FlagValues, str] = weakref.WeakKeyDictionary()


def DEFINE_dataset_json(help_string: str,  # noqa: N802 (absl style)
                        flag_values: flags.FlagValues = flags.FLAGS,
                        config: str | None = None) -> flags.FlagHolder:
  """The `--dataset_json PATH` flag of every tool that reads a dataset. With `config` (the name
  of a config flag of `flag_values`) a given value replaces that config's `data.dataset_json`
  when the flags are parsed; giving it and `--CONFIG.data.dataset_json` is refused."""
  holder = flags.DEFINE_string("dataset_json", None, help_string, flag_values=flag_values)
  if config is not None:
    _DATASET_CONFIG[flag_values] = config
  return holder


def _apply_dataset_json(flag_values: flags.FlagValues) -> None:
  name = _DATASET_CONFIG.get(flag_values)
  if name is None or not flag_values["dataset_json"].present:
    return
  override = _flag(flag_values, f"{name}.data.dataset_json")
  if override is not None and override.present:
    raise flags.Error(f"--dataset_json and --{name}.data.dataset_json say the same thing: "
                      "give --dataset_json alone")
  flag_values[name].value.data.dataset_json = flag_values["dataset_json"].value
