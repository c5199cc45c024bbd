"""Devices, meshes and multi-host start-up: where a global batch and the replicated state live.

One 1-axis `('data',)` mesh over every device of every process. Batches are sharded along
their first axis (`NamedSharding(mesh, P('data'))`); states and variables are replicated
(`P()`). Each process holds its own rows of a global batch (`shard_batch`); XLA then computes
batch statistics and gradients over the global batch, so 1 device, N devices and N processes
give the same step. Used by training (`training`) and evaluation (`eval_lib`) alike.

Multi-host: `maybe_initialize_distributed()` calls `jax.distributed.initialize` from
JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, or lets JAX detect a cluster
(SLURM, ...) when SBEVNET_DISTRIBUTED=auto is set.
"""
from __future__ import annotations

import collections
import os
from collections.abc import Hashable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from sbevnet_jax import errors, host_malloc


class ShardingError(errors.UserInputError):
  """A batch size the devices cannot split (the message names the nearest ones that work)."""


def make_mesh(devices: Sequence[Any] | None = None) -> Mesh:
  """A 1-axis ('data',) mesh over all devices of all processes."""
  devices = jax.devices() if devices is None else list(devices)
  return Mesh(np.asarray(devices), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P("data"))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def check_divisible(batch_size: int, mesh: Mesh, field: str) -> None:
  """Refuses a global batch the mesh (and the processes) cannot split evenly, naming the
  config field and the nearest batch sizes that work."""
  n = mesh.size
  if batch_size <= 0:
    raise ShardingError(f"{field}={batch_size}: must be a positive number of samples")
  if batch_size % n or batch_size % jax.process_count():
    lo, hi = (batch_size // n) * n, (batch_size // n + 1) * n
    options = " or ".join(str(v) for v in (lo, hi) if v > 0)
    raise ShardingError(f"{field}={batch_size} is not divisible by the {n} devices of the data "
                        f"mesh; use {options} (or fewer devices)")


def abstract_batch(sample: Mapping[str, Any], global_batch: int, mesh: Mesh) -> dict:
  """ShapeDtypeStructs of a global batch of `sample`s, sharded along the batch axis."""
  sharding = batch_sharding(mesh)
  return {k: jax.ShapeDtypeStruct((global_batch,) + np.shape(v), np.asarray(v).dtype,
                                  sharding=sharding) for k, v in sample.items()}


def put_replicated(tree: Any, mesh: Mesh) -> Any:
  """Host values (identical on every process) -> arrays replicated over the mesh."""
  sharding = replicated(mesh)

  def put(x):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

  return jax.tree.map(put, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
  """`tree` replicated over `mesh`: arrays already replicated there are kept as they are
  (a training state's variables), anything else goes through `put_replicated`."""
  want = replicated(mesh)

  def ok(x):
    return isinstance(x, jax.Array) and x.sharding.is_equivalent_to(want, x.ndim)

  if all(ok(x) for x in jax.tree.leaves(tree)):
    return tree
  return put_replicated(jax.device_get(tree), mesh)


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict:
  """This process's rows of a global batch -> global arrays sharded along the batch axis."""
  sharding = batch_sharding(mesh)
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
          for k, v in batch.items()}


# Compiled programs kept for the life of the process, so that the runs of a study (seeds of one
# row) and repeated trainings in one process reuse them instead of tracing, lowering and
# loading again; the oldest is dropped beyond `_KEEP`.
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
_KEEP = 4


def _signature(args) -> tuple:
  """The tree, shapes, dtypes and shardings of `args`: what a compiled program is called with."""
  leaves, tree = jax.tree.flatten(args)
  return tree, tuple((tuple(np.shape(x)), str(getattr(x, "dtype", type(x))),
                      getattr(x, "sharding", None)) for x in leaves)


def aot_compile(jitted, *args, opt_level: int = -1, key: Hashable = None):
  """`jitted.lower(*args).compile()`: compiled exactly once, for these shapes and shardings.

  `opt_level` >= 0 sets XLA's backend optimisation level for this function only (0 compiles
  the CPU code several times faster and runs it somewhat slower: right for run-once init;
  -1 keeps XLA's default).
  `key` (hashable) names what `jitted` computes apart from its arguments (the model, the
  config but its seed, ...): a later call with an equal key, options and argument signature
  returns the program compiled then, the same executable, so no result can differ.
  """
  memo = None if key is None else (key, opt_level, _signature(args))
  try:
    hash(memo)
  except TypeError:                    # a model or argument that cannot be a key: no reuse
    memo = None
  if memo is not None and memo in _PROGRAMS:
    _PROGRAMS.move_to_end(memo)
    return _PROGRAMS[memo]
  options = None if opt_level < 0 else {"xla_backend_optimization_level": int(opt_level)}
  compiled = jitted.lower(*args).compile(compiler_options=options)
  host_malloc.release_freed_heap()
  if memo is not None:
    _PROGRAMS[memo] = compiled
    while len(_PROGRAMS) > _KEEP:
      _PROGRAMS.popitem(last=False)
  return compiled


def maybe_initialize_distributed() -> bool:
  """Starts `jax.distributed` for a multi-host run (one process per host); a no-op otherwise.

  - JAX_COORDINATOR_ADDRESS set: JAX_NUM_PROCESSES and JAX_PROCESS_ID must be set too.
  - SBEVNET_DISTRIBUTED=auto: `jax.distributed.initialize()` without arguments, so JAX reads
    the cluster from its environment (SLURM, Open MPI, Cloud TPU, ...).
  Returns True when it initialised.
  """
  if jax.distributed.is_initialized():
    return False
  addr = os.environ.get("JAX_COORDINATOR_ADDRESS")
  if addr:
    try:
      n, pid = int(os.environ["JAX_NUM_PROCESSES"]), int(os.environ["JAX_PROCESS_ID"])
    except KeyError as e:
      raise RuntimeError(f"JAX_COORDINATOR_ADDRESS={addr} is set but {e.args[0]} is not; set "
                         "JAX_NUM_PROCESSES and JAX_PROCESS_ID too") from None
    jax.distributed.initialize(addr, num_processes=n, process_id=pid)
    return True
  if os.environ.get("SBEVNET_DISTRIBUTED", "").lower() == "auto":
    jax.distributed.initialize()
    return True
  return False


def barrier(name: str) -> None:
  """Waits for every process (a no-op with one)."""
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices(name)


def is_main_process() -> bool:
  return jax.process_index() == 0
