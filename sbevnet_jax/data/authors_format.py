"""Reader for the authors' `dataset.json` layout, decoding every file as their loader did.

Layout (see docs/data.md for every convention): `dataset.json` holds the splits `train` and
`test`, each a dict of equally long lists of paths relative to the json's folder:

  rgb_left, rgb_right  RGB images (PIL `.convert('RGB')`, resized to the configured size with
                       PIL's default filter when needed, ToTensor (/255), ImageNet mean/std)
  top_seg              BEV label PNG, stored transposed (file rows = depth); a 3-channel file
                       carries the label in channel index 2 as OpenCV reads it (red)
  mask                 BEV visibility PNG (> 0 visible), stored transposed
  top_ipm              RGB IPM picture, stored transposed; normalised like the images
  top_ipm_m            .npy, 11 floats: 3x3 homography row-major, image height, image width
  confs                (optional) .npy [f, cx, cy, tx], per-sample camera
  disparity            (optional, ours) left disparity PNG, uint16 = disparity * 256, 0 unknown
  proxy_disparity      (optional, ours) the same, a matcher's confident pixels
                       (`data.proxy_disparity`); read in place of `disparity` when
                       `loss.disparity_key` names it
  rgb_seg              (optional, ours) left-image semantic PNG, uint8 label ids (BEV ids)

A decoded sample is a dict of numpy arrays (the batch contract; BEV arrays in the network
order [Y, X]: rows lateral from ymin, columns depth from xmin):

  left, right  float32 [H, W, 3]  normalised
  label        int32 [N, N]       raw label ids everywhere (masked cells keep their id)
  mask         bool [N, N]
  ipm_rgb      float32 [N, N, 3]  normalised
  ipm_m        float32 (11,)
  cam          float32 (4,)       [f, cx, cy, tx]: `confs` when present, else the config camera
  disparity    float32 [H, W]     only when the split lists the reader's `disparity_key`
                                  (`disparity`, or `proxy_disparity`); 0 = unknown
  seg          int32 [H, W]       only when the split lists `rgb_seg`: left-image label ids
  index        int32 ()           sample index in the split

Errors are `DatasetError`s that name the split, the index, the key and the file.
"""
from __future__ import annotations

import dataclasses
import json
import os
import stat
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
from PIL import Image

from sbevnet_jax import errors, geometry

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)

SPLITS = ("train", "test")
REQUIRED_KEYS = ("rgb_left", "rgb_right", "top_seg", "mask", "top_ipm")
OPTIONAL_KEYS = ("top_ipm_m", "confs", "disparity", "proxy_disparity", "rgb_seg")
DISPARITY_KEYS = ("disparity", "proxy_disparity")   # a reader reads one of them (disparity_key)
SAMPLE_KEYS = ("left", "right", "label", "mask", "ipm_rgb", "ipm_m", "cam", "index")


class DatasetError(errors.UserInputError):
  """A dataset problem, located: `split[index] key: file: reason`."""

  def __init__(self, reason: str, *, split: str | None = None, index: int | None = None,
               key: str | None = None, path: str | None = None):
    self.reason, self.split, self.index, self.key, self.path = reason, split, index, key, path
    where = ""
    if split is not None:
      where += split if index is None else f"{split}[{index}]"
    if key is not None:
      where += f" {key}" if where else key
    if path is not None:
      where += f": {path}" if where else path
    super().__init__(f"{where}: {reason}" if where else reason)


# --------------------------------------------------------------------------- file decoders
# Each decoder raises a plain ValueError with the reason; the dataset adds split/index/key/file.


def normalize_rgb(img_u8: np.ndarray) -> np.ndarray:
  """uint8 [..., 3] -> float32, ToTensor (/255) then ImageNet mean/std, in float32 like torch."""
  x = img_u8.astype(np.float32) / np.float32(255.0)
  return (x - IMAGENET_MEAN) / IMAGENET_STD


def denormalize_rgb(x: np.ndarray) -> np.ndarray:
  """Inverse of `normalize_rgb` to uint8 (for pictures)."""
  return np.clip(np.rint((x * IMAGENET_STD + IMAGENET_MEAN) * 255.0), 0, 255).astype(np.uint8)


def _open_rgb(path: str) -> Image.Image:
  if not os.path.exists(path):
    raise FileNotFoundError("file not found")
  try:
    img = Image.open(path)
    return img.convert("RGB")
  except Exception as e:  # PIL raises several types for corrupt files
    raise ValueError(f"unreadable image ({type(e).__name__}: {e})") from None


