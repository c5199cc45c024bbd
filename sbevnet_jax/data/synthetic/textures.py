"""Procedural textures: colours as functions of the world point (view-consistent).

Every function takes world (or object-local) coordinates and returns RGB in [0, 1], so the two
cameras of a stereo pair see exactly the same surface pattern.
"""
from __future__ import annotations

import numpy as np

from sbevnet_jax.data.synthetic import scene as sc

_RNG = np.random.default_rng(20240611)
_PERM = np.concatenate([_RNG.permutation(256)] * 2).astype(np.int64)
_VALS = _RNG.random(256)


_TABLE2 = _VALS[_PERM[(_PERM[np.arange(256)][:, None] + np.arange(256)[None, :]) & 255]].reshape(-1)


def _hash2(ix, iy):
  """Lattice value of integer point (ix, iy), in [0, 1) (period 256)."""
  return _TABLE2[((ix & 255) << 8) | (iy & 255)]


def value_noise2(x, y):
  """Smooth value noise in [0, 1] with unit lattice spacing."""
  x0, y0 = np.floor(x), np.floor(y)
  fx, fy = x - x0, y - y0
  fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
  ix, iy = x0.astype(np.int64), y0.astype(np.int64)
  a, b = _hash2(ix, iy), _hash2(ix + 1, iy)
  c, d = _hash2(ix, iy + 1), _hash2(ix + 1, iy + 1)
  return (a + (b - a) * fx) + ((c + (d - c) * fx) - (a + (b - a) * fx)) * fy


def fbm2(x, y, octaves=3, scale=1.0):
  """Fractal sum of value noise, roughly in [-1, 1]."""
  total, amp, norm = 0.0, 1.0, 0.0
  for o in range(octaves):
    f = scale * 2.0 ** o
    total = total + amp * (value_noise2(x * f + 17.1 * o, y * f - 9.3 * o) * 2 - 1)
    norm += amp
    amp *= 0.5
  return total / norm


def fbm3(p, octaves=2, scale=1.0):
  """A cheap 3-D noise: 2-D noise on two skewed planes."""
  x, y, z = p[:, 0], p[:, 1], p[:, 2]
  return 0.5 * (fbm2(x + 0.6 * z, y - 0.3 * z, octaves, scale) +
                fbm2(y + 0.5 * z + 31.0, x - 0.7 * z, octaves, scale))


def _mix(c, color, amount):
  return np.asarray(color)[None] * (1 + amount * c)[:, None]


def ground(x, y, roads, style, seed_off, texture: float = 1.0):
  """Ground colour at (x, y): asphalt with lane markings, paved sidewalks with kerbs, grass.
  `texture` scales the amplitude of the surface noise (1 = the default look, 0 = flat)."""
  nx, ny = x + seed_off[0], y + seed_off[1]       # noise coordinates (per-scene offset)
  cls, near = sc.ground_class(roads, x, y)
  n_fine = texture * fbm2(nx, ny, 3, 3.0)
  n_coarse = texture * fbm2(nx, ny, 2, 0.15)
  col = np.empty(x.shape + (3,))
  # off-road: grass / earth
  m = cls == sc.OTHER
  col[m] = _mix(0.35 * n_fine[m] + 0.35 * n_coarse[m], style.offroad_color, 1.0)
  # asphalt
  m = cls == sc.ROAD
  col[m] = _mix(0.22 * n_fine[m] + 0.15 * n_coarse[m], style.asphalt, 1.0)
  # sidewalk tiles in the nearest road's frame
  m_walk = cls == sc.SIDEWALK
  paint = np.zeros(x.shape, bool)
  for i, r in enumerate(roads):
    s, sd, valid = r.coords(x, y)
    sel = m_walk & (near == i)
    if sel.any():
      tile = 0.6
      a, b = np.mod(s[sel], tile), np.mod(np.abs(sd[sel]) - r.half_w, tile)
      grout = (a < 0.04) | (b < 0.04)
      kerb = (np.abs(sd[sel]) - r.half_w) < 0.18
      c = _mix(0.12 * n_fine[sel] + 0.1 * n_coarse[sel], style.sidewalk_color, 1.0)
      c[grout] *= 0.75
      c[kerb] = c[kerb] * 0.6 + 0.35
      col[sel] = c
    # lane markings of this road (skipped inside another road)
    inside_other = np.zeros(x.shape, bool)
    for j, r2 in enumerate(roads):
      if j != i:
        _, sd2, v2 = r2.coords(x, y)
        inside_other |= v2 & (np.abs(sd2) < r2.half_w)
    on = (cls == sc.ROAD) & valid & ~inside_other
    asd = np.abs(sd)
    edge = np.abs(asd - (r.half_w - 0.3)) < 0.08
    if r.lanes == 1:
      centre = (asd < 0.07) & (np.mod(s, 9.0) < 3.5)
    else:
      centre = np.abs(asd - 0.12) < 0.06
      lane = (np.abs(asd - r.lane_w) < 0.07) & (np.mod(s, 9.0) < 3.5)
      centre |= lane
    paint |= on & (edge | centre)
  col[paint] = 0.82 + 0.05 * n_fine[paint, None]
  return col, cls


