"""Ships a trained run with the repository: a variables-only checkpoint and example pairs.

usage:
  python tools/ship_checkpoint.py --checkpoint runs/synthetic/ckpt_0 --out checkpoints/synthetic \\
      --examples examples --num_examples 4 [--split test] [--step N] [--overwrite]

Writes OUT with `checkpoints.save_for_inference` (config.json + the variables of one step; no
optimizer state), its config made portable: data.dataset_json and workdir_root relative to the
repository root (a path outside it is refused unless --dataset_json names the one to ship),
data.generate_if_missing on for a synthetic dataset (so `python evaluate.py --checkpoint OUT`
renders the test data on a fresh clone; the generator options must be the ones the dataset was
rendered with), init_from cleared (the weights are in OUT). Then copies the first N stereo pairs
of the run's dataset split to EXAMPLES/left/NNNNNN.png and EXAMPLES/right/NNNNNN.png (same
pixels, PNG re-encoded smaller), writes EXAMPLES/reference.npz (the arg-max label ids the
shipped model predicts for each pair through `predictor.Predictor`, the numpy-in path of
predict.py, restored from the files just written) and EXAMPLES/README.md.
tests/test_shipped_model.py checks the shipped model against reference.npz. See
docs/shipped_model.md.
"""
from __future__ import annotations

import inspect
import json
import math
import os
import shlex
import shutil
import time
from collections.abc import Callable

import jax
import ml_collections
import numpy as np
from absl import app, flags, logging
from PIL import Image

from sbevnet_jax import checkpoints, cli, config_lib
from sbevnet_jax.data import authors_format
from sbevnet_jax.data.synthetic import writer
from sbevnet_jax.predict import cameras, predictor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the repository root
REFERENCE = "reference.npz"
MAX_SHIPPED_MB = 50.0          # refuse an OUT bigger than this (optimizer state, a wrong run)

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
flags.DEFINE_string("checkpoint", None, "run directory to ship (train.py's, e.g. "
                    "runs/synthetic/ckpt_0); required", **_F)
flags.DEFINE_string("out", "checkpoints/synthetic", "where to write the shipped checkpoint "
                    "(a run directory that evaluate.py and predict.py read)", **_F)
flags.DEFINE_string("examples", "examples", "folder for the example pairs, reference.npz and "
                    "README.md", **_F)
flags.DEFINE_integer("num_examples", 4, "how many pairs to copy: the first N of --split", **_F)
flags.DEFINE_string("split", "test", "dataset.json split the examples come from", **_F)
flags.DEFINE_integer("step", None, "checkpoint step of --checkpoint to ship (default: the "
                     "latest)", **_F)
flags.DEFINE_string("dataset_json", None, "data.dataset_json to write into the shipped config, "
                    "relative to the repository root (default: the run's, made relative to the "
                    "repository root; needed when the run's dataset lies outside it)", **_F)
flags.DEFINE_boolean("overwrite", False, "replace an existing OUT and the examples this tool "
                     "wrote into EXAMPLES (left/, right/, reference.npz, README.md)", **_F)


class ShipError(config_lib.ConfigError):
  """The run cannot be shipped as asked; the message names the file, field or flag."""


# ----------------------------------------------------------------------------- paths


def repo_path(path: str, root: str = ROOT) -> str:
  """A config path as the repository's tools read it: relative ones from the repository root."""
  return path if os.path.isabs(path) else os.path.join(root, path)


def relative_to_root(path: str, root: str = ROOT) -> str | None:
  """`path` relative to `root` ('/'-separated), or None when it lies outside `root`."""
  rel = os.path.relpath(os.path.abspath(repo_path(path, root)), os.path.abspath(root))
  if rel == os.pardir or rel.startswith(os.pardir + os.sep):
    return None
  return rel.replace(os.sep, "/")


def shown(path: str, root: str = ROOT) -> str:
  """A path as the docs and README show it: relative to the repository root when inside it."""
  return relative_to_root(os.path.abspath(path), root) or os.path.abspath(path)


