"""The input pipeline (grain): the one place batches are made, for training, evaluation, the
benchmarks and the studies.

Sources: `open_split(config, split)` is the authors'-layout reader over
`config.data.dataset_json` (rendered first for the synthetic default, see
`synthetic.writer.ensure_dataset`), a random-access `grain`-style source.

Training (`train_dataset`): a `grain.MapDataset` over the global element stream. The subset
(`subset_indices`, the paper's data-amount study) is drawn with `data.subset_seed` (default
0), independent of `config.seed`, so every seed of an ensemble at one `train_fraction` trains
on the same samples and a smaller fraction's subset lies inside a larger one's. Epoch e is the
permutation `default_rng([config.seed, e])` of the subset, cut into global batches of
`optim.batch_size` (the remainder dropped, so every batch has the same shape and none
straddles two epochs). Process p of P loads rows [p*B/P, (p+1)*B/P) of each global batch, so
1 and N processes see the same global batches. The order is a function of (seed, subset, step)
only.

Evaluation (`eval_dataset`): every sample once, in order; each process takes its shard,
padded to the same number of full batches with zero samples marked `valid = False`.

Workers: `data.num_workers` grain worker processes (`mp_prefetch`; 0 reads in-process with
`data.read_threads` threads), `data.prefetch` batches ahead. Workers give the same batches
as in-process reading.

Resume: the iterator's grain state (`iterator.get_state()`, JSON) is saved in every
checkpoint with the worker count (`train_state_record`); `train_iterator` restores it, or,
when the worker count changed or the checkpoint has none, starts the stream at the resumed
step. Either way a resumed run sees exactly the batches an uninterrupted one would.

Batches are dicts of stacked numpy arrays with every key of a decoded sample
(`authors_format.SAMPLE_KEYS`, plus `disparity` and the other optional keys a dataset lists),
plus `valid` [B] bool for evaluation.
"""
from __future__ import annotations

import math
import os
from typing import Any, Iterator, Sequence

from absl import flags
import grain
import jax
import numpy as np

from sbevnet_jax import errors, sharding
from sbevnet_jax.data import authors_format, proxy_disparity
from sbevnet_jax.data.synthetic import writer


# ----------------------------------------------------------------------------- sources


def ensure_dataset(config: Any) -> str:
  """The dataset.json path; renders the synthetic dataset first when it is missing and
  `data.generate_if_missing` is set (process 0 renders, the others wait)."""
  path = config.data.dataset_json
  if not path:
    raise errors.ConfigError("config.data.dataset_json is empty: pass "
                             "--config.data.dataset_json=PATH/dataset.json")
  if config.data.get("generate_if_missing", False):
    if sharding.is_main_process():
      writer.ensure_dataset(config)
    sharding.barrier("dataset")
  if not os.path.exists(path):
    raise errors.InputFileError(
        f"config.data.dataset_json={path!r} does not exist. Download the authors' data "
        "(https://huggingface.co/datasets/divamgupta/sbevnet_data) and unzip it so that this "
        f"file exists (e.g. datasets/{config.name}/dataset.json), or pass "
        "--config.data.dataset_json=/path/to/dataset.json; docs/data.md describes the layout.")
  writer.check_geometry_matches(path, config.geometry)
  ensure_disparity_key(config)
  return path


def ensure_disparity_key(config: Any) -> None:
  """The training split lists the key the disparity loss reads (`loss.disparity_key`, when
  `loss.disparity_weight > 0`). `proxy_disparity` is computed on first use for a dataset the
  config renders itself (`data.generate_if_missing`: the synthetic towns; process 0 computes,
  the others wait); any other missing key is refused, naming it and the tool that makes it."""
  key = str(config.loss.get("disparity_key", "disparity")) if "loss" in config else "disparity"
  if key == "disparity" or not float(config.loss.get("disparity_weight", 0.0)):
    return
  path = config.data.dataset_json
  if proxy_disparity.has_proxy(path):
    return
  if key == proxy_disparity.KEY and config.data.get("generate_if_missing", False):
    if sharding.is_main_process():
      proxy_disparity.ensure_for_config(config)
    sharding.barrier("proxy_disparity")
    if proxy_disparity.has_proxy(path):
      return
  raise errors.ConfigError(
      f"config.loss.disparity_key={key!r}, but the train split of {path} lists no {key!r}; "
      f"make it with `python -m sbevnet_jax.data.proxy_disparity --dataset_json {path}` "
      "(add --config=CONFIG for its image size and disparity range), or train on the ground "
      "truth (--config.loss.disparity_key=disparity)")


