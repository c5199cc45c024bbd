"""The authors' PyTorch state_dict <-> our Flax variables (numpy only; torch is not needed).

Flax module names mirror the reference's state_dict prefixes, so a Flax leaf at path
`(collection, m1, m2, ..., leaf)` is the torch entry `m1.m2....<torch leaf>` with
  conv `kernel` -> `weight` (transposed), `bias` -> `bias`;
  BatchNorm `scale` -> `weight`, `bias` -> `bias`, batch_stats `mean` / `var` ->
  `running_mean` / `running_var` (`num_batches_tracked` is not used in eval mode).
Kernel layouts: Conv2d (out, in, kh, kw) -> (kh, kw, in, out); Conv3d (out, in, kd, kh, kw)
-> (kd, kh, kw, in, out); ConvTranspose2d (in, out, kh, kw) -> (kh, kw, in, out).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from flax import traverse_util

_BN_LEAVES = {"scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}


def torch_name(path: tuple, is_bn: bool) -> str:
  """Reference state_dict name of the Flax leaf at `path` (collection first)."""
  *mods, leaf = path[1:]
  if is_bn:
    return ".".join(mods) + "." + _BN_LEAVES[leaf]
  return ".".join(mods) + "." + {"kernel": "weight", "bias": "bias"}[leaf]


def _to_flax(name: str, arr: np.ndarray) -> np.ndarray:
  if arr.ndim == 5:
    return arr.transpose(2, 3, 4, 1, 0)
  if arr.ndim == 4:
    if ".up_sample_" in name:
      return arr.transpose(2, 3, 0, 1)
    return arr.transpose(2, 3, 1, 0)
  return arr


def _to_torch(name: str, arr: np.ndarray) -> np.ndarray:
  if arr.ndim == 5:
    return arr.transpose(4, 3, 0, 1, 2)
  if arr.ndim == 4:
    if ".up_sample_" in name:
      return arr.transpose(2, 3, 0, 1)
    return arr.transpose(3, 2, 0, 1)
  return arr


def _leaves(template: Mapping) -> dict:
  """{flax path: (torch name, shape)} for every leaf of a {'params', 'batch_stats'} tree."""
  flat = traverse_util.flatten_dict({k: template[k] for k in ("params", "batch_stats")
                                     if k in template})
  bn_modules = {p[1:-1] for p in flat if p[0] == "batch_stats"}
  return {p: (torch_name(p, p[1:-1] in bn_modules), np.shape(v)) for p, v in flat.items()}


def clean_state_dict(state: Mapping[str, np.ndarray]) -> dict:
  """Accepts a bare state_dict or one nested under a key; strips `module.` prefixes."""
  for key in ("state_dict", "model_state_dict", "model", "network", "net"):
    if key in state and isinstance(state[key], Mapping):
      state = state[key]
  out = {}
  for k, v in state.items():
    while k.startswith("module."):
      k = k[len("module."):]
    if k.startswith("network."):
      k = k[len("network."):]
    out[k] = np.asarray(v)
  return out


def torch_to_flax(state: Mapping[str, np.ndarray], template: Mapping) -> dict:
  """Converts a reference state_dict to Flax variables shaped like `template`.

  Raises ValueError listing the first offenders when a name is missing, unexpected, or has
  the wrong shape (i.e. the state_dict is of another architecture or configuration).
  """
  state = clean_state_dict(state)
  leaves = _leaves(template)
  wanted = {name for name, _ in leaves.values()}
  missing = sorted(wanted - set(state))
  unexpected = sorted(k for k in set(state) - wanted if not k.endswith("num_batches_tracked"))
  bad_shape = []
  flat = {}
  for path, (name, shape) in leaves.items():
    if name not in state:
      continue
    arr = _to_flax(name, state[name])
    if arr.shape != tuple(shape):
      bad_shape.append(f"{name}: got {tuple(state[name].shape)}, the model needs "
                       f"{tuple(_to_torch(name, np.zeros(shape)).shape)}")
      continue
    flat[path] = arr.astype(np.float32)
  if missing or unexpected or bad_shape:
    parts = []
    for label, items in (("missing", missing), ("unexpected", unexpected),
                         ("wrong shape", bad_shape)):
      if items:
        parts.append(f"{len(items)} {label}: " + "; ".join(items[:5]) +
                     (" ..." if len(items) > 5 else ""))
    raise ValueError("state_dict does not match this model configuration ("
                     + " | ".join(parts) + ")")
  return traverse_util.unflatten_dict(flat)


def flax_to_torch(variables: Mapping) -> dict:
  """Inverse of `torch_to_flax` (numpy arrays in PyTorch layout and names)."""
  flat = traverse_util.flatten_dict({k: variables[k] for k in ("params", "batch_stats")
                                     if k in variables})
  leaves = _leaves(variables)
  return {leaves[p][0]: _to_torch(leaves[p][0], np.asarray(v)) for p, v in flat.items()}
