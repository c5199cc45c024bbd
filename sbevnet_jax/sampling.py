"""Applying sampling tables and separable resizes in JAX (one gather + explicit weighted sums).

Tables come from `geometry` (`idx` int32 [..., P, 4], `w` float32 [..., P, 4]); a four-term
sum is written out rather than reduced over the tap axis, which XLA's CPU backend runs ~100x
faster.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def apply_table(src, idx, w):
  """Bilinear resampling of a channels-last image through a sampling table.

  Args:
    src: [B, R, C, K] source image (rows, cols, channels) or already flat [B, R*C, K].
    idx: int32 [P, 4] (shared by the batch) or [B, P, 4] flat tap indices into R*C.
    w: float32, same shape as idx: tap weights (0 for taps outside the source).
  Returns:
    [B, P, K] resampled values, in src's dtype.
  """
  b, k = src.shape[0], src.shape[-1]
  flat = src.reshape(b, -1, k)                                   # (B, S, K)
  if isinstance(idx, np.ndarray) and isinstance(w, np.ndarray) and idx.ndim == 2:
    return _constant_table(flat, idx, w)
  return _apply_flat(flat, jnp.asarray(idx), jnp.asarray(w).astype(src.dtype))


def _apply_flat(flat, idx, w):
  if idx.ndim == 2:                                              # one table for the batch
    taps = [flat[:, idx[:, t], :] * w[None, :, t, None] for t in range(4)]
  else:                                                          # per-sample tables
    gather = jnp.take_along_axis
    taps = [gather(flat, idx[:, :, t, None], axis=1) * w[:, :, t, None] for t in range(4)]
  return taps[0] + taps[1] + taps[2] + taps[3]                  # (B, P, K)


def after_gradient(x, g):
  """x, made to depend on the gradient g (both [B, ...]): x + 0 * g[b, 0, ..., 0].

  For hand-written backward passes: XLA's CPU scheduler runs work that depends only on
  forward values (recomputations, zero-filled buffers) as early as it can, in the forward
  pass, and holds the result to the backward; an optimization barrier does not survive its
  pipeline, a data dependency does. Per batch element, so a batch-sharded step needs no
  communication. Exact for finite g; a non-finite g makes the step's gradients non-finite
  either way.
  """
  first = g[(slice(None),) + (slice(0, 1),) * (g.ndim - 1)]
  return x + (first.reshape((-1,) + (1,) * (x.ndim - 1)) * 0).astype(x.dtype)


def _constant_table(flat, idx: np.ndarray, w: np.ndarray):
  """`_apply_flat` for a constant shared table, with its gradient (a scatter-add into zeros)
  made to wait for the incoming gradient (`after_gradient`): XLA would otherwise fill the
  [B, S, K] zeros in the forward pass and hold them to the backward (2 x 100 MB at the CARLA
  train step's peak). Same values and gradient."""
  n_src = flat.shape[1]

  @jax.custom_vjp
  def table(flat):
    return _apply_flat(flat, jnp.asarray(idx), jnp.asarray(w).astype(flat.dtype))

  def fwd(flat):
    return table(flat), None

  def bwd(_, g):
    acc = after_gradient(jnp.zeros((g.shape[0], n_src, g.shape[2]), g.dtype), g)
    wg = jnp.asarray(w).astype(g.dtype)
    for t in range(4):
      acc = acc.at[:, idx[:, t], :].add(g * wg[None, :, t, None])
    return (acc,)

  table.defvjp(fwd, bwd)
  return table(flat)


def _lerp_taps(n_in: int, n_out: int, align_corners: bool):
  """Static 2-tap linear interpolation along one axis (torch `interpolate` semantics)."""
  i = np.arange(n_out, dtype=np.float64)
  if align_corners:
    pos = i * ((n_in - 1) / (n_out - 1)) if n_out > 1 else np.zeros_like(i)
  else:
    pos = np.maximum((i + 0.5) * (n_in / n_out) - 0.5, 0.0)
  i0 = np.minimum(np.floor(pos).astype(np.int32), n_in - 1)
  i1 = np.minimum(i0 + 1, n_in - 1)
  frac = (pos - i0).astype(np.float32)
  return i0, i1, frac


def _one_hot_rows(index: np.ndarray, n_in: int) -> np.ndarray:
  """[len(index), n_in] float32 matrix whose row i is one-hot at index[i] (selects rows)."""
  m = np.zeros((index.size, n_in), np.float32)
  m[np.arange(index.size), index] = 1.0
  return m


def resize_bilinear(x, out_h: int, out_w: int, *, align_corners: bool, form: str = "lerp"):
  """torch `F.interpolate(mode='bilinear')` on [B, H, W, C], as two separable 2-tap lerps.

  Each axis is `a + (b - a) * frac` of two rows a, b of the input. `form="lerp"` gathers the
  rows; `form="matmul"` selects them by products with one-hot [out, in] matrices, which for
  finite inputs gives the same values bit for bit at `in` times the FLOPs. The point of it:
  a product's output is materialised, while XLA's CPU backend fuses gathers into every
  consumer, and in training that recomputes them in a transposed order for a convolution's
  weight gradient (the stereo BEV's x4 upsample: 0.94x train step, docs/benchmarks.md).
  """
  _, h, w, _ = x.shape
  if (h, w) == (out_h, out_w) and not align_corners:
    return x
  if form not in ("lerp", "matmul"):
    raise ValueError(f"resize_bilinear: form={form!r}, expected 'lerp' or 'matmul'")
  if form == "matmul":
    hi = jax.lax.Precision.HIGHEST

    def rows(idx, n, spec, v):
      return jnp.einsum(spec, jnp.asarray(_one_hot_rows(idx, n), v.dtype), v, precision=hi)
    r0, r1, fr = _lerp_taps(h, out_h, align_corners)
    a, b = rows(r0, h, "oh,bhwc->bowc", x), rows(r1, h, "oh,bhwc->bowc", x)
    x = a + (b - a) * jnp.asarray(fr, x.dtype)[None, :, None, None]
    c0, c1, fc = _lerp_taps(w, out_w, align_corners)
    a, b = rows(c0, w, "pw,bowc->bopc", x), rows(c1, w, "pw,bowc->bopc", x)
    return a + (b - a) * jnp.asarray(fc, x.dtype)[None, None, :, None]
  r0, r1, fr = _lerp_taps(h, out_h, align_corners)
  x = x[:, r0] + (x[:, r1] - x[:, r0]) * jnp.asarray(fr, x.dtype)[None, :, None, None]
  c0, c1, fc = _lerp_taps(w, out_w, align_corners)
  return x[:, :, c0] + (x[:, :, c1] - x[:, :, c0]) * jnp.asarray(fc, x.dtype)[None, None, :, None]


# --- computing only what a table reads (numpy, static) ------------------------------------
#
# A shared table reads few of its source pixels (the stereo table reads ~12% of the
# [W, max_disp] map at the CARLA config), so the layers that produce that map can run at those
# pixels alone when nothing else needs the rest (inference: BatchNorm is then a per-pixel
# affine map). `compact_table` lists the pixels a table reads, `conv3x3_neighbours` gives a
# 3x3 convolution's input positions for a list of output pixels.


def compact_table(idx: np.ndarray, w: np.ndarray, n_src: int):
  """A shared table restricted to the source pixels it reads.

  Returns (pixels, idx2): `pixels` the sorted flat source indices some tap with a nonzero
  weight reads, and `idx2` [P, 4] the table's taps as positions in `pixels` (zero-weight taps
  point at position 0), so `apply_table(src_flat[:, pixels], idx2, w)` equals
  `apply_table(src, idx, w)` for finite sources.
  """
  idx, w = np.asarray(idx), np.asarray(w)
  if idx.ndim != 2 or idx.shape != w.shape or idx.shape[1] != 4:
    raise ValueError(f"compact_table needs one shared table idx/w [P, 4]; got {idx.shape}, "
                     f"{w.shape}")
  if idx.size and (idx.min() < 0 or idx.max() >= n_src):
    raise ValueError(f"table indices span [{idx.min()}, {idx.max()}], outside a source of "
                     f"{n_src} pixels")
  pixels = np.unique(idx[w != 0]).astype(np.int32)
  pos = np.zeros(n_src, np.int32)
  pos[pixels] = np.arange(pixels.size, dtype=np.int32)
  return pixels, np.where(w != 0, pos[idx], 0).astype(np.int32)


def dilate3x3(pixels: np.ndarray, rows: int, cols: int) -> np.ndarray:
  """Sorted flat indices of `pixels` and their 8-neighbours inside a rows x cols image."""
  keep = np.zeros((rows + 2, cols + 2), bool)
  r, c = np.divmod(np.asarray(pixels), cols)
  for dr in (0, 1, 2):
    for dc in (0, 1, 2):
      keep[r + dr, c + dc] = True
  return np.flatnonzero(keep[1:-1, 1:-1].reshape(-1)).astype(np.int32)


def conv3x3_neighbours(out_pixels: np.ndarray, in_pixels: np.ndarray, rows: int, cols: int):
  """[N, 9] int32: for each output pixel, the positions in `in_pixels` of its 3x3 inputs
  (order kh, kw as an HWIO kernel), or len(in_pixels) (a zero row) outside the image.

  Every in-image neighbour of an output pixel must be listed in `in_pixels` (sorted).
  """
  in_pixels = np.asarray(in_pixels)
  r, c = np.divmod(np.asarray(out_pixels), cols)
  out = np.empty((r.size, 9), np.int32)
  for t, (dr, dc) in enumerate((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)):
    rr, cc = r + dr, c + dc
    inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
    flat = np.where(inside, rr * cols + cc, 0)
    pos = np.searchsorted(in_pixels, flat)
    found = inside & (pos < in_pixels.size)
    found[found] = in_pixels[pos[found]] == flat[found]
    if np.any(inside & ~found):
      raise ValueError("conv3x3_neighbours: an output pixel's neighbour is not in in_pixels")
    out[:, t] = np.where(inside, pos, in_pixels.size)
  return out


def conv3x3_at(x, kernel, nbr):
  """A 3x3 convolution (HWIO kernel [3, 3, C, O], no bias) at listed pixels only.

  x: [B, S, C] values at the input pixels `nbr` indexes (a zero row is appended for the
  out-of-image taps); nbr: [N, 9] from `conv3x3_neighbours`. Returns [B, N, O]. One gather
  of the 3x3 patches and one matrix product.
  """
  b, _, c = x.shape
  o = kernel.shape[-1]
  flat = jnp.concatenate([x, jnp.zeros((b, 1, c), x.dtype)], axis=1)
  patches = flat[:, jnp.asarray(nbr)].reshape(b, nbr.shape[0], 9 * c)
  return patches @ kernel.reshape(9 * c, o).astype(x.dtype)


def warp_by_disparity(right, disparity):
  """The right image seen from the left camera through a left-view disparity map.

  `warped[b, v, u] = right[b, v, u - disparity[b, v, u]]`, linear along the row (rectified
  images: a match lies on the same row), differentiable in both arguments.

  Args:
    right: [B, H, W, C] image.
    disparity: float [B, H, W] px, in the left image's frame (column u of the left image
      matches column u - d of the right one).
  Returns:
    (warped [B, H, W, C] float32, valid bool [B, H, W]: the source column lies inside the
    right image, 0 <= u - d <= W - 1; elsewhere warped repeats the border column).
  """
  w = right.shape[2]
  x = jnp.arange(w, dtype=jnp.float32)[None, None, :] - disparity.astype(jnp.float32)
  x0 = jnp.floor(x)
  frac = (x - x0)[..., None]
  i0 = jnp.clip(x0, 0, w - 1).astype(jnp.int32)[..., None]
  i1 = jnp.clip(x0 + 1, 0, w - 1).astype(jnp.int32)[..., None]
  src = right.astype(jnp.float32)
  g0 = jnp.take_along_axis(src, i0, axis=2)
  g1 = jnp.take_along_axis(src, i1, axis=2)
  valid = (x >= 0) & (x <= w - 1)
  return g0 + (g1 - g0) * frac, valid