def open_split(config: Any, split: str) -> authors_format.AuthorsDataset:
  """The configured dataset's split as a random-access source (sample dicts), after the fast
  pass over every file it lists (`AuthorsDataset.check_files`: present, non-empty, readable),
  so a missing file stops a run before it starts (a DatasetError naming it)."""
  ensure_dataset(config)
  source = authors_format.AuthorsDataset.from_config(config, split)
  source.check_files()
  return source


class Subset:
  """`source` restricted to `indices` (random access, picklable for grain workers)."""

  def __init__(self, source: Any, indices: Sequence[int]):
    self.source, self.indices = source, np.asarray(indices, np.int64)

  def __len__(self) -> int:
    return len(self.indices)

  def __getitem__(self, i: int) -> dict:
    return self.source[int(self.indices[int(i)])]


def subset_indices(n: int, fraction: float, seed: int = 0) -> np.ndarray:
  """Sorted indices of a seeded subset (`round(fraction * n)`, at least 1) of a split of n.

  The subset of a smaller fraction is contained in a larger one's (same seed), and fraction
  1.0 is the whole split in order.
  """
  if not 0.0 < fraction <= 1.0:
    raise errors.ConfigError(f"config.train_fraction={fraction}: must be in (0, 1]")
  k = max(1, int(round(fraction * n)))
  return np.sort(np.random.default_rng(seed).permutation(n)[:k])


def train_subset(config: Any, n: int) -> np.ndarray:
  """The training subset of a split of size n under `config` (`train_fraction`,
  `data.subset_seed`)."""
  return subset_indices(n, float(config.get("train_fraction", 1.0)),
                        int(config.data.get("subset_seed", 0)))


# ----------------------------------------------------------------------------- elements


class _TrainElement:
  """Local element j of process p's stream -> a decoded sample (picklable, for workers).

  Local element j is row r = j % L of the process's share of global batch s = j // L, i.e.
  global element k = s * B + p * L + r; k lies in epoch k // (steps * B) at position
  k % (steps * B) of that epoch's permutation.
  """

  def __init__(self, source, indices: np.ndarray, seed: int, global_batch: int, local: int,
               offset: int, steps_per_epoch: int):
    self.source, self.indices, self.seed = source, np.asarray(indices), int(seed)
    self.global_batch, self.local, self.offset = global_batch, local, offset
    self.per_epoch = steps_per_epoch * global_batch
    self._epoch, self._perm = -1, None

  def global_index(self, j: int) -> int:
    s, r = divmod(int(j), self.local)
    return s * self.global_batch + self.offset + r

  def sample_index(self, j: int) -> int:
    epoch, pos = divmod(self.global_index(j), self.per_epoch)
    if epoch != self._epoch:
      self._perm = np.random.default_rng([self.seed, epoch]).permutation(len(self.indices))
      self._epoch = epoch
    return int(self.indices[self._perm[pos]])

  def __call__(self, j):
    return self.source[self.sample_index(j)]


class _EvalElement:
  """Element k of a process's padded eval stream -> sample + `valid`."""

  def __init__(self, source, indices: np.ndarray, template: dict):
    self.source, self.indices = source, np.asarray(indices)
    self.padding = {k: np.zeros_like(v) for k, v in template.items()}
    if "index" in self.padding:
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
  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()


def _finish(ds: grain.MapDataset, num_workers: int, prefetch: int,
            read_threads: int) -> grain.IterDataset:
  it = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(1, int(read_threads)),
                                            prefetch_buffer_size=max(1, int(prefetch))))
  if num_workers > 0:
    _absl_flags_parsed()
    it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=int(num_workers),
                                                     per_worker_buffer_size=max(1, prefetch)),
                        worker_init_fn=_absl_flags_parsed)
  return it


# ----------------------------------------------------------------------------- training


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
  if process_index is None or process_count is None:
    process_index = jax.process_index() if process_index is None else process_index
    process_count = jax.process_count() if process_count is None else process_count
  if not 0 <= process_index < process_count:
    raise ValueError(f"process_index {process_index} not in [0, {process_count})")
  return int(process_index), int(process_count)


def steps_per_epoch(n_samples: int, global_batch: int) -> int:
  """Full global batches per epoch of `n_samples` (the remainder is dropped)."""
  if global_batch <= 0:
    raise errors.ConfigError(f"config.optim.batch_size={global_batch}: must be a positive "
                             "number of samples")
  steps = n_samples // global_batch
  if steps == 0:
    raise errors.ConfigError(f"{n_samples} training samples make no batch of "
                             f"config.optim.batch_size={global_batch}; lower the batch size or "
                             "raise config.train_fraction")
  return steps


