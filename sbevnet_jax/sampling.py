"""Applying sampling tables and separable resizes in JAX (one gather + explicit weighted sums).

Tables come from `geometry` (`idx` int32 [..., P, 4], `w` float32 [..., P, 4]); a four-term
sum is written out rather than reduced over the tap axis, which XLA's CPU backend runs ~100x
faster (see ../shared/design/jax-stack.md).
"""
from __future__ import annotations

import numpy as np
import jax.numpy as jnp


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
  w = jnp.asarray(w).astype(src.dtype)
  idx = jnp.asarray(idx)
  if idx.ndim == 2:                                              # one table for the batch
    taps = [flat[:, idx[:, t], :] * w[None, :, t, None] for t in range(4)]
  else:                                                          # per-sample tables
    gather = jnp.take_along_axis
    taps = [gather(flat, idx[:, :, t, None], axis=1) * w[:, :, t, None] for t in range(4)]
  return taps[0] + taps[1] + taps[2] + taps[3]                  # (B, P, K)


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


def resize_bilinear(x, out_h: int, out_w: int, *, align_corners: bool):
  """torch `F.interpolate(mode='bilinear')` on [B, H, W, C], as two separable 2-tap lerps."""
  _, h, w, _ = x.shape
  if (h, w) == (out_h, out_w) and not align_corners:
    return x
  r0, r1, fr = _lerp_taps(h, out_h, align_corners)
  x = x[:, r0] + (x[:, r1] - x[:, r0]) * jnp.asarray(fr, x.dtype)[None, :, None, None]
  c0, c1, fc = _lerp_taps(w, out_w, align_corners)
  return x[:, :, c0] + (x[:, :, c1] - x[:, :, c0]) * jnp.asarray(fc, x.dtype)[None, None, :, None]
