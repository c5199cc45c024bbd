"""Run identity: a study run is its resolved config minus the seed and the fields that do not
change training (`NEUTRAL`, and optional features that are off, `OPTIONAL`). It lives in
`<runs_root>/<variant>-<hash of that config>/ckpt_<seed>`, so two rows (or two studies) with
the same config share their runs (the data-amount 1.0 row is the ablation's `full`), and any
change, including a `--config.X=...` override, gives new directories: runs never collide.
"""
from __future__ import annotations

import base64
import hashlib
import json
import os

import ml_collections

from sbevnet_jax import config_lib

# Fields that do not change what a run computes (logging, I/O, parallelism of the reader),
# and the seed, which a run directory's name carries instead.
NEUTRAL = ("seed",) + config_lib.NEUTRAL_FIELDS
OPTIONAL = config_lib.OPTIONAL_FEATURES


def config_hash(config: ml_collections.ConfigDict) -> str:
  """The run identity: the first 6 bytes of sha1 over the config without seed, the `NEUTRAL`
  fields and the `OPTIONAL` features that are off, as 10 lowercase base32 characters (a-z,
  2-7; not hexadecimal, so that it never reads as a commit)."""
  d = json.loads(config.to_json())
  for path in NEUTRAL:
    config_lib.drop_path(d, path)
  for switch, (off, options) in OPTIONAL.items():
    if config_lib.get_path(d, switch, off) == off:
      for path in (switch,) + options:
        config_lib.drop_path(d, path)
  digest = hashlib.sha1(json.dumps(d, sort_keys=True).encode()).digest()
  return base64.b32encode(digest[:6]).decode().rstrip("=").lower()


def run_dir(runs_root: str, config: ml_collections.ConfigDict, seed: int) -> str:
  slug = str(config.model.variant).replace("+", "_")
  return os.path.join(runs_root, f"{slug}-{config_hash(config)}", f"ckpt_{seed}")
