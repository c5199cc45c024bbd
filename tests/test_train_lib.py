"""The training loop with a fake model (tests/fakes.py): data order, resume, guards, logging."""
import collections
import json
import os
import shutil

import fakes
import jax
import numpy as np
import pytest

from sbevnet_jax import checkpoints, metrics, sharding, training
from sbevnet_jax.data import pipeline


def _assert_trees_equal(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ----------------------------------------------------------------------------- data order


def _local_indices(src, steps, **kw):
  """Sample indices of the batches the pipeline yields (one list per step)."""
  it = iter(pipeline.train_dataset(src, num_steps=steps, **kw))
  return [b["index"].tolist() for b in it]


def test_train_subset_is_seeded_nested_and_sized():
  a = pipeline.subset_indices(100, 0.1)
  assert len(a) == 10 and np.array_equal(a, pipeline.subset_indices(100, 0.1))
  assert set(a) <= set(pipeline.subset_indices(100, 0.5))
  assert np.array_equal(pipeline.subset_indices(7, 1.0), np.arange(7))
  with pytest.raises(ValueError, match="train_fraction"):
    pipeline.subset_indices(10, 0.0)


def test_train_batches_cover_each_epoch_once_and_shard_by_process():
  src = fakes.FakeSource(10)
  kw = dict(global_batch=4, seed=3, process_index=0, process_count=1)
  full = _local_indices(src, 4, **kw)
  assert pipeline.steps_per_epoch(10, 4) == 2                  # drop remainder
  for epoch in (0, 1):
    seen = sum(full[2 * epoch:2 * epoch + 2], [])
    assert len(set(seen)) == 8
  assert full[0] != full[2]                                    # reshuffled each epoch
  # the order: epoch e is default_rng([seed, e]).permutation(subset)
  perm0 = np.random.default_rng([3, 0]).permutation(10)
  assert full[0] == perm0[:4].tolist() and full[1] == perm0[4:8].tolist()
  halves = [_local_indices(src, 4, global_batch=4, seed=3, process_index=p, process_count=2)
            for p in (0, 1)]
  for step in range(4):
    assert halves[0][step] + halves[1][step] == full[step]
  assert _local_indices(src, 4, start_step=1, **kw) == full[1:]  # a resumed stream
  first = next(iter(pipeline.train_dataset(src, num_steps=1, **kw)))
  assert first["left"].shape == (4, 16, 32, 3) and first["mask"].dtype == bool


def test_collapse_rule():
  assert metrics.is_collapsed(np.array([86, 10, 4])) == (True, 0, 0.86)
  collapsed, cls, frac = metrics.is_collapsed(np.array([10, 85, 5]))
  assert not collapsed and cls == 1 and frac == pytest.approx(0.85)
  hist = metrics.class_histogram(np.array([[[1, 1], [2, 0]], [[5, 5], [5, 5]]]),
                                 np.array([True, False]), 6)
  assert hist.tolist() == [1, 2, 1, 0, 0, 0]                   # the invalid sample not counted


# ----------------------------------------------------------------------------- the step


def test_train_step_compiles_once_without_implicit_transfers():
  c = fakes.fake_config()
  model = fakes.FakeSBEVNet()
  mesh = sharding.make_mesh()
  src = fakes.FakeSource(8)
  state = training.init_state(model, c, src[0], mesh, training.make_optimizer(c))
  step_fn = training.compile_train_step(model, c, mesh)
  batches = pipeline.train_dataset(src, global_batch=4, seed=0, num_steps=6)
  for local in batches:
    batch = sharding.shard_batch(local, mesh)
    with jax.transfer_guard("disallow"):
      state, metrics = step_fn(state, batch)
  assert step_fn._cache_size() == 1
  assert int(jax.device_get(state.step)) == 6
  assert float(jax.device_get(metrics["finite"])) == 1.0


def test_nonfinite_step_keeps_the_previous_state():
  c = fakes.fake_config()
  model = fakes.FakeSBEVNet()
  mesh = sharding.make_mesh()
  src = fakes.FakeSource(4, nan_index=2)
  state = training.init_state(model, c, src[0], mesh, training.make_optimizer(c))
  before = jax.device_get(state.params)
  batch = sharding.shard_batch(pipeline.stack_samples([src[i] for i in range(4)]), mesh)
  state, metrics = training.compile_train_step(model, c, mesh)(state, batch)
  assert float(jax.device_get(metrics["finite"])) == 0.0
  _assert_trees_equal(state.params, before)


# ----------------------------------------------------------------------------- the loop


@pytest.mark.slow
def test_loop_lowers_loss_and_writes_everything(tmp_path):
  c = fakes.fake_config()
  c.optim.num_epochs = 4
  out = fakes.train_fake(c, tmp_path / "run")
  run_dir = out["run_dir"]
  train = [r for r in fakes.records(run_dir) if "train/loss" in r]
  assert len(train) == 16
  first, last = train[0]["train/loss"], np.mean([r["train/loss"] for r in train[-3:]])
  assert last < 0.8 * first
  evals = [r for r in fakes.records(run_dir) if "eval/miou" in r]
  assert len(evals) == 4 and evals[-1]["eval/miou"] > evals[0]["eval/miou"]
  assert {"train/grad_norm", "train/lr", "train/steps_per_second"} <= set(train[-1])
  assert out["miou"] == evals[-1]["eval/miou"]
  assert os.listdir(os.path.join(run_dir, "tb"))
  assert len(os.listdir(os.path.join(run_dir, "images"))) == 4
  assert checkpoints.latest_step(run_dir) == 16
  assert checkpoints.load_config(run_dir).name == "fake"
  _, variables = checkpoints.restore_for_inference(run_dir)
  _assert_trees_equal(variables["params"], out["state"].params)


@pytest.mark.slow
def test_resume_after_interruption_ends_bitwise_equal(tmp_path, monkeypatch):
  c = fakes.fake_config()  # 4 steps per epoch, 2 epochs, checkpoints every 2 steps
  monkeypatch.setattr(sharding, "_PROGRAMS", collections.OrderedDict())
  straight = fakes.train_fake(c, tmp_path / "a")     # batches read in this process
  c.data.num_workers = 1   # the grain state saved and restored through a worker process
  part = fakes.train_fake(c, tmp_path / "b", stop_after_steps=3)
  assert part["step"] == 3
  # Simulate a kill after step 3 but before its save: only the step-2 checkpoint survives.
  shutil.rmtree(os.path.join(checkpoints.checkpoint_dir(part["run_dir"]), "3"))
  resumed = fakes.train_fake(c, tmp_path / "b")
  assert resumed["how"] == "resumed from step 2"
  # Same batches, same order of float operations on the same CPU: bitwise equal.
  _assert_trees_equal(resumed["state"].params, straight["state"].params)
  _assert_trees_equal(resumed["state"].opt_state, straight["state"].opt_state)
  _assert_trees_equal(resumed["state"].batch_stats, straight["state"].batch_stats)
  steps = [r["step"] for r in fakes.records(resumed["run_dir"]) if "train/loss" in r]
  assert steps == list(range(1, 9))  # records past the resumed step were dropped, none doubled
  # the three trainings in one process (configs differing in a neutral field) compiled the
  # step and the init once
  assert sorted(k[0][0] for k in sharding._PROGRAMS) == ["init", "train_step"]


@pytest.mark.slow
def test_nonfinite_loss_stops_with_step_and_keeps_last_checkpoint(tmp_path):
  c = fakes.fake_config()
  order = _local_indices(fakes.FakeSource(16), 8, global_batch=4, seed=0)
  bad_step = next(s for s in range(8) if 9 in order[s] and s >= 2)
  with pytest.raises(training.NonFiniteError, match=f"at step {bad_step}") as err:
    fakes.train_fake(c, tmp_path / "run", nan_index=9)
  good = (bad_step // 2) * 2
  assert f"last good checkpoint: step {good}" in str(err.value)
  assert checkpoints.latest_step(str(tmp_path / "run")) == good


@pytest.mark.slow
def test_collapse_is_reported_and_restarts_with_next_seed(tmp_path):
  c = fakes.fake_config(check_degenerate=True)
  c.optim.num_epochs = 1
  with pytest.raises(training.TrainingCollapsed, match="class 0 takes 100.0%"):
    fakes.train_fake(c, tmp_path / "run", model=fakes.FakeSBEVNet(collapse=True))
  assert json.load(open(tmp_path / "run" / "COLLAPSED.json"))["seed"] == 0
  c.train.restart_on_collapse = True
  c.train.max_collapse_restarts = 2
  with pytest.raises(training.TrainingCollapsed):
    fakes.train_fake(c, tmp_path / "run", model=fakes.FakeSBEVNet(collapse=True))
  # seed 0 was known to have collapsed; seeds 1 and 2 were tried from scratch.
  assert (tmp_path / "run_seed1" / "COLLAPSED.json").exists()
  assert json.load(open(tmp_path / "run_seed2" / "COLLAPSED.json"))["seed"] == 2


@pytest.mark.slow
def test_restart_on_collapse_continues_with_a_healthy_seed(tmp_path, monkeypatch):
  c = fakes.fake_config(check_degenerate=True, restart_on_collapse=True)
  c.optim.num_epochs = 1
  calls = []
  real = training.train_once

  def flaky(config, run_dir, **kw):   # seed 0 collapses, seed 1 trains normally
    calls.append(int(config.seed))
    if config.seed == 0:
      kw["model"] = fakes.FakeSBEVNet(collapse=True)
    return real(config, run_dir, **kw)

  monkeypatch.setattr(training.control, "train_once", flaky)
  out = fakes.train_fake(c, tmp_path / "run")
  assert calls == [0, 1] and out["run_dir"] == str(tmp_path / "run_seed1")
  assert checkpoints.load_config(out["run_dir"]).seed == 1


@pytest.mark.slow
def test_init_from_another_run(tmp_path):
  c = fakes.fake_config()
  c.optim.num_epochs = 1
  src = fakes.train_fake(c, tmp_path / "src")
  c2 = fakes.fake_config()
  c2.seed = 5
  c2.init_from = src["run_dir"]
  out = fakes.train_fake(c2, tmp_path / "dst", stop_after_steps=0)
  assert out["how"].startswith("initialised from") and out["step"] == 0
  _assert_trees_equal(out["state"].params, src["state"].params)
  _assert_trees_equal(out["state"].batch_stats, src["state"].batch_stats)
  c3 = fakes.fake_config()
  c3.init_from = src["run_dir"]
  with pytest.raises(ValueError, match="do not fit this model"):
    fakes.train_fake(c3, tmp_path / "bad", model=fakes.FakeSBEVNet(width=6), stop_after_steps=0)


@pytest.mark.slow
def test_cmd_variant_logs_its_parts(tmp_path):
  c = fakes.fake_config()
  c.model.variant, c.model.cmd_k = "cmd", 2
  c.optim.num_epochs = 1
  out = fakes.train_fake(c, tmp_path / "run", model=fakes.FakeSBEVNet(variant="cmd"))
  last = [r for r in fakes.records(out["run_dir"]) if "train/loss" in r][-1]
  np.testing.assert_allclose(last["train/loss"], last["train/ce"] + last["train/ce_ipm"]
                             + last["train/cmd_l1"], rtol=1e-5)


@pytest.mark.slow
def test_train_fraction_trains_on_a_subset(tmp_path):
  c = fakes.fake_config()
  c.train_fraction = 0.5
  c.optim.num_epochs = 1
  out = fakes.train_fake(c, tmp_path / "run")
  assert out["step"] == 2  # 8 of 16 samples, batch 4


def test_missing_authors_data_says_where_to_put_it(tmp_path):
  c = fakes.fake_config()
  c.data.dataset_json = str(tmp_path / "datasets/carla/dataset.json")
  with pytest.raises(FileNotFoundError,
                     match="huggingface.*dataset.json|dataset.json.*huggingface"):
    pipeline.open_split(c, "train")


def test_batch_not_divisible_by_devices_is_clear(tmp_path):
  c = fakes.fake_config()
  c.optim.batch_size = 3
  with pytest.raises(ValueError, match="not divisible by the 2 processes"):
    pipeline.train_dataset(fakes.FakeSource(8), global_batch=3, seed=0, num_steps=2,
                           process_index=0, process_count=2)
  with pytest.raises(sharding.ShardingError, match=r"batch_size=3 is not divisible by the 2 "
                     r"devices of the data mesh; use 2 or 4"):
    sharding.check_divisible(3, sharding.make_mesh(jax.devices() * 2), "config.optim.batch_size")
  with pytest.raises(ValueError, match="batch_size=0: must be a positive"):
    pipeline.steps_per_epoch(8, 0)
