"""Grain pipeline: seeded shuffling, fixed-shape batches, eval padding, sharding, resume."""
import numpy as np
import pytest

from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data import pipeline as pl
from sbevnet_jax.data.synthetic import writer


class _Source:
  """A tiny in-memory random-access source."""

  def __init__(self, n):
    self.n = n

  def __len__(self):
    return self.n

  def __getitem__(self, i):
    return {"x": np.full((2, 3), i, np.float32), "index": np.int32(i)}


def _indices(ds):
  it = iter(ds)
  out = [b["index"].tolist() for b in it]
  it.close()
  return out


def test_train_batches_are_seeded_per_epoch_permutations():
  src = _Source(10)
  kw = dict(global_batch=3, num_steps=9, process_index=0, process_count=1)
  batches = _indices(pl.train_dataset(src, seed=4, **kw))
  assert len(batches) == 3 * 3                       # 10 // 3 full batches per epoch
  epochs = [sum(batches[e * 3:(e + 1) * 3], []) for e in range(3)]
  for e in epochs:
    assert len(set(e)) == 9 and set(e) <= set(range(10))
  assert epochs[0] != epochs[1]
  again = _indices(pl.train_dataset(src, seed=4, **kw))
  other = _indices(pl.train_dataset(src, seed=5, **kw))
  assert again == batches and other != batches
  b = next(iter(pl.train_dataset(src, seed=4, **kw)))
  assert b["x"].shape == (3, 2, 3) and b["index"].shape == (3,)


def test_processes_split_every_global_batch():
  src = _Source(12)
  full = _indices(pl.train_dataset(src, global_batch=6, seed=0, num_steps=2, process_index=0,
                                   process_count=1))
  parts = [_indices(pl.train_dataset(src, global_batch=6, seed=0, num_steps=2, process_index=p,
                                     process_count=3)) for p in range(3)]
  for step in range(2):
    assert sum((parts[p][step] for p in range(3)), []) == full[step]
    assert all(len(parts[p][step]) == 2 for p in range(3))


def test_train_fraction_subset():
  src = _Source(20)
  sub = pl.subset_indices(20, 0.5, 1)
  b = _indices(pl.train_dataset(src, global_batch=2, num_steps=10, seed=1, indices=sub,
                                process_index=0, process_count=1))
  assert len(b) == 2 * 5
  assert set(sum(b[:5], [])) == set(sum(b[5:], [])) == set(sub.tolist())


def test_eval_padding_keeps_every_sample_once():
  src = _Source(7)
  ds = pl.eval_dataset(src, batch_size=3, process_index=0, process_count=1)
  it = iter(ds)
  batches = list(it)
  it.close()
  assert len(batches) == 3 == pl.num_eval_batches(7, batch_size=3)
  head = list(pl.eval_dataset(src, batch_size=3, limit=4, process_index=0, process_count=1))
  assert [b["valid"].tolist() for b in head] == [[True] * 3, [True, False, False]]
  valid = np.concatenate([b["valid"] for b in batches])
  idx = np.concatenate([b["index"] for b in batches])
  assert valid.tolist() == [True] * 7 + [False] * 2
  assert idx[valid].tolist() == list(range(7)) and (idx[~valid] == -1).all()
  assert (batches[-1]["x"][~batches[-1]["valid"]] == 0).all()
  # two processes: same number of batches, together every sample exactly once
  per = [list(pl.eval_dataset(src, batch_size=2, process_index=p, process_count=2))
         for p in range(2)]
  assert len(per[0]) == len(per[1]) == 2
  got = sorted(int(i) for bs in per for b in bs for i, v in zip(b["index"], b["valid"]) if v)
  assert got == list(range(7))


def test_resume_from_iterator_state_or_from_the_step():
  src = _Source(9)
  ds = pl.train_dataset(src, global_batch=2, seed=3, num_steps=16, process_index=0,
                        process_count=1)
  it = iter(ds)
  for _ in range(5):
    next(it)
  state = it.get_state()
  rest = [b["index"].tolist() for b in it]
  it2 = iter(ds)
  it2.set_state(state)
  assert [b["index"].tolist() for b in it2] == rest
  sliced = pl.train_dataset(src, global_batch=2, seed=3, num_steps=16, start_step=5,
                            process_index=0, process_count=1)
  assert _indices(sliced) == rest


def test_train_iterator_restores_a_record_or_starts_at_the_step():
  from sbevnet_jax import config_lib
  c = config_lib.base_config()
  c.optim.batch_size = 2
  src = _Source(9)
  it, how = pl.train_iterator(c, src, num_steps=10, process_index=0, process_count=1)
  for _ in range(3):
    next(it)
  record = pl.train_state_record(it, 0, 3)
  rest = [b["index"].tolist() for b in it]
  it2, how = pl.train_iterator(c, src, num_steps=10, start_step=3, record=record,
                               process_index=0, process_count=1)
  assert how == "grain iterator state restored" and _indices_of(it2) == rest
  other = dict(record, num_workers=2)               # saved with another worker count
  it3, how = pl.train_iterator(c, src, num_steps=10, start_step=3, record=other,
                               process_index=0, process_count=1)
  assert how.startswith("data stream started at step 3") and _indices_of(it3) == rest


def _indices_of(it):
  return [b["index"].tolist() for b in it]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  root = tmp_path_factory.mktemp("syn")
  return writer.generate(str(root), num_train=5, num_test=2, image_w=64, image_h=48, n_hmap=16,
                         workers=0, progress=False)


@pytest.mark.slow
def test_workers_give_the_same_batches(tiny):
  src = af.AuthorsDataset(tiny, "train", af.ReaderSpec(64, 48, 16))
  kw = dict(global_batch=2, seed=0, num_steps=4, process_index=0, process_count=1)
  it0 = iter(pl.train_dataset(src, num_workers=0, **kw))
  it2 = iter(pl.train_dataset(src, num_workers=1, **kw))   # a worker process
  a, b = list(it0), list(it2)
  it2.close()
  assert len(a) == len(b) == 4
  for x, y in zip(a, b):
    assert set(x) == set(af.SAMPLE_KEYS) | {"disparity", "seg"}
    for k in x:
      np.testing.assert_array_equal(x[k], y[k])
  assert a[0]["left"].shape == (2, 48, 64, 3) and a[0]["label"].shape == (2, 16, 16)
