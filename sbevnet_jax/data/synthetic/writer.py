"""Generating a synthetic dataset in the authors' layout (`generate`, `ensure_dataset`).

Output tree (paths in dataset.json are relative to its folder):

  DIR/dataset.json                      {"train": {key: [paths]}, "test": {...}}
  DIR/synthetic.json                    generator options and the resolved geometry
  DIR/<split>/rgb_left/000000.png       left image, RGB
  DIR/<split>/rgb_right/000000.png      right image
  DIR/<split>/top_seg/000000.png        BEV label, 3-channel, label id in channel 2 as OpenCV
                                        reads it (red), transposed: file rows = depth X
  DIR/<split>/mask/000000.png           BEV visibility, uint8 255/0, transposed
  DIR/<split>/top_ipm/000000.png        IPM picture of the left image, RGB, transposed
  DIR/<split>/top_ipm_m/000000.npy      11 float32: M row-major, image height, image width
  DIR/<split>/confs/000000.npy          float32 [f, cx, cy, tx]
  DIR/<split>/disparity/000000.png      uint16 left disparity * 256 (0: sky / unknown)
  DIR/<split>/rgb_seg/000000.png        uint8 label id of each left-image pixel (the BEV ids;
                                        0: sky, other ground)

`dataset.json` is written last, so its presence means the dataset is complete.
"""
from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time
from typing import Any, Mapping

import cv2
import numpy as np
from tqdm import tqdm

from sbevnet_jax import errors, fileio, geometry
from sbevnet_jax.data.synthetic import render
from sbevnet_jax.data.synthetic import scene as sc

KEYS = ("rgb_left", "rgb_right", "top_seg", "mask", "top_ipm", "top_ipm_m", "confs", "disparity",
        "rgb_seg")
_EXT = {"top_ipm_m": ".npy", "confs": ".npy"}

# CARLA's camera and BEV (the authors' README command, `geometry.CARLA_*`), at 512 x 288.
_CAM, _GRID = geometry.CARLA_CAMERA, geometry.CARLA_GRID
CARLA_GEOMETRY = dict(image_w=geometry.CARLA_IMAGE_SIZE[0], image_h=geometry.CARLA_IMAGE_SIZE[1],
                      max_disp=64, n_hmap=_GRID.n, xmin=_GRID.xmin, xmax=_GRID.xmax,
                      ymin=_GRID.ymin, ymax=_GRID.ymax, f=_CAM.f, cx=_CAM.cx, cy=_CAM.cy,
                      tx=_CAM.tx, camera_ext_x=_GRID.ext_x, camera_ext_y=_GRID.ext_y,
                      camera_height=geometry.CARLA_CAMERA_HEIGHT)
# The embedded default: CARLA's field of view and BEV range at 192 x 112, 48 x 48 cells.
DEFAULT_SIZE = (192, 112)
DEFAULT_N_HMAP = 48
DEFAULT_MAX_DISP = 32
GEOMETRY_FIELDS = tuple(CARLA_GEOMETRY)


def resolve_geometry(geometry_cfg: Any = None, image_w: int | None = None,
                     image_h: int | None = None, n_hmap: int | None = None) -> dict:
  """The generator's geometry: `geometry_cfg` (a ConfigDict / dict with the
  configs/common.py fields; default CARLA's) with the image size and n_hmap overridden.

  Changing the image size scales the camera (f and cx by the width ratio, cy by the height
  ratio), so the horizontal field of view stays the same.
  """
  if geometry_cfg is None:
    g = dict(CARLA_GEOMETRY, max_disp=DEFAULT_MAX_DISP)
    image_w = DEFAULT_SIZE[0] if image_w is None else image_w
    image_h = DEFAULT_SIZE[1] if image_h is None else image_h
    n_hmap = DEFAULT_N_HMAP if n_hmap is None else n_hmap
  else:
    get = geometry_cfg.get if hasattr(geometry_cfg, "get") else lambda k: getattr(geometry_cfg, k)
    g = {k: get(k) for k in GEOMETRY_FIELDS}
    missing = [k for k, v in g.items() if v is None]
    if missing:
      raise ValueError(f"geometry is missing fields {missing}")
  g = {k: (int(v) if k in ("image_w", "image_h", "n_hmap", "max_disp") else float(v))
       for k, v in g.items()}
  w = g["image_w"] if image_w is None else int(image_w)
  h = g["image_h"] if image_h is None else int(image_h)
  if (w, h) != (g["image_w"], g["image_h"]):
    sx, sy = w / g["image_w"], h / g["image_h"]
    g.update(f=g["f"] * sx, cx=g["cx"] * sx, cy=g["cy"] * sy, image_w=w, image_h=h)
  if n_hmap is not None:
    g["n_hmap"] = int(n_hmap)
  return g


