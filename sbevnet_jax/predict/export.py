"""Exports a checkpoint's inference function as one jax.export file plus a JSON sidecar.

  python -m sbevnet_jax.predict.export --checkpoint runs/synthetic/ckpt_0 [--out out/model.jax]
      [--batch_size N] [--platforms cpu,cuda]

The file (default out/model.jax: `out/` is ignored by git) holds `make_predict_fn(config)` with
the checkpoint's variables baked in as constants, serialized with jax.export (StableHLO),
lowered for every platform in --platforms.
A consumer needs only jax (and flatbuffers, which its deserializer imports):

  exported = jax.export.deserialize(open("model.jax", "rb").read())
  log_probs = exported.call(left, right, ipm_rgb, ipm_m, cam)   # [B, N, N, n_classes], [Y, X]

All five inputs are float32 and always passed (those the variant does not read are ignored):
left, right [B, H, W, 3] and ipm_rgb [B, N, N, 3] ImageNet-normalised, ipm_m [B, 11], cam
[B, 4]. model.json (the sidecar) lists them with shapes ("B" = a symbolic batch) and dtypes,
and holds the class ids, the BEV grid, the normalisation and the checkpoint camera's cam and
ipm_m. --batch_size 0 (default) exports a symbolic batch dimension; --batch_size N fixes it.
Variables are constants, not a second input, so that the consumer's call is one line with no
parameter file to load; see docs/predict.md, 'Exported function'.
"""
from __future__ import annotations

import importlib.metadata
import json
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from absl import app, flags

from sbevnet_jax import checkpoints, cli, errors, fileio, geometry, models, xla_flags
from sbevnet_jax.predict import inference

FORMAT = "sbevnet-jax exported predict function"
FORMAT_VERSION = 1
INPUT_NAMES = models.INPUT_KEYS          # ("left", "right", "ipm_rgb", "ipm_m", "cam")
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
DEFAULT_PLATFORMS = ("cpu", "cuda")
BATCH_SYMBOL = "B"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_MEANING = {
    "left": "left image, RGB / 255 then (x - mean) / std (see `image.normalisation`)",
    "right": "right image, normalised as left",
    "ipm_rgb": "RGB IPM picture of the left image (the authors' top_ipm), normalised as left, "
               "BEV order [Y, X]",
    "ipm_m": "the authors' top_ipm_m: IPM homography M (image point -> warp pixel (n-1-Y, X)) "
             "row-major, then image height, image width",
    "cam": "camera f, cx, cy (px, network image size), tx (stereo baseline, m)",
}


class ExportError(errors.UserInputError):
  """An export that cannot be made; the message names the flag or field and its value."""


def parse_platforms(text: str | Sequence[str]) -> tuple[str, ...]:
  """'cpu,cuda' -> ('cpu', 'cuda'); refuses unknown or repeated platforms."""
  items = [p.strip().lower() for p in (text.split(",") if isinstance(text, str) else text)]
  items = [p for p in items if p]
  bad = [p for p in items if p not in PLATFORMS]
  if not items or bad or len(set(items)) != len(items):
    raise ExportError(f"--platforms={text!r}: need a comma list of "
                      f"distinct platforms from {PLATFORMS}" + (f"; unknown: {bad}" if bad else ""))
  return tuple(items)


def input_specs(config, batch: int | None) -> list[jax.ShapeDtypeStruct]:
  """ShapeDtypeStructs of the five inputs; batch None = a symbolic dimension `B`."""
  if batch is not None and batch < 1:
    raise ExportError(f"--batch_size={batch}: must be >= 1 (or 0 for a "
                      "symbolic batch dimension)")
  spec = models.spec_from_config(config)
  shapes = models.batch_shapes(spec, 1)
  b = jax.export.symbolic_shape(BATCH_SYMBOL)[0] if batch is None else int(batch)
  return [jax.ShapeDtypeStruct((b,) + tuple(shapes[k][1:]), jnp.float32) for k in INPUT_NAMES]


