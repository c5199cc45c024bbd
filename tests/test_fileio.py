"""fileio.atomic_write: the target holds the old or the new payload, never a mixture."""
import json
import os

import pytest

from sbevnet_jax import fileio


def test_writes_text_bytes_and_json_and_leaves_no_temporary(tmp_path):
  p = str(tmp_path / "sub" / "a.txt")
  assert fileio.atomic_write(p, "hello") == p and open(p).read() == "hello"
  fileio.atomic_write(p, b"\x00\x01")
  assert open(p, "rb").read() == b"\x00\x01"
  fileio.atomic_write_json(str(tmp_path / "b.json"), {"x": [1, 2]}, indent=1)
  assert json.load(open(tmp_path / "b.json")) == {"x": [1, 2]}
  assert sorted(os.listdir(tmp_path / "sub")) == ["a.txt"]


def test_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
  p = str(tmp_path / "a.json")
  fileio.atomic_write(p, "old")
  monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk gone")))
  with pytest.raises(OSError, match="disk gone"):
    fileio.atomic_write(p, "new")
  assert open(p).read() == "old"
