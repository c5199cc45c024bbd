"""Training losses: visibility-masked pixel-wise cross-entropy, the CMD feature L1, the
smooth-L1 disparity loss and the self-supervised photometric stereo loss.

Shapes: BEV arrays are [B, N, N, ...] in network order ([Y, X]); `log_probs` are
log-softmax outputs [B, N, N, C]; `labels` int [B, N, N] raw dataset ids; `mask` bool [B, N, N]
visibility (True = the cell is in the camera's view and is supervised). Disparity maps are
float [B, H, W] in full-resolution pixels of the left image, 0 = unknown.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp

from sbevnet_jax import sampling
from sbevnet_jax.data.authors_format import IMAGENET_MEAN, IMAGENET_STD
from sbevnet_jax.models.pseudo_lidar import PSEUDO_LIDAR_VARIANTS


def masked_cross_entropy(log_probs: jax.Array, labels: jax.Array,
                         mask: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Mean negative log-likelihood over the visible cells of the whole batch.

  Cells outside `mask` contribute nothing, whatever their label (like the authors'
  `NLLLoss2d(ignore_index=-100)` with the invisible labels set to -100). Labels outside
  [0, C) must be masked out. With no visible cell the loss is 0.

  Returns:
    (loss, n_visible): float32 scalars.
  """
  n_classes = log_probs.shape[-1]
  safe = jnp.clip(labels.astype(jnp.int32), 0, n_classes - 1)
  nll = -jnp.take_along_axis(log_probs, safe[..., None], axis=-1)[..., 0]  # (B, N, N)
  weight = mask.astype(log_probs.dtype)
  n_visible = jnp.sum(weight)
  loss = jnp.sum(jnp.where(mask, nll, 0.0)) / jnp.maximum(n_visible, 1.0)
  return loss, n_visible


def first_k_l1(ipm_feats: jax.Array, stereo_feats: jax.Array, k: int,
               stop_grad_ipm: bool = False) -> jax.Array:
  """Mean |R_ipm[..., :K] - R_stereo[..., :K]| over batch, cells and the first K channels.

  The paper's L_KT = ||R_IPM_feat[:K] - R_stereo[:K]||_1 (a mean, so that its scale does not
  grow with N or K). `k = -1` uses all channels of `ipm_feats`. With `stop_grad_ipm` the IPM
  features act as a fixed teacher; by default both branches receive the gradient.
  """
  c_ipm, c_st = ipm_feats.shape[-1], stereo_feats.shape[-1]
  k = c_ipm if k == -1 else int(k)
  if not 0 < k <= min(c_ipm, c_st):
    raise ValueError(f"config.model.cmd_k={k}: must be -1 or in 1..{min(c_ipm, c_st)} "
                     f"(IPM features have {c_ipm} channels, stereo BEV {c_st})")
  teacher = ipm_feats[..., :k]
  if stop_grad_ipm:
    teacher = jax.lax.stop_gradient(teacher)
  return jnp.mean(jnp.abs(teacher - stereo_feats[..., :k]))


def smooth_l1(x: jax.Array) -> jax.Array:
  """Elementwise Huber loss with threshold 1 (torch `smooth_l1_loss`, beta 1, as PSMNet):
  0.5 x^2 for |x| < 1, |x| - 0.5 beyond."""
  ax = jnp.abs(x)
  return jnp.where(ax < 1.0, 0.5 * x * x, ax - 0.5)


def known_disparity(target: jax.Array, max_disp: int) -> jax.Array:
  """bool [B, H, W]: pixels whose true disparity is known and in the head's range,
  0 < d < max_disp (0 = unknown, e.g. the sky; the head cannot output d >= max_disp)."""
  return (target > 0) & (target < max_disp)


