"""Procedural street scenes: town styles, road layouts, object placement.

A scene is sampled around the ego vehicle, in the vehicle frame (x forward, y right, z up,
ground z = 0): roads (straight, curved, crossings and T-junctions) with sidewalks, buildings
behind the sidewalks, trees and hedges, and cars in the lanes or parked at the kerb. Every
object is a list of primitives the ray caster understands (oriented boxes, vertical
cylinders, ellipsoids) and carries its BEV label id.

Train and test come from different towns: each `TownStyle` has its own layout and style
parameter ranges, and the test town's ranges are disjoint from the train towns'.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

# The authors' CARLA label ids.
ROAD, SIDEWALK, VEGETATION, CAR, BUILDING, OTHER = 7, 8, 9, 10, 1, 0

# Primitive kinds.
BOX, CYL, ELL = 0, 1, 2
# Materials (shading).
M_BUILDING, M_CAR_BODY, M_CAR_CABIN, M_HEDGE, M_TRUNK, M_CROWN = range(6)


@dataclasses.dataclass(frozen=True)
class TownStyle:
  """Parameter ranges (lo, hi) of one town; a sample draws uniformly inside them."""
  name: str
  lane_w: tuple = (3.0, 3.5)
  two_lane_prob: float = 0.3            # 2 lanes per direction
  sidewalk_w: tuple = (1.6, 2.6)
  layout_probs: tuple = (0.35, 0.25, 0.25, 0.15)   # straight, curve, crossing, T-junction
  curve_radius: tuple = (30.0, 80.0)
  cross_x: tuple = (10.0, 30.0)
  building_h: tuple = (5.0, 14.0)
  building_len: tuple = (8.0, 18.0)
  building_depth: tuple = (8.0, 14.0)
  setback: tuple = (0.0, 3.0)
  building_gap_prob: float = 0.2
  car_gap: tuple = (4.0, 22.0)
  parked_prob: float = 0.3
  tree_spacing: tuple = (7.0, 14.0)
  tree_prob: float = 0.6
  hedge_prob: float = 0.5
  crown_r: tuple = (1.3, 2.3)
  # colours (RGB in [0, 1]) the town picks from
  facade_colors: tuple = ((0.62, 0.45, 0.36), (0.78, 0.72, 0.60), (0.55, 0.52, 0.50))
  car_colors: tuple = ((0.7, 0.1, 0.1), (0.1, 0.2, 0.6), (0.85, 0.85, 0.85), (0.1, 0.1, 0.1))
  asphalt: tuple = (0.30, 0.30, 0.32)
  sidewalk_color: tuple = (0.62, 0.60, 0.57)
  offroad_color: tuple = (0.30, 0.42, 0.18)     # grass
  leaf_color: tuple = (0.20, 0.38, 0.12)


# Four train towns (splitting the train ranges) and one test town with disjoint ranges.
TRAIN_TOWNS = (
    TownStyle("town01", lane_w=(3.0, 3.25), building_h=(5.0, 9.0), layout_probs=(0.5, 0.2, 0.2, 0.1)),
    TownStyle("town02", lane_w=(3.25, 3.5), building_h=(7.0, 12.0), sidewalk_w=(1.6, 2.1),
              facade_colors=((0.70, 0.66, 0.58), (0.50, 0.36, 0.30), (0.60, 0.62, 0.64)),
              offroad_color=(0.36, 0.33, 0.26), layout_probs=(0.3, 0.2, 0.3, 0.2)),
    TownStyle("town03", lane_w=(3.0, 3.5), building_h=(9.0, 14.0), sidewalk_w=(2.1, 2.6),
              curve_radius=(30.0, 55.0), layout_probs=(0.2, 0.5, 0.2, 0.1),
              car_colors=((0.9, 0.9, 0.9), (0.2, 0.4, 0.2), (0.5, 0.5, 0.55), (0.6, 0.4, 0.1))),
    TownStyle("town04", lane_w=(3.1, 3.4), building_h=(5.0, 14.0), two_lane_prob=0.5,
              facade_colors=((0.80, 0.76, 0.70), (0.45, 0.40, 0.38), (0.66, 0.52, 0.40)),
              asphalt=(0.26, 0.26, 0.27), layout_probs=(0.3, 0.2, 0.2, 0.3)),
)
TEST_TOWN = TownStyle(
    "town05", lane_w=(3.5, 3.8), sidewalk_w=(2.6, 3.2), curve_radius=(80.0, 120.0),
    cross_x=(12.0, 28.0), building_h=(14.0, 20.0), building_len=(18.0, 26.0),
    building_depth=(14.0, 18.0), setback=(3.0, 4.5), layout_probs=(0.3, 0.25, 0.3, 0.15),
    facade_colors=((0.58, 0.60, 0.70), (0.72, 0.60, 0.48), (0.40, 0.44, 0.42)),
    car_colors=((0.8, 0.6, 0.0), (0.3, 0.1, 0.4), (0.2, 0.5, 0.6), (0.75, 0.75, 0.7)),
    asphalt=(0.34, 0.33, 0.33), sidewalk_color=(0.55, 0.50, 0.48), offroad_color=(0.40, 0.45, 0.22),
    leaf_color=(0.25, 0.33, 0.10), crown_r=(2.3, 2.8))


# --------------------------------------------------------------------------- roads


@dataclasses.dataclass(frozen=True)
class Road:
  """A road centreline: a line (p0, angle) or a circular arc; s = arc length, sd = signed
  offset, positive to the right of the travel direction."""
  kind: str                 # "line" | "arc"
  a: float                  # line: p0 x;  arc: centre x
  b: float                  # line: p0 y;  arc: centre y
  angle: float              # line: heading (rad); arc: polar angle phi0 of the point s = 0
  radius: float = 0.0       # arc only
  turn: int = 1             # arc only: +1 curves right (+y), -1 left
  s_min: float = -1e9       # line: half-line for a T-junction
  half_w: float = 3.5
  lane_w: float = 3.5
  lanes: int = 1            # per direction
  sidewalk_w: float = 2.0

  def coords(self, x, y):
    """(s, sd, valid) of points (x, y)."""
    if self.kind == "line":
      c, s_ = math.cos(self.angle), math.sin(self.angle)
      rx, ry = x - self.a, y - self.b
      s = rx * c + ry * s_
      sd = -rx * s_ + ry * c
      return s, sd, s >= self.s_min
    rx, ry = x - self.a, y - self.b
    r = np.hypot(rx, ry)
    dphi = np.angle(np.exp(1j * (np.arctan2(ry, rx) - self.angle)))
    return self.turn * dphi * self.radius, self.turn * (self.radius - r), np.abs(dphi) < 0.6 * np.pi

  def point(self, s):
    """Centreline point(s) and heading(s) at arc length s."""
    s = np.asarray(s, np.float64)
    if self.kind == "line":
      c, s_ = math.cos(self.angle), math.sin(self.angle)
      return self.a + s * c, self.b + s * s_, np.full_like(s, self.angle)
    phi = self.angle + self.turn * s / self.radius
    return (self.a + self.radius * np.cos(phi), self.b + self.radius * np.sin(phi),
            phi + self.turn * np.pi / 2)

  def offset_point(self, s, sd):
    x, y, h = self.point(s)
    return x - np.sin(h) * sd, y + np.cos(h) * sd, h


def ground_class(roads, x, y):
  """Ground label (ROAD / SIDEWALK / OTHER) and the index of the nearest road, for points."""
  cls = np.full(np.shape(x), OTHER, np.int32)
  near = np.zeros(np.shape(x), np.int32)
  best = np.full(np.shape(x), np.inf)
  on_road = np.zeros(np.shape(x), bool)
  on_walk = np.zeros(np.shape(x), bool)
  for i, r in enumerate(roads):
    _, sd, valid = r.coords(x, y)
    d = np.where(valid, np.abs(sd), np.inf)
    on_road |= d < r.half_w
    on_walk |= d < r.half_w + r.sidewalk_w
    closer = d < best
    best = np.where(closer, d, best)
    near = np.where(closer, i, near)
  cls[on_walk] = SIDEWALK
  cls[on_road] = ROAD
  return cls, near


# --------------------------------------------------------------------------- objects


@dataclasses.dataclass
class Prim:
  kind: int
  obj: int                  # index of the owning object
  material: int
  color: tuple
  # box: cx, cy, yaw, hx, hy, z0, z1 ; cyl: cx, cy, r, z0, z1 ; ell: cx, cy, cz, rx, ry, rz
  p: tuple
  extra: tuple = ()         # material parameters (window spacing, ...)


@dataclasses.dataclass
class SceneObject:
  label: int
  top: float                # highest point (m), for the BEV label's "topmost wins"
  footprint: tuple          # ("box", cx, cy, yaw, hx, hy) | ("ell", cx, cy, rx, ry)
  name: str = ""


@dataclasses.dataclass
class Scene:
  roads: list
  objects: list
  prims: list
  style: TownStyle
  light: dict
  tex_seed: int


class _Occupancy:
  """A 0.25 m raster of the ground class and of placed footprints, for rejection sampling."""
  RES, X0, X1, Y0, Y1 = 0.25, -6.0, 72.0, -48.0, 48.0

  def __init__(self, roads):
    xs = np.arange(self.X0, self.X1, self.RES) + self.RES / 2
    ys = np.arange(self.Y0, self.Y1, self.RES) + self.RES / 2
    self.gx, self.gy = np.meshgrid(xs, ys, indexing="ij")
    self.cls, _ = ground_class(roads, self.gx, self.gy)
    self.occ = np.zeros(self.gx.shape, bool)

  def _cells(self, fp, margin=0.0):
    kind, cx, cy = fp[0], fp[1], fp[2]
    ext = (max(fp[4], fp[5]) * 1.5 if kind == "box" else max(fp[3], fp[4])) + margin
    i0, i1 = [int(np.clip((v - self.X0) / self.RES, 0, self.gx.shape[0])) for v in (cx - ext, cx + ext + 1)]
    j0, j1 = [int(np.clip((v - self.Y0) / self.RES, 0, self.gx.shape[1])) for v in (cy - ext, cy + ext + 1)]
    gx, gy = self.gx[i0:i1, j0:j1], self.gy[i0:i1, j0:j1]
    inside = footprint_contains(fp, gx, gy, margin)
    return (slice(i0, i1), slice(j0, j1)), inside

  def free(self, fp, allowed_classes, margin=0.0) -> bool:
    sl, inside = self._cells(fp, margin)
    if not inside.any():
      return False
    ok_cls = np.isin(self.cls[sl][inside], allowed_classes).all()
    return bool(ok_cls and not self.occ[sl][inside].any())

  def mark(self, fp, margin=0.0):
    sl, inside = self._cells(fp, margin)
    self.occ[sl] |= inside


def footprint_contains(fp, x, y, margin=0.0):
  """Boolean: points (x, y) inside a footprint (grown by `margin` metres)."""
  if fp[0] == "box":
    _, cx, cy, yaw, hx, hy = fp
    c, s = math.cos(yaw), math.sin(yaw)
    lx = (x - cx) * c + (y - cy) * s
    ly = -(x - cx) * s + (y - cy) * c
    return (np.abs(lx) <= hx + margin) & (np.abs(ly) <= hy + margin)
  _, cx, cy, rx, ry = fp
  return ((x - cx) / (rx + margin)) ** 2 + ((y - cy) / (ry + margin)) ** 2 <= 1.0


def _u(rng, lohi):
  return float(rng.uniform(lohi[0], lohi[1]))


def _pick(rng, seq):
  return seq[int(rng.integers(len(seq)))]


def _vary(rng, color, amount=0.08):
  return tuple(float(np.clip(c * rng.uniform(1 - amount, 1 + amount), 0, 1)) for c in color)


def sample_roads(rng, style: TownStyle) -> list:
  lanes = 2 if rng.random() < style.two_lane_prob else 1
  lane_w = _u(rng, style.lane_w)
  walk = _u(rng, style.sidewalk_w)
  half = lanes * lane_w
  # the ego drives in a right-hand lane: the centreline is to its left
  lane_k = int(rng.integers(lanes))
  off = (lane_k + 0.5 + rng.uniform(-0.15, 0.15)) * lane_w
  common = dict(half_w=half, lane_w=lane_w, lanes=lanes, sidewalk_w=walk)
  layout = rng.choice(4, p=np.asarray(style.layout_probs) / np.sum(style.layout_probs))
  if layout == 1:   # curve
    turn = 1 if rng.random() < 0.5 else -1
    rad = _u(rng, style.curve_radius)
    roads = [Road("arc", 0.0, -off + turn * rad, -turn * np.pi / 2, radius=rad, turn=turn, **common)]
  else:
    heading = rng.uniform(-0.07, 0.07)
    roads = [Road("line", 0.0, -off, heading, **common)]
  if layout in (2, 3):   # crossing / T-junction with a second road
    xc = _u(rng, style.cross_x)
    ang = np.pi / 2 + rng.uniform(-0.25, 0.25)
    lanes2 = 2 if rng.random() < style.two_lane_prob else 1
    lw2 = _u(rng, style.lane_w)
    common2 = dict(half_w=lanes2 * lw2, lane_w=lw2, lanes=lanes2, sidewalk_w=_u(rng, style.sidewalk_w))
    x0, y0, _ = roads[0].point(xc)
    if layout == 2:
      roads.append(Road("line", float(x0), float(y0), ang, **common2))
    else:   # T: the side road leaves the main road to one side only
      side = 1 if rng.random() < 0.5 else -1
      roads.append(Road("line", float(x0), float(y0), ang if side > 0 else ang + np.pi, s_min=0.0, **common2))
  return roads


def _road_span(road: Road):
  """The arc-length range of a road worth populating."""
  if road.kind == "arc":
    return -10.0, min(75.0, 0.55 * np.pi * road.radius)
  if road.s_min > -1e8:
    return 0.0, 50.0
  if abs(math.cos(road.angle)) > 0.7:
    return -10.0, 75.0
  return -50.0, 50.0


def add_building(scene: Scene, x, y, yaw, length, depth, height, color=(0.7, 0.6, 0.5),
                 windows=(3.0, 3.0, 0.5, 0.5)) -> int:
  """Adds a box building centred at (x, y) (footprint length along yaw, depth across)."""
  fp = ("box", float(x), float(y), float(yaw), length / 2, depth / 2)
  oi = len(scene.objects)
  scene.objects.append(SceneObject(BUILDING, float(height), fp, "building"))
  scene.prims.append(Prim(BOX, oi, M_BUILDING, tuple(color),
                          (fp[1], fp[2], fp[3], fp[4], fp[5], 0.0, float(height)), tuple(windows)))
  return oi


def add_car(scene: Scene, x, y, yaw, length=4.4, width=1.8, body_top=1.0, cabin_top=1.45,
            color=(0.7, 0.1, 0.1), cabin_frac=0.55, cabin_shift=0.0) -> int:
  """Adds a car (body box + cabin box) centred at (x, y), heading yaw; footprint = body."""
  fp = ("box", float(x), float(y), float(yaw), length / 2, width / 2)
  oi = len(scene.objects)
  scene.objects.append(SceneObject(CAR, float(cabin_top), fp, "car"))
  scene.prims.append(Prim(BOX, oi, M_CAR_BODY, tuple(color),
                          (fp[1], fp[2], fp[3], fp[4], fp[5], 0.12, float(body_top))))
  ccx, ccy = x + math.cos(yaw) * cabin_shift, y + math.sin(yaw) * cabin_shift
  scene.prims.append(Prim(BOX, oi, M_CAR_CABIN, tuple(color),
                          (float(ccx), float(ccy), fp[3], length * cabin_frac / 2, fp[5] * 0.9,
                           float(body_top), float(cabin_top))))
  return oi


def _add_building(scene, occ, rng, road, s, side, length):
  st = scene.style
  depth = _u(rng, st.building_depth)
  h = _u(rng, st.building_h)
  off = road.half_w + road.sidewalk_w + _u(rng, st.setback) + depth / 2
  cx, cy, hd = road.offset_point(s + length / 2, side * off)
  fp = ("box", float(cx), float(cy), float(hd), length / 2, depth / 2)
  if not occ.free(fp, [OTHER], margin=0.3):
    return False
  occ.mark(fp, margin=0.3)
  win = (rng.uniform(2.5, 4.0), rng.uniform(2.8, 3.4), rng.uniform(0.35, 0.6), rng.uniform(0.4, 0.6))
  add_building(scene, cx, cy, hd, length, depth, h, _vary(rng, _pick(rng, st.facade_colors)), win)
  return True


def _add_car(scene, occ, rng, road, s, sd, heading_flip, allowed):
  length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 2.0)
  cx, cy, hd = road.offset_point(s, sd)
  hd = float(hd + (np.pi if heading_flip else 0.0))
  fp = ("box", float(cx), float(cy), hd, length / 2, width / 2)
  if not occ.free(fp, allowed, margin=0.4):
    return False
  occ.mark(fp, margin=0.4)
  body_top = rng.uniform(0.95, 1.1)
  add_car(scene, cx, cy, hd, length, width, body_top, body_top + rng.uniform(0.4, 0.55),
          _vary(rng, _pick(rng, scene.style.car_colors), 0.15), rng.uniform(0.45, 0.6),
          rng.uniform(-0.1, 0.05) * length)
  return True


def empty_scene(roads, style: TownStyle | None = None, light: dict | None = None,
                tex_seed: int = 0) -> Scene:
  """A scene with the given roads and no objects (add them with add_car / add_building)."""
  return Scene(list(roads), [], [], style or TRAIN_TOWNS[0],
               light or sample_light(np.random.default_rng(0)), tex_seed)


def _add_tree(scene, occ, rng, x, y):
  st = scene.style
  rx = _u(rng, st.crown_r)
  trunk_h = rng.uniform(2.0, 3.2)
  rz = rx * rng.uniform(1.0, 1.4)
  fp_trunk = ("ell", float(x), float(y), 0.6, 0.6)
  fp = ("ell", float(x), float(y), rx, rx)
  if not occ.free(fp_trunk, [OTHER, SIDEWALK], margin=0.2) or not occ.free(fp, [OTHER, SIDEWALK, ROAD]):
    return False
  occ.mark(fp, margin=0.0)
  oi = len(scene.objects)
  cz = trunk_h + rz * 0.8
  scene.objects.append(SceneObject(VEGETATION, cz + rz, fp, "tree"))
  r_trunk = rng.uniform(0.15, 0.3)
  scene.prims.append(Prim(CYL, oi, M_TRUNK, (0.35, 0.25, 0.16), (float(x), float(y), r_trunk, 0.0, cz)))
  scene.prims.append(Prim(ELL, oi, M_CROWN, _vary(rng, st.leaf_color, 0.2),
                          (float(x), float(y), cz, rx, rx, rz)))
  return True


def _add_hedge(scene, occ, rng, road, s, side, length):
  width, h = rng.uniform(0.6, 1.2), rng.uniform(0.7, 1.6)
  off = road.half_w + road.sidewalk_w + 0.15 + width / 2
  cx, cy, hd = road.offset_point(s + length / 2, side * off)
  fp = ("box", float(cx), float(cy), float(hd), length / 2, width / 2)
  if not occ.free(fp, [OTHER], margin=0.1):
    return False
  occ.mark(fp, margin=0.1)
  oi = len(scene.objects)
  scene.objects.append(SceneObject(VEGETATION, h, fp, "hedge"))
  scene.prims.append(Prim(BOX, oi, M_HEDGE, _vary(rng, scene.style.leaf_color, 0.2),
                          (fp[1], fp[2], fp[3], fp[4], fp[5], 0.0, h)))
  return True


def sample_light(rng) -> dict:
  elev = rng.uniform(np.radians(25), np.radians(65))
  azim = rng.uniform(-np.pi, np.pi)
  sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
  return dict(sun=sun, sun_gain=rng.uniform(0.55, 0.8), ambient=rng.uniform(0.35, 0.5),
              exposure=rng.uniform(0.85, 1.15), tint=tuple(rng.uniform(0.95, 1.05, 3)),
              sky_top=(0.25 + rng.uniform(-0.05, 0.05), 0.45, 0.80), haze=(0.75, 0.80, 0.85))


def sample_scene(rng: np.random.Generator, style: TownStyle) -> Scene:
  """A random street scene around the ego vehicle (at the origin, heading +x)."""
  roads = sample_roads(rng, style)
  scene = Scene(roads, [], [], style, sample_light(rng), int(rng.integers(2**31)))
  occ = _Occupancy(roads)
  occ.mark(("box", 0.5, 0.0, 0.0, 3.0, 1.2))   # the ego vehicle's own place
  for road in roads:
    s0, s1 = _road_span(road)
    # cars in the lanes (both directions) and parked at the kerb
    for k in range(road.lanes):
      for direction in (1, -1):
        s = s0 + rng.uniform(0, 8)
        while s < s1:
          _add_car(scene, occ, rng, road, s, direction * (k + 0.5) * road.lane_w, direction < 0, [ROAD])
          s += rng.uniform(*style.car_gap)
    for side in (1, -1):
      if rng.random() < style.parked_prob:
        s = s0 + rng.uniform(0, 10)
        while s < s1:
          _add_car(scene, occ, rng, road, s, side * (road.half_w - 1.1), False, [ROAD])
          s += rng.uniform(5.5, 14.0)
    # buildings along both sides, hedges in some gaps
    for side in (1, -1):
      s = s0 + rng.uniform(-5, 5)
      while s < s1:
        length = _u(rng, style.building_len)
        if rng.random() < style.building_gap_prob or not _add_building(scene, occ, rng, road, s, side, length):
          if rng.random() < style.hedge_prob:
            _add_hedge(scene, occ, rng, road, s + 0.5, side, length - 1.0)
        s += length + rng.uniform(0.5, 4.0)
    # trees along the outer edge of the sidewalks
    for side in (1, -1):
      if rng.random() > style.tree_prob:
        continue
      s = s0 + rng.uniform(0, 6)
      while s < s1:
        x, y, _ = road.offset_point(s, side * (road.half_w + road.sidewalk_w - 0.5))
        _add_tree(scene, occ, rng, x, y)
        s += _u(rng, style.tree_spacing)
  # a few trees in open ground
  for _ in range(int(rng.integers(0, 12))):
    _add_tree(scene, occ, rng, rng.uniform(3, 60), rng.uniform(-35, 35))
  return scene