# ----------------------------------------------------------------------------- the config


def synthetic_mismatch(dataset_json: str, config) -> dict:
  """{option: (rendered, configured)} where the synthetic dataset next to `dataset_json`
  (its synthetic.json) was rendered with other generator options or counts than
  `config.data.synthetic` (with `writer.generate`'s defaults) asks for; {} when they agree or
  the dataset is not a synthetic one. A fresh clone renders from the config, so a mismatch
  would give it other test data than the dataset the run used."""
  meta_path = os.path.join(os.path.dirname(dataset_json), "synthetic.json")
  if not os.path.exists(meta_path):
    return {}
  with open(meta_path) as fh:
    meta = json.load(fh)
  defaults = {k: p.default for k, p in inspect.signature(writer.generate).parameters.items()
              if p.default is not inspect.Parameter.empty}
  opts = dict(config.data.get("synthetic", {}) or {})
  want = dict(meta.get("options", {}), num_train=meta["counts"]["train"],
              num_test=meta["counts"]["test"])
  diff = {}
  for key, rendered in want.items():
    configured = opts.get(key, defaults.get(key))
    if configured != rendered and not (isinstance(rendered, float) and configured is not None
                                       and math.isclose(float(configured), rendered)):
      diff[key] = (rendered, configured)
  return diff


def portable_config(config, *, dataset_json: str | None = None, root: str = ROOT,
                    source: str = "the run's config.json"):
  """A copy of `config` that works on a fresh clone, and the notes of what changed.

  data.dataset_json: `dataset_json` (must be relative), else the config's made relative to
  `root` (ShipError naming the field when it lies outside); workdir_root: relative to `root`
  or the base default; init_from cleared; data.generate_if_missing on when the dataset is a
  synthetic one (its folder has synthetic.json), after checking that the config's generator
  options are the ones it was rendered with (`synthetic_mismatch`).
  """
  c = ml_collections.ConfigDict(config.to_dict())
  notes = []
  run_json = c.data.dataset_json
  if not run_json:
    raise ShipError(f"{source}: data.dataset_json is empty; the examples are copied from the "
                    "run's dataset")
  if dataset_json is not None:
    if os.path.isabs(dataset_json) or relative_to_root(dataset_json, root) is None:
      raise ShipError(f"--dataset_json={dataset_json!r}: give a path relative to the "
                      f"repository root ({root}), e.g. data/synthetic/dataset.json")
    rel = os.path.normpath(dataset_json).replace(os.sep, "/")
  else:
    rel = relative_to_root(run_json, root)
    if rel is None:
      raise ShipError(f"{source}: data.dataset_json={run_json!r} lies outside the repository "
                      f"({root}), so a fresh clone cannot find it; pass --dataset_json with the "
                      "path (relative to the repository root) the shipped config should name")
  if rel != run_json:
    notes.append(f"data.dataset_json: {run_json!r} -> {rel!r}")
  c.data.dataset_json = rel
  real = repo_path(run_json, root)             # the dataset the run read (examples, checks)
  if os.path.exists(os.path.join(os.path.dirname(real), "synthetic.json")):
    diff = synthetic_mismatch(real, c)
    if diff:
      raise ShipError(
          f"{source}: data.synthetic does not render the dataset {real} the run used "
          f"(option: (rendered, configured)) {diff}; a fresh clone would render other data. "
          "Ship a run whose config rendered its dataset")
    if not c.data.get("generate_if_missing", False):
      notes.append("data.generate_if_missing: False -> True (a fresh clone renders the "
                   "synthetic dataset on first use)")
      c.data.generate_if_missing = True
  workdir = relative_to_root(c.workdir_root, root) if c.workdir_root else None
  if workdir != c.workdir_root:
    new = workdir or config_lib.base_config().workdir_root
    notes.append(f"workdir_root: {c.workdir_root!r} -> {new!r}")
    c.workdir_root = new
  if c.get("init_from"):
    notes.append(f"init_from: {c.init_from!r} -> '' (the shipped weights are in the checkpoint)")
    c.init_from = ""
  return c, notes