def decode_rgb(path: str, image_w: int, image_h: int) -> np.ndarray:
  """An input image: float32 [image_h, image_w, 3], normalised.

  As the authors' ImgsLoader: the aspect ratio must be unchanged (`w/h == tw/th`, their float
  test) and the image is resized with PIL's default filter (bicubic) when its size differs.
  """
  img = _open_rgb(path)
  w, h = img.size
  if w / h != image_w / image_h:
    raise ValueError(f"image is {w}x{h} (WxH), aspect ratio differs from the configured "
                     f"{image_w}x{image_h}")
  if (w, h) != (image_w, image_h):
    img = img.resize((image_w, image_h))
  return normalize_rgb(np.asarray(img))


def _imread_unchanged(path: str) -> np.ndarray:
  if not os.path.exists(path):
    raise FileNotFoundError("file not found")
  a = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if a is None:
    raise ValueError("unreadable image (OpenCV could not decode it)")
  return a


def decode_label(path: str) -> np.ndarray:
  """BEV label: int32 [N, N] in [Y, X] order (file transposed; 3-channel: channel 2 as read)."""
  a = _imread_unchanged(path)
  if a.ndim == 3:
    if a.shape[2] < 3:
      raise ValueError(f"label image has {a.shape[2]} channels; expected 1, 3 or 4")
    a = a[:, :, 2]
  if a.ndim != 2:
    raise ValueError(f"label image has shape {a.shape}")
  return np.ascontiguousarray(a.T).astype(np.int32)


def decode_mask(path: str) -> np.ndarray:
  """BEV visibility: bool [N, N] in [Y, X] order (file transposed), > 0 visible."""
  a = _imread_unchanged(path)
  if a.ndim != 2:
    raise ValueError(f"mask image must be single-channel, got shape {a.shape}")
  return np.ascontiguousarray(a.T > 0)


def decode_ipm(path: str) -> np.ndarray:
  """Precomputed IPM picture: float32 [N, N, 3] in [Y, X] order, normalised.

  The authors: PIL RGB -> ToTensor -> Normalize -> permute(0, 2, 1), i.e. a transpose of the
  file's rows (depth) and columns (lateral)."""
  img = np.asarray(_open_rgb(path))
  return np.ascontiguousarray(normalize_rgb(img).transpose(1, 0, 2))


def _load_npy(path: str) -> np.ndarray:
  if not os.path.exists(path):
    raise FileNotFoundError("file not found")
  try:
    return np.load(path, allow_pickle=False)
  except Exception as e:
    raise ValueError(f"unreadable .npy ({type(e).__name__}: {e})") from None


def decode_ipm_m(path: str) -> np.ndarray:
  """`top_ipm_m`: float32 (11,) [M row-major, image height, image width]."""
  a = _load_npy(path).astype(np.float32).reshape(-1)
  if a.shape != (11,):
    raise ValueError(f"expected 11 values (3x3 homography, height, width), got {a.size}")
  if not np.all(np.isfinite(a)):
    raise ValueError("non-finite values")
  problem = geometry.homography_problem(a[:9].astype(np.float64).reshape(3, 3))
  if problem:
    raise ValueError(f"the IPM homography {problem}")
  return a


def decode_confs(path: str) -> np.ndarray:
  """`confs`: float32 (4,) [f, cx, cy, tx]."""
  a = _load_npy(path).astype(np.float32).reshape(-1)
  if a.shape != (4,):
    raise ValueError(f"expected 4 values [f, cx, cy, tx], got {a.size}")
  if not np.all(np.isfinite(a)) or a[0] <= 0 or a[3] <= 0:
    raise ValueError(f"invalid camera {a.tolist()} (f and tx must be positive)")
  return a


def decode_disparity(path: str, image_w: int, image_h: int) -> np.ndarray:
  """Left disparity: float32 [image_h, image_w] px (uint16 PNG / 256, 0 = unknown).

  A file of another size with the same aspect ratio is resized with nearest neighbour and its
  values scaled by image_w / file width (zeros stay unknown)."""
  a = _imread_unchanged(path)
  if a.ndim != 2:
    raise ValueError(f"disparity image must be single-channel, got shape {a.shape}")
  d = a.astype(np.float32) / np.float32(256.0)
  h, w = d.shape
  if (w, h) != (image_w, image_h):
    if w / h != image_w / image_h:
      raise ValueError(f"disparity is {w}x{h} (WxH), aspect ratio differs from {image_w}x{image_h}")
    d = cv2.resize(d, (image_w, image_h), interpolation=cv2.INTER_NEAREST) * np.float32(image_w / w)
  return d


