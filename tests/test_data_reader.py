"""The authors'-layout reader: conventions on hand-made files, round trip, documented errors."""
import json
import os

import cv2
import numpy as np
import pytest
from PIL import Image

from sbevnet_jax import geometry
from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data.synthetic import writer

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
W, H, N = 8, 6, 4
CAM = [10.0, 4.0, 3.0, 0.2]


def _write_handmade(root, n_samples=2, seed=0):
  """A dataset in the authors' layout, written with plain cv2 / PIL / numpy."""
  rng = np.random.default_rng(seed)
  os.makedirs(root / "d", exist_ok=True)
  entries = {k: [] for k in ("rgb_left", "rgb_right", "top_seg", "mask", "top_ipm", "top_ipm_m",
                             "confs")}
  truth = []
  for i in range(n_samples):
    left = rng.integers(0, 256, (H, W, 3), np.uint8)
    right = rng.integers(0, 256, (H, W, 3), np.uint8)
    seg_file = rng.integers(0, 25, (N, N), np.uint8)           # rows depth X, cols lateral Y
    seg_bgr = np.stack([rng.integers(0, 256, (N, N)), rng.integers(0, 256, (N, N)), seg_file],
                       -1).astype(np.uint8)
    mask_file = (rng.random((N, N)) > 0.5).astype(np.uint8) * 200
    mask_file[0, 0] = 1
    ipm_file = rng.integers(0, 256, (N, N, 3), np.uint8)          # RGB, rows depth
    ipm_m = rng.normal(size=11).astype(np.float32)
    for key, name in (("rgb_left", f"l{i}.png"), ("rgb_right", f"r{i}.png"),
                      ("top_seg", f"s{i}.png"), ("mask", f"m{i}.png"), ("top_ipm", f"i{i}.png"),
                      ("top_ipm_m", f"M{i}.npy"), ("confs", f"c{i}.npy")):
      entries[key].append(f"d/{name}")
    Image.fromarray(left).save(root / f"d/l{i}.png")
    Image.fromarray(right).save(root / f"d/r{i}.png")
    cv2.imwrite(str(root / f"d/s{i}.png"), seg_bgr)
    cv2.imwrite(str(root / f"d/m{i}.png"), mask_file)
    Image.fromarray(ipm_file).save(root / f"d/i{i}.png")
    np.save(root / f"d/M{i}.npy", ipm_m.astype(np.float64))
    np.save(root / f"d/c{i}.npy", np.array(CAM))
    truth.append(dict(left=left, right=right, seg_file=seg_file, mask_file=mask_file,
                      ipm_file=ipm_file, ipm_m=ipm_m))
  with open(root / "dataset.json", "w") as fh:
    json.dump({"train": entries, "test": {k: v[:1] for k, v in entries.items()}}, fh)
  return str(root / "dataset.json"), truth


def _spec(**kw):
  return af.ReaderSpec(kw.pop("w", W), kw.pop("h", H), kw.pop("n", N), **kw)


def test_handmade_sample_conventions(tmp_path):
  path, truth = _write_handmade(tmp_path)
  s = af.AuthorsDataset(path, "train", _spec())[1]
  t = truth[1]
  # images: /255 then ImageNet mean/std, float32, [H, W, 3]
  want = (t["left"].astype(np.float32) / np.float32(255) - MEAN) / STD
  np.testing.assert_array_equal(s["left"], want)
  assert s["left"].dtype == np.float32 and s["left"].shape == (H, W, 3)
  # label: channel 2 of the 3-channel file (as OpenCV reads it), transposed to [Y, X]
  for Y in range(N):
    for X in range(N):
      assert s["label"][Y, X] == t["seg_file"][X, Y]
      assert s["mask"][Y, X] == (t["mask_file"][X, Y] > 0)
      np.testing.assert_array_equal(
          s["ipm_rgb"][Y, X],
          (t["ipm_file"][X, Y].astype(np.float32) / np.float32(255) - MEAN) / STD)
  assert s["label"].dtype == np.int32 and s["mask"].dtype == bool
  assert s["mask"][0, 0]            # > 0 is visible, even 1
  np.testing.assert_array_equal(s["ipm_m"], t["ipm_m"])
  np.testing.assert_array_equal(s["cam"], np.float32(CAM))
  assert s["index"] == 1 and "disparity" not in s