def train_dataset(source: Any, *, global_batch: int, seed: int, num_steps: int,
                  indices: np.ndarray | None = None, start_step: int = 0, num_workers: int = 0,
                  prefetch: int = 2, read_threads: int = 2, process_index: int | None = None,
                  process_count: int | None = None) -> grain.IterDataset:
  """This process's rows of the global training batches of steps [start_step, num_steps).

  Args:
    source: random-access source (`len`, `__getitem__` -> sample dict), picklable for workers.
    global_batch: samples per step over all processes (divisible by the process count).
    seed: the permutation seed (config.seed).
    num_steps: the length of the run in steps (epochs follow each other).
    indices: the subset of `source` to train on (default all; see `subset_indices`).
    start_step: the first step to yield (a resumed run).
  """
  p, count = _process(process_index, process_count)
  if global_batch % count:
    raise ValueError(f"config.optim.batch_size={global_batch} is not divisible by the {count} "
                     "processes")
  indices = np.arange(len(source)) if indices is None else np.asarray(indices)
  local = global_batch // count
  spe = steps_per_epoch(len(indices), global_batch)
  element = _TrainElement(source, indices, seed, global_batch, local, p * local, spe)
  ds = grain.MapDataset.range(int(num_steps) * local).map(element)
  ds = ds.batch(local, drop_remainder=True)
  if start_step:
    ds = ds[int(start_step):]
  return _finish(ds, num_workers, prefetch, read_threads)


def train_state_record(iterator: Any, num_workers: int, step: int) -> dict:
  """What a checkpoint stores of the data position: grain's iterator state (JSON), the worker
  count it belongs to and the step it stands before."""
  return {"grain_state": iterator.get_state(), "num_workers": int(num_workers),
          "step": int(step)}


def train_iterator(config: Any, source: Any, *, num_steps: int, start_step: int = 0,
                   record: dict | None = None, process_index: int | None = None,
                   process_count: int | None = None) -> tuple[Iterator[dict], str]:
  """(iterator over local batches from `start_step`, how it was positioned).

  With a `record` of the same worker count and step, grain's saved state is restored;
  otherwise the stream starts at `start_step` (the same batches).
  """
  d = config.data
  workers = int(d.get("num_workers", 0))
  restore = (record is not None and record.get("grain_state") is not None
             and int(record.get("num_workers", -1)) == workers
             and int(record.get("step", -1)) == int(start_step))
  ds = train_dataset(source, global_batch=int(config.optim.batch_size), seed=int(config.seed),
                     num_steps=num_steps, indices=train_subset(config, len(source)),
                     start_step=0 if restore else start_step, num_workers=workers,
                     prefetch=int(d.get("prefetch", 2)),
                     read_threads=int(d.get("read_threads", 2)),
                     process_index=process_index, process_count=process_count)
  it = iter(ds)
  if restore:
    it.set_state(record["grain_state"])
    return it, "grain iterator state restored"
  return it, f"data stream started at step {start_step}"


# ----------------------------------------------------------------------------- evaluation


def eval_dataset(source: Any, *, batch_size: int, num_workers: int = 0, prefetch: int = 2,
                 read_threads: int = 2, limit: int | None = None,
                 process_index: int | None = None,
                 process_count: int | None = None) -> grain.IterDataset:
  """Every sample once (the first `limit` when given), in order, in full local batches padded
  with `valid = False` samples."""
  p, count = _process(process_index, process_count)
  n = len(source) if not limit else min(int(limit), len(source))
  if n == 0:
    raise ValueError("eval split is empty")
  local = np.arange(n)[p::count]
  padded = num_eval_batches(n, batch_size=batch_size, process_count=count) * batch_size
  ds = grain.MapDataset.range(padded).map(_EvalElement(source, local, source[0]))
  ds = ds.batch(batch_size)
  return _finish(ds, num_workers, prefetch, read_threads)


def num_eval_batches(n: int, *, batch_size: int, process_count: int = 1) -> int:
  return math.ceil(math.ceil(n / process_count) / batch_size)


def eval_batches(config: Any, source: Any, batch_size: int,
                 limit: int | None = None) -> tuple[grain.IterDataset, int]:
  """(configured eval batches of `source`, number of batches)."""
  d = config.data
  n = len(source) if not limit else min(int(limit), len(source))
  ds = eval_dataset(source, batch_size=batch_size, num_workers=int(d.get("num_workers", 0)),
                    prefetch=int(d.get("prefetch", 2)), read_threads=int(d.get("read_threads", 2)),
                    limit=limit)
  return ds, num_eval_batches(n, batch_size=batch_size, process_count=jax.process_count())


def stack_samples(samples: Sequence[dict]) -> dict:
  """Stacks sample dicts into a batch (what grain's batch does), for tests and tools."""
  return {k: np.stack([s[k] for s in samples]) for k in samples[0]}
