"""Runs many command-line invocations of the project's tools in one process, each exactly as
`python TOOL ARGS` would (the tool's `__main__` code: `cli.run(main, FLAGS, __doc__)`), and
records each one's exit status, stdout and stderr (captured at the file-descriptor level, so
absl logging, warnings and tracebacks are all seen).

    python tests/cli_cases.py CASES.json RESULTS.json

CASES.json: [{"name": ..., "tool": "train.py" | "sbevnet_jax.data.check" | ..., "args": [...],
"cwd": optional, "env": optional {VAR: value}, "timeout": optional seconds}, ...]. A tool that
ends in .py is a script of the repository root; anything else a module (`python -m`).
One process for all cases: the interpreter, jax and the project are imported once, which is
what keeps a table of dozens of refused inputs fast. Each case's tool module is executed
afresh (new FlagValues), like a new process would.
"""
import contextlib
import json
import os
import runpy
import signal
import sys
import tempfile
import time
import traceback

from helpers import ROOT


class CaseTimeout(BaseException):
  pass


def _alarm(signum, frame):
  raise CaseTimeout()


@contextlib.contextmanager
def _captured():
  """Redirects fds 1 and 2 into temporary files; yields a dict filled on exit."""
  out = {}
  files = [tempfile.TemporaryFile(mode="w+b") for _ in range(2)]
  sys.stdout.flush()
  sys.stderr.flush()
  saved = [os.dup(1), os.dup(2)]
  os.dup2(files[0].fileno(), 1)
  os.dup2(files[1].fileno(), 2)
  try:
    yield out
  finally:
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(saved[0], 1)
    os.dup2(saved[1], 2)
    for fd in saved:
      os.close(fd)
    for key, f in zip(("stdout", "stderr"), files):
      f.seek(0)
      out[key] = f.read().decode("utf-8", "replace")
      f.close()


def run_case(case: dict) -> dict:
  tool, args = case["tool"], list(case.get("args", []))
  env = case.get("env", {}) or {}
  old_env = {k: os.environ.get(k) for k in env}
  old_cwd, old_argv = os.getcwd(), sys.argv
  code, t0 = None, time.time()
  with _captured() as out:
    try:
      os.environ.update({k: str(v) for k, v in env.items()})
      os.chdir(case.get("cwd") or ROOT)
      signal.signal(signal.SIGALRM, _alarm)
      signal.alarm(int(case.get("timeout", 120)))
      try:
        if tool.endswith(".py"):
          path = os.path.join(ROOT, tool)
          sys.argv = [path] + args
          runpy.run_path(path, run_name="__main__")
        else:
          sys.argv = [tool] + args
          runpy.run_module(tool, run_name="__main__", alter_sys=True)
        code = 0
      except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if e.code is not None and not isinstance(e.code, int):
          print(e.code, file=sys.stderr)
      except CaseTimeout:
        code = "timeout"
      except BaseException:  # noqa: BLE001  (what the interpreter would print, then exit 1)
        traceback.print_exc()
        code = 1
      finally:
        signal.alarm(0)
    finally:
      sys.argv = old_argv
      os.chdir(old_cwd)
      for k, v in old_env.items():
        if v is None:
          os.environ.pop(k, None)
        else:
          os.environ[k] = v
  return {"name": case["name"], "code": code, "stdout": out["stdout"], "stderr": out["stderr"],
          "seconds": round(time.time() - t0, 3)}


def main(cases_path: str, results_path: str) -> None:
  sys.path[:0] = [ROOT]
  with open(cases_path) as f:
    cases = json.load(f)
  results = []
  for case in cases:
    results.append(run_case(case))
    with open(results_path, "w") as f:         # written after every case: a hang shows where
      json.dump(results, f, indent=1)


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2])