# ----------------------------------------------------------------------------- checks


def tree_size(path: str) -> int:
  """Bytes of the files under `path`."""
  return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)


def empty_dirs(path: str) -> list[str]:
  """Folders under `path` with no file below them: git drops them, so a clone lacks them."""
  return [d for d, _, _ in os.walk(path) if not any(fs for _, _, fs in os.walk(d))]


def check_shipped(out: str, max_mb: float = MAX_SHIPPED_MB) -> int:
  """Checks OUT as git will store it; returns its size in bytes (ShipError when unusable)."""
  items = set()
  step_root = checkpoints.checkpoint_dir(out)
  for step in os.listdir(step_root):
    items |= set(os.listdir(os.path.join(step_root, step)))
  if "train" in items:
    raise ShipError(f"{out}: holds a 'train' item (optimizer state); ship with "
                    "checkpoints.save_for_inference only")
  empty = empty_dirs(out)
  if empty:
    raise ShipError(f"{out}: empty folders {empty} would be lost in git")
  size = tree_size(out)
  if size > max_mb * 1e6:
    raise ShipError(f"{out}: {size / 1e6:.1f} MB, more than {max_mb:g} MB; is this the model "
                    "you mean to commit?")
  return size


# ----------------------------------------------------------------------------- examples


def camera_of(config, paths: dict, index: int, w: int, h: int):
  """The example's camera (f, cx, cy, tx) in its images' pixels when it differs from the
  checkpoint's (per-sample `confs`), else None (predict.py's default is right for it)."""
  if "confs" not in paths:
    return None
  cam = np.asarray(authors_format.decode_confs(paths["confs"][index]), np.float64)
  train = cameras.camera_at_input(cameras.spec_from_config(config), w, h).as_array()
  return None if np.allclose(cam, train, rtol=1e-5, atol=1e-5) else cam


def split_paths(dataset_json: str, split: str, num: int) -> dict:
  """{key: [absolute paths]} of `split` of `dataset_json`, checked to hold `num` stereo pairs."""
  index = authors_format.load_index(dataset_json)
  if split not in index:
    raise ShipError(f"{dataset_json}: no split {split!r} (has {sorted(index)}); see --split")
  paths = index[split]
  for key in ("rgb_left", "rgb_right"):
    if key not in paths:
      raise ShipError(f"{dataset_json}: split {split!r} lists no {key!r}")
  have = len(paths["rgb_left"])
  if not 1 <= num <= have:
    raise ShipError(f"--num_examples={num}: split {split!r} of {dataset_json} has {have} "
                    "samples; give 1 to that many")
  return paths


def copy_examples(dataset_json: str, split: str, num: int, examples: str, config) -> list[dict]:
  """Copies the first `num` pairs of `split` to EXAMPLES/{left,right}/NNNNNN.png (the same
  pixels, PNG at the highest compression); returns one record per example."""
  paths = split_paths(dataset_json, split, num)
  root = os.path.dirname(os.path.abspath(dataset_json))
  records = []
  for i in range(num):
    name = f"{i:06d}.png"
    rec = {"name": name}
    for side, key in (("left", "rgb_left"), ("right", "rgb_right")):
      src = paths[key][i]
      img = np.asarray(Image.open(src).convert("RGB"))
      dst = os.path.join(examples, side, name)
      os.makedirs(os.path.dirname(dst), exist_ok=True)
      Image.fromarray(img).save(dst, optimize=True, compress_level=9)
      if not np.array_equal(np.asarray(Image.open(dst).convert("RGB")), img):
        raise ShipError(f"{dst}: the re-encoded picture differs from {src}")
      rec[side] = dst
      rec[f"{side}_source"] = os.path.relpath(src, root).replace(os.sep, "/")
      rec["size"] = (img.shape[1], img.shape[0])
    rec["camera"] = camera_of(config, paths, i, *rec["size"])
    records.append(rec)
  return records


