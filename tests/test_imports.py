"""The package's import graph: every module imports on its own, and no two import each other.

The cycle check reads each module's imports with `ast`: those run at import time (the module
body, including its `if`/`try` blocks), and also those inside functions, so that a cycle
cannot hide behind an import deferred into a function. With no cycle,
the order in which modules are first imported cannot matter; the subprocess check then imports
every module as the first of the package (the package's modules are dropped from
`sys.modules` before each one), which is what `python -c "import sbevnet_jax.X"` does for X,
at the cost of one interpreter.
"""
import ast
import os
import subprocess
import sys

import pytest
from helpers import ROOT

PACKAGE = "sbevnet_jax"


def package_modules() -> dict[str, str]:
  """{dotted module name: file path} of every module of the package."""
  out = {}
  for dirpath, dirs, files in os.walk(os.path.join(ROOT, PACKAGE)):
    dirs[:] = sorted(d for d in dirs if d != "__pycache__")
    for f in sorted(files):
      if f.endswith(".py"):
        path = os.path.join(dirpath, f)
        name = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
        out[name[:-len(".__init__")] if name.endswith(".__init__") else name] = path
  return out


def _top_level_imports(tree: ast.Module):
  """Import statements run when the module is imported (not inside a def or a class)."""
  todo = list(tree.body)
  while todo:
    node = todo.pop()
    if isinstance(node, (ast.Import, ast.ImportFrom)):
      yield node
    elif isinstance(node, (ast.If, ast.Try, ast.With)):
      for field in ("body", "orelse", "finalbody", "handlers"):
        for child in getattr(node, field, []):
          todo.extend(child.body if isinstance(child, ast.ExceptHandler) else [child])


def _all_imports(tree: ast.Module):
  return (n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)))


def import_graph(modules: dict[str, str], top_level_only: bool = True) -> dict[str, set[str]]:
  """{module: package modules it imports}: `import a.b` needs a.b; `from a import b` needs the
  module a.b if there is one, else a (b is then one of a's attributes). Only the imports run at
  import time, or (`top_level_only=False`) every import statement of the module."""
  graph = {}
  for name, path in modules.items():
    with open(path) as f:
      tree = ast.parse(f.read(), path)
    is_pkg = path.endswith("__init__.py")
    deps = set()
    for node in (_top_level_imports(tree) if top_level_only else _all_imports(tree)):
      if isinstance(node, ast.Import):
        deps.update(a.name for a in node.names)
        continue
      base = node.module or ""
      if node.level:                                    # relative: from . / .. import
        parts = name.split(".")[:len(name.split(".")) - node.level + is_pkg]
        base = ".".join(parts + ([base] if base else []))
      for a in node.names:
        sub = f"{base}.{a.name}"
        deps.add(sub if sub in modules else base)
    graph[name] = {d for d in deps if d in modules and d != name}
  return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
  """One cycle of `graph` as [a, b, ..., a], or None."""
  state, stack = {}, []

  def visit(n):
    state[n] = "open"
    stack.append(n)
    for m in sorted(graph[n]):
      if state.get(m) == "open":
        return stack[stack.index(m):] + [m]
      if m not in state:
        found = visit(m)
        if found:
          return found
    stack.pop()
    state[n] = "done"
    return None

  for n in sorted(graph):
    if n not in state:
      found = visit(n)
      if found:
        return found
  return None


def test_the_cycle_finder_finds_a_cycle():
  assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
  assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_import_graph_reads_the_package():
  graph = import_graph(package_modules())
  inference, predictor = "sbevnet_jax.predict.inference", "sbevnet_jax.predict.predictor"
  assert "sbevnet_jax.models" in graph[inference]                  # from sbevnet_jax import models
  assert inference in graph[predictor]                             # from pkg.predict import x
  assert "sbevnet_jax.models.torch_port" in graph["sbevnet_jax.parity"]   # from pkg.models import x
  assert "sbevnet_jax.predict.cameras" not in graph[inference]


def test_the_package_has_no_import_cycle():
  cycle = find_cycle(import_graph(package_modules()))
  assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_cycle_hides_behind_an_import_inside_a_function():
  graph = import_graph(package_modules(), top_level_only=False)
  assert "sbevnet_jax.predict.inference" in graph["sbevnet_jax"]   # the lazy make_predict_fn
  cycle = find_cycle(graph)
  assert cycle is None, "import cycle through a function-level import: " + " -> ".join(cycle)


@pytest.mark.slow
def test_every_module_imports_as_the_first_of_the_package():
  names = sorted(package_modules())
  code = f"""
import importlib, sys, traceback
bad = []
for name in {names!r}:
  for k in [k for k in sys.modules if k == {PACKAGE!r} or k.startswith({PACKAGE!r} + ".")]:
    del sys.modules[k]
  try:
    importlib.import_module(name)
  except BaseException:
    bad.append(name + ": " + traceback.format_exc(limit=3))
print("\\n".join(bad) or "ALL IMPORTED")
"""
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                     timeout=600, env=env)
  assert r.returncode == 0, r.stderr[-3000:]
  assert r.stdout.strip().endswith("ALL IMPORTED"), r.stdout[-5000:]
  assert len(names) > 30                                # the walk found the package


MAX_MODULE_LINES = 600


def test_every_library_module_fits_in_600_lines_and_says_its_job():
  too_long, silent = [], []
  for folder, _, files in os.walk(os.path.join(ROOT, "sbevnet_jax")):
    for name in files:
      if name.endswith(".py"):
        path = os.path.join(folder, name)
        text = open(path).read()
        if text.count("\n") > MAX_MODULE_LINES:
          too_long.append(f"{os.path.relpath(path, ROOT)}: {text.count(chr(10))} lines")
        if name != "__init__.py" and not ast.get_docstring(ast.parse(text)):
          silent.append(os.path.relpath(path, ROOT))
  assert not too_long, too_long
  assert not silent, f"modules without a docstring saying their job: {silent}"
