"""The proxy disparity: closed-form scenes, its filters, its files, resume, and the reader."""
import json
import os
import shutil

import cv2
import numpy as np
import pytest

from sbevnet_jax import config_lib, errors, validate
from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data import pipeline
from sbevnet_jax.data import proxy_disparity as pd
from sbevnet_jax.data.synthetic import writer
from sbevnet_jax.studies import identity

H, W = 64, 160


def _texture(rng, h=H, w=W):
  """Band-limited random texture (uint8 grey), the kind a block matcher can lock on to."""
  t = rng.normal(0, 1, (h, w)).astype(np.float32)
  t = cv2.GaussianBlur(t, (0, 0), 1.0)
  t = (t - t.mean()) / t.std()
  return np.clip(128 + 40 * t, 0, 255).astype(np.uint8)


def _render(layers):
  """A rectified pair from fronto-parallel layers in the left view: `layers` is a list of
  (disparity, mask [H, W] in the left image, texture [H, W + margin]) drawn back to front.
  The right image sees surface point x of a layer at x - d; a nearer layer (larger d) wins.
  Returns (left, right, true disparity, occluded: left pixels the right camera cannot see)."""
  left = np.zeros((H, W), np.uint8)
  disp = np.zeros((H, W), np.float32)
  for d, mask, tex in layers:
    left[mask] = tex[:, :W][mask]
    disp[mask] = d
  right = np.zeros((H, W), np.uint8)
  zbuf = np.full((H, W), -1.0, np.float32)
  seen = np.zeros((H, W), bool)
  ys, xs = np.mgrid[0:H, 0:W]
  for d, mask, tex in layers:                 # the background layer covers the whole view
    full = np.ones((H, W), bool) if mask.all() else mask
    xr = xs - int(d)
    ok = full & (xr >= 0) & (d > zbuf[ys, np.clip(xr, 0, W - 1)])
    right[ys[ok], xr[ok]] = tex[:, :W][ok]
    zbuf[ys[ok], xr[ok]] = d
  # a left pixel is seen by the right camera when its own layer won the right pixel it lands on
  xr = xs - disp.astype(int)
  inside = xr >= 0
  seen[inside] = zbuf[ys[inside], xr[inside]] == disp[inside]
  return left, right, disp, ~seen


def _plane(d=12.0, seed=0):
  rng = np.random.default_rng(seed)
  tex = _texture(rng)
  return [(d, np.ones((H, W), bool), tex)]


def test_textured_plane_at_a_known_depth_gives_its_disparity():
  left, right, truth, _ = _render(_plane(12.0))
  proxy = pd.match(left, right, pd.params_for(32))
  kept = proxy > 0
  assert kept.mean() > 0.6                   # most of a well-textured plane is kept
  assert np.abs(proxy[kept] - truth[kept]).max() <= 1.0
  # the columns the right camera cannot see (x < d) are not kept
  assert not kept[:, :12].any()


def test_padding_lets_the_matcher_search_the_leftmost_columns():
  left, right, truth, _ = _render(_plane(6.0))
  padded = pd.match(left, right, pd.params_for(32, pad_left=True))
  unpadded = pd.match(left, right, pd.params_for(32, pad_left=False))
  n = pd.params_for(32).num_disparities              # 48: the unpadded matcher's blind band
  assert not (unpadded[:, :n] > 0).any()
  band = padded[:, 8:n] > 0
  assert band.mean() > 0.5
  assert np.abs(padded[:, 8:n][band] - 6.0).max() <= 1.0


def test_an_occluded_strip_is_dropped_by_the_left_right_check():
  rng = np.random.default_rng(1)
  back = (8.0, np.ones((H, W), bool), _texture(rng))
  strip = np.zeros((H, W), bool)
  strip[:, 90:120] = True
  front = (24.0, strip, _texture(rng))
  left, right, truth, occluded = _render([back, front])
  occ = occluded & (np.arange(W)[None, :] >= 24)     # the strip's shadow, past the blind band
  assert occ.sum() >= H * 10
  no_other = dict(uniqueness=0, speckle_window=0, min_texture=0.0)   # the check alone
  checked = pd.match(left, right, pd.params_for(32, **no_other))
  unchecked = pd.match(left, right, pd.params_for(32, lr_tolerance=1e9, **no_other))
  assert (unchecked[occ] > 0).mean() > 0.5           # the matcher alone guesses there
  assert (checked[occ] > 0).mean() < 0.1
  default = pd.match(left, right, pd.params_for(32))
  assert (default[occ] > 0).mean() < 0.1
  visible = (default > 0) & ~occluded
  assert (np.abs(default[visible] - truth[visible]) <= 1.0).mean() > 0.99


def test_a_textureless_region_is_dropped_by_the_confidence_filter():
  rng = np.random.default_rng(2)
  tex = _texture(rng)
  flat = np.zeros((H, W), bool)
  flat[16:48, 60:120] = True
  tex[flat] = 128                                    # no texture at all
  left, right, _, _ = _render([(10.0, np.ones((H, W), bool), tex)])
  right[:, 50:110][flat[:, 60:120]] = 128
  proxy = pd.match(left, right, pd.params_for(32))
  inner = np.zeros_like(flat)
  inner[18:46, 62:118] = True                        # the flat patch less the block's reach
  assert not (proxy[inner] > 0).any()
  assert (proxy[~flat] > 0).mean() > 0.5