def camera_arg(cam) -> str:
  return ",".join(f"{float(v):.6g}" for v in cam)


LOW_MARGIN = 1e-3             # log-probability gap of the top two classes below which a cell is
                              # a near tie (float32 rounding elsewhere moves it by ~1e-5)
TEST_MIN_AGREEMENT = 0.99     # tests/test_shipped_model.py's MIN_AGREEMENT


def predict_reference(out: str, records: list[dict]) -> tuple[np.ndarray, list[float]]:
  """The arg-max label ids uint8 [K, N, N] ([Y, X]) the checkpoint in OUT (restored from the
  files) predicts for each example through `predictor.Predictor`, as predict.py does; and per
  example the share of cells that are near ties (log-probability gap of the top two classes
  below LOW_MARGIN: the cells that float rounding on another machine could flip)."""
  config, variables = checkpoints.restore_for_inference(out)
  if int(config.model.n_classes) > 256:
    raise ShipError(f"{out}: model.n_classes={config.model.n_classes} does not fit uint8 ids")
  pred = predictor.Predictor(config, variables)
  labels, ties = [], []
  for rec in records:
    left = np.asarray(Image.open(rec["left"]).convert("RGB"))
    right = np.asarray(Image.open(rec["right"]).convert("RGB"))
    out_ = pred(left, right, rec["camera"])
    top2 = np.log(np.sort(out_.probs.astype(np.float64), axis=-1)[..., -2:])
    labels.append(out_.label)
    ties.append(float(np.mean(top2[..., 1] - top2[..., 0] < LOW_MARGIN)))
  return np.stack(labels).astype(np.uint8), ties


def write_reference(path: str, records: list[dict], labels: np.ndarray, info: dict) -> None:
  """reference.npz: label uint8 [K, N, N] ([Y, X]), names [K], camera float64 [K, 4] (NaN: the
  checkpoint's camera), info (JSON text: how it was made)."""
  cams = np.array([np.full(4, np.nan) if r["camera"] is None else r["camera"] for r in records])
  np.savez_compressed(path, label=labels, names=np.array([r["name"] for r in records]),
                      camera=cams, info=np.array(json.dumps(info, sort_keys=True)))


