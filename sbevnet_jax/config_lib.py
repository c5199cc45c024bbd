"""Configs: the shared skeleton (`base_config`) and `load_config`, the one way to read one.

Every config file under `configs/` defines `get_config(arg=None)` on top of `base_config()`;
`arg` is the text after the colon in `--config=configs/NAME.py:ARG` (e.g. `smoke`). Sections:
data, geometry, model, optim, loss, train, eval. Field meanings are documented inline; every
file overrides a few of them. The skeleton lives in the package (not in `configs/`) so that an
installed package can load any config file by path without `configs/` on `sys.path`.
"""
from __future__ import annotations

import copy
import importlib.util
import json
import os
from collections.abc import Mapping
from typing import Any

import ml_collections

from sbevnet_jax import errors, geometry

# The authors' CARLA label ids (sbevnet/evaluate.py) and KITTI ones; the paper's five classes.
CARLA_CLASSES = {"road": 7, "sidewalk": 8, "car": 10, "building": 1, "vegetation": 9}
KITTI_CLASSES = {"road": 2, "sidewalk": 7, "car": 5, "building": 8, "vegetation": 4}


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.name = "base"
  c.seed = 0
  c.workdir_root = "runs"          # default workdir: <workdir_root>/<name>/ckpt_<seed>
  c.init_from = ""                 # checkpoint dir to start from (e.g. converted authors' weights)
  c.train_fraction = 1.0           # seeded subset of the train split (paper's data-amount study)

  # Data
  c.data = ml_collections.ConfigDict()
  c.data.dataset_json = ""         # authors' layout: <root>/dataset.json
  c.data.generate_if_missing = False  # synthetic only: render the dataset when absent
  c.data.synthetic = ml_collections.ConfigDict()  # generator options (synthetic config only)
  c.data.num_workers = 0           # grain worker processes (0: read in this process)
  c.data.read_threads = 2          # reader threads when num_workers = 0
  c.data.prefetch = 2              # batches read ahead
  c.data.subset_seed = 0           # seed of the train_fraction subset (independent of c.seed)
  c.data.allow_outside_paths = False  # True: dataset.json may list absolute paths and paths
                                   # that climb out of its folder ('..'); refused by default

  # Geometry (a camera is (f, cx, cy, tx) plus the BEV-grid offset of the left camera)
  # (CARLA's rig by default: geometry.CARLA_*)
  cam, grid = geometry.CARLA_CAMERA, geometry.CARLA_GRID
  c.geometry = ml_collections.ConfigDict()
  c.geometry.image_w, c.geometry.image_h = geometry.CARLA_IMAGE_SIZE
  c.geometry.max_disp = 64         # full-resolution pixels; the volume has max_disp/4 levels
  c.geometry.n_hmap = grid.n       # BEV cells per side
  c.geometry.xmin = grid.xmin      # depth range (m), forward from the vehicle origin
  c.geometry.xmax = grid.xmax
  c.geometry.ymin = grid.ymin      # lateral range (m), positive to the right
  c.geometry.ymax = grid.ymax
  c.geometry.f = cam.f             # focal length and principal point (px)
  c.geometry.cx = cam.cx
  c.geometry.cy = cam.cy
  c.geometry.tx = cam.tx           # stereo baseline (m); right camera is tx to the right
  c.geometry.camera_ext_x = grid.ext_x   # left camera position in the BEV frame (m)
  c.geometry.camera_ext_y = grid.ext_y
  c.geometry.camera_height = geometry.CARLA_CAMERA_HEIGHT  # metres above a flat ground (used
                                   # when no ipm_m is given)
  c.geometry.fixed_cam = True      # False: per-sample cameras from `confs`

  # Model
  c.model = ml_collections.ConfigDict()
  c.model.variant = "full"         # stereo | stereo+rgb_ipm | stereo+feat_ipm | full | cmd
                                   # | ipm_unet | pseudo_lidar_unet | pseudo_lidar_seg
  c.model.n_classes = 25           # raw dataset label ids, as the reference
  c.model.dtype = "float32"        # compute dtype (params stay float32): float32 | bfloat16
  c.model.backbone_widths = (32, 32, 64, 128, 128)  # firstconv, layer1..layer4
  c.model.backbone_blocks = (3, 16, 3, 3)           # BasicBlocks per residual stage
  c.model.spp_pools = (64, 32, 16, 8)  # pyramid pools (feature px), clamped to the feature size
  c.model.spp_channels = 32
  c.model.lastconv_channels = 128
  c.model.feat_channels = 32       # feature extractor output = IPM feature channels
  c.model.refine_channels = 32
  c.model.refine_blocks = 4
  c.model.bev_channels = 256       # stereo BEV feature width
  c.model.unet_widths = (64, 128, 256, 512, 512)
  c.model.head_res_blocks = 3
  c.model.cmd_k = 16               # cmd: L1 on the first K channels; -1 = all feature channels
  c.model.reduce_mode = "concat"   # stereo-BEV height reduction: concat (the reference) | sum
  c.model.pl_height_edges = (-1.0, 0.2, 1.0, 2.0, 4.0, 30.0)  # pseudo_lidar_*: height bins (m
                                   # above the ground) of the lifted points; outside: dropped
  c.model.exact_geometry = False   # True: sampling follows the documented geometry exactly
                                   # (no reference slips; breaks parity, see README)

  # Optim
  c.optim = ml_collections.ConfigDict()
  c.optim.lr = 1e-3
  c.optim.b1 = 0.9
  c.optim.b2 = 0.999
  c.optim.batch_size = 3
  c.optim.num_epochs = 20
  c.optim.grad_clip = 0.0          # 0: off (the authors do not clip)

  # Loss
  c.loss = ml_collections.ConfigDict()
  c.loss.cmd_ce_ipm_weight = 1.0
  c.loss.cmd_ce_stereo_weight = 1.0
  c.loss.cmd_l1_weight = 1.0
  c.loss.cmd_stop_grad_ipm = False  # True: the L1 pulls only the stereo features
  c.loss.disparity_weight = 0.0    # > 0: smooth-L1 disparity loss on a small head over the
                                   # refined volume (needs `disparity` in the data); 0 = paper
  c.loss.disparity_key = "disparity"  # the dataset key it reads: `disparity` (ground truth) or
                                   # `proxy_disparity` (a matcher's confident pixels, no label;
                                   # sbevnet_jax.data.proxy_disparity)
  c.loss.photometric_weight = 0.0  # > 0: self-supervised stereo loss (losses.photometric_loss)
                                   # on the same head's disparity; images only; 0 = paper
  c.loss.photometric_ssim = 0.85   # its SSIM share (the rest is L1)
  c.loss.photometric_automask = True  # count a pixel only where the warp beats no warp
  c.loss.smoothness_weight = 1e-3  # its edge-aware disparity smoothness (relative weight)
  c.loss.pseudo_lidar_disparity_weight = 1.0  # pseudo_lidar_*: their depth network's smooth-L1
                                   # (loss.disparity_weight is for the SBEVNet variants only)
  c.loss.pseudo_lidar_seg_weight = 1.0  # pseudo_lidar_seg: front-view CE on the data's `rgb_seg`

  # Train
  c.train = ml_collections.ConfigDict()
  c.train.log_every = 10
  c.train.checkpoint_every = 200
  c.train.keep_checkpoints = 3
  c.train.eval_every_epochs = 1
  c.train.check_degenerate = True  # the authors' collapse check after each epoch
  c.train.restart_on_collapse = False
  c.train.collapse_samples = 100   # training samples the collapse check predicts (authors: 100)
  c.train.collapse_threshold = 0.85
  c.train.max_collapse_restarts = 3
  c.train.log_images = 3           # BEV predictions logged per evaluation
  c.train.xla_opt_level = -1       # -1: XLA default
  c.train.transfer_guard = "disallow"  # around the train step: a hidden host transfer fails

  # Eval
  c.eval = ml_collections.ConfigDict()
  c.eval.batch_size = 1
  c.eval.class_ids = dict(CARLA_CLASSES)
  c.eval.max_samples = 0           # 0: the whole split
  c.eval.parallax_control = True   # training's evaluation also scores right = left (stereo gain)
  c.eval.distance_bins_m = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0)
  return c