def disparity_loss(pred: jax.Array, target: jax.Array,
                   max_disp: int) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Mean smooth-L1 and mean end-point error |pred - target| over the known pixels.

  Args:
    pred, target: float [B, H, W] disparities (px); target 0 = unknown.
    max_disp: targets >= max_disp are ignored too (`known_disparity`).
  Returns:
    (smooth_l1, epe, n_known): float32 scalars; both means are 0 when no pixel is known.
  """
  known = known_disparity(target, max_disp)
  err = pred.astype(jnp.float32) - target.astype(jnp.float32)
  n = jnp.sum(known.astype(jnp.float32))
  denom = jnp.maximum(n, 1.0)
  l1 = jnp.sum(jnp.where(known, smooth_l1(err), 0.0)) / denom
  epe = jnp.sum(jnp.where(known, jnp.abs(err), 0.0)) / denom
  return l1, epe, n


def unnormalize(image: jax.Array) -> jax.Array:
  """ImageNet-normalised [..., 3] images (the data's `left` / `right`) back to [0, 1]."""
  return image.astype(jnp.float32) * jnp.asarray(IMAGENET_STD) + jnp.asarray(IMAGENET_MEAN)


def _box3(x: jax.Array) -> jax.Array:
  """3x3 mean over the two spatial axes of [B, H, W, C], edges reflected."""
  p = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
  h, w = x.shape[1], x.shape[2]
  rows = p[:, 0:h] + p[:, 1:h + 1] + p[:, 2:h + 2]
  return (rows[:, :, 0:w] + rows[:, :, 1:w + 1] + rows[:, :, 2:w + 2]) / 9.0


def ssim_dissimilarity(x: jax.Array, y: jax.Array) -> jax.Array:
  """(1 - SSIM) / 2 per pixel and channel, in [0, 1]: SSIM over 3x3 windows (reflected edges)
  with the usual constants for images in [0, 1], C1 = 0.01^2, C2 = 0.03^2 (the
  self-supervised depth literature's form). x, y: [B, H, W, C]."""
  c1, c2 = 0.01 ** 2, 0.03 ** 2
  mx, my = _box3(x), _box3(y)
  sx = _box3(x * x) - mx * mx
  sy = _box3(y * y) - my * my
  sxy = _box3(x * y) - mx * my
  ssim = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sx + sy + c2))
  return jnp.clip((1.0 - ssim) / 2.0, 0.0, 1.0)


def photometric_error(x: jax.Array, y: jax.Array, alpha: float = 0.85) -> jax.Array:
  """Per-pixel alpha * (1 - SSIM) / 2 + (1 - alpha) * |x - y|, both averaged over channels.
  x, y: [B, H, W, C] in [0, 1]; returns [B, H, W]."""
  ssim = jnp.mean(ssim_dissimilarity(x, y), axis=-1)
  l1 = jnp.mean(jnp.abs(x - y), axis=-1)
  return alpha * ssim + (1.0 - alpha) * l1


def edge_aware_smoothness(disparity: jax.Array, image: jax.Array) -> jax.Array:
  """Mean of |d/dx d*| exp(-|d/dx I|) + |d/dy d*| exp(-|d/dy I|) with d* = d / mean(d) per
  image (so the term does not shrink the disparities) and |dI| the channel mean of the image's
  absolute gradient: disparity may change where the image has an edge. disparity [B, H, W],
  image [B, H, W, C] in [0, 1]."""
  d = disparity / (jnp.mean(disparity, axis=(1, 2), keepdims=True) + 1e-7)
  ddx = jnp.abs(d[:, :, 1:] - d[:, :, :-1])
  ddy = jnp.abs(d[:, 1:] - d[:, :-1])
  idx = jnp.mean(jnp.abs(image[:, :, 1:] - image[:, :, :-1]), axis=-1)
  idy = jnp.mean(jnp.abs(image[:, 1:] - image[:, :-1]), axis=-1)
  return jnp.mean(ddx * jnp.exp(-idx)) + jnp.mean(ddy * jnp.exp(-idy))