def examples_readme(info: dict, records: list[dict], labels: np.ndarray, class_ids: dict) -> str:
  """EXAMPLES/README.md: what the files are and how they were made."""
  names = {v: k for k, v in class_ids.items()}
  ckpt, ex = info["checkpoint"], info["examples"]
  rows = []
  for rec, lab in zip(records, labels):
    ids, counts = np.unique(lab, return_counts=True)
    top = ", ".join(f"{names.get(int(i), f'id {int(i)}')} {100 * c / lab.size:.0f}%"
                    for i, c in sorted(zip(ids, counts), key=lambda t: -t[1])[:3])
    cam = "checkpoint's" if rec["camera"] is None else f"`--camera {camera_arg(rec['camera'])}`"
    rows.append(f"| `{rec['name']}` | `{rec['left_source']}` | {rec['size'][0]}x{rec['size'][1]} "
                f"| {cam} | {top} |")
  first = records[0]
  cam_flag = "" if first["camera"] is None else f" --camera {camera_arg(first['camera'])}"
  return f"""# Example stereo pairs for the shipped model

The first {len(records)} stereo pairs of the `{info['split']}` split of
`{info['dataset_json']}`, the dataset the model in `{ckpt}` was trained and evaluated on,
shipped so that the model can be tried with nothing downloaded or rendered:

```bash
python predict.py --checkpoint {ckpt} --left {ex}/left/{first['name']} --right {ex}/right/{first['name']}{cam_flag} --out out/shipped
```

| file | what |
|---|---|
| `left/NNNNNN.png`, `right/NNNNNN.png` | the left and right images of pair NNNNNN (uint8 RGB, the dataset's pixels, PNG re-encoded) |
| `reference.npz` | `label`: uint8 [{len(records)}, {labels.shape[1]}, {labels.shape[2]}] arg-max label ids the shipped model predicts for each pair, BEV order [Y, X] (rows lateral, columns depth); `names`: the file names; `camera`: float64 [{len(records)}, 4] f, cx, cy, tx given to the predictor (NaN: the checkpoint's camera); `info`: JSON, how it was made |
| `README.md` | this file |

| pair | source (in the dataset's folder) | size | camera | predicted (largest classes, share of cells) |
|---|---|---|---|---|
{chr(10).join(rows)}

How they were made: from the run `{info['run']}` at step {info['step']}
(config `{info['config_name']}`, variant `{info['variant']}`), by

```bash
{info['command']}
```

which writes `{ckpt}` with `checkpoints.save_for_inference` (variables only), copies
the pairs and predicts each one through `sbevnet_jax.predict.predictor.Predictor` (the numpy-in path predict.py
uses, with the IPM computed from the camera as predict.py does for images outside the
dataset's layout). `tests/test_shipped_model.py` predicts them again and requires the arg-max
to agree with `reference.npz` on at least {100 * TEST_MIN_AGREEMENT:.0f}% of the cells of every pair, so a change that
silently breaks old checkpoints fails the tests. Near ties when shipped (top-2 class
log-probabilities within {LOW_MARGIN:g}, the cells float rounding elsewhere could flip):
{', '.join(f'{n} {100 * t:.2f}%' for n, t in info['near_tie_share'].items())} of the cells. Regenerate both with the command above (add
`--overwrite`) whenever the shipped model is replaced.
"""


# ----------------------------------------------------------------------------- the tool


def command_line(run: str, out: str, examples: str, num: int, split: str, step: int | None,
                 dataset_json: str | None, root: str = ROOT) -> str:
  """The tool's command that ships `run` like this (paths as seen from `root`)."""
  args = ["python", "tools/ship_checkpoint.py", "--checkpoint", shown(run, root), "--out",
          shown(out, root), "--examples", shown(examples, root), "--num_examples", str(num),
          "--split", split]
  if step is not None:
    args += ["--step", str(step)]
  if dataset_json is not None:
    args += ["--dataset_json", dataset_json]
  return " ".join(shlex.quote(a) for a in args)


def _clear(out: str, examples: str, overwrite: bool) -> None:
  ours = [os.path.join(examples, p) for p in ("left", "right", REFERENCE, "README.md")]
  there = [p for p in [out] + ours if os.path.exists(p)]
  if there and not overwrite:
    raise ShipError(f"{', '.join(there)} exist; pass --overwrite to replace them")
  if os.path.exists(out):
    if os.path.isdir(out) and os.listdir(out) and not os.path.exists(
        os.path.join(out, checkpoints.CONFIG_FILE)):
      raise ShipError(f"--out={out}: not a run directory (no {checkpoints.CONFIG_FILE}); "
                      "refusing to delete it")
    shutil.rmtree(out)
  for p in ours:
    if os.path.isdir(p):
      shutil.rmtree(p)
    elif os.path.exists(p):
      os.remove(p)