def test_resize_is_pil_bicubic_and_aspect_checked(tmp_path):
  path, truth = _write_handmade(tmp_path)
  s = af.AuthorsDataset(path, "train", _spec(w=4, h=3))[0]
  resized = np.asarray(Image.fromarray(truth[0]["left"]).resize((4, 3), Image.BICUBIC))
  np.testing.assert_array_equal(s["left"], af.normalize_rgb(resized))
  with pytest.raises(af.DatasetError, match=r"train\[0\] rgb_left: .*l0\.png: .*aspect ratio"):
    af.AuthorsDataset(path, "train", _spec(w=4, h=4))[0]


def test_fallback_camera_and_homography(tmp_path):
  path, _ = _write_handmade(tmp_path)
  with open(path) as fh:
    js = json.load(fh)
  for split in js.values():
    del split["confs"], split["top_ipm_m"]
  with open(path, "w") as fh:
    json.dump(js, fh)
  cam = geometry.Camera(*CAM)
  grid = geometry.BEVGrid(1.0, 9.0, -4.0, 4.0, N, 0.5, 0.0)
  s = af.AuthorsDataset(path, "train", _spec(camera=cam, grid=grid, camera_height=1.2))[0]
  np.testing.assert_array_equal(s["cam"], cam.as_array())
  np.testing.assert_allclose(s["ipm_m"], geometry.ipm_m_vector(
      geometry.ground_homography(cam, grid, 1.2), H, W))
  with pytest.raises(af.DatasetError, match=r"train: .*confs"):
    af.AuthorsDataset(path, "train", _spec(camera=cam, grid=grid, fixed_cam=False))


def _expect_error(path, spec, split, index, key, fname, reason):
  with pytest.raises(af.DatasetError) as e:
    af.AuthorsDataset(path, split, spec)[index]
  msg = str(e.value)
  assert f"{split}[{index}] {key}: " in msg and fname in msg and reason in msg, msg
  assert (e.value.split, e.value.index, e.value.key) == (split, index, key)


def test_missing_file(tmp_path):
  path, _ = _write_handmade(tmp_path)
  os.remove(tmp_path / "d/s1.png")
  _expect_error(path, _spec(), "train", 1, "top_seg", "s1.png", "file not found")


