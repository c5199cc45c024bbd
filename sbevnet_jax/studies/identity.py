"""Run identity: a study run is its resolved config minus the seed and the fields that do not
change training (`NEUTRAL`, and optional features that are off, `OPTIONAL`). It lives in
`<runs_root>/<variant>-<hash of that config>/ckpt_<seed>`, so two rows (or two studies) with
the same config share their runs (the data-amount 1.0 row is the ablation's `full`), and any
change, including a `--config.X=...` override, gives new directories: runs never collide.
"""
from __future__ import annotations

import base64
import copy
import hashlib
import json
import os
from collections.abc import Mapping
from typing import Any

import ml_collections

from sbevnet_jax import config_lib

# Fields that do not change what a run computes (logging, I/O, parallelism of the reader),
# and the seed, which a run directory's name carries instead.
NEUTRAL = ("seed",) + config_lib.NEUTRAL_FIELDS
OPTIONAL = config_lib.OPTIONAL_FEATURES


def apply_overrides(config: ml_collections.ConfigDict,
                    overrides: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """A copy of `config` with dotted-path overrides; an unknown path is an error."""
  out = ml_collections.ConfigDict(copy.deepcopy(config.to_dict()))
  for path, value in overrides.items():
    *parents, leaf = path.split(".")
    node = out
    for p in parents:
      if p not in node:
        raise KeyError(f"study override {path!r}: config has no section {p!r}")
      node = node[p]
    if leaf not in node:
      raise KeyError(f"study override {path!r}: config has no field {leaf!r}")
    node[leaf] = value
  return out


def _drop(d: dict, path: str) -> None:
  *parents, leaf = path.split(".")
  for p in parents:
    d = d.get(p, {})
  d.pop(leaf, None)


def _get_path(d: dict, path: str, default=None):
  for p in path.split("."):
    if not isinstance(d, dict) or p not in d:
      return default
    d = d[p]
  return d


def config_hash(config: ml_collections.ConfigDict) -> str:
  """The run identity: the first 6 bytes of sha1 over the config without seed, the `NEUTRAL`
  fields and the `OPTIONAL` features that are off, as 10 lowercase base32 characters (a-z,
  2-7; not hexadecimal, so that it never reads as a commit)."""
  d = json.loads(config.to_json())
  for path in NEUTRAL:
    _drop(d, path)
  for switch, (off, options) in OPTIONAL.items():
    if _get_path(d, switch, off) == off:
      for path in (switch,) + options:
        _drop(d, path)
  digest = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).digest()
  return base64.b32encode(digest[:6]).decode().rstrip("=").lower()


def run_dir(runs_root: str, config: ml_collections.ConfigDict, seed: int) -> str:
  slug = str(config.model.variant).replace("+", "_")
  return os.path.join(runs_root, f"{slug}-{config_hash(config)}", f"ckpt_{seed}")


def with_seed(config: ml_collections.ConfigDict, seed: int) -> ml_collections.ConfigDict:
  return apply_overrides(config, {"seed": int(seed)})


def uses_stereo(config) -> bool:
  return str(config.model.variant) not in ("ipm_unet",)