def export_predict(config, variables, *, batch: int | None = None,
                   platforms: Sequence[str] = DEFAULT_PLATFORMS) -> jax.export.Exported:
  """`make_predict_fn(config)` with `variables` as constants, exported for `platforms`.

  The exported function is `f(left, right, ipm_rgb, ipm_m, cam) -> log_probs`, batch
  dimension symbolic when `batch` is None.
  """
  missing = {"params", "batch_stats"} - set(variables)
  if missing:
    raise ExportError(f"variables lack {sorted(missing)}; expected "
                      "{'params': ..., 'batch_stats': ...}")
  predict = inference.make_predict_fn(config)
  consts = jax.tree.map(jnp.asarray, {"params": variables["params"],
                                      "batch_stats": variables["batch_stats"]})

  def predict_positional(left, right, ipm_rgb, ipm_m, cam):
    batch_dict = dict(left=left, right=right, ipm_rgb=ipm_rgb, ipm_m=ipm_m, cam=cam)
    return predict(consts, batch_dict).astype(jnp.float32)

  fn = jax.jit(predict_positional)
  return jax.export.export(fn, platforms=tuple(platforms))(*input_specs(config, batch))


def _reads(spec: models.ModelSpec) -> dict[str, bool]:
  return {name: name in spec.input_keys for name in INPUT_NAMES}


def _shape_json(shape) -> list:
  return [d if isinstance(d, int) else str(d) for d in shape]


def _version(pkg: str) -> str | None:
  try:
    return importlib.metadata.version(pkg)
  except importlib.metadata.PackageNotFoundError:
    return None


def metadata(config, exported: jax.export.Exported, *, model_file: str,
             checkpoint: str | None = None, step: int | None = None) -> dict:
  """The sidecar JSON: what a consumer passes and how to read what comes back."""
  spec = models.spec_from_config(config)
  g, grid, cam = config.geometry, spec.grid, spec.camera
  reads = _reads(spec)
  batch = exported.in_avals[0].shape[0]
  height = float(g.camera_height)
  m = geometry.ground_homography(cam, grid, height)
  ipm_m = geometry.ipm_m_vector(m, spec.image_h, spec.image_w)
  raw_ids = config.eval.class_ids
  raw_ids = raw_ids.to_dict() if hasattr(raw_ids, "to_dict") else dict(raw_ids)
  inputs = [{"name": name, "shape": _shape_json(aval.shape), "dtype": str(aval.dtype),
             "read": reads[name], "meaning": _MEANING[name]}
            for name, aval in zip(INPUT_NAMES, exported.in_avals)]
  out = exported.out_avals[0]
  return {
      "format": FORMAT, "format_version": FORMAT_VERSION,
      "model_file": model_file,
      "serialization": "jax.export.Exported.serialize() (StableHLO); variables are constants",
      "call": "jax.export.deserialize(data).call(" + ", ".join(INPUT_NAMES) + ")",
      "jax_version": jax.__version__, "jaxlib_version": _version("jaxlib"),
      "calling_convention_version": int(exported.calling_convention_version),
      "platforms": list(exported.platforms),
      "batch": batch if isinstance(batch, int) else None,
      "batch_dim": batch if isinstance(batch, int) else BATCH_SYMBOL,
      "inputs": inputs,
      "output": {"name": "log_probs", "shape": _shape_json(out.shape), "dtype": str(out.dtype),
                 "meaning": "log-probabilities over the n_classes label ids (softmax over the "
                            "last axis); BEV order [Y, X]"},
      "n_classes": spec.n_classes,
      "class_ids": {str(k): int(v) for k, v in raw_ids.items()},
      "image": {"h": spec.image_h, "w": spec.image_w,
                "normalisation": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                                  "formula": "(rgb_u8 / 255 - mean) / std, per channel"}},
      "bev_grid": {"n": grid.n, "xmin": grid.xmin, "xmax": grid.xmax, "ymin": grid.ymin,
                   "ymax": grid.ymax, "cell_x_m": grid.dx, "cell_y_m": grid.dy,
                   "camera_ext_x": grid.ext_x, "camera_ext_y": grid.ext_y,
                   "axes": "[Y, X]: axis -2 (rows) lateral, row 0 at ymin (far left); axis -1 "
                           "(columns) depth, column 0 at xmin (nearest); cell (Y, X) stands "
                           "for x = xmin + X * cell_x_m, y = ymin + Y * cell_y_m (vehicle "
                           "frame: x forward, y right). Top view: picture row n-1-X, column Y"},
      "camera": {"f": cam.f, "cx": cam.cx, "cy": cam.cy, "tx": cam.tx,
                 "fixed": spec.fixed_cam, "height_m": height},
      "defaults": {"cam": [float(v) for v in cam.as_array()],
                   "ipm_m": [float(v) for v in ipm_m],
                   "note": "for the checkpoint's camera, `camera.height_m` above a flat ground"},
      "model": {"variant": spec.variant, "dtype": spec.dtype, "max_disp": spec.max_disp},
      "checkpoint": {"path": os.path.abspath(checkpoint) if checkpoint else None, "step": step},
      "cpu_xla_flags": " ".join(xla_flags.CPU_FLAGS),
  }