def tiny_model(c: ml_collections.ConfigDict) -> None:
  """Same architecture, a fraction of the widths: for tests and smoke runs."""
  c.model.backbone_widths = (8, 8, 8, 16, 16)
  c.model.backbone_blocks = (1, 2, 1, 1)
  c.model.spp_channels = 4
  c.model.lastconv_channels = 16
  c.model.feat_channels = 8
  c.model.refine_channels = 8
  c.model.refine_blocks = 1
  c.model.bev_channels = 16
  c.model.unet_widths = (8, 16, 16, 32, 32)
  c.model.head_res_blocks = 1
  c.model.cmd_k = 4


def make_smoke(c: ml_collections.ConfigDict, scale: float = 0.25) -> None:
  """Shrinks a config so a whole train/eval run finishes in about a minute on a CPU: tiny
  widths, images at `scale` (1/4) of their size, and a dozen synthetic samples rendered in
  this config's geometry (so `configs/carla.py:smoke` runs without the authors' data)."""
  tiny_model(c)
  c.name = f"{c.name}_smoke"
  c.data.dataset_json = f"data/{c.name}/dataset.json"
  c.data.generate_if_missing = True
  c.data.synthetic = ml_collections.ConfigDict(dict(num_train=12, num_test=3, seed=0,
                                                    supersample=1))
  s = scale
  g = c.geometry
  g.image_w, g.image_h = int(g.image_w * s) // 4 * 4, int(g.image_h * s) // 4 * 4
  g.f, g.cx, g.cy = g.f * s, g.cx * s, g.cy * s
  g.max_disp = 16
  g.n_hmap = 32
  c.optim.num_epochs = 1
  c.train.checkpoint_every = 2
  c.train.check_degenerate = False


