"""`python -m sbevnet_jax.data.check`: summary, dump, located errors, pictures."""
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from sbevnet_jax import cli, config_lib, geometry, viz
from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data import check
from sbevnet_jax.data.synthetic import writer


def run_check(*args):
  """The command in-process (its own FlagValues, parsed and reset here); the exit status."""
  rest = cli.parse_flags(check.FLAGS, ["check", *args], check.__doc__)
  try:
    return cli.guard(check.main)(rest)          # as cli.run: a refused input is exit 2
  finally:
    check.FLAGS.unparse_flags()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  root = tmp_path_factory.mktemp("syn")
  return writer.generate(str(root), num_train=3, num_test=2, image_w=64, image_h=48, n_hmap=16,
                         workers=0, progress=False)


def test_check_cli_passes_and_dumps(tiny, tmp_path, capsys):
  out = tmp_path / "s.npz"
  assert run_check("--dataset_json", tiny, "--dump", str(out), "--dump_index", "1") == 0
  text = capsys.readouterr().out
  assert "OK" in text and "class_histogram_in_mask" in text and '"index": 1' in text
  d = np.load(out)
  assert d["left"].shape == (48, 64, 3) and d["label"].shape == (16, 16)
  assert d["mask"].dtype == bool and d["ipm_m"].shape == (11,) and d["cam"].shape == (4,)
  assert d["disparity"].shape == (48, 64) and int(d["index"]) == 1


def test_check_cli_reads_sizes_from_a_config_and_the_size_flag(tiny, tmp_path, capsys):
  assert run_check("--dataset_json", tiny, "--size", "32x24", "--split", "test", "--dump",
                   str(tmp_path / "a.npz")) == 0
  assert np.load(tmp_path / "a.npz")["left"].shape == (24, 32, 3)
  assert 'decoded_image_size: "32x24"' in capsys.readouterr().out
  # a config whose class count is too small for the labels: every sample is refused
  cfg = tmp_path / "cfg.py"
  cfg.write_text("from sbevnet_jax import config_lib\n\ndef get_config(arg=None):\n"
                 "  c = config_lib.base_config()\n  c.model.n_classes = 2\n"
                 "  c.geometry.image_w, c.geometry.image_h, c.geometry.n_hmap = 64, 48, 16\n"
                 "  c.geometry.f, c.geometry.cx, c.geometry.cy = 22.4, 32.0, 24.0\n"
                 "  c.eval.class_ids = {'road': 1}\n"
                 "  return c\n")
  assert run_check("--dataset_json", tiny, "--config", str(cfg), "--split", "test") == 1
  assert "(n_classes)" in capsys.readouterr().out


def test_check_cli_reports_located_errors(tiny, tmp_path, capsys):
  root = tmp_path / "copy"
  shutil.copytree(os.path.dirname(tiny), root)
  os.remove(root / writer.rel_path("train", "top_ipm", 2))
  with open(root / writer.rel_path("test", "mask", 0), "wb") as fh:
    fh.write(b"broken")
  assert run_check("--dataset_json", str(root / "dataset.json")) == 1
  text = capsys.readouterr().out
  assert "ERROR train[2] top_ipm: " in text and "file not found" in text
  assert "ERROR test[0] mask: " in text and "unreadable" in text
  assert "2 invalid sample(s)" in text


def test_check_cli_usage_errors(tiny, capsys):
  assert run_check() == 2 and "--dataset_json PATH is required" in capsys.readouterr().err
  assert run_check("--dataset_json", tiny, "--size", "64by48") == 2
  assert "--size='64by48': expected WxH" in capsys.readouterr().err


def test_check_picture_uses_the_project_palette_and_bev_pictures(tiny, tmp_path, capsys):
  out = tmp_path / "p.png"
  assert run_check("--dataset_json", tiny, "--split", "test", "--picture", str(out),
                   "--picture_indices", "0", "1", "--picture_height", "120") == 0
  assert "no --config; pictures use the base config's BEV range" in capsys.readouterr().out
  img = np.asarray(Image.open(out).convert("RGB"))
  row_h = 120 + viz.TITLE_H
  assert img.shape[0] == 2 * row_h + 4                       # two rows, a gap
  # the first row is `picture` of sample 0 with the base config's grid and CARLA names
  sample = af.AuthorsDataset(tiny, "test", af.spec_from_files(tiny, "test"))[0]
  grid = config_lib.base_config().geometry
  want = check.picture(sample, dict(config_lib.CARLA_CLASSES), geometry.BEVGrid.from_config(grid),
                       height=120)
  np.testing.assert_array_equal(img[:row_h, :want.shape[1]], want)
  # the label tile shows the palette's colours (road at least), not a private palette
  road = np.array(viz.PALETTE[7])
  assert (img[:row_h] == road).all(-1).sum() > 50