@dataclasses.dataclass(frozen=True)
class Options:
  geometry: dict
  seed: int = 0
  jitter_camera: bool = False
  supersample: int = 2
  noise_std: float = 1.0            # sensor noise (0..255 units), independent per camera
  object_depth_m: float = 5.0       # visibility: how far behind a seen face an object counts
  texture: float = 1.0              # surface-noise amplitude (0 = flat colours)
  pitch_jitter: float = 0.0         # horizon (cy) shift, uniform +- this fraction of the height
  height_jitter: float = 0.0        # camera height, uniform +- this many metres


def sample_view(opts: Options, rng: np.random.Generator | None) -> render.View:
  """The sample's camera: the configured one, or a jittered one (f, cx, cy, tx, height)."""
  g = opts.geometry
  f, cx, cy, tx, h = g["f"], g["cx"], g["cy"], g["tx"], g["camera_height"]
  if rng is not None:
    f *= rng.uniform(0.92, 1.08)
    cx += rng.uniform(-0.02, 0.02) * g["image_w"]
    cy += rng.uniform(-0.03, 0.03) * g["image_h"]
    tx *= rng.uniform(0.85, 1.15)
    h += rng.uniform(-0.1, 0.1)
  return render.View(geometry.Camera(f, cx, cy, tx), g["camera_ext_x"], g["camera_ext_y"], h,
                     g["image_w"], g["image_h"])


def grid_of(g: Mapping) -> geometry.BEVGrid:
  return geometry.BEVGrid(g["xmin"], g["xmax"], g["ymin"], g["ymax"], g["n_hmap"],
                          g["camera_ext_x"], g["camera_ext_y"])


def _rngs(opts: Options, split: str, index: int):
  sid = 0 if split == "train" else 1
  return (np.random.default_rng([opts.seed, sid, index, 0]),
          np.random.default_rng([opts.seed, sid, index, 1]),
          np.random.default_rng([opts.seed, sid, index, 2]))


def town_of(split: str, index: int) -> sc.TownStyle:
  return sc.TRAIN_TOWNS[index % len(sc.TRAIN_TOWNS)] if split == "train" else sc.TEST_TOWN


def render_sample(scene: sc.Scene, view: render.View, grid: geometry.BEVGrid, opts: Options,
                  noise_rng: np.random.Generator) -> dict:
  """Everything one sample stores, in network order (BEV [Y, X]), before file encoding."""
  imgs, depth, seg = [], None, None
  for right in (False, True):
    img, t, prim = render.render_view(scene, view, right, opts.supersample, with_prim=True,
                                      texture=opts.texture)
    img = img * 255.0
    if opts.noise_std > 0:
      img = img + noise_rng.normal(0, opts.noise_std, img.shape)
    imgs.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    if not right:
      depth, seg = t, render.semantic_image(scene, view, t, prim)
  label, owner = render.bev_labels(scene, grid)
  mask = render.visibility_mask(scene, view, grid, owner, opts.object_depth_m)
  m = geometry.ground_homography(view.cam, grid, view.height)
  return dict(left=imgs[0], right=imgs[1], disparity=render.disparity_from_depth(depth, view),
              seg=seg,
              label=label, mask=mask, ipm_file=render.ipm_picture(imgs[0], m, grid.n),
              ipm_m=geometry.ipm_m_vector(m, view.image_h, view.image_w),
              cam=view.cam.as_array(), owner=owner)


