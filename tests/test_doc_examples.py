"""The examples of the README and docs/ run as written: each page's Python blocks, in order,
against the shipped model (a block that starts with "# after `COMMAND`" runs that command
first), and the README's minimal dataset.json reads. Their command lines are parsed by their
tools' flags in test_cli_forms.py."""
import json
import os
import re
import shlex
import subprocess
import sys

import fakes
import pytest
from helpers import ROOT, child_env

from sbevnet_jax import geometry
from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data.synthetic import writer

README = os.path.join(ROOT, "README.md")
PAGES = ["README.md"] + sorted(os.path.join("docs", f)
                               for f in os.listdir(os.path.join(ROOT, "docs")) if f.endswith(".md"))
AFTER = re.compile(r"^# after `(.+)`$")


def blocks(path: str, lang: str) -> list[tuple[int, str]]:
  """(first line number, text) of every ```lang fenced block of `path`."""
  out, cur, start = [], None, 0
  with open(path) as f:
    for i, line in enumerate(f, 1):
      if cur is None and line.rstrip() == f"```{lang}":
        cur, start = [], i + 1
      elif cur is not None and line.rstrip() == "```":
        out.append((start, "".join(cur)))
        cur = None
      elif cur is not None:
        cur.append(line)
  return out


def test_the_block_reader_finds_the_readmes_examples():
  assert len(blocks(README, "python")) >= 2 and len(blocks(README, "json")) == 1
  assert any(AFTER.match(code.splitlines()[0]) for _, code in blocks(README, "python"))


WITH_PYTHON = [p for p in PAGES if blocks(os.path.join(ROOT, p), "python")]


def test_the_pages_with_python_examples_are_the_ones_the_suite_runs():
  assert {"README.md", "docs/predict.md", "docs/export.md"} <= set(WITH_PYTHON)


@pytest.mark.slow
@fakes.same_program("shipped_model")   # the shipped model's compiled predictor
@pytest.mark.parametrize("page", WITH_PYTHON)
def test_the_python_blocks_of_a_page_run_as_written(page, tmp_path, monkeypatch):
  for name in ("checkpoints", "examples", "configs", "results"):
    os.symlink(os.path.join(ROOT, name), tmp_path / name)
  monkeypatch.chdir(tmp_path)
  namespace: dict = {}
  for line, code in blocks(os.path.join(ROOT, page), "python"):
    first = code.splitlines()[0]
    m = AFTER.match(first)
    if m:
      cmd = shlex.split(m.group(1))
      assert cmd[0] == "python", first
      r = subprocess.run([sys.executable, *cmd[1:]], capture_output=True, text=True,
                         env=child_env(), timeout=900)
      assert r.returncode == 0, f"{page}:{line}: {m.group(1)}\n{r.stderr[-3000:]}"
    exec(compile(code, f"{page}:{line}", "exec"), namespace)
  if page == "README.md":
    assert namespace["log_probs"].shape[0] == 1
    assert namespace["out"].label.shape == namespace["log_probs"].shape[1:3]


def test_the_readmes_minimal_dataset_json_is_enough_to_read(tmp_path):
  ((_, text),) = blocks(README, "json")
  index = json.loads(text)
  assert set(index["train"]) == set(af.REQUIRED_KEYS) == set(index["test"])
  root = tmp_path / "own"
  writer.generate(str(root), num_train=1, num_test=1, image_w=64, image_h=48, n_hmap=16,
                  workers=0, progress=False, supersample=1)
  (root / "dataset.json").write_text(text)                # only what the README lists
  g = writer.resolve_geometry(None, 64, 48, 16)          # the camera and grid it was drawn in
  spec = af.ReaderSpec(64, 48, 16, camera=geometry.Camera(g["f"], g["cx"], g["cy"], g["tx"]),
                       grid=writer.grid_of(g), camera_height=g["camera_height"])
  for split in ("train", "test"):
    ds = af.AuthorsDataset(str(root / "dataset.json"), split, spec)
    ds.check_files()
    sample = ds[0]
    assert sample["left"].shape == (48, 64, 3) and sample["label"].shape == (16, 16)