def facade(local, normal_axis_is_x, size, color, win, texture: float = 1.0):
  """Building facade: wall colour, a grid of windows, a darker ground floor band, a roof."""
  along = np.where(normal_axis_is_x, local[:, 1], local[:, 0]) + size
  z = local[:, 2]
  sx, sz, fw, fh = win
  n = fbm2(along * 1.3, z * 1.3, 2, 1.0)
  col = _mix(0.12 * texture * n, color, 1.0)
  wu, wv = np.mod(along, sx) / sx, np.mod(z, sz) / sz
  window = (np.abs(wu - 0.5) < fw / 2) & (np.abs(wv - 0.55) < fh / 2) & (z > sz * 0.9)
  glass = 0.18 + 0.12 * value_noise2(np.floor(along / sx) * 3.1, np.floor(z / sz) * 1.7)
  col[window] = np.stack([glass[window] * 0.9, glass[window], glass[window] * 1.15], -1)
  band = (z < 0.5)
  col[band] *= 0.6
  return col


def car(local, cabin, hx, color):
  """Car paint with darker windows on the cabin and dark wheels/bumpers low on the body."""
  col = np.broadcast_to(np.asarray(color), local.shape).copy()
  z = local[:, 2]
  if cabin:
    glass = (z > 0.08) & (z < (z.max() if z.size else 1) - 0.05)
    col[glass] = (0.12, 0.14, 0.18)
  else:
    low = z < 0.25
    col[low] *= 0.35
    wheel = low | ((z < 0.45) & (np.abs(np.abs(local[:, 0]) - 0.65 * hx) < 0.35))
    col[wheel] = (0.05, 0.05, 0.05)
  return col


def foliage(p, color, scale=2.5, texture: float = 1.0):
  n = fbm3(p, 3, scale)
  return _mix(0.45 * texture * n, color, 1.0)


def bark(local, texture: float = 1.0):
  n = fbm2(local[:, 0] * 6, local[:, 2] * 1.5, 2, 1.0)
  return _mix(0.3 * texture * n, (0.33, 0.24, 0.16), 1.0)


def sky(d, light):
  """Sky colour from the ray direction only (the sky is at infinity)."""
  dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
  e = np.clip(dn[:, 2], 0, 1)[:, None]
  top, haze = np.asarray(light["sky_top"]), np.asarray(light["haze"])
  col = haze[None] * (1 - e) + top[None] * e
  az = np.arctan2(dn[:, 1], dn[:, 0])
  cloud = np.clip(fbm2(az * 8, e[:, 0] * 20, 3, 1.0), 0, 1)[:, None]
  return col * (1 - 0.5 * cloud) + 0.5 * cloud
