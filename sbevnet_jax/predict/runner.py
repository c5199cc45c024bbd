"""`predict.py`'s runner: image files and folders in, pictures (and a GIF) out.

`run(checkpoint, pairs, out_dir, ...)` first refuses whatever cannot work, before anything is
restored or compiled (`errors.UserInputError`s naming the culprit): the checkpoint's config
(`validate.check_config`), the camera (`cameras.spec_from_args`: --camera, --calib or the
checkpoint's; its setup for every input size, `predictor.make_setup`), and every image pair
(`check_pairs`: present, decodable, left and right of one size). Then it restores the
checkpoint (its variables must fit the config's model) and predicts every (left, right)
pair with one `predictor.Predictor` (one compiled function for all frames of a camera) and
writes per frame NAME_ids.png (the class ids as a paletted PNG in the top view of the layout,
`viz.save_label_png`), NAME_layout.png (top view, field of view, metre scale, legend),
NAME_panel.png and optionally NAME_probs.npy; for several pairs also sequence.gif.
Files are read here: `load_rgb`, the folders (`pair_folders`) and an
IPM stored next to an image of the authors' layout (`precomputed_ipm`).
"""
from __future__ import annotations

import collections
import os
import time
from collections.abc import Callable, Sequence

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from sbevnet_jax import checkpoints, errors, validate, viz
from sbevnet_jax.data import authors_format
from sbevnet_jax.predict import cameras, predictor

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")
PANEL_HEIGHT = 192                   # rows of each panel tile (px)
LAYOUT_HEIGHT = 320                  # rows of NAME_layout.png


def load_rgb(path: str) -> np.ndarray:
  """An image file as uint8 RGB [H, W, 3] (PIL `.convert('RGB')`, as the dataset reader)."""
  if not os.path.exists(path):
    raise errors.InputFileError(f"{path}: image not found")
  try:
    with Image.open(path) as img:
      return np.asarray(img.convert("RGB"))
  except Exception as e:  # noqa: BLE001  (PIL raises several types for corrupt files)
    raise errors.InputFileError(f"{path}: unreadable image ({type(e).__name__}: {e})") from None


def image_size(path: str) -> tuple[int, int]:
  """(width, height) of an image file after checking that it decodes (PIL's `verify`: the
  header and, for PNG, every chunk's checksum); InputFileError naming the file otherwise."""
  if not os.path.exists(path):
    raise errors.InputFileError(f"{path}: image not found")
  if not os.path.isfile(path):
    raise errors.InputFileError(f"{path}: not a file")
  try:
    with Image.open(path) as img:
      size = img.size
      img.verify()
  except Exception as e:  # noqa: BLE001  (PIL raises several types for corrupt files)
    raise errors.InputFileError(f"{path}: unreadable image ({type(e).__name__}: {e})") from None
  if size[0] < 1 or size[1] < 1:
    raise errors.InputFileError(f"{path}: empty image ({size[0]}x{size[1]})")
  return size


def check_pairs(pairs: Sequence[tuple[str, str]]) -> list[tuple[int, int]]:
  """Every pair's (width, height), after checking both files decode and have one size;
  InputFileError naming the files otherwise. Run before any work starts."""
  sizes = []
  for left, right in pairs:
    ls, rs = image_size(left), image_size(right)
    if ls != rs:
      raise errors.InputFileError(f"{left} is {ls[0]}x{ls[1]} but {right} is {rs[0]}x{rs[1]}: "
                                  "the two images of a stereo pair must have one size")
    sizes.append(ls)
  return sizes


def precomputed_ipm(left_path: str):
  """(ipm_rgb float32 [N, N, 3], ipm_m float32 (11,)) stored next to an image of the authors'
  layout (`<split>/rgb_left/NAME.png` with `<split>/top_ipm/NAME.png` and
  `<split>/top_ipm_m/NAME.npy`), or None."""
  folder, name = os.path.split(os.path.abspath(left_path))
  if os.path.basename(folder) != "rgb_left":
    return None
  root, stem = os.path.dirname(folder), os.path.splitext(name)[0]
  ipm = os.path.join(root, "top_ipm", stem + ".png")
  m = os.path.join(root, "top_ipm_m", stem + ".npy")
  if not (os.path.exists(ipm) and os.path.exists(m)):
    return None
  return authors_format.decode_ipm(ipm), authors_format.decode_ipm_m(m)


def list_images(folder: str) -> list[str]:
  """Image files of a folder, sorted by file name."""
  if not os.path.isdir(folder):
    raise errors.InputFileError(f"{folder}: not a folder")
  return sorted(os.path.join(folder, f) for f in os.listdir(folder)
                if f.lower().endswith(IMAGE_EXTS))


def pair_folders(left_dir: str, right_dir: str) -> list[tuple[str, str]]:
  """(left, right) pairs matched by sorted file name; an error when the counts differ."""
  left, right = list_images(left_dir), list_images(right_dir)
  if not left:
    raise errors.InputFileError(f"--left_dir {left_dir}: no images ({', '.join(IMAGE_EXTS)})")
  if len(left) != len(right):
    raise errors.InputFileError(
        f"--left_dir {left_dir} has {len(left)} images but --right_dir {right_dir} "
                     f"has {len(right)}; pairs are matched by sorted file name")
  return list(zip(left, right))


def frame_outputs(out_dir: str, stem: str) -> dict:
  """The files one frame writes: ids, layout, panel, probs."""
  return {"ids": os.path.join(out_dir, f"{stem}_ids.png"),
          "layout": os.path.join(out_dir, f"{stem}_layout.png"),
          "panel": os.path.join(out_dir, f"{stem}_panel.png"),
          "probs": os.path.join(out_dir, f"{stem}_probs.npy")}