def decode_seg(path: str, image_w: int, image_h: int) -> np.ndarray:
  """Left-image semantic labels: int32 [image_h, image_w] label ids (single-channel PNG; a
  3-channel file carries the id in channel index 2 as OpenCV reads it, like `top_seg`).

  A file of another size with the same aspect ratio is resized with nearest neighbour."""
  a = _imread_unchanged(path)
  if a.ndim == 3:
    if a.shape[2] < 3:
      raise ValueError(f"segmentation image has {a.shape[2]} channels; expected 1, 3 or 4")
    a = a[:, :, 2]
  h, w = a.shape
  if (w, h) != (image_w, image_h):
    if w / h != image_w / image_h:
      raise ValueError(f"segmentation is {w}x{h} (WxH), aspect ratio differs from "
                       f"{image_w}x{image_h}")
    a = cv2.resize(a, (image_w, image_h), interpolation=cv2.INTER_NEAREST)
  return a.astype(np.int32)


# --------------------------------------------------------------------------- the dataset


def resolve_path(root: str, rel: str, *, allow_outside: bool = False) -> str | None:
  """`rel` (a path listed in dataset.json) resolved against the json's folder `root`, or None
  when it is absolute or climbs out of `root` ('..') and `allow_outside` is False. The check
  is on the path's text (normalised), so a folder that is a symlink to another disk is fine."""
  if os.path.isabs(rel) or (os.name == "nt" and os.path.splitdrive(rel)[0]):
    return os.path.normpath(rel) if allow_outside else None
  path = os.path.normpath(os.path.join(root, rel))
  if not allow_outside and os.path.commonpath([root, path]) != root:
    return None
  return path


def load_index(dataset_json: str, *, allow_outside_paths: bool = False) -> dict:
  """Reads `dataset.json`; returns {split: {key: [absolute paths]}} after checking list lengths
  and that every path stays inside the json's folder (relative, no '..' out of it) unless
  `allow_outside_paths` (a dataset.json from elsewhere must not make us read /etc/...)."""
  if not os.path.exists(dataset_json):
    raise DatasetError("dataset.json not found", path=dataset_json)
  if os.path.isdir(dataset_json):
    raise DatasetError("is a folder; pass the dataset.json inside it", path=dataset_json)
  try:
    with open(dataset_json) as fh:
      raw = json.load(fh)
  except OSError as e:
    raise DatasetError(f"cannot be read ({e.strerror or e})", path=dataset_json) from None
  except Exception as e:  # noqa: BLE001  (JSONDecodeError, UnicodeDecodeError: a bad file)
    raise DatasetError(f"not valid JSON ({e})", path=dataset_json) from None
  if not isinstance(raw, dict):
    raise DatasetError("top level must be an object with 'train' / 'test' splits", path=dataset_json)
  root = os.path.dirname(os.path.abspath(dataset_json))
  out = {}
  for split, entry in raw.items():
    if not isinstance(entry, dict):
      raise DatasetError("a split must map keys to lists of paths", split=split, path=dataset_json)
    lengths = {}
    lists = {}
    for key, paths in entry.items():
      if not isinstance(paths, list) or not all(isinstance(p, str) for p in paths):
        raise DatasetError("must be a list of path strings", split=split, key=key, path=dataset_json)
      resolved = []
      for i, rel in enumerate(paths):
        path = resolve_path(root, rel, allow_outside=allow_outside_paths)
        if path is None:
          how = "is absolute" if os.path.isabs(rel) else "climbs out of the dataset folder"
          raise DatasetError(
              f"listed path {rel!r} {how} ({root}); dataset.json paths must be relative to "
              "its folder and stay inside it. If this is intended, pass "
              "--config.data.allow_outside_paths=True (data.check: --allow_outside_paths)",
              split=split, index=i, key=key, path=dataset_json)
        resolved.append(path)
      lists[key] = resolved
      lengths[key] = len(paths)
    if len(set(lengths.values())) > 1:
      raise DatasetError(f"lists have different lengths: {lengths}", split=split, path=dataset_json)
    out[split] = lists
  return out


def file_problem(path: str) -> str | None:
  """Why a listed file cannot be read (missing, not a file, empty, no permission), or None.
  One stat (and an access check): cheap enough for every file of a split."""
  try:
    st = os.stat(path)
  except FileNotFoundError:
    return "file not found"
  except OSError as e:
    return e.strerror or str(e)
  if not stat.S_ISREG(st.st_mode):
    return "not a regular file"
  if st.st_size == 0:
    return "empty file"
  if not os.access(path, os.R_OK):
    return "not readable (permission denied)"
  return None


