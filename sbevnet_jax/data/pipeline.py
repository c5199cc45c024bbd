"""Grain input pipelines over a random-access source (e.g. `AuthorsDataset`).

Train: each process takes its shard of the (optionally subsetted) split, every epoch is a fresh
seeded permutation of that shard, cut into `steps_per_epoch = len(shard) // batch_size` full
batches (drop remainder, per epoch, so every batch has the same shape and no batch straddles
two epochs). Eval: no shuffling; each process's shard is padded to the same number of full
batches, padding samples are zeros with `index = -1`, and the batch's `valid` [B] bool marks
the real ones, so no test sample is dropped and every process runs the same number of steps.

Both return a `grain.IterDataset`; `iter(ds)` gives a `grain.DatasetIterator` whose
`get_state()` / `set_state(state)` checkpoint the position: a resumed run sees exactly the
batches it would have seen. Worker processes (`num_workers > 0`) give the same batches as
in-process reading. The order depends only on (seed, epoch, process index, process count).

Batches are dicts of stacked numpy arrays with the keys of `authors_format.SAMPLE_KEYS`
(+ `disparity` when the dataset has it, + `valid` for eval). Cameras travel as `cam` and
`ipm_m` per sample; the model builds (and caches) its sampling tables from them.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import grain
import numpy as np


def _process(shard_index: int | None, shard_count: int | None) -> tuple[int, int]:
  if shard_index is None or shard_count is None:
    import jax  # only for the multi-host defaults
    shard_index = jax.process_index() if shard_index is None else shard_index
    shard_count = jax.process_count() if shard_count is None else shard_count
  if not 0 <= shard_index < shard_count:
    raise ValueError(f"shard_index {shard_index} not in [0, {shard_count})")
  return int(shard_index), int(shard_count)


def subset_indices(n: int, fraction: float, seed: int) -> np.ndarray:
  """A seeded subset of round(n * fraction) indices of [0, n), sorted (the paper's data-amount
  study); all of them for fraction >= 1."""
  if fraction >= 1.0:
    return np.arange(n)
  if fraction <= 0:
    raise ValueError(f"fraction must be in (0, 1], got {fraction}")
  k = max(1, int(round(n * fraction)))
  return np.sort(np.random.default_rng([seed, 7919]).permutation(n)[:k])


class _TrainElement:
  """Element k of the train stream -> a decoded sample (picklable, for grain workers)."""

  def __init__(self, source, indices: np.ndarray, seed: tuple, per_epoch: int):
    self.source, self.indices, self.seed, self.per_epoch = source, indices, seed, per_epoch
    self._perm_epoch, self._perm = -1, None

  def sample_index(self, k: int) -> int:
    epoch, pos = divmod(int(k), self.per_epoch)
    if epoch != self._perm_epoch:
      self._perm = np.random.default_rng([*self.seed, epoch]).permutation(len(self.indices))
      self._perm_epoch = epoch
    return int(self.indices[self._perm[pos]])

  def __call__(self, k):
    return self.source[self.sample_index(k)]


class _EvalElement:
  """Element k of a process's padded eval stream -> sample + `valid`."""

  def __init__(self, source, indices: np.ndarray, template: dict):
    self.source, self.indices = source, indices
    self.padding = {k: np.zeros_like(v) for k, v in template.items()}
    self.padding["index"] = np.int32(-1)

  def __call__(self, k):
    k = int(k)
    if k < len(self.indices):
      s = dict(self.source[int(self.indices[k])])
      s["valid"] = np.bool_(True)
    else:
      s = dict(self.padding)
      s["valid"] = np.bool_(False)
    return s


def _absl_flags_parsed(*_):
  """Grain reads absl flags; outside an absl app (tests, notebooks) mark them parsed."""
  from absl import flags
  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()


def _finish(ds: grain.MapDataset, num_workers: int, prefetch: int, read_threads: int):
  it = ds.to_iter_dataset(grain.ReadOptions(num_threads=read_threads,
                                            prefetch_buffer_size=max(1, prefetch)))
  if num_workers > 0:
    _absl_flags_parsed()
    it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers,
                                                     per_worker_buffer_size=max(1, prefetch)),
                        worker_init_fn=_absl_flags_parsed)
  return it