def frame_panel(pred: predictor.Prediction, class_ids, palette, title: str = "") -> np.ndarray:
  """The panel of one prediction (`viz.predict_panel`)."""
  s = pred.setup
  return viz.predict_panel(pred.left_u8, s.grid_outline(), pred.ipm_rgb, pred.label, s.fov,
                           class_ids, palette, grid=s.grid, height=PANEL_HEIGHT, title=title)


def write_frame(pred: predictor.Prediction, out_dir: str, stem: str, class_ids, palette, *,
                save_probs: bool = False) -> tuple[dict, np.ndarray]:
  """Writes one frame's pictures; returns (paths, panel picture)."""
  paths = frame_outputs(out_dir, stem)
  viz.save_label_png(paths["ids"], pred.label, palette)
  viz.save_png(paths["layout"], viz.layout_with_legend(
      pred.label, pred.setup.fov, class_ids, palette, grid=pred.setup.grid, height=LAYOUT_HEIGHT))
  pic = frame_panel(pred, class_ids, palette, title=stem)
  viz.save_png(paths["panel"], pic)
  if save_probs:
    np.save(paths["probs"], pred.probs.astype(np.float16))
  else:
    del paths["probs"]
  return paths, pic


def run(checkpoint: str, pairs: Sequence[tuple[str, str]], out_dir: str, *,
        camera: str | None = None, calib: str | None = None, camera_height: float | None = None,
        pitch_deg: float = 0.0, ipm: str = "auto", resize: str = "crop", step: int | None = None,
        gif: bool | None = None, gif_fps: float = 4.0, save_probs: bool = False,
        progress: bool = True, log: Callable[[str], None] = print) -> dict:
  """`predict.py`: predicts every (left, right) pair with the checkpoint in `checkpoint`.

  resize: 'crop' (centre crop to the network's aspect ratio, then resize) or 'stretch'.
  ipm: 'auto' uses a precomputed IPM stored next to the images (authors' layout, images at the
  network size) and computes it otherwise; 'compute' always computes it from the camera.
  Variants that read no IPM (`stereo`, `cmd`) get none either way.
  gif: write `sequence.gif` of the panels (default: when there are several pairs).
  Returns a report: frames, seconds, frames_per_s (after the first frame, which compiles),
  first_frame_s, outputs (per frame), gif, warnings, ipm (counts of 'precomputed', 'computed',
  'none'), camera.
  """
  if ipm not in ("auto", "compute"):
    raise errors.UserInputError(f"--ipm={ipm!r}: expected 'auto' or 'compute'")
  if resize not in ("crop", "stretch"):
    raise errors.UserInputError(f"--resize={resize!r}: expected 'crop' or 'stretch'")
  if not pairs:
    raise errors.UserInputError("no stereo pair given (--left/--right or --left_dir/--right_dir)")
  # Everything that can be refused is refused here, before the checkpoint is restored.
  config = checkpoints.load_config(checkpoint)
  validate.check_config(config)
  spec = cameras.spec_from_args(config, camera=camera, calib=calib, camera_height=camera_height,
                                pitch_deg=pitch_deg)
  for w, h in sorted(set(check_pairs(pairs))):
    predictor.make_setup(config, spec, w, h, resize)     # CameraError: the camera cannot work
  config, variables = checkpoints.restore_for_inference(checkpoint, step)
  validate.check_variables(config, variables, checkpoint)
  pred_fn = predictor.Predictor(config, variables, resize=resize)
  os.makedirs(out_dir, exist_ok=True)
  seen, warnings, outputs, panels, times = set(), [], [], [], []
  ipm_sources = collections.Counter()
  for left_path, right_path in tqdm(pairs, desc="predict", unit="frame",
                                    disable=not progress or len(pairs) < 2):
    t0 = time.perf_counter()
    left, right = load_rgb(left_path), load_rgb(right_path)
    setup = pred_fn.setup(spec, left.shape[1], left.shape[0])
    if id(setup) not in seen:
      seen.add(id(setup))
      log(predictor.describe_setup(setup))
      for w in setup.warnings:
        log(f"WARNING: {w}")
        warnings.append(w)
    reads_ipm = "ipm_rgb" in setup.input_keys or "ipm_m" in setup.input_keys
    stored = (precomputed_ipm(left_path)
              if reads_ipm and ipm == "auto" and setup.resize.identity else None)
    ipm_sources["precomputed" if stored else "computed" if reads_ipm else "none"] += 1
    try:
      pred = pred_fn(left, right, spec, ipm_rgb=stored[0] if stored else None,
                     ipm_m=stored[1] if stored else None)
    except errors.UserInputError:
      raise
    except ValueError as e:                       # name the files of a bad pair
      raise errors.InputFileError(f"{left_path} / {right_path}: {e}") from None
    stem = os.path.splitext(os.path.basename(left_path))[0]
    paths, pic = write_frame(pred, out_dir, stem, pred_fn.class_ids, pred_fn.palette,
                             save_probs=save_probs)
    outputs.append(paths)
    panels.append(pic)
    times.append(time.perf_counter() - t0)
  report = {"frames": len(times), "seconds": float(sum(times)), "first_frame_s": times[0],
            "frames_per_s": (len(times) - 1) / sum(times[1:]) if len(times) > 1 else 1 / times[0],
            "outputs": outputs, "warnings": warnings, "ipm": dict(ipm_sources),
            "camera": predictor.describe_setup(setup), "gif": None}
  if gif if gif is not None else len(pairs) > 1:
    report["gif"] = viz.save_gif(os.path.join(out_dir, "sequence.gif"), panels, gif_fps)
  return report
