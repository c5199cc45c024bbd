"""Validates an authors'-layout dataset and dumps or draws decoded samples.

usage:
  python -m sbevnet_jax.data.check --dataset_json PATH [--split S] [--config configs/x.py[:arg]]
      [--size WxH] [--n_classes K] [--camera f,cx,cy,tx]
      [--dump OUT.npz --dump_index I] [--picture OUT.png --picture_indices 0 1 2]
      [--allow_outside_paths]

Every sample of the split(s) is decoded exactly as the model receives it (files present and
decodable, sizes consistent, label ids below the class count, masks not empty); then a
summary is printed: counts, the class histogram inside the mask, image sizes, camera values.
Sizes come from --config (its geometry and model.n_classes), else from the files themselves
(the first left image's size, the first label's size) and --n_classes (default 25). `--dump`
writes one decoded sample (BEV arrays in the network order [Y, X]) to an .npz; `--picture`
draws samples with the project's palette and BEV pictures (`viz`), one row each. Exit status 0
when every sample is valid, 1 otherwise (each problem is printed, naming the split, the index,
the key and the file), 2 when the check cannot run (no dataset.json, not JSON, a listed path
outside the dataset folder, a bad --config or flag: one message on stderr).

It checks what training and evaluation check before they start (the same reader: paths
inside the dataset folder unless --allow_outside_paths, every listed file present, non-empty
and readable: `AuthorsDataset.file_problems`), then decodes every sample as they would.
"""
from __future__ import annotations

import dataclasses
import json
from collections import Counter

import cv2
import numpy as np
from absl import app, flags

from sbevnet_jax import cli, config_lib, errors, geometry, validate, viz
from sbevnet_jax.data import authors_format as af

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
cli.DEFINE_dataset_json("dataset.json to check; required", FLAGS)
flags.DEFINE_enum("split", None, list(af.SPLITS), "split to check (default: train and test)",
                  **_F)
flags.DEFINE_string("config", None, "config (configs/x.py[:arg] or a run directory) for the "
                    "sizes, the class count, the class names and the BEV range of pictures "
                    "(default: sizes from the files)", **_F)
flags.DEFINE_string("size", None, "decoded image WxH (default: the config's, else the files')",
                    **_F)
flags.DEFINE_integer("n_classes", None, "label ids must be below this (default: the config's "
                     "model.n_classes, else 25)", **_F)
flags.DEFINE_string("camera", None, "f,cx,cy,tx when the dataset has no confs (default: the "
                    "config's camera)", **_F)
flags.DEFINE_string("dump", None, "write sample --dump_index of the split (--split, or train) "
                    "to this .npz", **_F)
flags.DEFINE_integer("dump_index", 0, "the sample --dump writes", **_F)
flags.DEFINE_string("picture", None, "write a picture of the samples --picture_indices of the "
                    "split (--split, or train) to this PNG", **_F)
flags.DEFINE_list("picture_indices", ["0"], "samples --picture draws, one row each", **_F)
flags.DEFINE_integer("picture_height", 192, "rows of each picture tile (px)", **_F)
flags.DEFINE_boolean("allow_outside_paths", False, "accept dataset.json paths that are "
                     "absolute or climb out of its folder ('..')", **_F)


def _spec(dataset_json: str, split: str, config, size, n_classes, camera,
          allow_outside_paths: bool = False) -> af.ReaderSpec:
  """The reader spec: the config's (or one from the files), with --size / --n_classes."""
  if config is not None:
    spec = af.ReaderSpec.from_config(config)
  else:
    spec = af.spec_from_files(dataset_json, split, n_classes, camera=camera,
                              allow_outside_paths=allow_outside_paths)
  if size:
    spec = dataclasses.replace(spec, image_w=size[0], image_h=size[1])
  if n_classes is not None:
    spec = dataclasses.replace(spec, n_classes=n_classes)
  if camera is not None and config is not None:
    spec = dataclasses.replace(spec, camera=geometry.Camera(*camera))
  return spec