def test_png_round_trip_is_exact_to_a_256th_of_a_pixel(tmp_path):
  rng = np.random.default_rng(3)
  d = rng.uniform(0, 200, (H, W)).astype(np.float32)
  d[:5] = 0
  path = tmp_path / "d.png"
  path.write_bytes(pd.encode(d))
  back = af.decode_disparity(str(path), W, H)
  assert np.abs(back - d).max() <= 1 / 512 + 1e-6
  assert (back[:5] == 0).all()
  sixteenths = np.rint(d * 16) / 16                  # what the matcher outputs: exact
  path.write_bytes(pd.encode(sixteenths))
  np.testing.assert_array_equal(af.decode_disparity(str(path), W, H), sixteenths)


def _smoke():
  return config_lib.load_config("configs/synthetic.py:smoke")    # 96x56, max_disp 16


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
  return writer.generate(str(tmp_path_factory.mktemp("rendered") / "towns"), num_train=4,
                         num_test=2, geometry=_smoke().geometry, workers=0, progress=False,
                         supersample=1)


@pytest.fixture
def towns(rendered, tmp_path):
  """Four training pairs in the smoke config's geometry (a fresh copy for each test)."""
  shutil.copytree(os.path.dirname(rendered), tmp_path / "towns")
  return str(tmp_path / "towns" / "dataset.json")


def test_the_tool_writes_lists_scores_and_resumes(towns, monkeypatch):
  before = json.load(open(towns))
  p = pd.params_for(16)
  s = pd.compute(towns, p, (96, 56), progress=False)
  after = json.load(open(towns))
  assert after["train"]["disparity"] == before["train"]["disparity"]      # never touched
  assert after["train"][pd.KEY] == [f"train/{pd.FOLDER}/{i:06d}.png" for i in range(4)]
  assert pd.KEY not in after["test"]
  assert s["computed"] == 4 and s["already_done"] == 0 and s["pairs"] == 4
  assert 0 < s["density_pct"] < 100 and s["epe"] < 1.5 and "bad3_pct" in s
  assert "3-px error" in pd.describe(s)
  # resume: nothing is matched again under the same parameters
  monkeypatch.setattr(pd, "match", lambda *a: pytest.fail("a done pair was matched again"))
  again = pd.compute(towns, p, (96, 56), progress=False)
  assert again["computed"] == 0 and again["already_done"] == 4
  assert again["density_pct"] == s["density_pct"]
  monkeypatch.undo()
  # a pair lost (or half-written) is redone alone; other parameters redo every pair
  os.remove(os.path.join(os.path.dirname(towns), "train", pd.FOLDER, "000002.png"))
  assert pd.compute(towns, p, (96, 56), progress=False)["computed"] == 1
  assert pd.compute(towns, pd.params_for(16, block_size=7), (96, 56),
                    progress=False)["computed"] == 4


def test_the_tool_refuses_missing_images_naming_the_file(towns):
  left = os.path.join(os.path.dirname(towns), "train", "rgb_right", "000001.png")
  os.remove(left)
  with pytest.raises(af.DatasetError, match=r"train\[1\] rgb_right: .*000001.png: file not found"):
    pd.compute(towns, pd.params_for(16), (96, 56), progress=False)


def _config(path, key="proxy_disparity", generate=False):
  c = _smoke()
  c.data.dataset_json = path
  c.data.generate_if_missing = generate
  c.loss.disparity_key = key
  return c


def test_a_config_naming_a_key_the_dataset_lacks_is_refused_naming_the_tool(towns):
  c = _config(towns)
  with pytest.raises(errors.ConfigError, match=r"lists no 'proxy_disparity'.*"
                     r"python -m sbevnet_jax.data.proxy_disparity --dataset_json"):
    pipeline.ensure_disparity_key(c)


def test_the_config_renders_and_computes_the_proxy_on_first_use(towns, capsys):
  c = _config(towns, generate=True)
  pipeline.ensure_disparity_key(c)
  assert pd.has_proxy(towns)
  assert "proxy disparity of 4 pairs" in capsys.readouterr().out


def test_the_reader_reads_the_proxy_and_never_opens_the_ground_truth(towns, monkeypatch):
  pd.compute(towns, pd.params_for(16), (96, 56), progress=False)
  c = _config(towns)
  opened = []
  real = cv2.imread
  monkeypatch.setattr(cv2, "imread", lambda p, *a: opened.append(p) or real(p, *a))
  real_stat = os.stat
  monkeypatch.setattr(os, "stat", lambda p, *a, **k: opened.append(str(p)) or real_stat(p, *a, **k))
  src = pipeline.open_split(c, "train")
  samples = [src[i] for i in range(len(src))]
  assert not [p for p in opened if f"{os.sep}disparity{os.sep}" in p]
  want = af.decode_disparity(os.path.join(os.path.dirname(towns), "train", pd.FOLDER,
                                          "000000.png"), 96, 56)
  np.testing.assert_array_equal(samples[0]["disparity"], want)
  test = pipeline.open_split(c, "test")           # the test split has no proxy: no disparity
  assert "disparity" not in test[0]


def test_disparity_key_is_checked_and_leaves_other_run_identities_alone():
  c = config_lib.load_config("configs/synthetic.py")
  c.loss.disparity_key = "disparity"
  h = identity.config_hash(c)
  del c.loss["disparity_key"]                         # the key at its default: the same runs
  assert identity.config_hash(c) == h
  c.loss.disparity_key = "proxy_disparity"
  assert identity.config_hash(c) != h
  validate.check_config(c, training=True)
  c.loss.disparity_key = "depth"
  with pytest.raises(errors.ConfigError, match="loss.disparity_key='depth'"):
    validate.check_config(c, training=True)
  c.loss.disparity_key = "proxy_disparity"
  c.loss.disparity_weight = 0.0
  with pytest.raises(errors.ConfigError, match="no effect while loss.disparity_weight=0"):
    validate.check_config(c, training=True)
