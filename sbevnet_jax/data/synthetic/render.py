"""Rendering a scene: stereo images, exact disparity, BEV labels, the visibility mask, the IPM.

Cameras follow sbevnet_jax.geometry: the left camera centre is (ext_x, ext_y, height), the
right one tx metres to its right (+y); both look along +x with no pitch or roll. The ray of
image point (u, v) is d = (1, (u - cx)/f, -(v - cy)/f), so a hit's ray parameter t is its depth
x - ext_x and its disparity is f tx / t.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from sbevnet_jax import geometry
from sbevnet_jax.data.synthetic import raycast as rc
from sbevnet_jax.data.synthetic import scene as sc
from sbevnet_jax.data.synthetic import textures as tx


@dataclasses.dataclass(frozen=True)
class View:
  """One sample's camera: intrinsics, baseline, left-camera position and height."""
  cam: geometry.Camera
  ext_x: float
  ext_y: float
  height: float
  image_w: int
  image_h: int

  def origin(self, right: bool = False) -> np.ndarray:
    return np.array([self.ext_x, self.ext_y + (self.cam.tx if right else 0.0), self.height])


def pixel_rays(view: View, supersample: int = 1):
  """Ray directions [H*s, W*s, 3] and image coordinates [H*s, W*s, 2] of sub-pixel centres."""
  s = supersample
  u = (np.arange(view.image_w * s) + 0.5) / s
  v = (np.arange(view.image_h * s) + 0.5) / s
  uu, vv = np.meshgrid(u, v)
  c = view.cam
  d = np.stack([np.ones_like(uu), (uu - c.cx) / c.f, -(vv - c.cy) / c.f], -1)
  return d, np.stack([uu, vv], -1)


def shade(scene: sc.Scene, o, d, hits: rc.Hits, texture: float = 1.0) -> np.ndarray:
  """RGB in [0, 1] of every ray's nearest hit (Lambert + ambient, ground shadows, haze);
  `texture` scales the surface noise (`textures.ground` etc.)."""
  light = scene.light
  sun = light["sun"]
  col = np.zeros((len(d), 3))
  pts = o + d * np.where(np.isfinite(hits.t), hits.t, 0)[:, None]
  sky = hits.prim == rc.SKY
  col[sky] = tx.sky(d[sky], light)
  lit = np.ones(len(d))
  # ground
  g = hits.prim == rc.GROUND
  if g.any():
    rng = np.random.default_rng(scene.tex_seed)
    off = rng.uniform(-500, 500, 2)
    gc, _ = tx.ground(pts[g, 0], pts[g, 1], scene.roads, scene.style, off, texture)
    col[g] = gc
    sh = rc.shadowed(scene.prims, pts[g], sun)
    lit[g] = np.where(sh, 0.0, sun[2])
  # objects, by primitive
  order = np.argsort(hits.prim, kind="stable")
  bounds = np.searchsorted(hits.prim[order], np.arange(len(scene.prims) + 1))
  for pi, prim in enumerate(scene.prims):
    m = order[bounds[pi]:bounds[pi + 1]]
    if m.size == 0:
      continue
    loc, nrm = hits.local[m], hits.normal[m]
    if prim.material == sc.M_BUILDING:
      hx, hy = prim.p[3], prim.p[4]
      c, s_ = np.cos(prim.p[2]), np.sin(prim.p[2])
      lnx = nrm[:, 0] * c + nrm[:, 1] * s_
      c_ = tx.facade(loc, np.abs(lnx) > 0.5, hx + hy, prim.color, prim.extra, texture)
      roof = nrm[:, 2] > 0.5
      c_[roof] = 0.35 + 0.05 * tx.fbm2(loc[roof, 0], loc[roof, 1], 2, 0.5)[:, None]
    elif prim.material in (sc.M_CAR_BODY, sc.M_CAR_CABIN):
      c_ = tx.car(loc, prim.material == sc.M_CAR_CABIN, prim.p[3], prim.color)
    elif prim.material == sc.M_HEDGE:
      c_ = tx.foliage(pts[m], prim.color, 4.0, texture)
    elif prim.material == sc.M_TRUNK:
      c_ = tx.bark(loc, texture)
    else:
      c_ = tx.foliage(pts[m], prim.color, 2.0, texture)
    col[m] = c_
    lit[m] = np.clip(nrm @ sun, 0, 1)
  gain = np.where(sky, 1.0, light["ambient"] + light["sun_gain"] * lit)
  dist = np.where(sky, 0.0, hits.t) * np.sqrt(np.einsum("ij,ij->i", d, d))
  fog = 1 - np.exp(-dist / 400.0)
  col = (col * (gain * (1 - fog))[:, None] + np.asarray(light["haze"])[None] * fog[:, None])
  col *= light["exposure"] * np.asarray(light["tint"])[None]
  return np.clip(col, 0, 1, out=col)


