"""SBEVNet and its variants as one Flax module, configured by a frozen `ModelSpec`.

Data flow (channels-last; B batch, H x W image, N = n_hmap):

  left, right [B, H, W, 3] --feature_extraction (shared)--> F_L, F_R [B, H/4, W/4, C]
  cost volume (vmap over D = max_disp/4 levels)           --> [B, D, H/4, W/4, 2C]
  cost_vol_refine (3-D convs, residual)                    --> [B, D, H/4, W/4, 32]
  ster_bev_feats: fold rows into channels, 2-D convs, x4   --> [B, W, max_disp, 256]
  stereo table gather                                      --> R_stereo   [B, N, N, 256]

  (Computed, not materialised: cost_vol_refine's first conv reads F_L and F_R directly, so
  the volume exists only as the aux `cost_volume`; in inference with a fixed camera the last
  two ster_bev_feats convs run only at the map pixels the stereo table reads. Both are exact;
  see cost_volume.VolumeConv3x3x3 and bev.TailPlan.)
  IPM table gather of F_L (table from ipm_m)               --> R_ipm_feat [B, N, N, C]
  head input (variant): [R_stereo ; ipm_rgb ; R_ipm_feat]  --> bev_seg_head --> [B, N, N, K]

Variants: stereo | stereo+rgb_ipm | stereo+feat_ipm | full | cmd | ipm_unet.
`cmd` has a stereo head (`bev_seg_head`, the output) and an IPM head (`ipm_seg_head` over
R_ipm_feat), the latter run only in training (and at init), returned as aux `log_probs_ipm`.
`ipm_unet` is the paper's IPM + BEV U-Net baseline: the head over the RGB IPM image alone.
`pseudo_lidar_unet` / `pseudo_lidar_seg` are the paper's Pseudo-LiDAR baselines
(models/pseudo_lidar.py, one submodule `pseudo_lidar_net`).
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn
from flax import traverse_util

from sbevnet_jax import geometry
from sbevnet_jax.errors import ConfigError
from sbevnet_jax.models import pseudo_lidar
from sbevnet_jax.models.bev import StereoBEVReduce, make_tail_plan, warp_to_bev
from sbevnet_jax.models.cost_volume import CostVolumeRefine, build_cost_volume
from sbevnet_jax.models.disparity import DisparityHead
from sbevnet_jax.models.features import FeatureExtractor
from sbevnet_jax.models.unet import BEVSegHead

SBEVNET_VARIANTS = ("stereo", "stereo+rgb_ipm", "stereo+feat_ipm", "full", "cmd", "ipm_unet")
VARIANTS = SBEVNET_VARIANTS + pseudo_lidar.PSEUDO_LIDAR_VARIANTS
INPUT_KEYS = ("left", "right", "ipm_rgb", "ipm_m", "cam")   # every input a variant may read
UNET_MIN_CELLS = 16   # the BEV U-Net's four 2x2 max pools need n_hmap >= 16
_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


@dataclasses.dataclass(frozen=True)
class ModelSpec:
  """Everything the network depends on (hashable, so it can be a Flax module field)."""
  variant: str = "full"
  n_classes: int = 25
  image_h: int = 288
  image_w: int = 512
  max_disp: int = 64
  camera: geometry.Camera = geometry.CARLA_CAMERA
  grid: geometry.BEVGrid = geometry.CARLA_GRID
  fixed_cam: bool = True
  backbone_widths: Sequence[int] = (32, 32, 64, 128, 128)
  backbone_blocks: Sequence[int] = (3, 16, 3, 3)
  spp_pools: Sequence[int] = (64, 32, 16, 8)
  spp_channels: int = 32
  lastconv_channels: int = 128
  feat_channels: int = 32
  refine_channels: int = 32
  refine_blocks: int = 4
  bev_channels: int = 256
  reduce_mode: str = "concat"
  unet_widths: Sequence[int] = (64, 128, 256, 512, 512)
  head_res_blocks: int = 3
  cmd_k: int = 32
  dtype: str = "float32"
  exact_geometry: bool = False   # True: tables follow the documented geometry (docs/geometry.md)
  disparity_head: bool = False      # loss.disparity_weight or photometric_weight > 0: the head
  camera_height: float = 1.5        # pseudo_lidar_*: camera above the ground (m), for lifting
  pl_height_edges: Sequence[float] = (-1.0, 0.2, 1.0, 2.0, 4.0, 30.0)  # pseudo_lidar_*: bins (m)

  @property
  def uses_stereo(self) -> bool:
    return self.variant != "ipm_unet"

  @property
  def is_pseudo_lidar(self) -> bool:
    return self.variant in pseudo_lidar.PSEUDO_LIDAR_VARIANTS

  @property
  def uses_rgb_ipm(self) -> bool:
    return self.variant in ("stereo+rgb_ipm", "full", "ipm_unet")

  @property
  def uses_feat_ipm(self) -> bool:
    return self.variant in ("stereo+feat_ipm", "full", "cmd")

  @property
  def input_keys(self) -> tuple[str, ...]:
    """The batch keys inference reads (SBEVNet-CMD's IPM branch exists only in training)."""
    keys = []
    if self.uses_stereo or self.uses_feat_ipm:
      keys.append("left")
    if self.uses_stereo:
      keys.append("right")
    if self.uses_rgb_ipm:
      keys.append("ipm_rgb")
    if self.uses_feat_ipm and self.variant != "cmd":
      keys.append("ipm_m")
    if self.uses_stereo and not self.fixed_cam:
      keys.append("cam")
    return tuple(keys)

  @property
  def n(self) -> int:
    return self.grid.n

  @property
  def k(self) -> int:
    """Channels compared by the CMD L1 loss."""
    return self.feat_channels if self.cmd_k == -1 else self.cmd_k


def spec_from_config(config) -> ModelSpec:
  """Builds and validates a ModelSpec from a full config (sections `geometry` and `model`)."""
  g, m = config.geometry, config.model
  try:
    grid = geometry.BEVGrid.from_config(g)
  except ValueError as e:
    raise ConfigError(f"geometry: {e}") from None
  spec = ModelSpec(
      variant=str(m.variant), n_classes=int(m.n_classes), image_h=int(g.image_h),
      image_w=int(g.image_w), max_disp=int(g.max_disp), camera=geometry.Camera.from_config(g),
      grid=grid, fixed_cam=bool(g.fixed_cam),
      backbone_widths=tuple(int(v) for v in m.backbone_widths),
      backbone_blocks=tuple(int(v) for v in m.backbone_blocks),
      spp_pools=tuple(int(v) for v in m.spp_pools), spp_channels=int(m.spp_channels),
      lastconv_channels=int(m.lastconv_channels), feat_channels=int(m.feat_channels),
      refine_channels=int(m.refine_channels), refine_blocks=int(m.refine_blocks),
      bev_channels=int(m.bev_channels), reduce_mode=str(m.get("reduce_mode", "concat")),
      unet_widths=tuple(int(v) for v in m.unet_widths), head_res_blocks=int(m.head_res_blocks),
      cmd_k=int(m.cmd_k), dtype=str(m.dtype),
      exact_geometry=bool(m.get("exact_geometry", False)))
  lw = config.get("loss", {})
  depth_loss = (float(lw.get("disparity_weight", 0.0)) > 0
                or float(lw.get("photometric_weight", 0.0)) > 0)
  if depth_loss and spec.uses_stereo and not spec.is_pseudo_lidar:
    spec = dataclasses.replace(spec, disparity_head=True)
  if spec.is_pseudo_lidar:
    spec = dataclasses.replace(spec, camera_height=float(g.camera_height), pl_height_edges=tuple(
        float(v) for v in m.get("pl_height_edges", spec.pl_height_edges)))
  validate_spec(spec)
  return spec


def validate_spec(s: ModelSpec) -> None:
  """Raises errors.ConfigError (a ValueError) naming the offending config field, its value and
  what would work, before anything is compiled."""
  if s.variant not in VARIANTS:
    raise ConfigError(f"model.variant={s.variant!r} is not one of {VARIANTS}")
  if s.dtype not in _DTYPES:
    raise ConfigError(f"model.dtype={s.dtype!r} is not one of {tuple(_DTYPES)}")
  for name, v in (("geometry.image_h", s.image_h), ("geometry.image_w", s.image_w),
                  ("geometry.max_disp", s.max_disp)):
    if v <= 0 or v % 4:
      near = " or ".join(str(x) for x in (v // 4 * 4, v // 4 * 4 + 4) if x > 0)
      raise ConfigError(f"{name}={v} must be a positive multiple of 4 (the network works at 1/4 "
                        f"resolution); e.g. {near}")
  for name, v in (("geometry.image_h", s.image_h), ("geometry.image_w", s.image_w)):
    if v < 8:
      raise ConfigError(f"{name}={v}: the 1/4-resolution feature maps need at least 2 pixels "
                        f"per side (the IPM and stereo warps interpolate between them), so "
                        f"{name} >= 8")
  if s.n < UNET_MIN_CELLS:
    raise ConfigError(f"geometry.n_hmap={s.n}: the BEV U-Net halves the grid 4 times, so it "
                      f"needs n_hmap >= {UNET_MIN_CELLS}")
  if s.reduce_mode not in ("concat", "sum"):
    raise ConfigError(f"model.reduce_mode={s.reduce_mode!r} is not 'concat' or 'sum'")
  if len(s.backbone_widths) != 5 or len(s.backbone_blocks) != 4 or len(s.unet_widths) != 5:
    raise ConfigError("model.backbone_widths needs 5 values, model.backbone_blocks 4, "
                      f"model.unet_widths 5 (got {len(s.backbone_widths)}, "
                      f"{len(s.backbone_blocks)}, {len(s.unet_widths)})")
  for name, vals in (("model.backbone_widths", s.backbone_widths),
                     ("model.backbone_blocks", s.backbone_blocks),
                     ("model.unet_widths", s.unet_widths)):
    if any(int(v) < 1 for v in vals):
      raise ConfigError(f"{name}={tuple(vals)}: every value must be >= 1")
  for name, v in (("model.feat_channels", s.feat_channels), ("model.bev_channels", s.bev_channels),
                  ("model.refine_channels", s.refine_channels),
                  ("model.spp_channels", s.spp_channels),
                  ("model.lastconv_channels", s.lastconv_channels)):
    if v < 1:
      raise ConfigError(f"{name}={v}: must be >= 1")
  if s.variant == "cmd":
    if s.cmd_k == 0 or s.cmd_k < -1 or s.k > min(s.feat_channels, s.bev_channels):
      raise ConfigError(
          f"model.cmd_k={s.cmd_k}: the CMD L1 compares the first K channels of R_ipm_feat "
          f"({s.feat_channels} channels) and R_stereo ({s.bev_channels}); K must be in "
          f"1..{min(s.feat_channels, s.bev_channels)}, or -1 for all IPM feature channels")
  try:
    if s.is_pseudo_lidar:
      pseudo_lidar.validate(s)
    if s.uses_stereo:
      geometry.check_geometry(s.camera, s.grid, s.image_w, s.image_h, s.max_disp,
                              s.exact_geometry)
  except ConfigError:
    raise
  except ValueError as e:
    raise ConfigError(f"geometry: {e}") from None


class SBEVNet(nn.Module):
  """`__call__(batch, *, train) -> (log_probs [B, N, N, n_classes], aux)`; see module doc."""
  spec: ModelSpec

  def setup(self):
    s, dt = self.spec, _DTYPES[self.spec.dtype]
    if s.is_pseudo_lidar:
      self.pseudo_lidar_net = pseudo_lidar.PseudoLidarNet(s)
      return
    if s.uses_stereo or s.uses_feat_ipm:
      self.feature_extraction = FeatureExtractor(
          s.backbone_widths, s.backbone_blocks, s.spp_pools, s.spp_channels,
          s.lastconv_channels, s.feat_channels, dt)
    if s.uses_stereo:
      self.cost_vol_refine = CostVolumeRefine(s.refine_channels, s.refine_blocks,
                                              s.max_disp // 4, dt)
      self.ster_bev_feats = StereoBEVReduce(s.bev_channels, s.reduce_mode, dt)
    if s.disparity_head:
      self.disparity_head = DisparityHead(s.max_disp, s.refine_channels, dt)
    self.bev_seg_head = BEVSegHead(s.n_classes, s.unet_widths, s.head_res_blocks, dt)
    if s.variant == "cmd":
      self.ipm_seg_head = BEVSegHead(s.n_classes, s.unet_widths, s.head_res_blocks, dt)

  def __call__(self, batch: Mapping[str, Any], *, train: bool):
    s = self.spec
    if s.is_pseudo_lidar:
      return self.pseudo_lidar_net(batch, train=train)
    ipm_branch = s.uses_feat_ipm and (s.variant != "cmd" or train or self.is_initializing())
    _check_batch_shapes(s, batch, ipm_branch)
    aux = {}
    head_in = []
    if s.uses_stereo or s.uses_feat_ipm:
      feat_left = self.feature_extraction(batch["left"], train=train)
      aux["feat_left"] = feat_left
    if s.uses_stereo:
      feat_right = self.feature_extraction(batch["right"], train=train)
      aux["feat_right"] = feat_right
      # The refinement reads the volume's first convolution straight from the two feature
      # maps; the volume itself is an aux output only (jit drops it unless it is returned).
      aux["cost_volume"] = build_cost_volume(feat_left, feat_right, s.max_disp // 4)
      refined = self.cost_vol_refine(feat_left, feat_right, train=train)
      aux["cost_refined"] = refined
      if s.disparity_head:
        aux["disparity"], aux["disparity_cost"] = self.disparity_head(refined, train=train)
      # With a fixed camera the stereo table is static: in inference the last two stereo-BEV
      # convolutions then run only at the map pixels it reads (`read`, exact); the full
      # prewarp map stays an aux output (dropped by jit unless returned).
      plan = (_tail_plan(s.camera, s.grid, s.image_w, s.max_disp, s.exact_geometry)
              if s.fixed_cam else None)
      prewarp, read, extra = self.ster_bev_feats(refined, train=train, plan=plan)
      aux.update(extra, bev_stereo_prewarp=prewarp)
      if read is not None:
        src, table = read, (jnp.asarray(plan.idx), jnp.asarray(plan.w))
      else:
        src, table = prewarp, self._stereo_table(batch)
      aux["bev_stereo"] = warp_to_bev(src, table, s.n)
      head_in.append(aux["bev_stereo"])
    if s.uses_rgb_ipm:
      head_in.append(batch["ipm_rgb"].astype(_DTYPES[s.dtype]))
    if ipm_branch:
      _, h4, w4, _ = feat_left.shape
      table = geometry.ipm_table(batch["ipm_m"].astype(jnp.float32), s.n, h4, w4, xnp=jnp,
                                 exact=s.exact_geometry, stride=s.image_w // w4)
      aux["bev_ipm_feats"] = warp_to_bev(feat_left, table, s.n)
      if s.variant != "cmd":
        head_in.append(aux["bev_ipm_feats"])
    x = jnp.concatenate(head_in, -1)
    aux["bev_concat"] = x
    log_probs, head_aux = self.bev_seg_head(x, train=train)
    aux.update(head_aux)
    if s.variant == "cmd" and (train or self.is_initializing()):
      aux["log_probs_ipm"], _ = self.ipm_seg_head(aux["bev_ipm_feats"], train=train)
    return log_probs, aux

  def _stereo_table(self, batch):
    s = self.spec
    if s.fixed_cam:
      # numpy, so that `sampling.apply_table` takes its constant-table gradient
      return geometry.stereo_table(s.camera, s.grid, s.image_w, s.max_disp, s.exact_geometry)
    return geometry.stereo_table_xnp(batch["cam"].astype(jnp.float32), s.grid, s.image_w,
                                     s.max_disp, jnp, s.exact_geometry)


@functools.lru_cache(maxsize=16)
def _tail_plan(camera, grid, image_w: int, max_disp: int, exact: bool = False):
  idx, w = geometry.stereo_table(camera, grid, image_w, max_disp, exact)
  return make_tail_plan(idx, w, image_w, max_disp)


def batch_shapes(spec: ModelSpec, batch_size: int) -> dict:
  """Expected shapes of the inputs `SBEVNet` reads."""
  n = spec.n
  return {"left": (batch_size, spec.image_h, spec.image_w, 3),
          "right": (batch_size, spec.image_h, spec.image_w, 3),
          "ipm_rgb": (batch_size, n, n, 3), "ipm_m": (batch_size, 11), "cam": (batch_size, 4)}


def _check_batch_shapes(spec: ModelSpec, batch, ipm_branch: bool) -> None:
  """Trace-time check (so before compilation) that the batch matches the configured sizes."""
  need = list(spec.input_keys) + (["ipm_m"] if ipm_branch and "ipm_m" not in spec.input_keys
                                  else [])
  present = [k for k in need if k in batch]
  b = batch[present[0]].shape[0] if present else 0
  expected = batch_shapes(spec, b)
  for key in need:
    if key not in batch:
      raise ValueError(f"batch has no {key!r} (variant {spec.variant} reads {need})")
    if tuple(batch[key].shape) != expected[key]:
      raise ValueError(
          f"batch[{key!r}] has shape {tuple(batch[key].shape)}, the model expects {expected[key]} "
          f"(geometry.image_h={spec.image_h}, geometry.image_w={spec.image_w}, "
          f"geometry.n_hmap={spec.n})")


def dummy_batch(config_or_spec, batch_size: int = 1) -> dict:
  """A zero batch with every key the model and the losses read."""
  spec = (config_or_spec if isinstance(config_or_spec, ModelSpec)
          else spec_from_config(config_or_spec))
  out = {k: np.zeros(v, np.float32) for k, v in batch_shapes(spec, batch_size).items()}
  m = geometry.ground_homography(spec.camera, spec.grid, 1.5)
  out["ipm_m"][:] = geometry.ipm_m_vector(m, spec.image_h, spec.image_w)
  out["cam"][:] = spec.camera.as_array()
  out["label"] = np.zeros((batch_size, spec.n, spec.n), np.int32)
  out["mask"] = np.ones((batch_size, spec.n, spec.n), bool)
  return out


def build_model(config) -> SBEVNet:
  return SBEVNet(spec_from_config(config))


def variable_shapes(model: SBEVNet, batch_size: int = 1) -> dict:
  """{'params', 'batch_stats'} as jax.ShapeDtypeStruct trees (traced, nothing computed)."""
  batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype)
           for k, v in dummy_batch(model.spec, batch_size).items()}
  return jax.eval_shape(lambda b: model.init(jax.random.key(0), b, train=False), batch)


def init_variables(model: SBEVNet, rng, config=None, batch_size: int = 1) -> dict:
  """Initial {'params', 'batch_stats'} of the network, drawn as PyTorch's defaults (see
  `torch_default_init`; the authors' network does not re-initialise)."""
  return torch_default_init(variable_shapes(model, batch_size), rng)


def module_init(module: nn.Module, rng, *args, **kwargs) -> dict:
  """`torch_default_init` for any Flax module, given example inputs (arrays or shapes)."""
  shapes = jax.eval_shape(lambda *a: module.init(jax.random.key(0), *a, **kwargs), *args)
  return torch_default_init(shapes, rng)


def torch_default_init(shapes: Mapping, rng) -> dict:
  """Fills a variables shape tree like PyTorch's default initialisation.

  Conv kernels and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (kaiming-uniform, a = sqrt(5));
  BatchNorm scale 1, bias 0, running mean 0, var 1. Drawn with numpy from a seed derived from
  `rng` (a jax key or an int), so nothing is compiled: jit-compiling Flax's random
  initialisers costs tens of seconds on a CPU.
  """
  if isinstance(rng, (int, np.integer)):
    seed = [int(rng)]
  else:
    seed = np.asarray(jax.random.key_data(rng)).ravel().tolist()
  gen = np.random.default_rng(seed)
  flat = traverse_util.flatten_dict({k: dict(v) for k, v in shapes.items()})
  bn = {p[1:-1] for p in flat if p[0] == "batch_stats"}
  kernels = {p[:-1]: v.shape for p, v in flat.items() if p[-1] == "kernel"}
  out = {}
  for path in sorted(flat):
    shape, mod = flat[path].shape, path[:-1]
    if path[1:-1] in bn:
      fill = {"scale": 1.0, "var": 1.0}.get(path[-1], 0.0)
      out[path] = np.full(shape, fill, np.float32)
      continue
    k = kernels[mod]
    # torch fan_in: weight.size(1) * receptive field; ConvTranspose2d weights are (in, out, ..)
    fan_in = int(np.prod(k[:-2])) * (k[-1] if "up_sample" in mod[-1] else k[-2])
    bound = 1.0 / np.sqrt(fan_in)
    out[path] = gen.uniform(-bound, bound, size=shape).astype(np.float32)
  return {c: jax.tree_util.tree_map(jnp.asarray, v)
          for c, v in traverse_util.unflatten_dict(out).items()}
