"""Validates an authors'-layout dataset and dumps decoded samples.

  python -m sbevnet_jax.data.check DATASET_JSON [--split S] [--dump INDEX OUT.npz]
                                   [--picture OUT.png INDEX [INDEX ...]]
                                   [--config configs/x.py[:arg]] [--size WxH] [--n-classes K]

Every sample of the split(s) is decoded exactly as the model receives it (files present and
decodable, sizes consistent, label ids below the class count, masks not empty); then a
summary is printed: counts, the class histogram inside the mask, image sizes, camera values.
Sizes come from --config (its geometry and model.n_classes), else from the files themselves
(the first left image's size, the first label's size) and --n-classes (default 25). `--dump`
writes one decoded sample (BEV arrays in the network order [Y, X]) to an .npz.
Exit status 0 when every sample is valid, 1 otherwise (each problem is printed, naming the
split, the index, the key and the file).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter

import numpy as np

from sbevnet_jax import config_lib
from sbevnet_jax.data import authors_format as af


def _spec(args, split: str) -> af.ReaderSpec:
  if args.config:
    spec = af.ReaderSpec.from_config(config_lib.load_config(args.config))
  else:
    spec = af.spec_from_files(args.dataset_json, split, args.n_classes, camera=args.camera)
  if args.size:
    spec = af.ReaderSpec(args.size[0], args.size[1], spec.n_hmap, spec.n_classes, spec.camera,
                         spec.grid, spec.camera_height, spec.fixed_cam)
  if args.n_classes is not None:
    spec = af.ReaderSpec(spec.image_w, spec.image_h, spec.n_hmap, args.n_classes, spec.camera,
                         spec.grid, spec.camera_height, spec.fixed_cam)
  return spec


def check_split(dataset_json: str, split: str, spec: af.ReaderSpec, out=print) -> tuple[dict, list]:
  """Decodes every sample of `split`. Returns (summary dict, list of error strings)."""
  src = af.AuthorsDataset(dataset_json, split, spec)
  errors = []
  hist, sizes, cams = Counter(), Counter(), []
  visible = []
  for i in range(len(src)):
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


def dump(dataset_json: str, split: str, index: int, spec: af.ReaderSpec, path: str) -> dict:
  s = af.AuthorsDataset(dataset_json, split, spec)[index]
  np.savez(path, **af.as_mapping(s))
  return {k: [list(v.shape), str(v.dtype)] for k, v in s.items()}


# Label colours (RGB) for pictures: the CARLA ids of the five classes, grey for the rest.
PALETTE = {0: (70, 70, 70), 1: (70, 70, 220), 7: (128, 64, 128), 8: (244, 35, 232),
           9: (107, 142, 35), 10: (200, 0, 0)}


def top_view(bev: np.ndarray) -> np.ndarray:
  """[Y, X, ...] network order -> usual top-view picture (far at the top, left on the left)."""
  return np.swapaxes(bev, 0, 1)[::-1]


def picture(sample: dict, height: int | None = None) -> np.ndarray:
  """A uint8 RGB panel: left, right, [disparity], BEV label, mask, label outside mask dimmed,
  IPM; BEV pictures as top views scaled to the image height."""
  import cv2
  left, right = af.denormalize_rgb(sample["left"]), af.denormalize_rgb(sample["right"])
  h = height or left.shape[0]
  lab = np.full(sample["label"].shape + (3,), 255, np.uint8)
  for k, col in PALETTE.items():
    lab[sample["label"] == k] = col
  dim = lab.copy()
  dim[~sample["mask"]] //= 3
  mask = np.repeat(sample["mask"][..., None].astype(np.uint8) * 255, 3, -1)
  ipm = af.denormalize_rgb(sample["ipm_rgb"])
  tiles = [left, right]
  if "disparity" in sample:
    d = sample["disparity"]
    d8 = np.clip(d / max(float(d.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
    tiles.append(cv2.applyColorMap(d8, cv2.COLORMAP_JET)[:, :, ::-1])
  tiles = [cv2.resize(t, (round(t.shape[1] * h / t.shape[0]), h), interpolation=cv2.INTER_NEAREST)
           for t in tiles]
  tiles += [cv2.resize(top_view(b), (h, h), interpolation=cv2.INTER_NEAREST)
            for b in (lab, mask, dim, ipm)]
  sep = np.full((h, 2, 3), 255, np.uint8)
  return np.concatenate(sum(([t, sep] for t in tiles), [])[:-1], 1)


def _size(text):
  w, h = (int(v) for v in text.lower().split("x"))
  return w, h


def _camera(text):
  vals = [float(v) for v in text.split(",")]
  if len(vals) != 4:
    raise argparse.ArgumentTypeError("camera is f,cx,cy,tx")
  return vals


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m sbevnet_jax.data.check",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("dataset_json")
  p.add_argument("--split", choices=af.SPLITS, default=None, help="default: train and test")
  p.add_argument("--dump", nargs=2, metavar=("INDEX", "OUT.npz"))
  p.add_argument("--picture", nargs="+", metavar="ARG",
                 help="OUT.png INDEX [INDEX ...]: a panel per sample (left, right, disparity, "
                 "label, mask, masked label, IPM as top views), stacked")
  p.add_argument("--config", default=None, help="config file[:arg] for sizes and class count")
  p.add_argument("--size", type=_size, default=None, help="decoded image WxH")
  p.add_argument("--n-classes", type=int, default=None)
  p.add_argument("--camera", type=_camera, default=None,
                 help="f,cx,cy,tx when the dataset has no confs")
  a = p.parse_args(argv)
  splits = [a.split] if a.split else list(af.SPLITS)
  n_err = 0
  try:
    if a.n_classes is None and not a.config:
      a.n_classes = 25
    for split in splits:
      summary, errors = check_split(a.dataset_json, split, _spec(a, split))
      n_err += len(errors)
      print(f"[{split}]")
      for k, v in summary.items():
        print(f"  {k}: {json.dumps(v)}")
    if a.dump:
      split = a.split or "train"
      keys = dump(a.dataset_json, split, int(a.dump[0]), _spec(a, split), a.dump[1])
      print(json.dumps({"dumped": a.dump[1], "split": split, "index": int(a.dump[0]),
                        "arrays": keys}))
    if a.picture:
      import cv2
      split = a.split or "train"
      src = af.AuthorsDataset(a.dataset_json, split, _spec(a, split))
      rows = [picture(src[int(i)]) for i in a.picture[1:] or ["0"]]
      cv2.imwrite(a.picture[0], np.concatenate(rows, 0)[:, :, ::-1])
      print(json.dumps({"picture": a.picture[0], "split": split, "indices": a.picture[1:] or [0]}))
  except af.DatasetError as e:
    print(f"ERROR {e}")
    return 1
  if n_err:
    print(f"{n_err} invalid sample(s)")
    return 1
  print("OK")
  return 0


if __name__ == "__main__":
  sys.exit(main())