def photometric_loss(left: jax.Array, right: jax.Array, disparity: jax.Array, *,
                     alpha: float = 0.85, automask: bool = True,
                     smoothness_weight: float = 1e-3) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The self-supervised stereo loss: how well `disparity` explains the left image by the
  right one.

  The right image is warped into the left view by the disparity (`sampling.warp_by_disparity`)
  and compared with the left image by `photometric_error` over the pixels whose source lies in
  the right image. With `automask`, a pixel also counts only where the warp explains it better
  than the unwarped right image does (the per-pixel minimum of the self-supervised depth
  literature: it drops pixels the warp cannot help, the sky and flat far regions, where
  disparity is ~0 and any shift looks alike). Plus `smoothness_weight` times
  `edge_aware_smoothness`. Reads no ground-truth disparity.

  Args:
    left, right: [B, H, W, 3] images in [0, 1] (`unnormalize` the data's).
    disparity: float [B, H, W] px in the left image's frame.
  Returns:
    (loss, {'photo', 'photo_smooth', 'photo_frac'}): the photometric mean over counted pixels,
    the smoothness term, the fraction of pixels counted.
  """
  warped, valid = sampling.warp_by_disparity(right, disparity)
  err = photometric_error(warped, left, alpha)
  count = valid
  if automask:
    identity = photometric_error(right.astype(jnp.float32), left, alpha)
    count = count & jax.lax.stop_gradient(err < identity)
  w = count.astype(jnp.float32)
  photo = jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)
  smooth = edge_aware_smoothness(disparity, left)
  return photo + smoothness_weight * smooth, {"photo": photo, "photo_smooth": smooth,
                                              "photo_frac": jnp.mean(w)}


def _photometric_parts(aux: Mapping[str, jax.Array], batch: Mapping[str, Any], config: Any
                       ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """`photometric_loss` of aux['disparity'] on the batch's images (config.loss's options)."""
  if "disparity" not in aux:
    raise KeyError("config.loss.photometric_weight > 0 needs aux['disparity'] from the model "
                   f"(its disparity head); got {sorted(aux)}")
  lw = config.loss
  return photometric_loss(unnormalize(batch["left"]), unnormalize(batch["right"]),
                          aux["disparity"], alpha=float(lw.get("photometric_ssim", 0.85)),
                          automask=bool(lw.get("photometric_automask", True)),
                          smoothness_weight=float(lw.get("smoothness_weight", 1e-3)))


def _disparity_parts(aux: Mapping[str, jax.Array], batch: Mapping[str, Any], config: Any,
                     weight_field: str, weight: float) -> tuple[jax.Array, dict[str, jax.Array]]:
  """(smooth-L1, {'disp_l1', 'disp_epe'}) of aux['disparity'] against batch['disparity'];
  refuses (at trace time) a batch without `disparity` or a model without the head."""
  if "disparity" not in batch:
    raise ValueError(
        f"batch has no 'disparity' but config.{weight_field}={weight} "
        f"(variant {config.model.variant!r}) "
        "trains a disparity head on it: use a dataset whose dataset.json lists 'disparity' "
        f"(config.data.dataset_json={config.data.get('dataset_json', '')!r}), or set "
        f"config.{weight_field}=0")
  if "disparity" not in aux:
    raise KeyError(f"config.{weight_field} > 0 needs aux['disparity'] from the model (its "
                   f"disparity head); got {sorted(aux)}")
  l1, epe, _ = disparity_loss(aux["disparity"], batch["disparity"],
                              int(config.geometry.max_disp))
  return l1, {"disp_l1": l1, "disp_epe": epe}


def pseudo_lidar_loss(ce: jax.Array, parts: dict, aux: Mapping[str, jax.Array],
                      batch: Mapping[str, Any], config: Any) -> tuple[jax.Array, dict]:
  """The Pseudo-LiDAR baselines' loss: the BEV masked CE `ce` + w_disp * smooth-L1 of their
  depth network (`loss.pseudo_lidar_disparity_weight`); `pseudo_lidar_seg` adds w_seg * the
  per-pixel CE of its front-view head against batch['seg'] (`loss.pseudo_lidar_seg_weight`,
  every pixel: 0 is a class, the sky's and the other ground's)."""
  lw, variant = config.loss, config.model.variant
  w_disp = float(lw.get("pseudo_lidar_disparity_weight", 1.0))
  total, parts = ce, dict(parts)
  if w_disp > 0:
    l1, disp_parts = _disparity_parts(aux, batch, config, "loss.pseudo_lidar_disparity_weight",
                                      w_disp)
    total = total + w_disp * l1
    parts.update(disp_parts)
  if variant == "pseudo_lidar_seg":
    if "seg" not in batch:
      raise ValueError(
          "batch has no 'seg' (the left-image labels of the dataset key 'rgb_seg'), but "
          "model.variant='pseudo_lidar_seg' trains its front-view segmentation on them: "
          f"config.data.dataset_json={config.data.get('dataset_json', '')!r} does not list "
          "'rgb_seg'; render the synthetic dataset again (python -m sbevnet_jax.data.synthetic "
          "--out DIR --overwrite) or use a dataset that has it")
    if "seg_log_probs" not in aux:
      raise KeyError(f"variant 'pseudo_lidar_seg' needs aux['seg_log_probs'] from the model; "
                     f"got {sorted(aux)}")
    seg = batch["seg"]
    fv_ce, _ = masked_cross_entropy(aux["seg_log_probs"], seg, jnp.ones(seg.shape, bool))
    total = total + float(lw.get("pseudo_lidar_seg_weight", 1.0)) * fv_ce
    parts["fv_ce"] = fv_ce
  return total, parts


def sbevnet_loss(log_probs: jax.Array, aux: Mapping[str, jax.Array], batch: Mapping[str, Any],
                 config: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The training loss of `config.model.variant` and its named parts (for logging).

  All variants: masked CE of `log_probs`. Variant `cmd` (SBEVNet-CMD):
  w_stereo * CE(stereo head) + w_ipm * CE(IPM head) + w_l1 * L1(first K feature channels),
  the weights from `config.loss` (the paper: all 1). With `loss.disparity_weight > 0`, every
  variant with a cost volume (all but `ipm_unet`, which has none and ignores the weight) adds
  disparity_weight * smooth-L1(aux['disparity'], batch['disparity']) over the known pixels
  (parts `disp_l1`, `disp_epe`); a batch without `disparity` is refused at trace time. With
  `loss.photometric_weight > 0` the same variants add photometric_weight * `photometric_loss`
  of that head's disparity (self-supervised: reads the images only).
  The Pseudo-LiDAR variants: `pseudo_lidar_loss` (their own disparity weight).
  """
  labels, mask = batch["label"], batch["mask"]
  ce, n_visible = masked_cross_entropy(log_probs, labels, mask)
  parts = {"ce": ce, "visible_frac": n_visible / mask.size}
  if config.model.variant in PSEUDO_LIDAR_VARIANTS:
    return pseudo_lidar_loss(ce, parts, aux, batch, config)
  extra = 0.0
  w_disp = float(config.loss.get("disparity_weight", 0.0))
  if w_disp > 0 and config.model.variant != "ipm_unet":
    l1_disp, disp_parts = _disparity_parts(aux, batch, config, "loss.disparity_weight", w_disp)
    extra = w_disp * l1_disp
    parts.update(disp_parts)
  w_photo = float(config.loss.get("photometric_weight", 0.0))
  if w_photo > 0 and config.model.variant != "ipm_unet":
    photo, photo_parts = _photometric_parts(aux, batch, config)
    extra = extra + w_photo * photo
    parts.update(photo_parts)
  if config.model.variant != "cmd":
    return ce + extra, parts
  for key in ("log_probs_ipm", "bev_ipm_feats", "bev_stereo"):
    if key not in aux:
      raise KeyError(f"variant 'cmd' needs aux[{key!r}] from the model; got {sorted(aux)}")
  lw = config.loss
  ce_ipm, _ = masked_cross_entropy(aux["log_probs_ipm"], labels, mask)
  l1 = first_k_l1(aux["bev_ipm_feats"], aux["bev_stereo"], config.model.cmd_k,
                  stop_grad_ipm=bool(lw.get("cmd_stop_grad_ipm", False)))
  total = (lw.cmd_ce_stereo_weight * ce + lw.cmd_ce_ipm_weight * ce_ipm
           + lw.cmd_l1_weight * l1 + extra)
  parts.update(ce_ipm=ce_ipm, cmd_l1=l1)
  return total, parts