def render_view(scene: sc.Scene, view: View, right: bool, supersample: int = 2,
                with_prim: bool = False, texture: float = 1.0):
  """One camera's image (float [H, W, 3] in [0, 1]) and pixel-centre depth t ([H, W], inf sky).

  With `with_prim`, also the primitive each pixel-centre ray hits (int [H, W]: an index into
  scene.prims, raycast.GROUND or raycast.SKY), for `semantic_image`; no extra ray is cast.
  """
  o = view.origin(right)
  f = (view.cam.f, view.cam.cx, view.cam.cy)
  d, uv = pixel_rays(view, supersample)
  hs, ws = d.shape[:2]
  d, uv = d.reshape(-1, 3), uv.reshape(-1, 2)
  hits = rc.cast(scene.prims, o, d, cam=f, grid=(hs, ws, supersample))
  img = shade(scene, o, d, hits, texture).reshape(hs, ws, 3)
  s = supersample
  img = img.reshape(view.image_h, s, view.image_w, s, 3).mean((1, 3))
  dc, uvc = pixel_rays(view, 1)
  if s % 2 == 1:   # the middle sub-sample is the pixel centre
    t = hits.t.reshape(hs, ws)[s // 2::s, s // 2::s]
    prim = hits.prim.reshape(hs, ws)[s // 2::s, s // 2::s]
  else:
    centre = rc.cast(scene.prims, o, dc.reshape(-1, 3), cam=f,
                     grid=(view.image_h, view.image_w, 1), detail=False)
    t = centre.t.reshape(view.image_h, view.image_w)
    prim = centre.prim.reshape(view.image_h, view.image_w)
  return (img, t, prim) if with_prim else (img, t)


def semantic_image(scene: sc.Scene, view: View, t: np.ndarray, prim: np.ndarray) -> np.ndarray:
  """Per-pixel label ids of the left image (uint8 [H, W], the BEV label ids).

  A pixel-centre ray that hits an object takes the object's label (a tree's trunk and crown:
  vegetation; a car's body and cabin: car; ...), one that hits the ground takes the ground's
  class at the hit point (road / sidewalk / other, as the BEV labels), the sky is 0.
  """
  out = np.zeros(prim.shape, np.uint8)
  obj_label = np.array([scene.objects[p.obj].label for p in scene.prims] + [0], np.uint8)
  hit_obj = prim >= 0
  out[hit_obj] = obj_label[prim[hit_obj]]
  ground = prim == rc.GROUND
  if ground.any():
    d, _ = pixel_rays(view, 1)
    o = view.origin(False)
    pts = o[None, :2] + d[ground][:, :2] * t[ground][:, None]
    out[ground], _ = sc.ground_class(scene.roads, pts[:, 0], pts[:, 1])
  return out


def disparity_from_depth(t: np.ndarray, view: View) -> np.ndarray:
  """Exact disparity f tx / depth at pixel centres, 0 where the ray sees the sky."""
  with np.errstate(divide="ignore"):
    return np.where(np.isfinite(t), geometry.depth_to_disparity(t, view.cam.f, view.cam.tx), 0.0)


def bev_labels(scene: sc.Scene, grid: geometry.BEVGrid):
  """Label [n, n] (network order [Y, X]) of each cell's lower-edge point, and its occupant.

  The label is that of the tallest object whose footprint holds the point (a tree counts by
  its crown), else the ground's (road / sidewalk / other). Returns (label int32, owner int32:
  object index or -1 for ground).
  """
  x, y = geometry.bev_cell_points(grid)
  label, _ = sc.ground_class(scene.roads, x, y)
  owner = np.full(x.shape, -1, np.int32)
  top = np.zeros(x.shape)
  for oi, ob in enumerate(scene.objects):
    inside = sc.footprint_contains(ob.footprint, x, y) & (ob.top > top)
    label[inside] = ob.label
    owner[inside] = oi
    top[inside] = ob.top
  return label.astype(np.int32), owner


def _column_heights(scene: sc.Scene, oi: int, x, y):
  """(bottom, top) heights of object `oi`'s surfaces above points (x, y) inside its footprint."""
  bottom = np.zeros_like(x)
  top = np.zeros_like(x)
  for prim in scene.prims:
    if prim.obj != oi:
      continue
    if prim.kind == sc.BOX:
      cx, cy, yaw, hx, hy, z0, z1 = prim.p
      inside = sc.footprint_contains(("box", cx, cy, yaw, hx, hy), x, y)
      top = np.where(inside, np.maximum(top, z1), top)
    elif prim.kind == sc.ELL:
      cx, cy, cz, rx, ry, rz = prim.p
      q = 1 - ((x - cx) / rx) ** 2 - ((y - cy) / ry) ** 2
      h = rz * np.sqrt(np.clip(q, 0, 1))
      top = np.maximum(top, np.where(q > 0, cz + h, 0))
      bottom = np.where(q > 0, cz - h, bottom)
  return bottom, top


def visibility_mask(scene: sc.Scene, view: View, grid: geometry.BEVGrid, owner: np.ndarray,
                    object_depth_m: float = 5.0, fractions=(0.1, 0.5, 0.9, 0.995)) -> np.ndarray:
  """Which BEV cells the left camera sees (bool [n, n], network order).

  A ground cell is visible when the ray from the left camera to its ground point reaches it
  unobstructed and the point lies inside the image. A cell under an object is visible when a
  ray toward some point of the object's column above the cell (at `fractions` of its height)
  lies inside the image and first hits that same object within `object_depth_m` metres
  (horizontally) of the cell, i.e. the camera sees the object's top or its side facing the
  camera standing there. Cells behind a building, a car or a hedge are therefore masked out,
  and so is the far part of a building's footprint.
  """
  x, y = geometry.bev_cell_points(grid)
  o = view.origin(False)
  c = view.cam
  xs, ys, zs, cell, want = [], [], [], [], []
  flat = np.arange(x.size)
  g = owner.reshape(-1) < 0
  xs.append(x.reshape(-1)[g]); ys.append(y.reshape(-1)[g]); zs.append(np.zeros(g.sum()))
  cell.append(flat[g]); want.append(np.full(g.sum(), -1))
  for oi in np.unique(owner[owner >= 0]):
    m = (owner == oi).reshape(-1)
    px, py = x.reshape(-1)[m], y.reshape(-1)[m]
    bottom, top = _column_heights(scene, int(oi), px, py)
    for fr in fractions:
      xs.append(px); ys.append(py); zs.append(bottom + (top - bottom) * fr)
      cell.append(flat[m]); want.append(np.full(m.sum(), oi))
  px, py, pz = np.concatenate(xs), np.concatenate(ys), np.concatenate(zs)
  cell, want = np.concatenate(cell), np.concatenate(want)
  depth = px - o[0]
  ok = depth > 1e-6
  depth = np.where(ok, depth, 1.0)
  u = c.cx + c.f * (py - o[1]) / depth
  v = c.cy + c.f * (o[2] - pz) / depth
  ok &= (u >= 0) & (u < view.image_w) & (v >= 0) & (v < view.image_h)
  d = np.stack([px - o[0], py - o[1], pz - o[2]], -1)[ok]      # target at t = 1
  hits = rc.cast(scene.prims, o, d, image_uv=np.stack([u, v], -1)[ok], cam=(c.f, c.cx, c.cy),
                 detail=False)
  w, cl, tp = want[ok], cell[ok], (px[ok], py[ok])
  prim_obj = np.array([p.obj for p in scene.prims] + [-1], np.int32)
  hit_obj = np.where(hits.prim >= 0, prim_obj[np.maximum(hits.prim, 0)], -1)
  seen_ground = (w < 0) & ~((hits.prim >= 0) & (hits.t < 1 - 1e-6))
  hx = o[0] + d[:, 0] * hits.t
  hy = o[1] + d[:, 1] * hits.t
  near = np.hypot(hx - tp[0], hy - tp[1]) <= object_depth_m
  seen_obj = (w >= 0) & (hits.prim >= 0) & (hit_obj == w) & near
  vis = np.zeros(x.size, bool)
  vis[cl[seen_ground | seen_obj]] = True
  return vis.reshape(x.shape)


def ipm_picture(left_u8: np.ndarray, m: np.ndarray, n: int) -> np.ndarray:
  """The n x n IPM picture in the authors' file layout (rows = depth X, columns = lateral Y).

  Warp pixel (q, r) = (n-1-Y, X) shows the left image at the continuous point
  M^-1 (q, r, 1), read bilinearly at index position (u - 0.5, v - 0.5) with black outside:
  what `cv2.warpPerspective(left, M @ S, (n, n))` computes with S = translate(0.5, 0.5).
  The file row is r (depth X) and the file column is Y = n-1-q.
  Returns uint8 [n (X), n (Y), 3].
  """
  h, w = left_u8.shape[:2]
  yy, xx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")    # [Y, X]
  pts = np.stack([n - 1 - yy, xx, np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float64)
  p = pts @ np.linalg.inv(m).T
  u, v = p[:, 0] / p[:, 2] - 0.5, p[:, 1] / p[:, 2] - 0.5
  u0, v0 = np.floor(u), np.floor(v)
  fu, fv = u - u0, v - v0
  src = left_u8.astype(np.float64)
  out = np.zeros((len(u), 3))
  for dv, wv in ((0, 1 - fv), (1, fv)):
    for du, wu in ((0, 1 - fu), (1, fu)):
      r, c_ = v0 + dv, u0 + du
      inside = (r >= 0) & (r < h) & (c_ >= 0) & (c_ < w)
      ri, ci = np.where(inside, r, 0).astype(np.int64), np.where(inside, c_, 0).astype(np.int64)
      out += np.where(inside, wv * wu, 0)[:, None] * src[ri, ci]
  ipm_yx = np.clip(np.rint(out), 0, 255).astype(np.uint8).reshape(n, n, 3)
  return np.ascontiguousarray(ipm_yx.transpose(1, 0, 2))