@dataclasses.dataclass(frozen=True)
class ReaderSpec:
  """What the reader needs from the config: sizes, class count and the fallback camera."""
  image_w: int
  image_h: int
  n_hmap: int
  n_classes: int = 25
  camera: geometry.Camera | None = None     # used when a split has no `confs`
  grid: geometry.BEVGrid | None = None      # used with camera_height when there is no top_ipm_m
  camera_height: float = 1.5
  fixed_cam: bool = True                    # False: `confs` are required
  disparity_key: str = "disparity"          # which listed disparity becomes `disparity`; the
                                            # other is never opened

  @classmethod
  def from_config(cls, config: Any) -> "ReaderSpec":
    g = config.geometry
    return cls(int(g.image_w), int(g.image_h), int(g.n_hmap), int(config.model.n_classes),
               geometry.Camera.from_config(g), geometry.BEVGrid.from_config(g),
               float(g.camera_height), bool(g.fixed_cam),
               str(config.loss.get("disparity_key", "disparity")) if "loss" in config
               else "disparity")


class AuthorsDataset:
  """Random-access source over one split of an authors'-layout dataset (grain-compatible).

  `ds[i]` decodes sample i into the batch-contract dict (module docstring). Picklable, so it
  can be handed to grain worker processes.
  """

  def __init__(self, dataset_json: str, split: str, spec: ReaderSpec, *,
               allow_outside_paths: bool = False):
    index = load_index(dataset_json, allow_outside_paths=allow_outside_paths)
    if split not in index:
      raise DatasetError(f"split not in dataset.json (has {sorted(index)})", split=split,
                         path=dataset_json)
    # The disparity the reader does not read is not listed, so none of its files is opened.
    lists = {k: v for k, v in index[split].items()
             if k not in DISPARITY_KEYS or k == spec.disparity_key}
    missing = [k for k in REQUIRED_KEYS if k not in lists]
    if missing:
      raise DatasetError(f"missing keys {missing} (has {sorted(lists)})", split=split,
                         path=dataset_json)
    if "top_ipm_m" not in lists and spec.grid is None:
      raise DatasetError("no 'top_ipm_m' and no BEV grid/camera to compute it from", split=split,
                         path=dataset_json)
    if "confs" not in lists and (not spec.fixed_cam or spec.camera is None):
      raise DatasetError("no 'confs' (per-sample cameras) but the config asks for them "
                         "(geometry.fixed_cam=False) or gives no camera", split=split,
                         path=dataset_json)
    self.dataset_json = dataset_json
    self.split = split
    self.spec = spec
    self.lists = lists
    self.has_disparity = spec.disparity_key in lists
    self.has_seg = "rgb_seg" in lists
    self._fallback_ipm_m = None
    if "top_ipm_m" not in lists:
      m = geometry.ground_homography(spec.camera, spec.grid, spec.camera_height)
      self._fallback_ipm_m = geometry.ipm_m_vector(m, spec.image_h, spec.image_w)

  @classmethod
  def from_config(cls, config: Any, split: str) -> "AuthorsDataset":
    return cls(config.data.dataset_json, split, ReaderSpec.from_config(config),
               allow_outside_paths=bool(config.data.get("allow_outside_paths", False)))

  def file_problems(self, limit: int | None = None) -> list[DatasetError]:
    """Every listed file of the split that is missing, empty or unreadable (`file_problem`),
    as located DatasetErrors in sample order (at most `limit`). No file is decoded: this is
    the fast pass run before training or evaluation starts; `data.check` decodes everything."""
    out = []
    keys = list(self.lists)
    for i in range(len(self)):
      for key in keys:
        reason = file_problem(self.lists[key][i])
        if reason:
          out.append(DatasetError(reason, split=self.split, index=i, key=key,
                                  path=self.lists[key][i]))
          if limit is not None and len(out) >= limit:
            return out
    return out

  def check_files(self) -> None:
    """Raises the first `file_problems` entry (with the count of the others) as a
    DatasetError; see `file_problems`."""
    problems = self.file_problems()
    if problems:
      first = problems[0]
      more = (f" (and {len(problems) - 1} more missing or unreadable files in this split; "
              f"`python -m sbevnet_jax.data.check {self.dataset_json}` lists them all)"
              if len(problems) > 1 else "")
      raise DatasetError(first.reason + more, split=first.split, index=first.index,
                         key=first.key, path=first.path)

  def __len__(self) -> int:
    return len(self.lists["rgb_left"])

  def __repr__(self) -> str:
    return f"AuthorsDataset({self.dataset_json!r}, {self.split!r}, {len(self)} samples)"

  def _decode(self, key: str, index: int, fn, *args):
    path = self.lists[key][index]
    try:
      return fn(path, *args)
    except DatasetError:
      raise
    except (OSError, ValueError) as e:
      reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
      raise DatasetError(reason, split=self.split, index=index, key=key, path=path) from None

  def _fail(self, index: int, key: str, reason: str):
    raise DatasetError(reason, split=self.split, index=index, key=key,
                       path=self.lists[key][index] if key in self.lists else None)

  def __getitem__(self, index: int) -> dict:
    index = int(index)
    if not 0 <= index < len(self):
      raise IndexError(f"{self.split}: index {index} out of range [0, {len(self)})")
    s, n = self.spec, self.spec.n_hmap
    out = {"left": self._decode("rgb_left", index, decode_rgb, s.image_w, s.image_h),
           "right": self._decode("rgb_right", index, decode_rgb, s.image_w, s.image_h)}
    label = self._decode("top_seg", index, decode_label)
    mask = self._decode("mask", index, decode_mask)
    ipm = self._decode("top_ipm", index, decode_ipm)
    for key, a in (("top_seg", label), ("mask", mask), ("top_ipm", ipm)):
      if a.shape[:2] != (n, n):
        self._fail(index, key, f"BEV size {a.shape[1]}x{a.shape[0]} (file), expected "
                   f"{n}x{n} (n_hmap)")
    if label.min() < 0 or label.max() >= s.n_classes:
      self._fail(index, "top_seg", f"label ids span {label.min()}..{label.max()}, outside "
                 f"[0, {s.n_classes}) (n_classes)")
    out.update(label=label, mask=mask, ipm_rgb=ipm)
    if self._fallback_ipm_m is None:
      out["ipm_m"] = self._decode("top_ipm_m", index, decode_ipm_m)
    else:
      out["ipm_m"] = self._fallback_ipm_m.copy()
    if "confs" in self.lists:
      out["cam"] = self._decode("confs", index, decode_confs)
    else:
      out["cam"] = s.camera.as_array()
    if self.has_disparity:
      out["disparity"] = self._decode(s.disparity_key, index, decode_disparity, s.image_w,
                                      s.image_h)
    if self.has_seg:
      seg = self._decode("rgb_seg", index, decode_seg, s.image_w, s.image_h)
      if seg.max() >= s.n_classes:
        self._fail(index, "rgb_seg", f"label ids span {seg.min()}..{seg.max()}, outside "
                   f"[0, {s.n_classes}) (n_classes)")
      out["seg"] = seg
    out["index"] = np.int32(index)
    return out

  def native_size(self, index: int = 0) -> tuple[int, int]:
    """(width, height) of the stored left image of sample `index`, before any resize."""
    return self._decode("rgb_left", index, lambda p: _open_rgb(p).size)