def test_unreadable_png(tmp_path):
  path, _ = _write_handmade(tmp_path)
  (tmp_path / "d/m0.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
  _expect_error(path, _spec(), "train", 0, "mask", "m0.png", "unreadable")
  (tmp_path / "d/l1.png").write_bytes(b"not an image")
  _expect_error(path, _spec(), "train", 1, "rgb_left", "l1.png", "unreadable")


def test_wrong_bev_size(tmp_path):
  path, _ = _write_handmade(tmp_path)
  cv2.imwrite(str(tmp_path / "d/i0.png"), np.zeros((N + 1, N, 3), np.uint8))
  _expect_error(path, _spec(), "train", 0, "top_ipm", "i0.png", "expected 4x4")
  _expect_error(path, _spec(n=5), "train", 1, "top_seg", "s1.png", "expected 5x5")


def test_label_beyond_class_count(tmp_path):
  path, _ = _write_handmade(tmp_path)
  cv2.imwrite(str(tmp_path / "d/s0.png"), np.full((N, N), 30, np.uint8))
  _expect_error(path, _spec(), "train", 0, "top_seg", "s0.png", "outside [0, 25)")
  af.AuthorsDataset(path, "train", _spec(n_classes=31))[0]       # fine with more classes


def test_mismatched_list_lengths_and_bad_json(tmp_path):
  path, _ = _write_handmade(tmp_path)
  with open(path) as fh:
    js = json.load(fh)
  js["train"]["mask"] = js["train"]["mask"][:1]
  with open(path, "w") as fh:
    json.dump(js, fh)
  with pytest.raises(af.DatasetError,
                     match=r"train: .*dataset\.json: lists have different lengths"):
    af.AuthorsDataset(path, "train", _spec())
  del js["train"]["mask"]
  with open(path, "w") as fh:
    json.dump(js, fh)
  with pytest.raises(af.DatasetError, match=r"missing keys \['mask'\]"):
    af.AuthorsDataset(path, "train", _spec())
  with pytest.raises(af.DatasetError, match="not found"):
    af.AuthorsDataset(str(tmp_path / "nope.json"), "train", _spec())
  with pytest.raises(af.DatasetError, match="split not in dataset.json"):
    af.AuthorsDataset(path, "val", _spec())


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  root = tmp_path_factory.mktemp("syn")
  path = writer.generate(str(root), num_train=3, num_test=2, image_w=64, image_h=48, n_hmap=16,
                         workers=0, progress=False, jitter_camera=True)
  return path


def test_reader_round_trips_writer(tiny, tmp_path):
  opts = writer.Options(writer.resolve_geometry(None, 64, 48, 16), jitter_camera=True)
  spec = af.ReaderSpec(64, 48, 16)
  src = af.AuthorsDataset(tiny, "test", spec)
  assert len(src) == 2 and src.has_disparity
  for i in range(2):
    _, _, want = writer.make_sample(opts, "test", i)
    got = src[i]
    np.testing.assert_array_equal(got["left"], af.normalize_rgb(want["left"]))
    np.testing.assert_array_equal(got["right"], af.normalize_rgb(want["right"]))
    np.testing.assert_array_equal(got["label"], want["label"])
    np.testing.assert_array_equal(got["mask"], want["mask"])
    np.testing.assert_array_equal(got["ipm_rgb"],
                                  af.normalize_rgb(want["ipm_file"]).transpose(1, 0, 2))
    np.testing.assert_array_equal(got["ipm_m"], want["ipm_m"])
    np.testing.assert_array_equal(got["cam"], want["cam"])
    np.testing.assert_allclose(got["disparity"], want["disparity"], atol=1 / 512 + 1e-6)
    np.testing.assert_array_equal(got["seg"], want["seg"])
    assert got["seg"].dtype == np.int32 and got["seg"].shape == (48, 64)
    assert set(got) == set(af.SAMPLE_KEYS) | {"disparity", "seg"}
  assert src.has_seg


def test_seg_resize_is_nearest_and_ids_are_checked(tiny, tmp_path):
  src = af.AuthorsDataset(tiny, "train", af.ReaderSpec(32, 24, 16))
  full = af.AuthorsDataset(tiny, "train", af.ReaderSpec(64, 48, 16))[0]["seg"]
  half = src[0]["seg"]
  assert half.shape == (24, 32) and set(np.unique(half)) <= set(np.unique(full))
  np.testing.assert_array_equal(half, cv2.resize(full.astype(np.uint8), (32, 24),
                                                 interpolation=cv2.INTER_NEAREST))
  # ids at or above n_classes are refused, naming the key and the file
  bad = af.AuthorsDataset(tiny, "train", af.ReaderSpec(64, 48, 16, n_classes=int(full.max())))
  with pytest.raises(af.DatasetError, match=r"train\[0\] (top_seg|rgb_seg): .*n_classes"):
    bad[0]
  # a dataset that does not list rgb_seg decodes without `seg`
  with open(tiny) as fh:
    index = json.load(fh)
  for split in index.values():
    del split["rgb_seg"]
  no_seg = os.path.join(os.path.dirname(tiny), "no_seg.json")
  with open(no_seg, "w") as fh:
    json.dump(index, fh)
  other = af.AuthorsDataset(no_seg, "train", af.ReaderSpec(64, 48, 16))
  assert not other.has_seg and "seg" not in other[0]


def test_disparity_resize_scales_values(tiny):
  src = af.AuthorsDataset(tiny, "train", af.ReaderSpec(32, 24, 16))
  full = af.AuthorsDataset(tiny, "train", af.ReaderSpec(64, 48, 16))[0]["disparity"]
  half = src[0]["disparity"]
  assert half.shape == (24, 32)
  np.testing.assert_allclose(half, full[::2, ::2] * 0.5, atol=1e-6)