def sidecar_path(out: str) -> str:
  """model.jax -> model.json; any other name gets '.json' appended."""
  root, ext = os.path.splitext(out)
  return root + ".json" if ext == ".jax" else out + ".json"


def write(exported: jax.export.Exported, meta: dict, out: str) -> tuple[str, str]:
  """Writes the serialized function and its sidecar (each via a temp file + rename)."""
  folder = os.path.dirname(os.path.abspath(out))
  os.makedirs(folder, exist_ok=True)
  data = exported.serialize()
  json_path = sidecar_path(out)
  fileio.atomic_write(out, bytes(data))
  fileio.atomic_write(json_path, json.dumps(meta, indent=2) + "\n")
  return out, json_path


def export_checkpoint(checkpoint: str, out: str, *, batch: int | None = None,
                      step: int | None = None,
                      platforms: Sequence[str] = DEFAULT_PLATFORMS) -> tuple[str, str, dict]:
  """Restores `checkpoint`, exports it and writes `out` + its sidecar: (out, json, meta)."""
  if not os.path.isdir(checkpoint):
    raise ExportError(f"--checkpoint={checkpoint!r} is not a directory "
                      "(a run directory of train.py or checkpoints.save_for_inference)")
  config = checkpoints.load_config(checkpoint)
  variables, step = checkpoints.restore_variables(checkpoint, step)
  exported = export_predict(config, variables, batch=batch, platforms=platforms)
  meta = metadata(config, exported, model_file=os.path.basename(out), checkpoint=checkpoint,
                  step=step)
  out, json_path = write(exported, meta, out)
  return out, json_path, meta


def load(path: str) -> tuple[jax.export.Exported, dict]:
  """(Exported, sidecar dict) of a file written by `write` (for tests and other JAX code)."""
  with open(path, "rb") as f:
    exported = jax.export.deserialize(f.read())
  with open(sidecar_path(path)) as f:
    meta = json.load(f)
  return exported, meta


# ----------------------------------------------------------------------------- CLI

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("checkpoint", None, "run directory to export (train.py's, or one written "
                    "by checkpoints.save_for_inference); required", **_F)
flags.DEFINE_string("out", "out/model.jax", "output file; the JSON sidecar goes next to it "
                    "(model.jax -> model.json)", **_F)
flags.DEFINE_integer("batch_size", 0, "batch size baked into the function; 0 = a symbolic batch "
                     "dimension (any batch size, one compile per size in the consumer)", **_F)
flags.DEFINE_integer("step", None, "checkpoint step (default: the latest)", **_F)
flags.DEFINE_list("platforms", list(DEFAULT_PLATFORMS), "platforms to lower for, from "
                  f"{','.join(PLATFORMS)}; several = one file that runs on each", **_F)


def main(argv) -> int:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  f = FLAGS
  if not f.checkpoint:
    raise app.UsageError("--checkpoint DIR is required (a run directory)")
  platforms = parse_platforms(",".join(f.platforms))
  if f.batch_size < 0:
    raise ExportError(f"--batch_size={f.batch_size}: must be >= 0 (0 = symbolic)")
  # A bad checkpoint raises an errors.UserInputError: cli.run prints it as `PROG: error: ...`.
  out, json_path, meta = export_checkpoint(f.checkpoint, f.out, batch=f.batch_size or None,
                                           step=f.step, platforms=platforms)
  ins = ", ".join(f"{i['name']} {i['shape']}" for i in meta["inputs"])
  size = os.path.getsize(out) / 1e6
  print(f"wrote {out} ({size:.1f} MB, {','.join(meta['platforms'])}, step "
        f"{meta['checkpoint']['step']}) and {json_path}\n  inputs: {ins}\n  output: "
        f"log_probs {meta['output']['shape']} [Y, X]")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