def ship(run: str, out: str, examples: str, *, num_examples: int = 4, split: str = "test",
         step: int | None = None, dataset_json: str | None = None, overwrite: bool = False,
         root: str = ROOT, log: Callable[[str], None] = print) -> dict:
  """The tool (see the module docstring). Returns a report: checkpoint, size_bytes,
  n_params, step, config_notes, examples (file paths), reference, readme, seconds."""
  t0 = time.perf_counter()
  if os.path.abspath(out) == os.path.abspath(run):
    raise ShipError(f"--out={out} is --checkpoint; write the shipped checkpoint elsewhere")
  config = checkpoints.load_config(run)
  variables, step = checkpoints.restore_variables(run, step)
  shipped, notes = portable_config(config, dataset_json=dataset_json, root=root,
                                   source=os.path.join(run, checkpoints.CONFIG_FILE))
  real_json = writer.ensure_dataset(
      _with_dataset(config, repo_path(config.data.dataset_json, root)))
  split_paths(real_json, split, num_examples)         # refuse before writing anything
  _clear(out, examples, overwrite)
  checkpoints.save_for_inference(out, shipped, variables, step=step)
  size = check_shipped(out)
  n_params = int(sum(np.size(x) for x in jax.tree.leaves(variables["params"])))
  log(f"wrote {out}: step {step}, {n_params / 1e6:.2f}M parameters, {size / 1e6:.2f} MB")
  for note in notes:
    log(f"  config: {note}")
  records = copy_examples(real_json, split, num_examples, examples, shipped)
  labels, ties = predict_reference(out, records)
  info = dict(run=shown(run, root), step=int(step), checkpoint=shown(out, root),
              examples=shown(examples, root),
              split=split, dataset_json=shipped.data.dataset_json, config_name=shipped.name,
              variant=shipped.model.variant, n_params=n_params,
              near_tie_share={r["name"]: round(t, 5) for r, t in zip(records, ties)},
              command=command_line(run, out, examples, num_examples, split,
                                   None if step == checkpoints.latest_step(run) else step,
                                   dataset_json, root))
  ref = os.path.join(examples, REFERENCE)
  write_reference(ref, records, labels, info)
  readme = os.path.join(examples, "README.md")
  with open(readme, "w") as fh:
    fh.write(examples_readme(info, records, labels, predictor.class_ids_of(shipped)))
  files = [r[s] for r in records for s in ("left", "right")]
  ex_size = sum(os.path.getsize(p) for p in files + [ref, readme])
  log(f"wrote {len(records)} example pairs to {examples} ({ex_size / 1e3:.0f} kB with "
      f"{REFERENCE} and README.md); near ties (top-2 log-probabilities within {LOW_MARGIN:g}): "
      f"{', '.join(f'{100 * t:.2f}%' for t in ties)} of the cells (the tests allow "
      f"{100 * (1 - TEST_MIN_AGREEMENT):.0f}% to differ)")
  for rec in records:
    if rec["camera"] is not None:
      log(f"  {rec['name']}: its camera differs from the checkpoint's; predict it with "
          f"--camera {camera_arg(rec['camera'])}")
  return dict(checkpoint=out, size_bytes=size, n_params=n_params, step=int(step),
              config_notes=notes, examples=files, reference=ref, readme=readme,
              examples_bytes=ex_size, seconds=time.perf_counter() - t0)


def _with_dataset(config, dataset_json: str):
  c = ml_collections.ConfigDict(config.to_dict())
  c.data.dataset_json = dataset_json
  return c


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments {argv[1:]}")
  if not FLAGS.checkpoint:
    raise app.UsageError("--checkpoint DIR is required (the run directory to ship)")
  if not (flags.FLAGS.is_parsed() and flags.FLAGS["verbosity"].present):
    logging.set_verbosity(logging.ERROR)          # Orbax logs every save and restore
  # A run that cannot be shipped raises a ShipError (a bad input): cli.run prints it as one
  # `ship_checkpoint.py: error: ...` line and exits 2.
  rep = ship(FLAGS.checkpoint, FLAGS.out, FLAGS.examples, num_examples=FLAGS.num_examples,
             split=FLAGS.split, step=FLAGS.step, dataset_json=FLAGS.dataset_json,
             overwrite=FLAGS.overwrite)
  print(f"done in {rep['seconds']:.1f} s; try it: python predict.py --checkpoint "
        f"{shown(rep['checkpoint'])} --left {shown(rep['examples'][0])} --right "
        f"{shown(rep['examples'][1])} --out out/shipped")
  return 0


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
