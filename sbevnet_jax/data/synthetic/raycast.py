"""Vectorised ray casting against the scene primitives and the ground plane z = 0.

Rays are `o + t d` (o (3,) or [R, 3], d [R, 3], not necessarily unit length). `cast` returns
the nearest hit per ray: its parameter t (inf: sky), the primitive index (-1 ground, -2 none),
the world normal and the hit point in the primitive's local frame (for texturing).
"""
from __future__ import annotations

import math

import numpy as np

from sbevnet_jax.data.synthetic import scene as sc

EPS = 1e-6
GROUND, SKY = -1, -2


def _box_local(p, o, d):
  cx, cy, yaw, hx, hy, z0, z1 = p
  c, s = math.cos(yaw), math.sin(yaw)
  ox, oy = o[..., 0] - cx, o[..., 1] - cy
  lo = (ox * c + oy * s, -ox * s + oy * c, o[..., 2] - (z0 + z1) / 2)
  ld = (d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2])
  return lo, ld, (hx, hy, (z1 - z0) / 2)


def _box_t(p, o, d):
  lo, ld, half = _box_local(p, o, d)
  tnear = np.full(len(d), -np.inf)
  tfar = np.full(len(d), np.inf)
  with np.errstate(divide="ignore", invalid="ignore"):
    for a in range(3):
      inv = 1.0 / ld[a]
      t1 = (-half[a] - lo[a]) * inv
      t2 = (half[a] - lo[a]) * inv
      tnear = np.maximum(tnear, np.minimum(t1, t2))
      tfar = np.minimum(tfar, np.maximum(t1, t2))
  hit = (tnear <= tfar) & (tnear > EPS)
  return np.where(hit, tnear, np.inf)


def _box_detail(p, o, d, t):
  lo, ld, half = _box_local(p, o, d)
  local = np.stack([lo[a] + ld[a] * t for a in range(3)], -1)
  rel = np.abs(local) / np.array(half)            # the hit face has |coordinate| = half
  axis = np.argmax(rel, -1)
  ln = np.zeros_like(local)
  ln[np.arange(len(t)), axis] = np.sign(local[np.arange(len(t)), axis])
  c, s = math.cos(p[2]), math.sin(p[2])
  n = np.stack([ln[:, 0] * c - ln[:, 1] * s, ln[:, 0] * s + ln[:, 1] * c, ln[:, 2]], -1)
  local[:, 2] += half[2]                          # local z measured from the box bottom
  return n, local


def _cyl_t(p, o, d):
  cx, cy, r, z0, z1 = p
  ox, oy = o[..., 0] - cx, o[..., 1] - cy
  a = d[:, 0] ** 2 + d[:, 1] ** 2
  b = 2 * (ox * d[:, 0] + oy * d[:, 1])
  cc = ox ** 2 + oy ** 2 - r * r
  disc = b * b - 4 * a * cc
  t = (-b - np.sqrt(np.maximum(disc, 0))) / np.maximum(2 * a, 1e-12)
  z = o[..., 2] + t * d[:, 2]
  hit = (disc > 0) & (t > EPS) & (z >= z0) & (z <= z1)
  return np.where(hit, t, np.inf)


def _cyl_detail(p, o, d, t):
  cx, cy, r, z0, z1 = p
  px, py = o[..., 0] - cx + t * d[:, 0], o[..., 1] - cy + t * d[:, 1]
  z = o[..., 2] + t * d[:, 2]
  n = np.stack([px / r, py / r, np.zeros_like(px)], -1)
  return n, np.stack([np.arctan2(py, px) * r, np.zeros_like(px), z], -1)


def _ell_t(p, o, d):
  cx, cy, cz, rx, ry, rz = p
  rad = np.array([rx, ry, rz])
  lo = (o - np.array([cx, cy, cz])) / rad
  ld = d / rad
  a = (ld * ld).sum(-1)
  b = 2 * (lo * ld).sum(-1)
  cc = (lo * lo).sum(-1) - 1
  disc = b * b - 4 * a * cc
  t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
  return np.where((disc > 0) & (t > EPS), t, np.inf)


def _ell_detail(p, o, d, t):
  cx, cy, cz, rx, ry, rz = p
  rad = np.array([rx, ry, rz])
  q = (o + d * t[:, None] - np.array([cx, cy, cz])) / rad     # unit-sphere point
  n = q / rad
  n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
  return n, q * rad


_T = {sc.BOX: _box_t, sc.CYL: _cyl_t, sc.ELL: _ell_t}
_DETAIL = {sc.BOX: _box_detail, sc.CYL: _cyl_detail, sc.ELL: _ell_detail}


def prim_corners(prim) -> np.ndarray:
  """(8, 3) corners of a primitive's bounding box."""
  if prim.kind == sc.BOX:
    cx, cy, yaw, hx, hy, z0, z1 = prim.p
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for a in (-hx, hx):
      for b in (-hy, hy):
        for z in (z0, z1):
          pts.append((cx + a * c - b * s, cy + a * s + b * c, z))
    return np.array(pts)
  if prim.kind == sc.CYL:
    cx, cy, r, z0, z1 = prim.p
    rx = ry = r
    zs = (z0, z1)
  else:
    cx, cy, cz, rx, ry, rz = prim.p
    zs = (cz - rz, cz + rz)
  return np.array([(cx + a, cy + b, z) for a in (-rx, rx) for b in (-ry, ry) for z in zs])