# ----------------------------------------------------------------------------- field groups

# Fields that do not change what a run computes: where it lives, logging, checkpoint cadence,
# the parallelism of the data reader, the evaluation batch. (A study's run identity leaves them
# out, and so does a resume's comparison with the saved config.)
NEUTRAL_FIELDS = ("workdir_root", "data.num_workers", "data.prefetch", "data.read_threads",
                  "train.log_every", "train.log_images", "train.checkpoint_every",
                  "train.keep_checkpoints", "eval.batch_size")
# Optional features, switch -> (its off value, its options): while the switch is off, the
# switch and its options change nothing (a config saved before the feature existed lacks them).
OPTIONAL_FEATURES = {"loss.photometric_weight": (0.0, ("loss.photometric_ssim",
                                                       "loss.photometric_automask",
                                                       "loss.smoothness_weight")),
                     "loss.disparity_key": ("disparity", ())}


# ----------------------------------------------------------------------------- dotted paths


def get_path(tree: Mapping, path: str, default: Any = None) -> Any:
  """The value at dotted `path` ('loss.disparity_weight') of nested mappings, else `default`."""
  for part in path.split("."):
    if not isinstance(tree, Mapping) or part not in tree:
      return default
    tree = tree[part]
  return tree


def drop_path(tree: dict, path: str) -> None:
  """Removes the leaf at dotted `path` from nested dicts, in place (nothing if it is absent)."""
  *parents, leaf = path.split(".")
  for part in parents:
    tree = tree.get(part, {})
  tree.pop(leaf, None)


def flatten(tree: Mapping, prefix: str = "") -> dict[str, Any]:
  """Nested mappings -> {dotted path: leaf value}; an empty mapping is a leaf."""
  out = {}
  for key, value in tree.items():
    if isinstance(value, Mapping) and value:
      out.update(flatten(value, f"{prefix}{key}."))
    else:
      out[f"{prefix}{key}"] = value
  return out


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """A copy of `config` with dotted-path overrides (ml_collections'
  `update_from_flattened_dict`); a path the config lacks is refused (KeyError naming it)."""
  tree = config.to_dict()
  for path in overrides:
    parent, _, leaf = path.rpartition(".")
    node = get_path(tree, parent) if parent else tree
    if not isinstance(node, Mapping):
      raise KeyError(f"override {path!r}: config has no section {parent!r}")
    if leaf not in node:
      raise KeyError(f"override {path!r}: config has no field {leaf!r}")
  out = ml_collections.ConfigDict(copy.deepcopy(tree))
  out.update_from_flattened_dict(dict(overrides))
  return out


def program_key(config: ml_collections.ConfigDict) -> str:
  """Every field of `config` but `seed` and the `NEUTRAL_FIELDS`, as canonical JSON: configs
  equal here build the same train step and initialisation programs (the seed enters them as
  data, not as a constant; the neutral fields are not read by either)."""
  fields = {k: v for k, v in config.to_dict().items() if k != "seed"}
  for path in NEUTRAL_FIELDS:
    drop_path(fields, path)
  return json.dumps(fields, sort_keys=True, default=repr)


def with_seed(config: ml_collections.ConfigDict, seed: int) -> ml_collections.ConfigDict:
  """A copy of `config` with `seed`."""
  return apply_overrides(config, {"seed": int(seed)})


# ----------------------------------------------------------------------------- loading


ConfigError = errors.ConfigError   # a config that cannot be loaded or used (names the field)


def _load_file(path: str, arg: str | None) -> ml_collections.ConfigDict:
  if not os.path.isfile(path):
    raise ConfigError(f"config file {path!r} does not exist (e.g. configs/synthetic.py)")
  name = "sbevnet_config_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  try:
    spec.loader.exec_module(module)
  except Exception as e:
    raise ConfigError(f"config file {path!r} failed to load: {type(e).__name__}: {e}") from e
  if not hasattr(module, "get_config"):
    raise ConfigError(f"config file {path!r} defines no get_config(arg=None)")
  try:
    config = module.get_config(arg) if arg else module.get_config()
  except errors.UserInputError:
    raise
  except (ValueError, KeyError, TypeError, AttributeError) as e:  # e.g. an unknown ':ARG'
    where = f"{path}:{arg}" if arg else path
    raise ConfigError(f"config {where!r}: get_config failed: {type(e).__name__}: {e}") from e
  if not isinstance(config, ml_collections.ConfigDict):
    raise ConfigError(f"config file {path!r}: get_config returned a {type(config).__name__}, "
                      "not an ml_collections.ConfigDict")
  return config


