"""Every picture the project draws: one palette, one top view, legends, BEV pictures, panels.

Evaluation panels (`panel`: eval_runs, training's logged images), prediction pictures
(`predict_panel`, `layout_with_legend`, the ids PNG `save_label_png`: predict.py), the dataset
check's panels (`data/check.py`) and the distance curves are drawn here, from the same pieces:
`colorize` and `top_view` for the orientation, `PALETTE` / `palette_for` for the colours,
`bev_picture` for the metre scale and the ego vehicle, `dim_outside` for the visibility mask
or field of view, `titled` / `titled_row` for the tile titles, `legend` for the class names
(every id that appears, named or not) and for the marks a picture draws besides the classes
(`MARK_*`, `mark_outside`: dimmed cells, the BEV grid's border on an image, the grey band, the
ego vehicle, error colours), so that every picture says what it shows.

Orientation. Network BEV arrays are [Y, X] (rows lateral, row 0 = ymin = far left; columns
depth, column 0 = xmin = nearest; see `geometry.py`). Every picture made here is a *top view*:
far at the top, left on the left, i.e. network cell (Y, X) lands at picture row n-1-X, picture
column Y (`top_view`; `from_top_view` undoes it). The authors' stored PNGs are the plain
transpose, file[X, Y] (`to_authors_png`); predict.py's ids PNG is the top view itself, paletted
(`save_label_png`, `read_label_png`).

Palette. `PALETTE` is uint8 [256, 3], indexed by raw label id, laid out for the CARLA ids that
the CARLA and synthetic configs use (`CARLA_CLASS_IDS` = `config_lib.CARLA_CLASSES`):

  id 0  unlabelled   black        (0, 0, 0)
  id 7  road         grey         (128, 128, 128)
  id 8  sidewalk     pink         (232, 35, 200)
  id 10 car          blue         (20, 60, 230)
  id 1  building     brown/orange (190, 110, 40)
  id 9  vegetation   green        (40, 170, 50)

every other id gets a muted colour of its own (`_OTHER_COLOURS`), ids >= 25 a dark grey.
Datasets with other ids (KITTI: road 2, sidewalk 7, vegetation 4, car 5, building 8) get the same
named colours at their own ids from `palette_for(class_ids)`, which every function here accepts
as `palette=`.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from sbevnet_jax import config_lib, geometry

NAMED_COLOURS = {
    "road": (128, 128, 128),
    "sidewalk": (232, 35, 200),
    "car": (20, 60, 230),
    "building": (190, 110, 40),
    "vegetation": (40, 170, 50),
}
UNLABELLED_COLOUR = (0, 0, 0)
# Muted, mutually distinct colours for ids that are not one of the five named classes.
_OTHER_COLOURS = (
    (112, 128, 144), (150, 120, 90), (95, 140, 140), (170, 150, 110), (120, 100, 140),
    (140, 90, 90), (90, 110, 80), (160, 160, 130), (100, 100, 160), (130, 160, 170),
    (170, 120, 150), (110, 150, 110), (80, 80, 110), (150, 140, 170), (120, 80, 60),
    (180, 170, 150), (70, 110, 120), (140, 120, 60), (100, 130, 100), (160, 100, 120),
    (90, 90, 70), (130, 130, 180), (110, 70, 90), (150, 180, 140),
)
N_PALETTE_CLASSES = 25
_FAR_ID_COLOUR = (60, 60, 60)

# ImageNet normalisation of the input images (the data contract).
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def palette_for(class_ids: Mapping[str, int]) -> np.ndarray:
  """Palette uint8 [256, 3] with the named colours at the ids in `class_ids` (name -> id).

  Names outside NAMED_COLOURS keep the muted colour of their id. Raises ValueError on an id
  outside [0, 256).
  """
  pal = np.empty((256, 3), np.uint8)
  pal[:] = _FAR_ID_COLOUR
  pal[0] = UNLABELLED_COLOUR
  for i in range(1, N_PALETTE_CLASSES):
    pal[i] = _OTHER_COLOURS[(i - 1) % len(_OTHER_COLOURS)]
  for name, cid in class_ids.items():
    if not 0 <= int(cid) < 256:
      raise ValueError(f"palette: class {name!r} has id {cid}, outside [0, 256)")
    if name in NAMED_COLOURS:
      pal[int(cid)] = NAMED_COLOURS[name]
  return pal


CARLA_CLASS_IDS = dict(config_lib.CARLA_CLASSES)
PALETTE = palette_for(CARLA_CLASS_IDS)


def top_view(bev: np.ndarray) -> np.ndarray:
  """Network-order BEV array [Y, X, ...] -> top-view picture array [n-1-X, Y, ...]."""
  bev = np.asarray(bev)
  if bev.ndim < 2:
    raise ValueError(f"top_view: expected a BEV array [Y, X, ...], got shape {bev.shape}")
  return np.swapaxes(bev, 0, 1)[::-1]


def from_top_view(picture: np.ndarray) -> np.ndarray:
  """Top-view picture array [n-1-X, Y, ...] -> network-order BEV array [Y, X, ...] (the inverse
  of `top_view`)."""
  picture = np.asarray(picture)
  if picture.ndim < 2:
    raise ValueError(f"from_top_view: expected a picture [rows, cols, ...], got {picture.shape}")
  return np.swapaxes(picture[::-1], 0, 1)


def to_authors_png(label: np.ndarray) -> np.ndarray:
  """Network-order label [Y, X] -> the authors' stored orientation [X, Y] (rows = depth), uint8."""
  label = np.asarray(label)
  if label.ndim != 2:
    raise ValueError(f"to_authors_png: expected a label map [Y, X], got shape {label.shape}")
  if label.size and (label.min() < 0 or label.max() > 255):
    raise ValueError(f"to_authors_png: ids {label.min()}..{label.max()} do not fit in uint8")
  return np.ascontiguousarray(label.T).astype(np.uint8)