def bounce(view: render.View, opts: Options, rng: np.random.Generator) -> render.View:
  """The vehicle's pitch and bounce: the horizon (cy) moves by up to `pitch_jitter` of the
  image height (a small pitch rotation, to first order) and the camera height by up to
  `height_jitter` metres. Neither changes a disparity (f tx / depth), so stereo depth is
  unaffected while depth read from the image row alone (the ground-plane cue) is not; the
  stored camera (`confs`) and homography (`top_ipm_m`) are the sample's true ones."""
  if opts.pitch_jitter <= 0 and opts.height_jitter <= 0:
    return view
  dv = rng.uniform(-1, 1) * opts.pitch_jitter * view.image_h
  dh = rng.uniform(-1, 1) * opts.height_jitter
  cam = geometry.Camera(view.cam.f, view.cam.cx, view.cam.cy + dv, view.cam.tx)
  return dataclasses.replace(view, cam=cam, height=view.height + dh)


def make_sample(opts: Options, split: str, index: int):
  """(scene, view, sample dict) of sample `index` of `split`, deterministic in (seed, split, index)."""
  rs, rj, rn = _rngs(opts, split, index)
  scene = sc.sample_scene(rs, town_of(split, index))
  view = sample_view(opts, rj if opts.jitter_camera else None)
  view = bounce(view, opts, np.random.default_rng([opts.seed, 0 if split == "train" else 1,
                                                   index, 3]))
  return scene, view, render_sample(scene, view, grid_of(opts.geometry), opts, rn)


def rel_path(split: str, key: str, index: int) -> str:
  return f"{split}/{key}/{index:06d}{_EXT.get(key, '.png')}"


def write_sample(out_dir: str, split: str, index: int, s: Mapping) -> None:
  """Encodes one sample into the authors' files."""
  def p(key):
    path = os.path.join(out_dir, rel_path(split, key, index))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    return path
  png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
  ok = cv2.imwrite(p("rgb_left"), s["left"][:, :, ::-1], png)
  ok &= cv2.imwrite(p("rgb_right"), s["right"][:, :, ::-1], png)
  lab = s["label"].T.astype(np.uint8)                         # file rows = depth X
  ok &= cv2.imwrite(p("top_seg"), np.stack([np.zeros_like(lab), np.zeros_like(lab), lab], -1), png)
  ok &= cv2.imwrite(p("mask"), (s["mask"].T * 255).astype(np.uint8), png)
  ok &= cv2.imwrite(p("top_ipm"), s["ipm_file"][:, :, ::-1], png)
  disp = np.clip(np.rint(s["disparity"] * 256.0), 0, 65535).astype(np.uint16)
  ok &= cv2.imwrite(p("disparity"), disp, png)
  ok &= cv2.imwrite(p("rgb_seg"), np.asarray(s["seg"], np.uint8), png)
  if not ok:
    raise OSError(f"could not write sample {split}[{index}] under {out_dir}")
  np.save(p("top_ipm_m"), np.asarray(s["ipm_m"], np.float32))
  np.save(p("confs"), np.asarray(s["cam"], np.float32))


def _work(args):
  out_dir, opts, split, index = args
  _, _, s = make_sample(opts, split, index)
  write_sample(out_dir, split, index, s)
  return split, index


def _default_workers() -> int:
  try:
    return max(1, len(os.sched_getaffinity(0)))
  except AttributeError:
    return max(1, os.cpu_count() or 1)