# ----------------------------------------------------------------------------- run configs

RUN_CONFIG_FILE = "config.json"    # a run directory's resolved config (checkpoints.CONFIG_FILE)
RUN_CONFIG_SECTIONS = ("data", "geometry", "model", "optim", "train", "eval")
# Fields whose value is one mapping chosen as a whole, not a section of fields: a saved value
# replaces the default entirely (a run's own class ids gain none of CARLA's).
WHOLE_VALUE_FIELDS = ("eval.class_ids", "data.synthetic")


def _lists_to_tuples(x):
  if isinstance(x, dict):
    return {k: _lists_to_tuples(v) for k, v in x.items()}
  if isinstance(x, list):
    return tuple(_lists_to_tuples(v) for v in x)
  return x


def with_base_defaults(saved: dict, base: dict | None = None, prefix: str = "") -> dict:
  """`saved` (a config as plain dicts) with every field it lacks taken from `base` (default:
  `base_config()`), recursively: a config saved before a field was added to the skeleton gets
  that field's current default. Every saved value wins, fields `base` lacks are kept, and the
  `WHOLE_VALUE_FIELDS` are taken from `saved` whole (never merged)."""
  base = base_config().to_dict() if base is None else base
  out = dict(saved)
  for key, default in base.items():
    name = prefix + key
    if key not in out:
      out[key] = default
    elif (isinstance(out[key], dict) and isinstance(default, dict)
          and name not in WHOLE_VALUE_FIELDS):
      out[key] = with_base_defaults(out[key], default, name + ".")
  return out


def load_run_config(run_dir: str) -> ml_collections.ConfigDict:
  """The resolved config saved in `run_dir/config.json` (`checkpoints.load_config`): JSON
  lists turned back into tuples, the fields it lacks at the current `base_config()` defaults
  (`with_base_defaults`: a run saved before they were added keeps loading; saved values win).

  A missing directory or config.json, an empty, truncated or unparsable file, or a JSON file
  that is not a config of this project raise `errors.CheckpointError` naming the path."""
  if not os.path.exists(run_dir):
    raise errors.CheckpointNotFoundError(f"{run_dir}: no such run directory")
  if not os.path.isdir(run_dir):
    raise errors.CheckpointError(f"{run_dir}: not a directory (a run directory holds "
                                 f"{RUN_CONFIG_FILE} and checkpoints/)")
  path = os.path.join(run_dir, RUN_CONFIG_FILE)
  if not os.path.exists(path):
    raise errors.CheckpointNotFoundError(
        f"{path}: no config.json; is {run_dir!r} a run directory written by train.py or "
        "checkpoints.save_for_inference?")
  try:
    with open(path, "rb") as f:
      text = f.read()
  except OSError as e:
    raise errors.CheckpointError(f"{path}: cannot be read ({e.strerror or e})") from e
  if not text.strip():
    raise errors.CheckpointError(f"{path}: the file is empty (truncated by a crash or a full "
                                 "disk?); restore it or train again into a new run directory")
  try:
    raw = json.loads(text.decode("utf-8"))
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise errors.CheckpointError(f"{path}: not valid JSON ({e}); the file is truncated or "
                                 "corrupt") from e
  missing = [k for k in RUN_CONFIG_SECTIONS if not isinstance(raw, dict) or
             not isinstance(raw.get(k), dict)]
  if missing:
    raise errors.CheckpointError(f"{path}: not a config of this project (no section(s) "
                                 f"{', '.join(missing)}); is {run_dir!r} a run directory of "
                                 "sbevnet-jax?")
  return ml_collections.ConfigDict(_lists_to_tuples(with_base_defaults(raw)))


def load_config(spec: str) -> ml_collections.ConfigDict:
  """A config from `path/to/config.py[:ARG]` (as `--config=`), or from a run directory or a
  `config.json` (the resolved config a run saved, `load_run_config`)."""
  if os.path.isdir(spec) or spec.endswith(".json"):
    run_dir = spec if os.path.isdir(spec) else os.path.dirname(spec) or "."
    return load_run_config(run_dir)
  path, _, arg = spec.partition(":")
  return _load_file(path, arg or None)
