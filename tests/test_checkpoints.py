"""Run directories, config round trip and Orbax checkpoints (no model needed)."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbevnet_jax import checkpoints
from sbevnet_jax import config_lib as common


def _variables(seed=0):
  rng = np.random.default_rng(seed)
  return {"params": {"conv": {"kernel": rng.normal(size=(3, 3, 2, 4)).astype(np.float32)},
                     "head": {"bias": rng.normal(size=(5,)).astype(np.float32)}},
          "batch_stats": {"bn": {"mean": rng.normal(size=(4,)).astype(np.float32),
                                 "var": rng.uniform(size=(4,)).astype(np.float32)}}}


def _train(seed=0):
  rng = np.random.default_rng(seed)
  return {"opt_state": (jnp.asarray(rng.normal(size=(3,)), jnp.float32), jnp.int32(seed)),
          "rng": jax.random.PRNGKey(seed), "step": jnp.int32(seed)}


def _assert_tree_equal(a, b):
  la, ta = jax.tree.flatten(a)
  lb, tb = jax.tree.flatten(b)
  assert ta == tb
  for x, y in zip(la, lb):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_default_run_dir_names_config_and_seed():
  c = common.base_config()
  c.name, c.seed, c.workdir_root = "carla", 3, "/tmp/runs"
  assert checkpoints.default_run_dir(c) == "/tmp/runs/carla/ckpt_3"


def test_config_round_trip_keeps_tuples(tmp_path):
  c = common.base_config()
  c.model.unet_widths = (8, 16, 16, 32, 32)
  checkpoints.save_config(str(tmp_path), c)
  back = checkpoints.load_config(str(tmp_path))
  assert back.model.unet_widths == (8, 16, 16, 32, 32)
  assert isinstance(back.eval.distance_bins_m, tuple)
  assert back.to_dict() == c.to_dict()


def test_load_config_missing_names_the_file(tmp_path):
  with pytest.raises(FileNotFoundError, match="config.json"):
    checkpoints.load_config(str(tmp_path))


def test_save_and_restore_for_inference_exact(tmp_path):
  c = common.base_config()
  v = _variables(1)
  run = checkpoints.save_for_inference(str(tmp_path / "run"), c, v, step=7)
  config, back = checkpoints.restore_for_inference(run)
  assert config.to_dict() == c.to_dict()
  _assert_tree_equal(back, v)
  assert checkpoints.latest_step(run) == 7


def test_save_for_inference_rejects_bad_variables(tmp_path):
  with pytest.raises(ValueError, match="batch_stats"):
    checkpoints.save_for_inference(str(tmp_path), common.base_config(), {"params": {}})


def test_train_round_trip_keep_last_k_and_latest(tmp_path):
  run = str(tmp_path)
  mngr = checkpoints.make_manager(run, keep=2)
  for step in (2, 4, 6):
    checkpoints.save(mngr, step, variables=_variables(step), train=_train(step),
                     meta={"epoch": step // 2, "data_position": step})
  mngr.wait_until_finished()
  assert mngr.all_steps() == [4, 6]
  mngr.close()
  mngr = checkpoints.make_manager(run, keep=2)
  v, t, meta = checkpoints.restore(mngr, mngr.latest_step(), variables=_variables(0),
                                   train=_train(0))
  _assert_tree_equal(v, _variables(6))
  _assert_tree_equal(t, _train(6))
  assert isinstance(t["opt_state"], tuple)
  assert meta["step"] == 6 and meta["epoch"] == 3
  # The inference view of a training checkpoint reads only the variables.
  vi, step = checkpoints.restore_variables(run)
  assert step == 6
  _assert_tree_equal(vi, _variables(6))


def test_interrupted_save_leaves_previous_step_latest(tmp_path):
  """A save that never committed (the process died) is ignored, and the next save succeeds."""
  run = str(tmp_path)
  mngr = checkpoints.make_manager(run, keep=3)
  checkpoints.save(mngr, 4, variables=_variables(4), train=_train(4), meta={})
  mngr.wait_until_finished()
  mngr.close()
  # What a process killed while writing step 8 leaves behind: a temporary folder with some items.
  tmp = os.path.join(checkpoints.checkpoint_dir(run), "8.orbax-checkpoint-tmp-1234")
  os.makedirs(os.path.join(tmp, "variables"))
  with open(os.path.join(tmp, "variables", "garbage"), "w") as f:
    f.write("partial")
  assert checkpoints.latest_step(run) == 4
  mngr = checkpoints.make_manager(run, keep=3)
  assert mngr.latest_step() == 4
  _, t, _ = checkpoints.restore(mngr, 4, variables=_variables(0), train=_train(0))
  _assert_tree_equal(t, _train(4))
  checkpoints.save(mngr, 8, variables=_variables(8), train=_train(8), meta={})
  mngr.wait_until_finished()
  assert mngr.all_steps() == [4, 8]
  mngr.close()
  assert not os.path.exists(tmp)


def test_restore_for_inference_without_checkpoint_is_clear(tmp_path):
  checkpoints.save_config(str(tmp_path), common.base_config())
  with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
    checkpoints.restore_for_inference(str(tmp_path))


def test_config_json_is_plain_json(tmp_path):
  checkpoints.save_config(str(tmp_path), common.base_config())
  with open(tmp_path / "config.json") as f:
    raw = json.load(f)
  assert raw["geometry"]["n_hmap"] == 100


def _save_then_edit(run_dir, config, edit):
  """Saves `config` as a run's config.json, then rewrites the JSON with `edit(raw)` (what a run
  saved by an older version of the code looks like)."""
  path = checkpoints.save_config(str(run_dir), config)
  with open(path) as f:
    raw = json.load(f)
  edit(raw)
  with open(path, "w") as f:
    json.dump(raw, f)
  return str(run_dir)


def test_an_old_config_gets_the_fields_added_since_at_their_defaults(tmp_path):
  c = common.base_config()
  c.model.n_classes = 9
  c.model.unet_widths = (8, 16, 16, 32, 32)
  c.eval.class_ids = {"road": 2, "car": 5, "tree": 4}      # a dataset's own ids, not CARLA's
  c.data.synthetic = {"num_test": 3}

  def older(raw):                                 # fields added after this run was saved
    del raw["model"]["exact_geometry"], raw["eval"]["parallax_control"], raw["loss"]
    del raw["train"]["transfer_guard"], raw["init_from"]
    raw["model"]["legacy_knob"] = 7               # a field the skeleton no longer has

  run = _save_then_edit(tmp_path, c, older)
  back = checkpoints.load_config(run)
  base = common.base_config()
  # the missing fields (a leaf, a whole section, a top-level field) at the current defaults
  assert back.model.exact_geometry is base.model.exact_geometry is False
  assert back.eval.parallax_control == base.eval.parallax_control
  assert back.loss.to_dict() == base.loss.to_dict()
  assert back.train.transfer_guard == base.train.transfer_guard and back.init_from == ""
  # every saved value wins; a mapping value is the saved one whole; unknown fields are kept
  assert back.model.n_classes == 9 and back.model.unet_widths == (8, 16, 16, 32, 32)
  assert back.eval.class_ids.to_dict() == {"road": 2, "car": 5, "tree": 4}
  assert back.data.synthetic.to_dict() == {"num_test": 3}
  assert back.model.legacy_knob == 7
  # the same through the config flag's loader (`--config=RUN_DIR`)
  assert common.load_config(run).to_dict() == back.to_dict()
  # nothing else changed: with the fields put back it is the saved config plus the extra one
  full = c.to_dict()
  full["model"]["legacy_knob"] = 7
  assert back.to_dict() == full


def test_a_shipped_checkpoint_with_an_old_config_still_restores_and_builds(tmp_path):
  """The model is rebuilt from a config.json that lacks fields the model code reads."""
  from sbevnet_jax import models
  c = common.base_config()
  common.tiny_model(c)
  c.geometry.image_w, c.geometry.image_h, c.geometry.n_hmap, c.geometry.max_disp = 64, 32, 16, 16
  v = models.init_variables(models.build_model(c), jax.random.key(0), c)
  run = checkpoints.save_for_inference(str(tmp_path / "run"), c, v)

  def older(raw):
    del raw["model"]["exact_geometry"], raw["model"]["pl_height_edges"]
    del raw["eval"]["distance_bins_m"], raw["loss"]
    raw["data"].pop("allow_outside_paths", None)

  _save_then_edit(run, c, older)
  config, back = checkpoints.restore_for_inference(run)
  assert config.to_dict() == c.to_dict()
  assert models.spec_from_config(config) == models.spec_from_config(c)
  _assert_tree_equal(back, v)


def test_with_base_defaults_merges_sections_not_values():
  base = {"a": 1, "sec": {"x": 1, "y": (1, 2)}, "eval": {"class_ids": {"road": 7, "car": 10}}}
  saved = {"sec": {"x": 5}, "eval": {"class_ids": {"tree": 4}}, "extra": True}
  out = common.with_base_defaults(saved, base)
  assert out == {"a": 1, "sec": {"x": 5, "y": (1, 2)}, "eval": {"class_ids": {"tree": 4}},
                 "extra": True}
  assert saved == {"sec": {"x": 5}, "eval": {"class_ids": {"tree": 4}}, "extra": True}  # a copy