def colorize(label: np.ndarray, palette: np.ndarray | None = None) -> np.ndarray:
  """Label map [Y, X] (network order, integer ids) -> top-view RGB uint8 [n, n, 3].

  Picture row n-1-X, column Y shows cell (Y, X): far at the top, left on the left.
  """
  pal = PALETTE if palette is None else np.asarray(palette, np.uint8)
  label = np.asarray(label)
  if label.ndim != 2:
    raise ValueError(f"colorize: expected a label map [Y, X], got shape {label.shape}")
  ids = np.clip(label.astype(np.int64), 0, len(pal) - 1)
  return pal[top_view(ids)]


def denormalize(image: np.ndarray) -> np.ndarray:
  """ImageNet-normalised float image [H, W, 3] -> RGB uint8."""
  x = np.asarray(image, np.float32) * IMAGENET_STD + IMAGENET_MEAN
  return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def error_map(label: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> np.ndarray:
  """Top-view RGB uint8 [n, n, 3]: red = wrong inside the mask, white = right, black = outside."""
  label, pred, mask = np.asarray(label), np.asarray(pred), np.asarray(mask, bool)
  if not label.shape == pred.shape == mask.shape:
    raise ValueError(f"error_map: label {label.shape}, pred {pred.shape} and mask {mask.shape} "
                     "must have one shape [Y, X]")
  out = np.zeros(label.shape + (3,), np.uint8)
  out[mask & (label == pred)] = (255, 255, 255)
  out[mask & (label != pred)] = WRONG_COLOUR
  return top_view(out)


# ----------------------------------------------------------------------------- drawing helpers

TITLE_H = 18                         # title strip above each panel tile, one line (px)
TITLE_LINE_H = 14                    # each further title line (px)
TITLE_FONT = 12
DIM = 0.45                           # brightness of cells outside the mask / field of view
OUTLINE_COLOUR = (255, 220, 0)       # edge of the mask / field of view in BEV pictures
GRID_BORDER_COLOUR = (0, 220, 255)   # the BEV grid's border on the ground, drawn on an image
OUTSIDE_GRID_COLOUR = (205, 205, 205)  # between the camera and the grid's near edge
EGO_COLOUR = (255, 255, 255)
WRONG_COLOUR = (220, 30, 30)         # error maps: wrong inside the mask (right: white)
IPM_TITLE = "IPM (left image projected onto the ground)"

# The marks a legend names besides the classes (`legend(..., marks=...)`): (kind, text, colour)
# with kind "dim" (a cell dimmed outside a region, its edge in OUTLINE_COLOUR), "line" (a line
# of `colour`), "colour" (a cell of `colour`) or "ego" (the ego-vehicle triangle).
MARK_GRID_BORDER = ("line", "left image: the BEV grid's border on the ground", GRID_BORDER_COLOUR)
MARK_NEAR_BAND = ("colour", "nearer than the BEV grid", OUTSIDE_GRID_COLOUR)
MARK_EGO = ("ego", "the camera (ego vehicle)", None)
MARK_WRONG = ("colour", "errors: wrong", WRONG_COLOUR)
MARK_RIGHT = ("colour", "errors: right", (255, 255, 255))


def mark_outside(region: str) -> tuple:
  """The legend mark of the cells dimmed outside `region` ('the field of view', 'the mask')."""
  return ("dim", f"dimmed: outside {region} (its edge in yellow)", None)


def _font(size: int):
  try:
    return ImageFont.load_default(size=size)
  except TypeError:                                     # Pillow < 10.1
    return ImageFont.load_default()


def outline(mask: np.ndarray) -> np.ndarray:
  """bool: the cells of `mask` that touch a cell outside it (4-neighbourhood, border counts)."""
  m = np.pad(np.asarray(mask, bool), 1, constant_values=False)
  inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
  return np.asarray(mask, bool) & ~inner


def _resize_nearest(picture: np.ndarray, h: int, w: int) -> np.ndarray:
  return np.asarray(Image.fromarray(np.asarray(picture, np.uint8)).resize((w, h), Image.NEAREST))


def dim_outside(top: np.ndarray, mask_top: np.ndarray) -> np.ndarray:
  """A top-view picture [h, w, 3] with the pixels outside `mask_top` (bool [h, w], same size)
  dimmed to DIM and the mask's border drawn in OUTLINE_COLOUR (1 px)."""
  mask_top = np.asarray(mask_top, bool)
  out = np.where(mask_top[..., None], top, (top * DIM).astype(np.uint8))
  out[outline(mask_top)] = OUTLINE_COLOUR
  return out


def nice_step(span: float, max_ticks: int) -> float:
  """The smallest of 1, 2, 5 x 10^k metres that puts at most `max_ticks` ticks on `span`."""
  for exp in range(-2, 6):
    for base in (1, 2, 5):
      step = base * 10.0 ** exp
      if span / step <= max_ticks:
        return step
  return 10.0 ** 6


def _ticks(lo: float, hi: float, step: float) -> list[float]:
  first = math.ceil(lo / step - 1e-9) * step
  return [round(first + i * step, 6) for i in range(int((hi - first) / step + 1e-9) + 1)]


def _tick_label(v: float) -> str:
  return f"{v:g}" if abs(v) >= 1e-9 else "0"


def bev_picture(top: np.ndarray, grid: geometry.BEVGrid | None, *, height: int = 192,
                mask: np.ndarray | None = None) -> np.ndarray:
  """A top-view BEV picture at `height` rows, with a metre scale and the ego vehicle.

  Args:
    top: uint8 [n, n, 3] top view (`colorize`, `error_map`, `top_view(...)`: far at the top,
      left on the left).
    grid: the BEV grid the picture covers; None draws the cells alone (no scale, no ego).
    mask: optional bool [n, n] in the network order [Y, X]: cells outside it are dimmed and
      its border outlined (`dim_outside`), as for the visibility mask or the field of view.
  Returns: uint8 [height, w, 3]: the grid (nearest upscaling), depth ticks (m) on the left,
    lateral ticks (m) below, and below the grid's near edge a grey band down to the camera
    with the ego vehicle as a white triangle whose tip is at the camera position
    (camera_ext_x, camera_ext_y), pointing forward. The band is capped at 30% of the grid
    (then the triangle sits at the band's bottom).
  """
  top = np.asarray(top, np.uint8)
  n_rows, n_cols = top.shape[:2]
  if grid is None:
    g = height
    pic = _resize_nearest(top, g, round(g * n_cols / n_rows))
    if mask is not None:
      seen = _resize_nearest(top_view(np.asarray(mask, np.uint8)), *pic.shape[:2]) > 0
      pic = dim_outside(pic, seen)
    return pic
  font = _font(10)
  left_m, right_m, bottom_m = 24, 8, 14
  depth_span = grid.xmax - grid.xmin
  band_m = max(0.0, grid.xmin - grid.ext_x)
  # grid side g, band b: g + b + bottom_m = height, b = g * band_m / span + the marker (so the
  # triangle's tip is at the camera and its body below it), at most 0.3 g
  g = height - bottom_m
  for _ in range(3):
    marker = max(7, g // 18)
    band = int(min(round(g * band_m / depth_span) + marker + 2, 0.3 * g))
    g = max(8, height - bottom_m - band)
  canvas = Image.new("RGB", (left_m + g + right_m, height), (255, 255, 255))
  pic = _resize_nearest(top, g, g)
  if mask is not None:
    pic = dim_outside(pic, _resize_nearest(top_view(np.asarray(mask, np.uint8)), g, g) > 0)
  canvas.paste(Image.fromarray(pic), (left_m, 0))
  draw = ImageDraw.Draw(canvas)
  draw.rectangle([left_m, g, left_m + g - 1, g + band - 1], fill=OUTSIDE_GRID_COLOUR)
  draw.rectangle([left_m - 1, -1, left_m + g, g], outline=(90, 90, 90))
  x_px = lambda y: left_m + g * (y - grid.ymin) / (grid.ymax - grid.ymin)   # lateral -> column
  y_px = lambda x: g * (grid.xmax - x) / depth_span                           # depth -> row
  max_ticks = max(2, g // 26)
  step = nice_step(depth_span, max_ticks)
  lowest = grid.xmax - depth_span * (g + band) / g                            # band's bottom
  for x in _ticks(lowest, grid.xmax, step):
    r = y_px(x)
    draw.line([(left_m - 4, r), (left_m - 1, r)], fill=(0, 0, 0))
    text = _tick_label(x)
    tw = draw.textlength(text, font=font)
    draw.text((left_m - 5 - tw, min(max(0, r - 6), height - bottom_m - 11)), text,
              fill=(0, 0, 0), font=font)
  step = nice_step(grid.ymax - grid.ymin, max_ticks)
  base = g + band
  for y in _ticks(grid.ymin, grid.ymax, step):
    c = x_px(y)
    draw.line([(c, base), (c, base + 3)], fill=(0, 0, 0))
    text = _tick_label(y)
    tw = draw.textlength(text, font=font)
    draw.text((min(max(left_m, c - tw / 2), canvas.width - tw - 1), base + 2), text,
              fill=(0, 0, 0), font=font)
  draw.text((2, height - 12), "m", fill=(0, 0, 0), font=font)
  tip_x, tip_y = x_px(grid.ext_y), min(y_px(grid.ext_x), g + band - marker - 1)
  draw.polygon([(tip_x, tip_y), (tip_x - marker / 2, tip_y + marker),
                (tip_x + marker / 2, tip_y + marker)], fill=EGO_COLOUR, outline=(0, 0, 0))
  return np.asarray(canvas)


def legend_entries(class_ids: Mapping[str, int], ids=()) -> list[tuple[str, int]]:
  """(name, id) rows of a legend: 'unlabelled' (0), every named class (`class_ids`, name ->
  id), and every other id in `ids` (e.g. the ids in the picture) as 'id N'; sorted by id."""
  names = {0: "unlabelled"} | {int(v): str(k) for k, v in class_ids.items()}
  every = set(names) | {int(i) for i in np.unique(np.asarray(ids, np.int64))}
  return [(names.get(i, f"id {i}"), i) for i in sorted(every)]


def _text_width(text: str, font) -> float:
  return ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(text, font=font)


def wrap_text(text: str, width: float, font) -> list[str]:
  """`text` broken at spaces into lines no wider than `width` px (a longer word keeps its own
  line)."""
  lines, cur = [], ""
  for word in text.split():
    cand = f"{cur} {word}".strip()
    if cur and _text_width(cand, font) > width:
      lines.append(cur)
      cur = word
    else:
      cur = cand
  return lines + ([cur] if cur else [])


MARKS_WIDTH = 200                    # px of the marks under a legend's classes


def _mark_swatch(draw, kind: str, colour, x: int, y: int, s: int) -> None:
  box = [x, y, x + s, y + s]
  if kind == "dim":                       # a road cell, bright inside and dimmed outside
    road = NAMED_COLOURS["road"]
    draw.rectangle(box, fill=tuple(int(v * DIM) for v in road))
    draw.rectangle([x, y, x + s // 2, y + s], fill=road)
    draw.line([(x + s // 2, y), (x + s // 2, y + s)], fill=OUTLINE_COLOUR, width=1)
    draw.rectangle(box, outline=(0, 0, 0))
  elif kind == "line":
    draw.line([(x, y + s // 2), (x + s, y + s // 2)], fill=tuple(colour), width=2)
  elif kind == "ego":
    draw.rectangle(box, fill=OUTSIDE_GRID_COLOUR)
    draw.polygon([(x + s / 2, y + 1), (x + 2, y + s - 1), (x + s - 2, y + s - 1)],
                 fill=EGO_COLOUR, outline=(0, 0, 0))
  else:
    draw.rectangle(box, fill=tuple(colour), outline=(0, 0, 0))


def _marks_picture(marks: Sequence[tuple], width: int, swatch: int,
                   separator: bool = True) -> np.ndarray:
  """The rows naming each mark (kind, text, colour), under a line that separates them from the
  classes above (`separator`); texts wrap to `width`."""
  font = _font(swatch - 2)
  line_h = swatch + 1
  rows = [(m, wrap_text(m[1], width - swatch - 14, font)) for m in marks]
  h = 8 + sum(max(swatch, line_h * len(t)) + 6 for _, t in rows)
  img = Image.new("RGB", (width, h), (255, 255, 255))
  draw = ImageDraw.Draw(img)
  if separator:
    draw.line([(4, 3), (width - 4, 3)], fill=(170, 170, 170))
  y = 8
  for (kind, _, colour), text in rows:
    _mark_swatch(draw, kind, colour, 4, y, swatch)
    for i, line in enumerate(text):
      draw.text((10 + swatch, y + i * line_h), line, fill=(0, 0, 0), font=font)
    y += max(swatch, line_h * len(text)) + 6
  return np.asarray(img)


def legend(class_ids: Mapping[str, int], palette: np.ndarray | None = None, *, ids=(),
           height: int | None = None, swatch: int = 14, marks: Sequence[tuple] = ()
           ) -> np.ndarray:
  """RGB uint8 picture listing each class with its swatch (`legend_entries`: the named
  classes and every id of `ids`), one per row (a second column when `height` is too small),
  then every mark of `marks` (`MARK_*`, `mark_outside`: what the picture draws besides the
  classes) with its swatch and text: below the classes, or beside them when `height` leaves
  no room below."""
  pal = PALETTE if palette is None else np.asarray(palette, np.uint8)
  entries = legend_entries(class_ids, ids)
  row_h, col_w = swatch + 6, 132
  key = _marks_picture(marks, MARKS_WIDTH, swatch) if marks else None
  beside = (key is not None and height is not None
            and row_h * len(entries) + 6 + key.shape[0] > height)   # no room below the classes
  room = height if key is None or beside or height is None else height - key.shape[0]
  if beside:
    key = _marks_picture(marks, MARKS_WIDTH, swatch, separator=False)
  per_col = len(entries) if room is None else max(1, (room - 6) // row_h)
  n_cols = -(-len(entries) // per_col)
  h = max(room or 0, row_h * min(per_col, len(entries)) + 6)
  img = Image.new("RGB", (col_w * n_cols, h), (255, 255, 255))
  draw, font = ImageDraw.Draw(img), _font(swatch - 2)
  for i, (name, cid) in enumerate(entries):
    x, y = 4 + col_w * (i // per_col), 4 + (i % per_col) * row_h
    draw.rectangle([x, y, x + swatch, y + swatch],
                   fill=tuple(int(v) for v in pal[min(int(cid), len(pal) - 1)]), outline=(0, 0, 0))
    draw.text((x + 6 + swatch, y), name if name == f"id {cid}" else f"{name} ({cid})",
              fill=(0, 0, 0), font=font)
  out = np.asarray(img)
  if key is None:
    return out
  return hstack([out, key], gap=4) if beside else vstack([out, key], gap=0)


def title_lines(title: str, width: int) -> list[str]:
  """The lines of a tile's title wrapped to the tile's width."""
  return wrap_text(title, width - 4, _font(TITLE_FONT)) or [""]


def _fit_width(picture: np.ndarray, height: int) -> int:
  h, w = np.shape(picture)[:2]
  return max(1, round(w * height / h))


def titled(picture: np.ndarray, title: str, height: int, *, lines: int | None = None
           ) -> np.ndarray:
  """Resizes (nearest) a picture to `height` rows (unless it has them) and puts its title above
  it, wrapped to the picture's width, in a strip of TITLE_H rows for one line and TITLE_LINE_H
  more for each further line (`lines`: at least that many, to match a row of tiles)."""
  img = Image.fromarray(np.asarray(picture, np.uint8))
  w = _fit_width(picture, height)
  if img.size != (w, height):
    img = img.resize((w, height), Image.NEAREST)
  text = title_lines(title, w)
  strip = TITLE_H + (max(len(text), lines or 1) - 1) * TITLE_LINE_H
  out = Image.new("RGB", (w, height + strip), (255, 255, 255))
  out.paste(img, (0, strip))
  draw, font = ImageDraw.Draw(out), _font(TITLE_FONT)
  for i, line in enumerate(text):
    draw.text((2, 2 + i * TITLE_LINE_H), line, fill=(0, 0, 0), font=font)
  return np.asarray(out)


def titled_row(tiles: Sequence[tuple[np.ndarray, str]], height: int) -> list[np.ndarray]:
  """(picture, title) pairs as `titled` tiles of one row: every title strip as high as the one
  with the most lines, so the pictures line up."""
  n = max(len(title_lines(t, _fit_width(p, height))) for p, t in tiles)
  return [titled(p, t, height, lines=n) for p, t in tiles]


def hstack(pictures: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
  """Side-by-side pictures (uint8 RGB), top-aligned on a white background."""
  h = max(p.shape[0] for p in pictures)
  w = sum(p.shape[1] for p in pictures) + gap * (len(pictures) - 1)
  out = np.full((h, w, 3), 255, np.uint8)
  x = 0
  for p in pictures:
    out[:p.shape[0], x:x + p.shape[1]] = p
    x += p.shape[1] + gap
  return out


def vstack(pictures: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
  """Pictures one above the other (uint8 RGB), left-aligned on a white background."""
  return np.swapaxes(hstack([np.swapaxes(p, 0, 1) for p in pictures], gap), 0, 1)


def same_size(pictures: Sequence[np.ndarray]) -> list[np.ndarray]:
  """Pads pictures (white, bottom and right) to the largest height and width."""
  h = max(p.shape[0] for p in pictures)
  w = max(p.shape[1] for p in pictures)
  out = []
  for p in pictures:
    canvas = np.full((h, w, 3), 255, np.uint8)
    canvas[:p.shape[0], :p.shape[1]] = p
    out.append(canvas)
  return out


def image_with_lines(image_u8: np.ndarray, lines, height: int,
                     colour: tuple = GRID_BORDER_COLOUR) -> np.ndarray:
  """An RGB image resized (bilinear) to `height` rows with polylines [[(u, v), ...], ...]
  (pixels of the given image) drawn on it in `colour`."""
  img = Image.fromarray(np.asarray(image_u8, np.uint8))
  s = height / img.height
  img = img.resize((max(1, round(img.width * s)), height), Image.BILINEAR)
  draw = ImageDraw.Draw(img)
  for line in lines:
    draw.line([(u * s, v * s) for u, v in line], fill=tuple(colour), width=2)
  return np.asarray(img)


# ----------------------------------------------------------------------------- the pictures


def _left_title(title: str) -> str:
  return f"left image ({title})" if title else "left image"


def _bev_marks(grid: geometry.BEVGrid | None) -> list[tuple]:
  return [MARK_NEAR_BAND, MARK_EGO] if grid is not None else []


def panel(left: np.ndarray, ipm_rgb: np.ndarray | None, label: np.ndarray, pred: np.ndarray,
          mask: np.ndarray, class_ids: Mapping[str, int], palette: np.ndarray | None = None, *,
          grid: geometry.BEVGrid | None = None, height: int = 192, title: str = "") -> np.ndarray:
  """One evaluated sample side by side: left image, IPM (the left image projected onto the
  ground), ground truth, prediction, errors, legend.

  Args:
    left: float32 [H, W, 3] ImageNet-normalised left image.
    ipm_rgb: float32 [N, N, 3] ImageNet-normalised IPM image in network order, or None.
    label, pred: int [N, N] ids in network order [Y, X]; mask: bool [N, N] visibility.
    class_ids: name -> id for the legend (which also lists every other id of label and pred).
    grid: the BEV grid, for the metre scale and the ego vehicle (`bev_picture`).
    title: named in the left image's title ("left image (TITLE)").
  Returns: RGB uint8 picture; the BEV pictures are top views, ground truth and prediction
    dimmed outside the mask with its edge outlined (as predict.py's layout picture); the legend
    names the classes, the dimmed cells, the error colours and (with `grid`) the grey band
    and the ego vehicle.
  """
  mask = np.asarray(mask, bool)
  tiles = [(denormalize(left), _left_title(title))]
  if ipm_rgb is not None:
    tiles.append((bev_picture(top_view(denormalize(ipm_rgb)), grid, height=height), IPM_TITLE))
  tiles += [(bev_picture(colorize(label, palette), grid, height=height, mask=mask),
             "ground truth"),
            (bev_picture(colorize(pred, palette), grid, height=height, mask=mask), "prediction"),
            (bev_picture(error_map(label, pred, mask), grid, height=height),
             "errors in the mask")]
  parts = titled_row(tiles, height)
  marks = [mark_outside("the mask, not scored"), MARK_WRONG, MARK_RIGHT] + _bev_marks(grid)
  parts.append(legend(class_ids, palette, ids=np.concatenate([np.ravel(label), np.ravel(pred)]),
                      height=parts[0].shape[0], marks=marks))
  return hstack(parts)


def predict_panel(left_u8: np.ndarray, grid_lines, ipm_rgb: np.ndarray | None,
                  label: np.ndarray, fov: np.ndarray, class_ids: Mapping[str, int],
                  palette: np.ndarray | None = None, *, grid: geometry.BEVGrid | None = None,
                  height: int = 192, title: str = "") -> np.ndarray:
  """One predicted frame: the left image with the BEV grid's border on the ground
  (`grid_lines`, in GRID_BORDER_COLOUR), the IPM (the left image projected onto the ground;
  when the variant read one), the prediction (dimmed outside the field of view `fov`, bool
  [N, N] [Y, X], its edge outlined), and a legend naming the classes and every mark. `title`
  is named in the left image's title. uint8 RGB."""
  tiles = [(image_with_lines(left_u8, grid_lines, height), _left_title(title))]
  if ipm_rgb is not None:
    tiles.append((bev_picture(top_view(denormalize(ipm_rgb)), grid, height=height), IPM_TITLE))
  tiles.append((bev_picture(colorize(label, palette), grid, height=height, mask=fov),
                "prediction"))
  parts = titled_row(tiles, height)
  marks = (([MARK_GRID_BORDER] if grid_lines else []) + [mark_outside("the field of view")]
           + _bev_marks(grid))
  parts.append(legend(class_ids, palette, ids=label, height=parts[0].shape[0], marks=marks))
  return hstack(parts)


def layout_with_legend(label: np.ndarray, fov: np.ndarray, class_ids: Mapping[str, int],
                       palette: np.ndarray | None = None, *,
                       grid: geometry.BEVGrid | None = None, height: int = 320) -> np.ndarray:
  """The colourised layout (top view, field of view outlined and dimmed outside, metre scale,
  ego vehicle) next to its legend, which names the dimmed cells ("outside the field of view")
  and, with `grid`, the grey band and the ego vehicle. uint8 RGB."""
  pic = bev_picture(colorize(label, palette), grid, height=height, mask=fov)
  marks = [mark_outside("the field of view")] + _bev_marks(grid)
  return hstack([pic, legend(class_ids, palette, ids=label, height=pic.shape[0], marks=marks)])


def save_png(path, picture: np.ndarray) -> None:
  """Writes a uint8 picture ([H, W] grey/ids or [H, W, 3] RGB) as PNG."""
  Image.fromarray(np.asarray(picture, np.uint8)).save(str(path))


def save_label_png(path, label: np.ndarray, palette: np.ndarray | None = None) -> None:
  """Writes a label map [Y, X] (ids 0..255) as a paletted PNG in the top-view orientation (far at
  the top, left on the left; one pixel per cell, as `colorize`): the pixel values are the class
  ids and the palette is `palette`, so an image viewer shows the coloured layout and
  `read_label_png` (or `np.asarray(PIL.Image.open(path))`, the top view) gives the ids back."""
  label = np.asarray(label)
  if label.ndim != 2:
    raise ValueError(f"save_label_png: expected a label map [Y, X], got shape {label.shape}")
  if label.size and (label.min() < 0 or label.max() > 255):
    raise ValueError(f"save_label_png: ids {label.min()}..{label.max()} do not fit in uint8")
  top = np.ascontiguousarray(top_view(label), np.uint8)
  img = Image.frombytes("P", (top.shape[1], top.shape[0]), top.tobytes())
  pal = PALETTE if palette is None else np.asarray(palette, np.uint8)
  img.putpalette(pal.reshape(-1).tolist())
  img.save(str(path))


def read_label_png(path) -> np.ndarray:
  """The label map [Y, X] (uint8 ids) of a file written by `save_label_png`."""
  with Image.open(str(path)) as img:
    if img.mode != "P":
      raise ValueError(f"{path}: not a paletted label PNG (mode {img.mode})")
    return np.ascontiguousarray(from_top_view(np.asarray(img)))


def save_gif(path: str, pictures: Sequence[np.ndarray], fps: float = 4.0) -> str:
  """Animated GIF of RGB pictures (padded to one size, adaptive palette, looping)."""
  if not pictures:
    raise ValueError("save_gif: no pictures")
  frames = [Image.fromarray(p).quantize(colors=128, method=Image.MEDIANCUT)
            for p in same_size(pictures)]
  frames[0].save(path, save_all=True, append_images=frames[1:], loop=0, optimize=True,
                 duration=max(20, round(1000 / fps)))
  return path
