"""Run directories and Orbax checkpoints.

A run directory `<workdir_root>/<config.name>/ckpt_<seed>/` holds

    config.json        the resolved config (`config.to_json()`); `load_config` rebuilds it
    checkpoints/<step>/  one Orbax step per save, three items:
        variables/     {'params', 'batch_stats'}: all that inference needs
        train/         {'opt_state', 'rng', 'step'}: the rest of the training state
        meta/          JSON: step, epoch, data position, seed, wall time ...

`variables` is its own item so that `restore_for_inference` reads nothing else, and so that a
run directory written by `save_for_inference` (no optimizer state) is a valid checkpoint for
`evaluate.py` and for `--config.init_from`.

Atomicity: Orbax writes a step into a `<step>.orbax-checkpoint-tmp-*` folder and renames it
when every item is complete, so a process killed during a save leaves only a temporary folder
that is ignored (and removed when the next manager opens the directory); the previous step
stays the latest good one.
"""
from __future__ import annotations

import json
import os
from typing import Any, Mapping

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp

CONFIG_FILE = "config.json"
CKPT_SUBDIR = "checkpoints"
ITEMS = ("variables", "train", "meta")


# ----------------------------------------------------------------------------- run dirs


def default_run_dir(config: ml_collections.ConfigDict) -> str:
  """`<workdir_root>/<name>/ckpt_<seed>`: several seeds side by side for the ensemble."""
  return os.path.join(config.workdir_root, config.name, f"ckpt_{config.seed}")


def checkpoint_dir(run_dir: str) -> str:
  return os.path.join(os.path.abspath(run_dir), CKPT_SUBDIR)


def _lists_to_tuples(x: Any) -> Any:
  if isinstance(x, dict):
    return {k: _lists_to_tuples(v) for k, v in x.items()}
  if isinstance(x, list):
    return tuple(_lists_to_tuples(v) for v in x)
  return x


def save_config(run_dir: str, config: ml_collections.ConfigDict) -> str:
  """Writes `run_dir/config.json` atomically (temp file + rename) and returns its path."""
  os.makedirs(run_dir, exist_ok=True)
  path = os.path.join(run_dir, CONFIG_FILE)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    f.write(config.to_json(indent=2, sort_keys=True))
  os.replace(tmp, path)
  return path


def load_config(run_dir: str) -> ml_collections.ConfigDict:
  """The resolved config saved in `run_dir/config.json` (JSON lists turned back into tuples)."""
  path = os.path.join(run_dir, CONFIG_FILE)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: no config.json; is {run_dir!r} a run directory written "
                            "by train.py or checkpoints.save_for_inference?")
  with open(path) as f:
    raw = json.load(f)
  return ml_collections.ConfigDict(_lists_to_tuples(raw))


# ----------------------------------------------------------------------------- managers


def make_manager(run_dir: str, *, keep: int | None = None,
                 read_only: bool = False) -> ocp.CheckpointManager:
  """An Orbax manager over `run_dir/checkpoints` keeping the last `keep` steps (None: all)."""
  options = ocp.CheckpointManagerOptions(
      max_to_keep=keep, create=not read_only, read_only=read_only,
      cleanup_tmp_directories=not read_only)
  return ocp.CheckpointManager(checkpoint_dir(run_dir), options=options, item_names=ITEMS)


def save(mngr: ocp.CheckpointManager, step: int, *, variables: Mapping, train: Mapping | None,
         meta: Mapping) -> bool:
  """Starts an asynchronous save of one step; `mngr.wait_until_finished()` completes it."""
  items = dict(variables=ocp.args.StandardSave(dict(variables)),
               meta=ocp.args.JsonSave(dict(meta, step=int(step))))
  if train is not None:
    items["train"] = ocp.args.StandardSave(dict(train))
  return mngr.save(int(step), args=ocp.args.Composite(**items), force=True)


def latest_step(run_dir: str) -> int | None:
  """The newest complete step in `run_dir/checkpoints` (None if there is none)."""
  if not os.path.isdir(checkpoint_dir(run_dir)):
    return None
  mngr = make_manager(run_dir, read_only=True)
  try:
    return mngr.latest_step()
  finally:
    mngr.close()


def _abstract(template: Any) -> Any:
  return jax.tree.map(ocp.utils.to_shape_dtype_struct, template)


def restore(mngr: ocp.CheckpointManager, step: int, *, variables: Any,
            train: Any) -> tuple[Any, Any, dict]:
  """Restores one training step onto the structure, shapes and shardings of the templates."""
  args = ocp.args.Composite(variables=ocp.args.StandardRestore(_abstract(variables)),
                            train=ocp.args.StandardRestore(_abstract(train)),
                            meta=ocp.args.JsonRestore())
  out = mngr.restore(int(step), args=args)
  return out["variables"], out["train"], dict(out["meta"])


# ----------------------------------------------------------------------------- inference


def _resolve_step(run_dir: str, step: int | None) -> int:
  ckpt = checkpoint_dir(run_dir)
  latest = latest_step(run_dir)
  if latest is None:
    raise FileNotFoundError(f"{ckpt}: no complete checkpoint (a run killed before its first "
                            "save, or not a run directory)")
  return latest if step is None else int(step)


def restore_variables(run_dir: str, step: int | None = None) -> tuple[dict, int]:
  """{'params', 'batch_stats'} of a step (default latest) as host numpy arrays, and the step.

  Reads the array metadata first, so a checkpoint written on any device topology (GPU, several
  hosts) restores on a single CPU.
  """
  step = _resolve_step(run_dir, step)
  path = os.path.join(checkpoint_dir(run_dir), str(step), "variables")
  meta = ocp.PyTreeCheckpointer().metadata(path)
  tree = getattr(meta, "item_metadata", meta)
  tree = getattr(tree, "tree", tree)
  restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
  mngr = make_manager(run_dir, read_only=True)
  try:
    out = mngr.restore(step, args=ocp.args.Composite(
        variables=ocp.args.PyTreeRestore(restore_args=restore_args)))
  finally:
    mngr.close()
  variables = dict(out["variables"])
  variables.setdefault("batch_stats", {})
  return variables, step


def save_for_inference(run_dir: str, config: ml_collections.ConfigDict, variables: Mapping,
                       step: int = 0) -> str:
  """Writes a run directory (config.json + a variables-only checkpoint) that evaluate.py reads.

  Used for converted weights (e.g. the authors' PyTorch checkpoints). Returns `run_dir`.
  """
  missing = {"params", "batch_stats"} - set(variables)
  if missing:
    raise ValueError(f"save_for_inference({run_dir!r}): variables lack {sorted(missing)}; "
                     "expected {'params': ..., 'batch_stats': ...}")
  save_config(run_dir, config)
  host = jax.tree.map(np.asarray, {"params": variables["params"],
                                   "batch_stats": variables["batch_stats"]})
  mngr = make_manager(run_dir)
  try:
    save(mngr, step, variables=host, train=None, meta={"source": "save_for_inference"})
    mngr.wait_until_finished()
  finally:
    mngr.close()
  return run_dir


def restore_for_inference(run_dir: str, step: int | None = None
                          ) -> tuple[ml_collections.ConfigDict, dict]:
  """(config, {'params', 'batch_stats'}) of `run_dir` at `step` (default: the latest)."""
  config = load_config(run_dir)
  variables, _ = restore_variables(run_dir, step)
  return config, jax.tree.map(jax.numpy.asarray, variables)
