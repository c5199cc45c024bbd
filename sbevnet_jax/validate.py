"""Up-front config validation: every field a run reads, checked before anything is built or
compiled, each refusal naming the field, the value and what would work.

`check_config(config, training=...)` is called by training (`training.setup_run`, so also by
the study runner for every row), evaluation (`eval_runs.load_members`), prediction
(`predict.predictor.make_setup` through the checkpoint's config) and `data.check --config`. It
raises one `errors.ConfigError` listing every problem found (one line each), or an
`errors.ShardingError` for a batch the devices cannot split (`sharding.check_divisible`, the
nearest batch sizes that work). The network's own constraints (variant, widths, image size,
max_disp, n_hmap, the stereo geometry) are `models.validate_spec`'s, reached through
`models.spec_from_config` unless the caller brings its own model (`model=False`).

Datasets are validated where they are opened (`data/authors_format.py`: paths inside the
dataset folder, every listed file present and readable); cameras and calibration files in
`predict/cameras.py`; run directories in `checkpoints.py`. docs/reliability.md has the whole list.
"""
from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np

from sbevnet_jax import checkpoints, errors, geometry, models, sharding

# The dataset keys the disparity loss can read (`loss.disparity_key`): the ground truth, or the
# proxy of `sbevnet_jax.data.proxy_disparity`.
DISPARITY_KEYS = ("disparity", "proxy_disparity")


def _get(config: Any, path: str, default: Any = None) -> Any:
  node = config
  for part in path.split("."):
    if node is None or not hasattr(node, "get"):
      return default
    node = node.get(part, None)
  return default if node is None else node


class _Problems:
  def __init__(self, config: Any):
    self.config, self.lines = config, []

  def add(self, text: str) -> None:
    self.lines.append(text)

  def number(self, path: str, *, lo: float | None = None, hi: float | None = None,
             lo_open: bool = False, hi_open: bool = False, integer: bool = False,
             what: str = "") -> None:
    v = _get(self.config, path)
    if v is None:
      return
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
    if ok and integer and float(v) != int(v):
      ok = False
    if ok:
      x = float(v)
      ok = math.isfinite(x)
      if ok and lo is not None:
        ok = x > lo if lo_open else x >= lo
      if ok and hi is not None:
        ok = x < hi if hi_open else x <= hi
    if not ok:
      rng = ""
      if lo is not None and hi is not None:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
      elif lo is not None:
        rng = f"{'>' if lo_open else '>='} {lo:g}"
      elif hi is not None:
        rng = f"{'<' if hi_open else '<='} {hi:g}"
      kind = "an integer" if integer else "a finite number"
      self.add(f"{path}={v!r}: must be {kind} {rng}".rstrip() + (f" ({what})" if what else ""))


def check_config(config: Any, *, training: bool = False, model: bool = True,
                 mesh: Any = None) -> None:
  """Refuses a config that cannot run (see the module docstring).

  Args:
    training: also check the fields only training reads (optim, train, data workers,
      train_fraction) and, with `mesh`, that `optim.batch_size` splits over its devices.
    model: also validate the network (`models.spec_from_config`); False when the caller
      supplies its own model (tests) or needs none (data.check).
  Raises errors.ConfigError (every problem, one per line) or errors.ShardingError.
  """
  p = _Problems(config)
  for section in ("data", "geometry", "model", "eval") + (("optim", "train") if training else ()):
    if not hasattr(_get(config, section), "get"):
      raise errors.ConfigError(f"config has no section {section!r}; build configs on "
                               "config_lib.base_config() (see configs/)")
  g = config.geometry
  # --- geometry: the camera and the BEV grid
  for f in ("f", "tx", "camera_height"):
    p.number(f"geometry.{f}", lo=0, lo_open=True)
  for f in ("cx", "cy", "xmin", "xmax", "ymin", "ymax", "camera_ext_x", "camera_ext_y"):
    p.number(f"geometry.{f}")
  for f in ("image_w", "image_h", "max_disp", "n_hmap"):
    p.number(f"geometry.{f}", lo=1, integer=True)
  if not p.lines:
    w, h = int(g.image_w), int(g.image_h)
    if not 0 <= float(g.cx) <= w:
      p.add(f"geometry.cx={g.cx}: the principal point must lie inside the image, in [0, {w}] "
            f"(geometry.image_w={w})")
    if not 0 <= float(g.cy) <= h:
      p.add(f"geometry.cy={g.cy}: the principal point must lie inside the image, in [0, {h}] "
            f"(geometry.image_h={h})")
    if not float(g.xmax) > float(g.xmin):
      p.add(f"geometry.xmin={g.xmin}, geometry.xmax={g.xmax}: the depth range is empty "
            "(xmax must exceed xmin)")
    if not float(g.ymax) > float(g.ymin):
      p.add(f"geometry.ymin={g.ymin}, geometry.ymax={g.ymax}: the lateral range is empty "
            "(ymax must exceed ymin)")
    if not float(g.xmin) > float(g.camera_ext_x):
      p.add(f"geometry.xmin={g.xmin}: the BEV grid must start in front of the camera at "
            f"geometry.camera_ext_x={g.camera_ext_x} (depth > 0)")
  if not p.lines:
    cam, grid = geometry.Camera.from_config(g), geometry.BEVGrid.from_config(g)
    problem = None
    try:
      with np.errstate(all="ignore"):
        m = geometry.ground_homography(cam, grid, float(g.camera_height))
      problem = geometry.homography_problem(m)
    except np.linalg.LinAlgError as e:
      problem = f"cannot be computed ({e})"
    if problem:
      p.add(f"geometry (f={cam.f}, cx={cam.cx}, cy={cam.cy}, camera_height={g.camera_height}): "
            f"the IPM ground homography {problem}")
  # --- classes and evaluation
  p.number("model.n_classes", lo=2, integer=True)
  ids = _get(config, "eval.class_ids", {}) or {}
  n_classes = _get(config, "model.n_classes")
  if isinstance(n_classes, int) and hasattr(ids, "items"):
    bad = {k: v for k, v in ids.items() if not isinstance(v, int) or not 0 <= v < n_classes}
    if bad:
      p.add(f"eval.class_ids={dict(ids)}: ids {bad} are outside [0, {n_classes}) "
            f"(model.n_classes={n_classes})")
  p.number("eval.batch_size", lo=1, integer=True)
  p.number("eval.max_samples", lo=0, integer=True, what="0 = the whole split")
  if training:
    _check_training(p, config)
  if p.lines:
    raise errors.ConfigError(_message(p.lines))
  if model:
    models.spec_from_config(config)          # the network's constraints (ConfigError)
  if training and mesh is not None:
    sharding.check_divisible(int(config.optim.batch_size), mesh, "config.optim.batch_size")


