"""Proxy disparity: a classical matcher's confident pixels, a depth signal that needs no label.

  python -m sbevnet_jax.data.proxy_disparity [--config=configs/synthetic.py]
      [--dataset_json PATH] [--split train] [--sweep]

For every pair of a split (the training split by default) it matches the rectified pair with
OpenCV's semi-global matcher (`cv2.StereoSGBM`) at the network's image size
(`geometry.image_w` x `geometry.image_h`), keeps only the pixels that pass

  - a left-right consistency check: the right image is matched against the left one too, and
    a left pixel is kept when the right pixel it lands on points back within `lr_tolerance` px
    (and the matcher's own check on its cost volume agrees within the same tolerance);
  - the matcher's uniqueness test (`uniqueness`: the best cost beats every other disparity by
    that many percent) and its speckle filter (small islands of disparity are dropped);
  - a texture test: the left image's grey-level standard deviation over the matching block is
    at least `min_texture` (a textureless patch matches anywhere);

and writes the result beside the images as `<split>/proxy_disparity/<name>.png`, uint16 =
disparity * 256 with 0 = unknown (the KITTI convention of the `disparity` key), then adds a
`proxy_disparity` list to the split in dataset.json. The ground-truth `disparity` key is never
overwritten; where it exists, the tool reports the proxy's end-point error and 3-px error on the
kept pixels. `loss.disparity_key = "proxy_disparity"` trains the cost volume on it.

Parameters (`params_for`): the search range is `search_factor` times the config's
`geometry.max_disp`, rounded up to a multiple of 16 (the matcher's unit), since scenes hold
disparities beyond the head's range and a search that stops at it would match those pixels
wrongly; the pair is padded on the left by that range so the leftmost columns are searched too
(`pad_left`; without it the matcher leaves them unknown). How the defaults were chosen: the
sweep (`--sweep`, the training split only), docs/data.md.

Resume: the parameters are written first (`<split>/proxy_disparity/params.json`); a pair
whose PNG exists under the same parameters is skipped, and each PNG is written atomically, so
an interrupted run continues where it stopped. dataset.json is rewritten (atomically) last.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Iterable, Mapping, Sequence

import cv2
import numpy as np
from absl import app, flags
from tqdm import tqdm

from sbevnet_jax import cli, errors, fileio
from sbevnet_jax.data import authors_format

KEY = "proxy_disparity"                 # the dataset.json key this tool writes
FOLDER = "proxy_disparity"              # beside the split's image folders
PARAMS_FILE = "params.json"             # in that folder: the parameters its PNGs were made with
SUMMARY_FILE = "summary.json"           # in that folder: density and errors of the last run


@dataclasses.dataclass(frozen=True)
class MatcherParams:
  """The matcher and its filters (module docstring). `num_disparities` is the search range
  (px, a multiple of 16)."""
  num_disparities: int
  block_size: int = 5
  uniqueness: int = 10
  lr_tolerance: float = 1.0
  min_texture: float = 1.0
  speckle_window: int = 50
  speckle_range: int = 2
  pad_left: bool = True
  p1: int = 8                      # smoothness penalties per channel and block pixel
  p2: int = 32

  def __post_init__(self):
    if self.num_disparities < 16 or self.num_disparities % 16:
      raise errors.ConfigError(f"proxy disparity: num_disparities={self.num_disparities} must "
                               "be a positive multiple of 16")
    if self.block_size < 1 or self.block_size % 2 == 0:
      raise errors.ConfigError(f"proxy disparity: block_size={self.block_size} must be odd")

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)


def params_for(max_disp: int, search_factor: float = 1.5, **changes) -> MatcherParams:
  """The default parameters for a config whose disparity range is `max_disp` px: a search of
  `search_factor * max_disp` rounded up to a multiple of 16, and `changes`."""
  n = max(16, 16 * math.ceil(search_factor * int(max_disp) / 16))
  return MatcherParams(num_disparities=n, **changes)


# ----------------------------------------------------------------------------- matching


def _sgbm(p: MatcherParams) -> Any:
  area = p.block_size * p.block_size
  # OpenCV's own left-right check (on its cost volume; it is on even when disp12MaxDiff is not
  # positive, at 1 px) takes the same tolerance as `left_right_consistent`, and a tolerance
  # past the search range turns both off.
  internal = (max(1, math.ceil(p.lr_tolerance)) if p.lr_tolerance < p.num_disparities
              else 1 << 20)
  return cv2.StereoSGBM_create(
      minDisparity=0, numDisparities=p.num_disparities, blockSize=p.block_size,
      P1=p.p1 * area, P2=p.p2 * area, disp12MaxDiff=internal, uniquenessRatio=p.uniqueness,
      speckleWindowSize=p.speckle_window, speckleRange=p.speckle_range, preFilterCap=63,
      mode=cv2.STEREO_SGBM_MODE_SGBM)


def _raw(matcher: Any, left: np.ndarray, right: np.ndarray, pad: int) -> np.ndarray:
  """The matcher's disparity of `left` (px, float32; < 0 where it gives none), the pair padded
  on the left by `pad` replicated columns and cropped back."""
  if pad:
    left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
  d = matcher.compute(left, right).astype(np.float32) / 16.0   # fixed point, 4 fraction bits
  return d[:, pad:] if pad else d


def local_std(gray: np.ndarray, block: int) -> np.ndarray:
  """Standard deviation of `gray` over `block` x `block` windows (edges replicated)."""
  g = gray.astype(np.float32)
  k = (block, block)
  mean = cv2.blur(g, k, borderType=cv2.BORDER_REPLICATE)
  sq = cv2.blur(g * g, k, borderType=cv2.BORDER_REPLICATE)
  return np.sqrt(np.maximum(sq - mean * mean, 0.0))


def left_right_consistent(d_left: np.ndarray, d_right: np.ndarray,
                          tolerance: float) -> np.ndarray:
  """bool [H, W]: left pixels whose disparity d lands on a right pixel (x - d, rounded) whose
  own disparity agrees within `tolerance` px. Negative values are unknown."""
  h, w = d_left.shape
  xs = np.arange(w, dtype=np.float32)[None, :]
  xr = np.rint(xs - d_left).astype(np.int64)
  inside = (d_left >= 0) & (xr >= 0) & (xr < w)
  back = np.take_along_axis(d_right, np.clip(xr, 0, w - 1), axis=1)
  return inside & (back >= 0) & (np.abs(back - d_left) <= tolerance)


def to_gray(image: np.ndarray) -> np.ndarray:
  """uint8 [H, W] grey of an RGB uint8 [H, W, 3] image (a grey image is returned as is)."""
  return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def match(left: np.ndarray, right: np.ndarray, p: MatcherParams) -> np.ndarray:
  """The proxy disparity of a rectified pair (uint8 RGB or grey, [H, W(, 3)]): float32
  [H, W] px of the left view, 0 where a filter drops the pixel (module docstring)."""
  gl, gr = to_gray(left), to_gray(right)
  if gl.shape != gr.shape:
    raise ValueError(f"left {gl.shape} and right {gr.shape} differ in size")
  matcher = _sgbm(p)
  pad = p.num_disparities if p.pad_left else 0
  d_left = _raw(matcher, gl, gr, pad)
  # The right view's disparity: the mirrored pair, right as the reference, matched the same way.
  d_right = _raw(matcher, np.ascontiguousarray(gr[:, ::-1]),
                 np.ascontiguousarray(gl[:, ::-1]), pad)[:, ::-1]
  keep = left_right_consistent(d_left, np.ascontiguousarray(d_right), p.lr_tolerance)
  keep &= local_std(gl, p.block_size) >= p.min_texture
  keep &= d_left > 0
  return np.where(keep, d_left, 0.0).astype(np.float32)


# ----------------------------------------------------------------------------- files


def encode(disparity: np.ndarray) -> bytes:
  """PNG bytes of a disparity map: uint16 = rint(disparity * 256), 0 = unknown."""
  a = np.clip(np.rint(np.asarray(disparity, np.float64) * 256.0), 0, 65535).astype(np.uint16)
  ok, buf = cv2.imencode(".png", a, [cv2.IMWRITE_PNG_COMPRESSION, 3])
  if not ok:
    raise OSError("could not encode a disparity PNG")
  return buf.tobytes()


def proxy_path(left_path: str) -> str:
  """Where the proxy of the pair whose left image is `left_path` goes:
  `<split folder>/proxy_disparity/<name>.png` (the image folder's sibling)."""
  split_dir = os.path.dirname(os.path.dirname(left_path))
  stem = os.path.splitext(os.path.basename(left_path))[0]
  return os.path.join(split_dir, FOLDER, stem + ".png")


def read_pair(left_path: str, right_path: str, size: tuple[int, int]) -> tuple[np.ndarray,
                                                                               np.ndarray]:
  """The pair as uint8 RGB at `size` (w, h), resized (area filter) when stored at another
  size with the same aspect ratio."""
  out = []
  for path in (left_path, right_path):
    a = cv2.imread(path, cv2.IMREAD_COLOR)
    if a is None:
      raise ValueError(f"{path}: unreadable image (OpenCV could not decode it)")
    h, w = a.shape[:2]
    if (w, h) != tuple(size):
      if abs(w / h - size[0] / size[1]) > 1e-6:
        raise ValueError(f"{path}: image is {w}x{h} (WxH), aspect ratio differs from the "
                         f"configured {size[0]}x{size[1]}")
      a = cv2.resize(a, tuple(size), interpolation=cv2.INTER_AREA)
    out.append(cv2.cvtColor(a, cv2.COLOR_BGR2RGB))
  return out[0], out[1]


# ----------------------------------------------------------------------------- scores


def error_sums(proxy: np.ndarray, truth: np.ndarray | None) -> dict:
  """Counts behind `summarise`: pixels, kept pixels, and where `truth` is given (0 = unknown)
  the known ones, the kept known ones, their absolute error sum and those off by > 3 px."""
  kept = proxy > 0
  out = {"pixels": int(proxy.size), "kept": int(kept.sum())}
  if truth is not None:
    known = truth > 0
    both = kept & known
    err = np.abs(proxy - truth)[both]
    out.update(known=int(known.sum()), kept_known=int(both.sum()), abs_err=float(err.sum()),
               bad3=int((err > 3.0).sum()))
  return out


def summarise(sums: Iterable[Mapping]) -> dict:
  """{'pairs', 'density_pct' (kept of all pixels), and with ground truth 'known_kept_pct'
  (kept of the pixels with a true disparity), 'epe' (px) and 'bad3_pct' on the kept ones}."""
  sums = list(sums)
  total = {k: sum(s.get(k, 0) for s in sums) for k in ("pixels", "kept", "known", "kept_known",
                                                       "abs_err", "bad3")}
  out = {"pairs": len(sums),
         "density_pct": 100.0 * total["kept"] / total["pixels"] if total["pixels"] else 0.0}
  if sums and all("known" in s for s in sums):
    n = total["kept_known"]
    out.update(known_kept_pct=100.0 * n / total["known"] if total["known"] else 0.0,
               epe=total["abs_err"] / n if n else float("nan"),
               bad3_pct=100.0 * total["bad3"] / n if n else float("nan"))
  return out


def describe(summary: Mapping) -> str:
  """One line a user reads before training on the proxy."""
  text = (f"proxy disparity of {summary['pairs']} pairs: {summary['density_pct']:.1f}% of the "
          "pixels kept")
  if "epe" in summary:
    text += (f" ({summary['known_kept_pct']:.1f}% of those with a true disparity); on the kept "
             f"pixels EPE {summary['epe']:.2f} px, 3-px error {summary['bad3_pct']:.2f}%")
  return text


# ----------------------------------------------------------------------------- the tool


def _split_lists(dataset_json: str, split: str, allow_outside: bool) -> dict:
  index = authors_format.load_index(dataset_json, allow_outside_paths=allow_outside)
  if split not in index:
    raise authors_format.DatasetError(f"split not in dataset.json (has {sorted(index)})",
                                      split=split, path=dataset_json)
  lists = index[split]
  for key in ("rgb_left", "rgb_right"):
    if key not in lists:
      raise authors_format.DatasetError(f"missing key {key!r} (has {sorted(lists)})",
                                        split=split, path=dataset_json)
  for i in range(len(lists["rgb_left"])):
    for key in ("rgb_left", "rgb_right"):
      reason = authors_format.file_problem(lists[key][i])
      if reason:
        raise authors_format.DatasetError(
            f"{reason}; the proxy disparity needs every pair's images", split=split, index=i,
            key=key, path=lists[key][i])
  return lists


def _read_truth(lists: Mapping, i: int, size: tuple[int, int]) -> np.ndarray | None:
  if "disparity" not in lists:
    return None
  return authors_format.decode_disparity(lists["disparity"][i], size[0], size[1])


def _load_png(path: str) -> np.ndarray | None:
  a = cv2.imread(path, cv2.IMREAD_UNCHANGED) if os.path.isfile(path) else None
  if a is None or a.ndim != 2 or a.dtype != np.uint16:
    return None
  return a.astype(np.float32) / np.float32(256.0)


def compute(dataset_json: str, params: MatcherParams, size: tuple[int, int], *,
            split: str = "train", allow_outside_paths: bool = False, progress: bool = True,
            limit: int | None = None, write: bool = True, score: bool = True) -> dict:
  """The proxy disparity of every pair of `split` (the first `limit` with `limit`), written
  beside the images and listed in dataset.json under `proxy_disparity` (`write=False`: only
  scored, nothing written, as the sweep does). `score`: compare with the ground-truth
  `disparity` where the split lists it (False: no ground-truth file is opened). Returns the
  summary (`summarise`) with the parameters, the number of pairs computed now and of those
  already done."""
  lists = _split_lists(dataset_json, split, allow_outside_paths)
  n = len(lists["rgb_left"]) if limit is None else min(limit, len(lists["rgb_left"]))
  paths = [proxy_path(p) for p in lists["rgb_left"][:n]]
  folder = os.path.dirname(paths[0]) if paths else None
  same = False
  if write and folder:
    params_path = os.path.join(folder, PARAMS_FILE)
    recorded = None
    if os.path.exists(params_path):
      try:
        with open(params_path) as f:
          recorded = json.load(f)
      except (OSError, json.JSONDecodeError):
        recorded = None
    same = recorded == {"params": params.to_dict(), "size": list(size)}
    if not same:
      fileio.atomic_write_json(params_path, {"params": params.to_dict(), "size": list(size)},
                               indent=1)
  sums, done, new = [], 0, 0
  bar = tqdm(range(n), desc=f"proxy disparity ({split})", unit="pair", disable=not progress)
  for i in bar:
    proxy = _load_png(paths[i]) if (write and same) else None
    if proxy is not None and proxy.shape == (size[1], size[0]):
      done += 1
    else:
      try:
        left, right = read_pair(lists["rgb_left"][i], lists["rgb_right"][i], size)
      except ValueError as e:
        raise authors_format.DatasetError(str(e), split=split, index=i, key="rgb_left") from None
      proxy = match(left, right, params)
      new += 1
      if write:
        fileio.atomic_write(paths[i], encode(proxy))
        proxy = _load_png(paths[i])
    sums.append(error_sums(proxy, _read_truth(lists, i, size) if score else None))
  bar.close()
  summary = dict(summarise(sums), params=params.to_dict(), size=list(size), computed=new,
                 already_done=done)
  if write and folder:
    fileio.atomic_write_json(os.path.join(folder, SUMMARY_FILE), summary, indent=1)
    if n == len(lists["rgb_left"]):
      _list_in_index(dataset_json, split, paths)
  return summary


def _list_in_index(dataset_json: str, split: str, paths: Sequence[str]) -> None:
  """Adds (or replaces) `proxy_disparity` in `split` of dataset.json, paths relative to it."""
  with open(dataset_json) as f:
    raw = json.load(f)
  root = os.path.dirname(os.path.abspath(dataset_json))
  raw[split][KEY] = [os.path.relpath(os.path.abspath(p), root) for p in paths]
  fileio.atomic_write_json(dataset_json, raw)


def has_proxy(dataset_json: str, split: str = "train") -> bool:
  """Whether `split` of dataset.json lists `proxy_disparity`."""
  try:
    with open(dataset_json) as f:
      return KEY in json.load(f).get(split, {})
  except (OSError, json.JSONDecodeError, AttributeError):
    return False


def params_of_config(config: Any) -> MatcherParams:
  """The default parameters for a config (`params_for` its `geometry.max_disp`)."""
  return params_for(int(config.geometry.max_disp))


def ensure_for_config(config: Any, progress: bool = True) -> dict | None:
  """Computes the proxy for the config's training split when it is not listed yet (what
  train.py does on first use with `loss.disparity_key = "proxy_disparity"`; a training reads
  no ground truth, so neither does this: no scores); returns the summary, or None when it was
  already there."""
  path = str(config.data.dataset_json)
  if has_proxy(path):
    return None
  g = config.geometry
  summary = compute(path, params_of_config(config), (int(g.image_w), int(g.image_h)),
                    allow_outside_paths=bool(config.data.get("allow_outside_paths", False)),
                    progress=progress, score=False)
  print(describe(summary) + f" (its scores against a ground truth: python -m "
        f"sbevnet_jax.data.proxy_disparity --dataset_json {path})", flush=True)
  return summary


# ----------------------------------------------------------------------------- the sweep

SWEEP = {"search_factor": (1.0, 1.5, 2.0), "block_size": (3, 5, 7), "uniqueness": (5, 10, 15),
         "min_texture": (0.0, 1.0, 2.0), "pad_left": (False, True)}


def sweep(dataset_json: str, max_disp: int, size: tuple[int, int], *, pairs: int = 40,
          allow_outside_paths: bool = False) -> list[dict]:
  """One parameter at a time around the defaults (`SWEEP`), each scored on the first `pairs`
  training pairs (nothing written): [{'param', 'value', summary...}]."""
  base = dict(search_factor=1.5)
  rows = []
  for name, values in SWEEP.items():
    for v in values:
      kw = dict(base, **{name: v})
      factor = kw.pop("search_factor")
      p = params_for(max_disp, factor, **kw)
      s = compute(dataset_json, p, size, split="train", allow_outside_paths=allow_outside_paths,
                  progress=False, limit=pairs, write=False)
      rows.append({"param": name, "value": v, "num_disparities": p.num_disparities,
                   **{k: s[k] for k in ("density_pct", "known_kept_pct", "epe", "bad3_pct")
                      if k in s}})
  return rows


def sweep_table(rows: Sequence[Mapping]) -> str:
  """The sweep as a Markdown table."""
  lines = ["| parameter | value | search (px) | kept % | kept % of known | EPE (px) | 3-px % |",
           "|---|---|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['param']} | {r['value']} | {r['num_disparities']} | "
                 f"{r['density_pct']:.1f} | {r.get('known_kept_pct', float('nan')):.1f} | "
                 f"{r.get('epe', float('nan')):.3f} | {r.get('bad3_pct', float('nan')):.2f} |")
  return "\n".join(lines)


# ----------------------------------------------------------------------------- command line

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
_CONFIG = cli.DEFINE_config("config", "configs/synthetic.py", "config whose image size and "
                            "disparity range (geometry.max_disp) the matcher uses",
                            flag_values=FLAGS)
cli.DEFINE_dataset_json("dataset.json whose pairs to match (default: the config's "
                        "data.dataset_json)", FLAGS, config="config")
flags.DEFINE_string("split", "train", "which split (the proxy trains; the test split needs "
                    "none)", **_F)
flags.DEFINE_boolean("sweep", False, "score the parameter sweep (SWEEP) on the first --pairs "
                     "pairs of the training split, print it as a table and write nothing", **_F)
flags.DEFINE_integer("pairs", 40, "pairs the sweep scores", **_F)
flags.DEFINE_boolean("progress", True, "progress bar", **_F)


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  config = _CONFIG.value
  path = str(config.data.dataset_json)
  if not os.path.exists(path):
    raise authors_format.DatasetError("dataset.json not found (render or download the dataset "
                                      "first; docs/data.md)", path=path)
  g = config.geometry
  size = (int(g.image_w), int(g.image_h))
  outside = bool(config.data.get("allow_outside_paths", False))
  if FLAGS.sweep:
    rows = sweep(path, int(g.max_disp), size, pairs=FLAGS.pairs, allow_outside_paths=outside)
    print(f"sweep on the first {FLAGS.pairs} training pairs of {path} (geometry.max_disp "
          f"{int(g.max_disp)}, {size[0]}x{size[1]}); one parameter at a time around the "
          "defaults")
    print(sweep_table(rows))
    return 0
  summary = compute(path, params_of_config(config), size, split=FLAGS.split,
                    allow_outside_paths=outside, progress=FLAGS.progress)
  print(describe(summary) + f" ({summary['computed']} computed, {summary['already_done']} "
        f"already done); listed as '{KEY}' in {path}")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
