"""The paper's Pseudo-LiDAR baselines: predicted depth -> 3-D points -> the BEV grid.

Both variants share a stereo disparity network built from SBEVNet's own blocks (the feature
extractor, the cost volume and its refinement, `disparity.DisparityHead`), trained on the
data's `disparity` with the smooth-L1 (`loss.pseudo_lidar_disparity_weight`). Every
left-image pixel (column j, row i, centre (j + 0.5, i + 0.5)) with predicted disparity d is
back-projected with the sample's camera (f, cx, cy, tx) and the camera position of
`geometry.BEVGrid` (ext_x, ext_y) at `geometry.camera_height` above a flat ground:

  depth = f tx / d,   x = ext_x + depth,   y = ext_y + (u - cx) depth / f,
  z = camera_height - (v - cy) depth / f                              (vehicle frame, m)

and falls into BEV cell (Y, X) = (floor((y - ymin) / dy), floor((x - xmin) / dx)) (the cell
whose lower-edge point is below it, the grid convention of `geometry`) and height bin
k with edges[k] <= z < edges[k + 1] (`model.pl_height_edges`); points outside the grid or the
bins are dropped. The camera is the config's when `geometry.fixed_cam` (as the stereo table),
else the batch's `cam`.

* `pseudo_lidar_unet` ("Pseudo-LiDAR + BEV U-Net"): the points are rasterised the way
  Pseudo-LiDAR detectors rasterise LiDAR: per cell, log(1 + number of points) in each height
  bin and the mean (normalised) RGB of its points (0 for empty cells), `n_bins + 3` channels;
  then SBEVNet's BEV U-Net head (`unet.BEVSegHead`) with the masked cross-entropy.
* `pseudo_lidar_seg` ("Pseudo-LiDAR + segmentation"): a small per-pixel head on the left
  features (ConvBN-ReLU, 1x1 conv to the classes at 1/4 resolution, bilinear x4, log-softmax;
  trained with the per-pixel CE on the data's front-view labels `seg`, weight
  `loss.pseudo_lidar_seg_weight`) labels every pixel; each BEV cell takes the mean of the
  log-probabilities of the points falling into it, renormalised with a log-softmax (a
  geometric-mean vote: every point an equal expert). A cell no point falls into takes a
  learned default: a linear function of the cell's normalised (lateral, depth) position
  (`empty_cell`), so that e.g. far, unseen cells can learn to predict the usual class there.
  The BEV CE reaches the front-view head through the mean (not through the depth).

Lifting uses the predicted disparity under `jax.lax.stop_gradient`: the cell and bin of a
point are piecewise-constant functions of its depth (a floor), so the BEV loss has no useful
gradient for the depth network anyway, and the stop makes that explicit (and spares a
backward pass through the scatter's indices). So this is one joint training with two
(three, for the segmentation variant) losses that meet only in the shared feature extractor;
the paper's two-stage recipe (train the depth network first, then the BEV network on its
frozen output) would be as valid, and differs only in that here the BEV network starts on
the poor depth of an untrained depth network. The lifting is a gather/scatter inside the
jitted step (`jax.ops.segment_sum` over flat cell indices), not a host loop.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from sbevnet_jax import geometry, sampling
from sbevnet_jax.models.cost_volume import CostVolumeRefine
from sbevnet_jax.models.disparity import DisparityHead
from sbevnet_jax.models.features import FeatureExtractor
from sbevnet_jax.models.layers import ConvBN, conv2d
from sbevnet_jax.models.unet import BEVSegHead

PSEUDO_LIDAR_VARIANTS = ("pseudo_lidar_unet", "pseudo_lidar_seg")
MIN_DISP = 1e-3   # px; points with a smaller predicted disparity (at infinity) are dropped


# ----------------------------------------------------------------------------- the lifting


def back_project(disp: jax.Array, cam: jax.Array, grid: geometry.BEVGrid,
                 camera_height: float) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """Left-image pixel centres at disparity `disp` -> vehicle-frame points (module docstring).

  Args:
    disp: float [B, H, W] disparity (px) of the left image.
    cam: float [B, 4] or [4] (f, cx, cy, tx).
    grid: the BEV grid (its ext_x, ext_y place the left camera).
    camera_height: metres above the flat ground.
  Returns:
    (x, y, z, valid): float32 [B, H, W] each (x forward, y right, z up, m), valid = d > MIN_DISP.
  """
  b, h, w = disp.shape
  cam = jnp.broadcast_to(jnp.asarray(cam, jnp.float32), (b, 4))
  f, cx, cy, tx = (cam[:, i, None, None] for i in range(4))           # (B, 1, 1)
  u = jnp.arange(w, dtype=jnp.float32)[None, None, :] + 0.5
  v = jnp.arange(h, dtype=jnp.float32)[None, :, None] + 0.5
  disp = disp.astype(jnp.float32)
  depth = geometry.disparity_to_depth(jnp.maximum(disp, MIN_DISP), f, tx)   # (B, H, W)
  x = grid.ext_x + depth
  y = grid.ext_y + (u - cx) * depth / f
  z = camera_height - (v - cy) * depth / f
  return x, y, z, disp > MIN_DISP


def point_cells(x: jax.Array, y: jax.Array, z: jax.Array, valid: jax.Array,
                grid: geometry.BEVGrid, edges: Sequence[float]) -> tuple[jax.Array, jax.Array]:
  """(cell, bin) of each point: int32 flat BEV index Y * n + X ([Y, X] order) and height bin,
  both -1 for a point outside the grid or outside [edges[0], edges[-1])."""
  X = jnp.floor((x - grid.xmin) / grid.dx).astype(jnp.int32)
  Y = jnp.floor((y - grid.ymin) / grid.dy).astype(jnp.int32)
  e = jnp.asarray(np.asarray(edges, np.float32))
  k = jnp.sum((z[..., None] >= e[1:-1]).astype(jnp.int32), -1)
  inside = (valid & (X >= 0) & (X < grid.n) & (Y >= 0) & (Y < grid.n) & (z >= e[0])
            & (z < e[-1]))
  return jnp.where(inside, Y * grid.n + X, -1), jnp.where(inside, k, -1)


def scatter_to_cells(values: jax.Array, cell: jax.Array, n_cells: int) -> jax.Array:
  """Sums per cell: values [B, P, K] with cell [B, P] (-1: dropped) -> [B, n_cells, K]."""
  b, p, k = values.shape
  seg = jnp.where(cell >= 0, cell + n_cells * jnp.arange(b, dtype=jnp.int32)[:, None],
                  b * n_cells)                                          # (B, P); b*n: the bin
  out = jax.ops.segment_sum(values.reshape(b * p, k), seg.reshape(-1),
                            num_segments=b * n_cells + 1)
  return out[:-1].reshape(b, n_cells, k)


def rasterize_points(disp: jax.Array, rgb: jax.Array, cam: jax.Array, grid: geometry.BEVGrid,
                     camera_height: float, edges: Sequence[float]) -> tuple[jax.Array, jax.Array]:
  """Pseudo-LiDAR BEV features of the left image lifted at `disp`.

  Args:
    disp: [B, H, W] disparity (px); rgb: [B, H, W, 3] the (normalised) left image.
  Returns:
    (features [B, n, n, n_bins + 3]: log(1 + count) per height bin, then the mean RGB of the
    cell's points (0 when empty); counts [B, n, n, n_bins]), BEV order [Y, X].
  """
  b, h, w = disp.shape
  nb, n = len(edges) - 1, grid.n
  cell, k = point_cells(*back_project(disp, cam, grid, camera_height), grid, edges)
  vals = jnp.concatenate([jax.nn.one_hot(k, nb, dtype=jnp.float32),
                          rgb.astype(jnp.float32)], -1).reshape(b, h * w, nb + 3)
  sums = scatter_to_cells(vals, cell.reshape(b, h * w), n * n).reshape(b, n, n, nb + 3)
  counts = sums[..., :nb]
  total = jnp.sum(counts, -1, keepdims=True)
  mean_rgb = sums[..., nb:] / jnp.maximum(total, 1.0)
  return jnp.concatenate([jnp.log1p(counts), mean_rgb], -1), counts


def project_scores(disp: jax.Array, scores: jax.Array, cam: jax.Array, grid: geometry.BEVGrid,
                   camera_height: float, edges: Sequence[float]) -> tuple[jax.Array, jax.Array]:
  """Per-pixel class scores [B, H, W, K] -> (mean score of each cell's points [B, n, n, K],
  number of points [B, n, n])."""
  b, h, w, k = scores.shape
  n = grid.n
  cell, _ = point_cells(*back_project(disp, cam, grid, camera_height), grid, edges)
  vals = jnp.concatenate([scores.astype(jnp.float32), jnp.ones((b, h, w, 1), jnp.float32)],
                         -1).reshape(b, h * w, k + 1)
  sums = scatter_to_cells(vals, cell.reshape(b, h * w), n * n).reshape(b, n, n, k + 1)
  count = sums[..., k]
  return sums[..., :k] / jnp.maximum(count, 1.0)[..., None], count


# ----------------------------------------------------------------------------- the networks


class FrontViewSegHead(nn.Module):
  """Per-pixel classes of the left image: [B, H/4, W/4, C] features -> ConvBN(C)-ReLU ->
  1x1 conv (bias) -> bilinear x4 (align_corners=False) -> log-softmax [B, H, W, n_classes]."""
  n_classes: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feat, *, train: bool):
    b, h4, w4, c = feat.shape
    x = nn.relu(ConvBN(c, dtype=self.dtype, name="0")(feat, train=train))
    x = conv2d(self.n_classes, 1, bias=True, dtype=self.dtype, name="1")(x)
    x = sampling.resize_bilinear(x.astype(jnp.float32), 4 * h4, 4 * w4, align_corners=False)
    return jax.nn.log_softmax(x, -1)


class EmptyCellPrior(nn.Module):
  """Learned class scores of a BEV cell no point falls into: a linear function of the cell's
  normalised position (Y / n, X / n) -> [n, n, n_classes]."""
  n_classes: int
  n: int

  @nn.compact
  def __call__(self):
    idx = (np.arange(self.n, dtype=np.float32) + 0.5) / self.n
    pos = np.stack(np.meshgrid(idx, idx, indexing="ij"), -1)           # (n, n, 2): (Y, X)
    return nn.Dense(self.n_classes, name="dense")(jnp.asarray(pos))


class PseudoLidarNet(nn.Module):
  """`__call__(batch, *, train) -> (log_probs [B, N, N, n_classes], aux)` for the variants
  `pseudo_lidar_unet` and `pseudo_lidar_seg`; `spec` is SBEVNet's `ModelSpec`.

  aux: feat_left, feat_right, cost_refined, disparity [B, H, W], disparity_cost, bev_points
  ([B, N, N, n_bins + 3], unet) or seg_log_probs ([B, H, W, K]) and bev_point_count (seg).
  """
  spec: Any

  @nn.compact
  def __call__(self, batch, *, train: bool):
    s = self.spec
    dt = jnp.dtype(s.dtype)
    check_batch(s, batch)
    fe = FeatureExtractor(s.backbone_widths, s.backbone_blocks, s.spp_pools, s.spp_channels,
                          s.lastconv_channels, s.feat_channels, dt, name="feature_extraction")
    feat_left = fe(batch["left"], train=train)
    feat_right = fe(batch["right"], train=train)
    refined = CostVolumeRefine(s.refine_channels, s.refine_blocks, s.max_disp // 4, dt,
                               name="cost_vol_refine")(feat_left, feat_right, train=train)
    disp, cost = DisparityHead(s.max_disp, s.refine_channels, dt, name="disparity_head")(
        refined, train=train)
    aux = {"feat_left": feat_left, "feat_right": feat_right, "cost_refined": refined,
           "disparity": disp, "disparity_cost": cost}
    cam = batch["cam"] if not s.fixed_cam else jnp.asarray(s.camera.as_array())
    lift_disp = jax.lax.stop_gradient(disp)
    edges = s.pl_height_edges
    if s.variant == "pseudo_lidar_unet":
      feats, _ = rasterize_points(lift_disp, batch["left"], cam, s.grid, s.camera_height, edges)
      aux["bev_points"] = aux["bev_concat"] = feats
      log_probs, head_aux = BEVSegHead(s.n_classes, s.unet_widths, s.head_res_blocks, dt,
                                       name="bev_seg_head")(feats.astype(dt), train=train)
      aux.update(head_aux)
      return log_probs, aux
    seg = FrontViewSegHead(s.n_classes, dt, name="fv_seg_head")(feat_left, train=train)
    mean, count = project_scores(lift_disp, seg, cam, s.grid, s.camera_height, edges)
    prior = EmptyCellPrior(s.n_classes, s.n, name="empty_cell")()
    scores = jnp.where(count[..., None] > 0, mean, prior[None].astype(jnp.float32))
    aux.update(seg_log_probs=seg, bev_point_count=count)
    return jax.nn.log_softmax(scores, -1), aux


def check_batch(spec: Any, batch) -> None:
  """Trace-time check of the inputs the Pseudo-LiDAR variants read (left, right; cam for
  per-sample cameras)."""
  need = ("left", "right") + (() if spec.fixed_cam else ("cam",))
  for key in need:
    if key not in batch:
      raise ValueError(f"batch has no {key!r} (variant {spec.variant} reads {list(need)})")
  b = batch["left"].shape[0]
  want = {"left": (b, spec.image_h, spec.image_w, 3), "right": (b, spec.image_h, spec.image_w, 3),
          "cam": (b, 4)}
  for key in need:
    if tuple(batch[key].shape) != want[key]:
      raise ValueError(f"batch[{key!r}] has shape {tuple(batch[key].shape)}, the model expects "
                       f"{want[key]} (geometry.image_h={spec.image_h}, "
                       f"geometry.image_w={spec.image_w})")


def validate(spec: Any) -> None:
  """Raises ValueError naming the config field when the height bins are unusable."""
  e = tuple(float(v) for v in spec.pl_height_edges)
  if len(e) < 2 or any(b <= a for a, b in zip(e, e[1:])):
    raise ValueError(f"model.pl_height_edges={e}: needs at least 2 strictly increasing "
                     "heights (m above the ground), the edges of the height bins")