def generate(out_dir: str, *, num_train: int = 600, num_test: int = 100,
             image_w: int | None = None, image_h: int | None = None, n_hmap: int | None = None,
             seed: int = 0, jitter_camera: bool = False, supersample: int = 2,
             noise_std: float = 1.0, object_depth_m: float = 5.0, texture: float = 1.0,
             pitch_jitter: float = 0.0, height_jitter: float = 0.0,
             geometry: Any = None,
             workers: int | None = None, progress: bool = True, overwrite: bool = False) -> str:
  """Renders a synthetic dataset into `out_dir` in the authors' layout; returns dataset.json's path.

  Args:
    num_train, num_test: samples per split (train from towns 01-04, test from town 05).
    image_w, image_h, n_hmap: override the geometry's image size / BEV cells (the camera is
      scaled with the image); without `geometry`, CARLA's camera at 192 x 112, 48 cells.
    seed: the dataset seed; a sample depends only on (seed, split, index).
    jitter_camera: per-sample cameras (f +-8%, cx +-2%, cy +-3%, tx +-15%, height +-0.1 m),
      stored in `confs` and `top_ipm_m`.
    supersample: sub-pixels per axis for anti-aliasing.
    noise_std: sensor noise std in 0..255 units (independent per camera).
    object_depth_m: see `render.visibility_mask`.
    texture: amplitude of the procedural surface noise (1 = default, 0 = flat colours).
    pitch_jitter, height_jitter: per-sample horizon shift (fraction of the image height) and
      camera height change (m), uniform +-; see `bounce`.
    geometry: a ConfigDict / dict with the configs/common.py geometry fields.
    workers: processes (default: all cores); 0 or 1 renders in this process.
  """
  json_path = os.path.join(out_dir, "dataset.json")
  if os.path.exists(json_path) and not overwrite:
    raise FileExistsError(f"{json_path} exists (pass overwrite=True / --overwrite)")
  g = resolve_geometry(geometry, image_w, image_h, n_hmap)
  opts = Options(g, int(seed), bool(jitter_camera), int(supersample), float(noise_std),
                 float(object_depth_m), float(texture), float(pitch_jitter),
                 float(height_jitter))
  counts = {"train": int(num_train), "test": int(num_test)}
  for split in counts:
    for key in KEYS:
      os.makedirs(os.path.join(out_dir, split, key), exist_ok=True)
  if os.path.exists(json_path):
    os.remove(json_path)
  tasks = [(out_dir, opts, split, i) for split, n in counts.items() for i in range(n)]
  workers = _default_workers() if workers is None else int(workers)
  t0 = time.time()
  bar = _progress(len(tasks), progress)
  if workers <= 1:
    for t in tasks:
      _work(t)
      bar.update(1)
  else:
    with mp.get_context("spawn").Pool(workers) as pool:
      for _ in pool.imap_unordered(_work, tasks, chunksize=4):
        bar.update(1)
      pool.close()
      pool.join()
  bar.close()
  meta = dict(generator="sbevnet_jax.data.synthetic", geometry=g,
              options=dict(seed=opts.seed, jitter_camera=opts.jitter_camera,
                           supersample=opts.supersample, noise_std=opts.noise_std,
                           object_depth_m=opts.object_depth_m, texture=opts.texture,
                           pitch_jitter=opts.pitch_jitter, height_jitter=opts.height_jitter),
              counts=counts, towns={"train": [t.name for t in sc.TRAIN_TOWNS],
                                    "test": [sc.TEST_TOWN.name]},
              seconds=round(time.time() - t0, 2), workers=workers)
  fileio.atomic_write_json(os.path.join(out_dir, "synthetic.json"), meta, indent=1)
  index = {split: {key: [rel_path(split, key, i) for i in range(n)] for key in KEYS}
           for split, n in counts.items()}
  fileio.atomic_write_json(json_path, index)
  return json_path


def _progress(total, enabled):
  return tqdm(total=total, desc="rendering", unit="sample", smoothing=0.1, disable=not enabled)