def spec_from_files(dataset_json: str, split: str = "train", n_classes: int = 25,
                    camera: Sequence[float] | None = None, *,
                    allow_outside_paths: bool = False) -> ReaderSpec:
  """A ReaderSpec inferred from the first sample's files (native image size, BEV size)."""
  lists = load_index(dataset_json, allow_outside_paths=allow_outside_paths).get(split)
  if not lists or not lists.get("rgb_left"):
    raise DatasetError("split missing or empty", split=split, path=dataset_json)
  for key in ("rgb_left", "top_seg"):
    if key not in lists:
      raise DatasetError(f"missing key {key!r} (has {sorted(lists)})", split=split,
                         path=dataset_json)
  try:
    w, h = _open_rgb(lists["rgb_left"][0]).size
  except (OSError, ValueError) as e:
    raise DatasetError(str(e), split=split, index=0, key="rgb_left",
                       path=lists["rgb_left"][0]) from None
  try:
    n = decode_label(lists["top_seg"][0]).shape[0]
  except (OSError, ValueError) as e:
    raise DatasetError(str(e), split=split, index=0, key="top_seg",
                       path=lists["top_seg"][0]) from None
  cam = geometry.Camera.from_array(camera) if camera is not None else None
  return ReaderSpec(w, h, n, n_classes, camera=cam)


def as_mapping(sample: Mapping[str, np.ndarray]) -> dict:
  """A plain dict copy (for np.savez)."""
  return {k: np.asarray(v) for k, v in sample.items()}
