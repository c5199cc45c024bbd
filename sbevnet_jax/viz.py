"""Pictures of BEV layouts: a fixed palette, top-view colourising, legends and panels.

Orientation. Network BEV arrays are [Y, X] (rows lateral, row 0 = ymin = far left; columns
depth, column 0 = xmin = nearest; see `geometry.py`). Every picture made here is a *top view*:
far at the top, left on the left, i.e. network cell (Y, X) lands at picture row n-1-X, picture
column Y (`top_view`). The authors' stored PNGs are the plain transpose, file[X, Y]
(`to_authors_png`).

Palette. `PALETTE` is uint8 [256, 3], indexed by raw label id, laid out for the CARLA ids that
the CARLA and synthetic configs use (`CARLA_CLASS_IDS`, as `configs/common.py` CARLA_CLASSES):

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

from typing import Mapping, Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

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


# The CARLA ids (same as configs/common.py CARLA_CLASSES; the library does not import configs/).
CARLA_CLASS_IDS = {"road": 7, "sidewalk": 8, "car": 10, "building": 1, "vegetation": 9}
PALETTE = palette_for(CARLA_CLASS_IDS)


def top_view(bev: np.ndarray) -> np.ndarray:
  """Network-order BEV array [Y, X, ...] -> top-view picture array [n-1-X, Y, ...]."""
  bev = np.asarray(bev)
  if bev.ndim < 2:
    raise ValueError(f"top_view: expected a BEV array [Y, X, ...], got shape {bev.shape}")
  return np.swapaxes(bev, 0, 1)[::-1]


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
  out[mask & (label != pred)] = (220, 30, 30)
  return top_view(out)


def _font(size: int):
  try:
    return ImageFont.load_default(size=size)
  except TypeError:                                     # Pillow < 10.1
    return ImageFont.load_default()


def legend(class_ids: Mapping[str, int], palette: np.ndarray | None = None, *,
           height: int | None = None, swatch: int = 14) -> np.ndarray:
  """RGB uint8 picture listing each class name (name -> id) with its swatch, one per row."""
  pal = PALETTE if palette is None else np.asarray(palette, np.uint8)
  entries = [("unlabelled", 0)] + sorted(class_ids.items(), key=lambda kv: kv[1])
  row_h = swatch + 6
  h = max(height or 0, row_h * len(entries) + 6)
  img = Image.new("RGB", (150, h), (255, 255, 255))
  draw, font = ImageDraw.Draw(img), _font(swatch - 2)
  for i, (name, cid) in enumerate(entries):
    y = 4 + i * row_h
    draw.rectangle([4, y, 4 + swatch, y + swatch], fill=tuple(int(v) for v in pal[int(cid)]),
                   outline=(0, 0, 0))
    draw.text((10 + swatch, y), f"{name} ({cid})", fill=(0, 0, 0), font=font)
  return np.asarray(img)


def titled(picture: np.ndarray, title: str, height: int) -> np.ndarray:
  """Resizes (nearest) a picture to `height` rows and puts a title strip above it."""
  img = Image.fromarray(np.asarray(picture, np.uint8))
  w = max(1, round(img.width * height / img.height))
  img = img.resize((w, height), Image.NEAREST)
  out = Image.new("RGB", (w, height + 18), (255, 255, 255))
  out.paste(img, (0, 18))
  ImageDraw.Draw(out).text((2, 2), title, fill=(0, 0, 0), font=_font(12))
  return np.asarray(out)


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


def panel(left: np.ndarray, ipm_rgb: np.ndarray | None, label: np.ndarray, pred: np.ndarray,
          mask: np.ndarray, class_ids: Mapping[str, int], palette: np.ndarray | None = None, *,
          height: int = 192, title: str = "") -> np.ndarray:
  """One sample side by side: left image, IPM image, ground truth, prediction, errors, legend.

  Args:
    left: float32 [H, W, 3] ImageNet-normalised left image.
    ipm_rgb: float32 [N, N, 3] ImageNet-normalised IPM image in network order, or None.
    label, pred: int [N, N] ids in network order [Y, X]; mask: bool [N, N] visibility.
    class_ids: name -> id for the legend.
  Returns: RGB uint8 picture; the BEV pictures are top views, ground truth shown only inside
    the mask (outside it is dimmed).
  """
  mask = np.asarray(mask, bool)
  gt = colorize(label, palette)
  gt = np.where(top_view(mask)[..., None], gt, (gt * 0.25).astype(np.uint8))
  parts = [titled(denormalize(left), title or "left image", height)]
  if ipm_rgb is not None:
    parts.append(titled(top_view(denormalize(ipm_rgb)), "IPM image", height))
  parts += [titled(gt, "ground truth (mask)", height),
            titled(colorize(pred, palette), "prediction", height),
            titled(error_map(label, pred, mask), "errors in mask", height),
            legend(class_ids, palette, height=height + 18)]
  return hstack(parts)


def save_png(path, picture: np.ndarray) -> None:
  """Writes a uint8 picture ([H, W] grey/ids or [H, W, 3] RGB) as PNG."""
  Image.fromarray(np.asarray(picture, np.uint8)).save(str(path))


def plot_distance_curves(curves: Mapping[str, Mapping], path, *, title: str = "") -> None:
  """Writes a PNG: mIoU over cells within d (left) and beyond d (right), one line per model.

  Args:
    curves: model name -> `eval_lib.distance_curves(...)` output ({'d', 'within', 'beyond'}).
  """
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt

  fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
  for ax, side, label in ((axes[0], "within", "cells at most d from the camera"),
                          (axes[1], "beyond", "cells more than d from the camera")):
    for name, c in curves.items():
      y = [np.nan if v is None else 100 * v for v in c[side]["miou"]]
      ax.plot(c["d"], y, marker="o", lw=2.5 if name == "ensemble" else 1.2,
              ls="-" if name == "ensemble" else "--", label=name)
    ax.set_xlabel("d (m)")
    ax.set_title(label)
    ax.grid(alpha=0.3)
  axes[0].set_ylabel("mIoU (%)")
  axes[1].legend(fontsize=8)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(str(path), dpi=100)
  plt.close(fig)