def ensure_dataset(config: Any) -> str:
  """Returns config.data.dataset_json, rendering the synthetic dataset first when it is
  missing and config.data.generate_if_missing is set.

  The dataset is generated with `geometry=config.geometry` and `**config.data.synthetic`.
  An existing synthetic dataset whose recorded geometry differs from the config's raises an
  errors.ConfigError (a ValueError; regenerate it, or point dataset_json elsewhere).
  """
  path = config.data.dataset_json
  if not os.path.exists(path):
    if not config.data.get("generate_if_missing", False):
      raise errors.InputFileError(
          f"{path} not found; render the synthetic dataset with `python -m "
          f"sbevnet_jax.data.synthetic --out {os.path.dirname(path) or '.'}` or set "
          "data.generate_if_missing=True")
    opts = dict(config.data.get("synthetic", {}) or {})
    opts.pop("out_dir", None)
    generate(os.path.dirname(path) or ".", geometry=config.geometry, **opts)
  check_geometry_matches(path, config.geometry)
  check_options_match(path, dict(config.data.get("synthetic", {}) or {}))
  return path


def check_options_match(dataset_json: str, options: Mapping) -> None:
  """Raises errors.ConfigError when a synthetic dataset was rendered with other generator options
  (seed, texture, noise_std, ...) than the config asks for (sample counts may differ)."""
  meta_path = os.path.join(os.path.dirname(dataset_json), "synthetic.json")
  if not os.path.exists(meta_path):
    return
  with open(meta_path) as fh:
    rec = json.load(fh).get("options", {})
  diff = {k: (rec[k], v) for k, v in options.items()
          if k in rec and k not in ("workers", "progress") and rec[k] != v
          and not (isinstance(v, (int, float)) and abs(float(rec[k]) - float(v)) < 1e-9)}
  if diff:
    raise errors.ConfigError(
        f"{dataset_json} was rendered with other generator options (dataset vs "
                     f"config.data.synthetic: {diff}); regenerate it (--overwrite) or point "
                     "config.data.dataset_json elsewhere")


def check_geometry_matches(dataset_json: str, geometry_cfg: Any, tol: float = 1e-4) -> None:
  """Raises errors.ConfigError when a synthetic dataset (its `synthetic.json`) was rendered for
  another geometry than `geometry_cfg` (baseline, camera, image size, BEV range and cells; the
  disparity range is the network's, not the renderer's): the message names every field that
  differs with both values, and the two ways out."""
  meta_path = os.path.join(os.path.dirname(dataset_json), "synthetic.json")
  if not os.path.exists(meta_path):
    return
  try:
    with open(meta_path) as fh:
      rec = json.load(fh)["geometry"]
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise errors.ConfigError(f"{meta_path}: unreadable ({type(e).__name__}: {e}); re-render "
                             "the dataset") from None
  get = geometry_cfg.get if hasattr(geometry_cfg, "get") else lambda k: getattr(geometry_cfg, k)
  diff = {k: (rec[k], get(k)) for k in GEOMETRY_FIELDS
          if k != "max_disp" and k in rec and get(k) is not None
          and abs(float(rec[k]) - float(get(k))) > tol * max(1.0, abs(float(rec[k])))}
  if diff:
    fields = "; ".join(f"geometry.{k}: dataset {a:g}, config {b:g}" for k, (a, b) in diff.items())
    folder = os.path.dirname(dataset_json) or "."
    overrides = " ".join(f"--config.geometry.{k}={a:g}" for k, (a, _) in diff.items())
    raise errors.ConfigError(
        f"{dataset_json} was rendered for another geometry ({meta_path}): {fields}. Either "
        f"re-render it for this config (`python -m sbevnet_jax.data.synthetic --out {folder} "
        "--overwrite --config=CONFIG`, or delete the folder and let the config render it), or "
        f"train for the dataset's geometry ({overrides})")