def train_shard(n: int, *, batch_size: int, seed: int = 0, fraction: float = 1.0,
                shard_index: int | None = None, shard_count: int | None = None) -> np.ndarray:
  """Sample indices this process trains on."""
  p, count = _process(shard_index, shard_count)
  shard = subset_indices(n, fraction, seed)[p::count]
  if len(shard) < batch_size:
    raise ValueError(f"process {p}/{count} has {len(shard)} train samples, fewer than "
                     f"batch_size {batch_size}: no full batch")
  return shard


def steps_per_epoch(n: int, *, batch_size: int, fraction: float = 1.0, seed: int = 0,
                    shard_index: int | None = None, shard_count: int | None = None) -> int:
  return len(train_shard(n, batch_size=batch_size, seed=seed, fraction=fraction,
                         shard_index=shard_index, shard_count=shard_count)) // batch_size


def train_dataset(source: Any, *, batch_size: int, seed: int = 0, num_epochs: int | None = None,
                  fraction: float = 1.0, num_workers: int = 0, prefetch: int = 2,
                  read_threads: int = 0, shard_index: int | None = None,
                  shard_count: int | None = None) -> grain.IterDataset:
  """Shuffled, drop-remainder training batches.

  Args:
    source: random-access source (`len`, `__getitem__` -> sample dict), picklable for workers.
    num_epochs: None repeats (practically) forever.
    fraction: train on a seeded subset of this fraction of the split.
    shard_index, shard_count: this process's shard (default jax.process_index/count()).
  """
  shard = train_shard(len(source), batch_size=batch_size, seed=seed, fraction=fraction,
                      shard_index=shard_index, shard_count=shard_count)
  per_epoch = (len(shard) // batch_size) * batch_size
  epochs = num_epochs if num_epochs is not None else 2 ** 40 // max(1, per_epoch)
  p, count = _process(shard_index, shard_count)
  ds = grain.MapDataset.range(epochs * per_epoch)
  ds = ds.map(_TrainElement(source, shard, (int(seed), p, count), per_epoch))
  ds = ds.batch(batch_size, drop_remainder=True)
  return _finish(ds, num_workers, prefetch, read_threads)


def eval_dataset(source: Any, *, batch_size: int, num_workers: int = 0, prefetch: int = 2,
                 read_threads: int = 0, shard_index: int | None = None,
                 shard_count: int | None = None) -> grain.IterDataset:
  """Every sample once, in order, in full batches padded with `valid = False` samples."""
  p, count = _process(shard_index, shard_count)
  n = len(source)
  if n == 0:
    raise ValueError("eval split is empty")
  local = np.arange(n)[p::count]
  per_process = math.ceil(n / count)
  padded = math.ceil(per_process / batch_size) * batch_size
  ds = grain.MapDataset.range(padded).map(_EvalElement(source, local, source[0]))
  ds = ds.batch(batch_size)
  return _finish(ds, num_workers, prefetch, read_threads)


def num_eval_batches(n: int, *, batch_size: int, shard_count: int = 1) -> int:
  return math.ceil(math.ceil(n / shard_count) / batch_size)


def from_config(config: Any, split: str, *, train: bool | None = None,
                shard_index: int | None = None, shard_count: int | None = None,
                num_epochs: int | None = None) -> grain.IterDataset:
  """The configured pipeline: AuthorsDataset over config.data.dataset_json (rendered first
  when synthetic and missing, see `synthetic.ensure_dataset`), train or eval batches."""
  from sbevnet_jax.data import authors_format
  from sbevnet_jax.data.synthetic import writer
  writer.ensure_dataset(config)
  src = authors_format.AuthorsDataset.from_config(config, split)
  train = (split == "train") if train is None else train
  common = dict(num_workers=int(config.data.num_workers), prefetch=int(config.data.prefetch),
                shard_index=shard_index, shard_count=shard_count)
  if train:
    return train_dataset(src, batch_size=int(config.optim.batch_size), seed=int(config.seed),
                         num_epochs=num_epochs, fraction=float(config.get("train_fraction", 1.0)),
                         **common)
  return eval_dataset(src, batch_size=int(config.eval.batch_size), **common)


def stack_samples(samples: Sequence[dict]) -> dict:
  """Stacks sample dicts into a batch (what grain's batch does), for tests and tools."""
  return {k: np.stack([s[k] for s in samples]) for k in samples[0]}