def check_split(dataset_json: str, split: str, spec: af.ReaderSpec, out=print, *,
                allow_outside_paths: bool = False) -> tuple[dict, list]:
  """Lists every missing or unreadable file of `split` (the check training runs before it
  starts), then decodes every other sample. Returns (summary dict, list of error strings).
  A dataset.json that cannot be used at all raises its DatasetError."""
  src = af.AuthorsDataset(dataset_json, split, spec, allow_outside_paths=allow_outside_paths)
  errors = []
  hist, sizes, cams = Counter(), Counter(), []
  visible = []
  bad = set()
  for e in src.file_problems():
    errors.append(str(e))
    out(f"ERROR {e}")
    bad.add(e.index)
  for i in range(len(src)):
    if i in bad:
      continue
    try:
      s = src[i]
      if not s["mask"].any():
        raise af.DatasetError("mask is empty (no visible cell)", split=split, index=i, key="mask",
                              path=src.lists["mask"][i])
      w, h = src.native_size(i)
      w_r, h_r = src._decode("rgb_right", i, lambda p: af._open_rgb(p).size)
      if (w_r, h_r) != (w, h):
        raise af.DatasetError(f"right image is {w_r}x{h_r}, left is {w}x{h}", split=split,
                              index=i, key="rgb_right", path=src.lists["rgb_right"][i])
    except af.DatasetError as e:
      errors.append(str(e))
      out(f"ERROR {e}")
      continue
    sizes[f"{w}x{h}"] += 1
    lab = s["label"][s["mask"]]
    hist.update(dict(zip(*np.unique(lab, return_counts=True))))
    cams.append(s["cam"])
    visible.append(s["mask"].mean())
  total = sum(hist.values()) or 1
  cams = np.array(cams) if cams else np.zeros((0, 4))
  summary = dict(
      split=split, samples=len(src), valid=len(src) - len(errors),
      keys=sorted(src.lists), image_sizes_on_disk=dict(sizes),
      decoded_image_size=f"{spec.image_w}x{spec.image_h}", n_hmap=spec.n_hmap,
      class_histogram_in_mask={int(k): round(v / total, 4) for k, v in sorted(hist.items())},
      visible_fraction_mean=round(float(np.mean(visible)), 4) if visible else 0.0,
      camera={"unique": int(len(np.unique(cams.round(4), axis=0))),
              "min": cams.min(0).round(4).tolist() if len(cams) else [],
              "max": cams.max(0).round(4).tolist() if len(cams) else []},
      disparity=src.has_disparity)
  return summary, errors


def dump(dataset_json: str, split: str, index: int, spec: af.ReaderSpec, path: str,
         allow_outside_paths: bool = False) -> dict:
  s = af.AuthorsDataset(dataset_json, split, spec, allow_outside_paths=allow_outside_paths)[index]
  np.savez(path, **af.as_mapping(s))
  return {k: [list(v.shape), str(v.dtype)] for k, v in s.items()}