def _check_training(p: _Problems, config: Any) -> None:
  p.number("optim.batch_size", lo=1, integer=True, what="samples per step over all devices")
  p.number("optim.num_epochs", lo=1, integer=True)
  p.number("optim.lr", lo=0, lo_open=True)
  p.number("optim.b1", lo=0, hi=1, hi_open=True)
  p.number("optim.b2", lo=0, hi=1, hi_open=True)
  p.number("optim.grad_clip", lo=0, what="0 = off")
  p.number("train_fraction", lo=0, hi=1, lo_open=True)
  for f in ("disparity_weight", "photometric_weight", "smoothness_weight"):
    p.number(f"loss.{f}", lo=0, what="0 = off")
  p.number("loss.photometric_ssim", lo=0, hi=1, what="the SSIM share of the photometric error")
  key = _get(config, "loss.disparity_key", "disparity")
  if key not in DISPARITY_KEYS:
    p.add(f"loss.disparity_key={key!r}: must be one of {', '.join(DISPARITY_KEYS)} (the "
          "dataset key the disparity loss reads)")
  elif key != "disparity" and not _get(config, "loss.disparity_weight", 0.0):
    p.add(f"loss.disparity_key={key!r} has no effect while loss.disparity_weight=0 (the "
          "disparity loss is off); set loss.disparity_weight > 0")
  for f in ("log_every", "checkpoint_every", "keep_checkpoints", "eval_every_epochs"):
    p.number(f"train.{f}", lo=1, integer=True)
  p.number("train.collapse_samples", lo=1, integer=True)
  p.number("train.collapse_threshold", lo=0, hi=1, lo_open=True)
  p.number("train.max_collapse_restarts", lo=0, integer=True)
  p.number("train.log_images", lo=0, integer=True)
  p.number("data.num_workers", lo=0, integer=True, what="0 = read in this process")
  p.number("data.read_threads", lo=1, integer=True)
  p.number("data.prefetch", lo=1, integer=True)


def _message(lines: list[str]) -> str:
  if len(lines) == 1:
    return f"config: {lines[0]}"
  return f"config: {len(lines)} problems:\n  " + "\n  ".join(lines)


def check_batch_fits(config: Any, n_train: int) -> None:
  """Refuses a training split too small for one batch of `optim.batch_size`."""
  b = int(config.optim.batch_size)
  k = max(1, int(round(float(config.get("train_fraction", 1.0)) * n_train)))
  if k < b:
    raise errors.ConfigError(
        f"config: optim.batch_size={b} but the training split has {n_train} samples"
        + (f" ({k} of them with train_fraction={config.train_fraction})" if k != n_train else "")
        + f"; no step can be made: use optim.batch_size <= {k} or more data")


def check_variables(config: Any, variables: Any, where: str) -> None:
  """Refuses restored `variables` that do not fit the model of `config` (a checkpoint of
  another architecture, a foreign run directory): errors.CheckpointError naming `where` and
  the first differing arrays. Traces the model's init only (no compilation)."""
  want = _variable_shapes(models.spec_from_config(config))
  got = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  want = {"params": want["params"], "batch_stats": want.get("batch_stats", {})}
  checkpoints.check_structure(got, want, f"checkpoint {where}",
                              "; was it written for another config (config.json)?")


@functools.lru_cache(maxsize=8)
def _variable_shapes(spec: models.ModelSpec) -> dict:
  return models.variable_shapes(models.SBEVNet(spec))
