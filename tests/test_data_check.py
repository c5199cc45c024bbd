"""`python -m sbevnet_jax.data.check`: summary, dump, located errors."""
import os
import shutil

import numpy as np
import pytest

from sbevnet_jax.data import check
from sbevnet_jax.data.synthetic import writer


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  root = tmp_path_factory.mktemp("syn")
  return writer.generate(str(root), num_train=3, num_test=2, image_w=64, image_h=48, n_hmap=16,
                         workers=0, progress=False)


def test_check_cli_passes_and_dumps(tiny, tmp_path, capsys):
  out = tmp_path / "s.npz"
  assert check.main([tiny, "--dump", "1", str(out)]) == 0
  text = capsys.readouterr().out
  assert "OK" in text and "class_histogram_in_mask" in text
  d = np.load(out)
  assert d["left"].shape == (48, 64, 3) and d["label"].shape == (16, 16)
  assert d["mask"].dtype == bool and d["ipm_m"].shape == (11,) and d["cam"].shape == (4,)
  assert d["disparity"].shape == (48, 64)


def test_check_cli_reports_located_errors(tiny, tmp_path, capsys):
  root = tmp_path / "copy"
  shutil.copytree(os.path.dirname(tiny), root)
  os.remove(root / writer.rel_path("train", "top_ipm", 2))
  with open(root / writer.rel_path("test", "mask", 0), "wb") as fh:
    fh.write(b"broken")
  assert check.main([str(root / "dataset.json")]) == 1
  text = capsys.readouterr().out
  assert "ERROR train[2] top_ipm: " in text and "file not found" in text
  assert "ERROR test[0] mask: " in text and "unreadable" in text
  assert "2 invalid sample(s)" in text


def test_check_picture(tiny, tmp_path):
  import cv2
  out = tmp_path / "p.png"
  assert check.main([tiny, "--split", "test", "--picture", str(out), "0", "1"]) == 0
  img = cv2.imread(str(out))
  assert img.shape[0] == 2 * 48 and img.shape[1] > 3 * 64
  s = {"label": np.zeros((4, 4), np.int32), "mask": np.zeros((4, 4), bool)}
  s["label"][0, 3] = 10                  # Y = 0 (far left), X = 3 (farthest)
  assert check.top_view(s["label"])[0, 0] == 10      # top-left corner of the picture