def picture(sample: dict, class_ids, grid: geometry.BEVGrid | None, *,
            height: int = 192) -> np.ndarray:
  """A uint8 RGB row: left, right, [disparity], ground truth (dimmed outside the mask), mask,
  IPM, legend; the BEV tiles are `viz.bev_picture`s (top views with a metre scale and the ego
  vehicle when `grid` is given) in the palette of `class_ids`."""
  palette = viz.palette_for(class_ids)
  tiles = [viz.titled(viz.denormalize(sample["left"]), "left", height),
           viz.titled(viz.denormalize(sample["right"]), "right", height)]
  if "disparity" in sample:
    d = sample["disparity"]
    d8 = np.clip(d / max(float(d.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
    tiles.append(viz.titled(cv2.applyColorMap(d8, cv2.COLORMAP_JET)[:, :, ::-1],
                            "disparity (0..max)", height))
  mask = np.asarray(sample["mask"], bool)
  white = np.repeat(mask[..., None].astype(np.uint8) * 255, 3, -1)
  tiles += [viz.titled(viz.bev_picture(viz.colorize(sample["label"], palette), grid,
                                       height=height, mask=mask), "label (mask)", height),
            viz.titled(viz.bev_picture(viz.top_view(white), grid, height=height), "mask", height),
            viz.titled(viz.bev_picture(viz.top_view(viz.denormalize(sample["ipm_rgb"])), grid,
                                       height=height), "IPM", height),
            viz.legend(class_ids, palette, ids=sample["label"], height=height + viz.TITLE_H)]
  return viz.hstack(tiles)


def _size(text: str) -> tuple[int, int]:
  try:
    w, h = (int(v) for v in text.lower().split("x"))
  except ValueError:
    raise errors.UserInputError(f"--size={text!r}: expected WxH, e.g. 192x112") from None
  if w < 1 or h < 1:
    raise errors.UserInputError(f"--size={text!r}: width and height must be positive")
  return w, h


def _camera(text: str) -> list[float]:
  try:
    vals = [float(v) for v in text.split(",")]
  except ValueError:
    vals = []
  if len(vals) != 4:
    raise errors.UserInputError(f"--camera={text!r}: expected four numbers f,cx,cy,tx")
  return vals


def _picture_grid(config, dataset_json: str) -> tuple[dict, geometry.BEVGrid]:
  """Class names and the BEV grid for pictures: the config's, else the base config's (the
  CARLA/synthetic range), said so on stdout."""
  if config is None:
    config = config_lib.base_config()
    print(f"{dataset_json}: no --config; pictures use the base config's BEV range x "
          f"[{config.geometry.xmin:g}, {config.geometry.xmax:g}) y [{config.geometry.ymin:g}, "
          f"{config.geometry.ymax:g}) m and its CARLA class names")
  return dict(config.eval.class_ids), geometry.BEVGrid.from_config(config.geometry)


def main(argv) -> int:
  """`python -m sbevnet_jax.data.check --dataset_json PATH [flags]`: 0 = every sample valid."""
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not FLAGS.dataset_json:
    raise app.UsageError("--dataset_json PATH is required")
  dataset_json = FLAGS.dataset_json
  # A bad flag value, config or dataset.json raises an errors.UserInputError: cli.run prints
  # it as one message and exits 2.
  config = config_lib.load_config(FLAGS.config) if FLAGS.config else None
  size = _size(FLAGS.size) if FLAGS.size else None
  camera = _camera(FLAGS.camera) if FLAGS.camera else None
  if config is not None:
    validate.check_config(config, model=False)    # sizes, camera, classes (ConfigError: 2)
  n_classes = FLAGS.n_classes if FLAGS.n_classes is not None or config else 25
  outside = bool(FLAGS.allow_outside_paths)
  spec = lambda split: _spec(dataset_json, split, config, size, n_classes, camera, outside)
  af.load_index(dataset_json, allow_outside_paths=outside)   # unusable json: DatasetError, 2
  splits = [FLAGS.split] if FLAGS.split else list(af.SPLITS)
  n_err = 0
  try:
    for split in splits:
      summary, errors = check_split(dataset_json, split, spec(split), allow_outside_paths=outside)
      n_err += len(errors)
      print(f"[{split}]")
      for k, v in summary.items():
        print(f"  {k}: {json.dumps(v)}")
    split = FLAGS.split or "train"
    if FLAGS.dump:
      keys = dump(dataset_json, split, FLAGS.dump_index, spec(split), FLAGS.dump, outside)
      print(json.dumps({"dumped": FLAGS.dump, "split": split, "index": FLAGS.dump_index,
                        "arrays": keys}))
    if FLAGS.picture:
      src = af.AuthorsDataset(dataset_json, split, spec(split), allow_outside_paths=outside)
      class_ids, grid = _picture_grid(config, dataset_json)
      indices = [int(i) for i in FLAGS.picture_indices]
      rows = [picture(src[i], class_ids, grid, height=FLAGS.picture_height) for i in indices]
      viz.save_png(FLAGS.picture, viz.vstack(viz.same_size(rows)))
      print(json.dumps({"picture": FLAGS.picture, "split": split, "indices": indices}))
  except af.DatasetError as e:
    print(f"ERROR {e}")
    return 1
  if n_err:
    print(f"{n_err} invalid sample(s)")
    return 1
  print("OK")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