class Hits:
  """Nearest hits of R rays."""

  def __init__(self, r: int):
    self.t = np.full(r, np.inf)
    self.prim = np.full(r, SKY, np.int32)
    self.normal = np.zeros((r, 3))
    self.local = np.zeros((r, 3))


def cast(prims, o, d, *, image_uv=None, cam=None, grid=None, max_t=np.inf,
         detail=True) -> Hits:
  """Nearest hit of every ray.

  Args:
    prims: list of `scene.Prim`.
    o: (3,) common origin (a camera centre) or [R, 3] origins.
    d: [R, 3] directions.
    image_uv: optional [R, 2] image coordinates of the rays (rays from a camera centre `o`);
      with `cam` = (f, cx, cy) it lets each primitive test only the rays inside its image
      bounding rectangle.
    grid: optional (rows, cols, s): the rays are the row-major sub-pixel grid of
      `render.pixel_rays` with s sub-pixels per pixel (faster culling; image_uv unused).
    max_t: hits beyond it are ignored.
    detail: also compute normals and local coordinates (needed for shading only).
  """
  r = len(d)
  hits = Hits(r)
  o = np.asarray(o, np.float64)
  # ground plane z = 0
  oz = o[..., 2] if o.ndim == 2 else o[2]
  with np.errstate(divide="ignore", invalid="ignore"):
    tg = np.where(d[:, 2] < -1e-12, -oz / d[:, 2], np.inf)
  tg = np.where((tg > EPS) & (tg < max_t), tg, np.inf)
  g = np.isfinite(tg)
  hits.t[g] = tg[g]
  hits.prim[g] = GROUND
  hits.normal[g] = (0.0, 0.0, 1.0)
  for pi, prim in enumerate(prims):
    idx = None
    if image_uv is not None or grid is not None:
      corners = prim_corners(prim)
      depth = corners[:, 0] - o[0]
      if depth.min() > 0.05:
        f, cx, cy = cam
        u = cx + f * (corners[:, 1] - o[1]) / depth
        v = cy + f * (o[2] - corners[:, 2]) / depth
        if grid is not None:          # rays on a regular sub-pixel grid: index ranges
          hs, ws, ss = grid
          j0, j1 = max(0, int(np.ceil((u.min() - 1) * ss - 0.5))), min(ws, int((u.max() + 1) * ss - 0.5) + 1)
          i0, i1 = max(0, int(np.ceil((v.min() - 1) * ss - 0.5))), min(hs, int((v.max() + 1) * ss - 0.5) + 1)
          if j0 >= j1 or i0 >= i1:
            continue
          idx = (np.arange(i0, i1)[:, None] * ws + np.arange(j0, j1)[None, :]).reshape(-1)
        else:
          sel = ((image_uv[:, 0] >= u.min() - 1) & (image_uv[:, 0] <= u.max() + 1) &
                 (image_uv[:, 1] >= v.min() - 1) & (image_uv[:, 1] <= v.max() + 1))
          idx = np.nonzero(sel)[0]
        if idx.size == 0:
          continue
      elif corners[:, 0].max() < o[0]:
        continue                                   # entirely behind the camera
    if idx is None:
      oo, dd = o, d
    else:
      oo = o if o.ndim == 1 else o[idx]
      dd = d[idx]
    t = _T[prim.kind](prim.p, oo, dd)
    cur = hits.t if idx is None else hits.t[idx]
    better = (t < cur) & (t < max_t)
    if not better.any():
      continue
    j = np.nonzero(better)[0] if idx is None else idx[better]
    hits.t[j] = t[better]
    hits.prim[j] = pi
    if detail:
      n, local = _DETAIL[prim.kind](prim.p, oo if oo.ndim == 1 else oo[better], dd[better], t[better])
      hits.normal[j] = n
      hits.local[j] = local
  return hits


def shadowed(prims, points, sun) -> np.ndarray:
  """Boolean [R]: ground points (z = 0) from which the ray toward the sun hits a primitive."""
  out = np.zeros(len(points), bool)
  if len(points) == 0:
    return out
  sun = np.asarray(sun, np.float64)
  k = sun[:2] / sun[2]
  order = np.argsort(points[:, 0])
  xs = points[order, 0]
  for prim in prims:
    c = prim_corners(prim)
    shadow_xy = c[:, :2] - k[None] * c[:, 2:3]      # where each corner's shadow falls
    allxy = np.concatenate([c[:, :2], shadow_xy])
    lo, hi = allxy.min(0), allxy.max(0)
    i0, i1 = np.searchsorted(xs, lo[0]), np.searchsorted(xs, hi[0], side="right")
    if i0 >= i1:
      continue
    cand = order[i0:i1]
    py = points[cand, 1]
    idx = cand[(py >= lo[1]) & (py <= hi[1])]
    idx = idx[~out[idx]]
    if idx.size == 0:
      continue
    t = _T[prim.kind](prim.p, points[idx], np.broadcast_to(sun, (idx.size, 3)))
    out[idx[np.isfinite(t)]] = True
  return out
