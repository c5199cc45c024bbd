"""The reference state_dict <-> Flax variables mapping, and the convert_torch CLI."""
import fakes
import jax
import numpy as np
import pytest

from sbevnet_jax import checkpoints, convert_torch, models
from sbevnet_jax.models import torch_port

tiny_config = fakes.tiny_model_config



@pytest.fixture(scope="module")
def tiny():
  c = tiny_config("full")
  m = models.build_model(c)
  return c, m, models.init_variables(m, jax.random.key(0), c)


def test_names_and_layouts_follow_the_reference(tiny):
  _, _, v = tiny
  sd = torch_port.flax_to_torch(v)
  assert sd["feature_extraction.firstconv.0.0.weight"].shape == (8, 3, 3, 3)
  assert "feature_extraction.layer2.0.downsample.1.running_var" in sd
  assert sd["cost_vol_refine.dres0.0.0.weight"].ndim == 5
  assert sd["bev_seg_head.unet.up.up_sample_54.weight"].shape == (32, 32, 2, 2)   # (in, out, k, k)
  assert sd["bev_seg_head.unet.up.up_sample_43.weight"].shape == (32, 16, 2, 2)
  assert sd["ster_bev_feats.dres4_2d_top.0.0.weight"].shape == (16, 8 * 32 // 4, 3, 3)
  assert "bev_seg_head.classify_seg.weight" in sd and "bev_seg_head.classify_seg.bias" not in sd


def test_round_trip_with_prefixes_and_nesting(tiny):
  _, _, v = tiny
  sd = torch_port.flax_to_torch(v)
  wrapped = {"state_dict": {"module." + k: a for k, a in sd.items()}}
  wrapped["state_dict"]["module.feature_extraction.firstconv.0.1.num_batches_tracked"] = np.int64(0)
  back = torch_port.torch_to_flax(wrapped, v)
  for a, b in zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(back)):
    np.testing.assert_array_equal(a, b)


def test_another_architecture_is_refused_with_offenders(tiny):
  _, _, v = tiny
  sd = torch_port.flax_to_torch(v)
  sd["bev_seg_head.classify_seg.weight"] = np.zeros((25, 27, 3, 3), np.float32)
  del sd["cost_vol_refine.dres1.0.0.weight"]
  sd["extra.layer.weight"] = np.zeros(3)
  with pytest.raises(ValueError) as e:
    torch_port.torch_to_flax(sd, v)
  msg = str(e.value)
  assert "1 missing: cost_vol_refine.dres1.0.0.weight" in msg
  assert "1 unexpected: extra.layer.weight" in msg
  assert ("bev_seg_head.classify_seg.weight: got (25, 27, 3, 3), the model needs "
          "(6, 27, 3, 3)") in msg


def test_convert_cli_writes_a_run_dir_evaluate_can_load(tiny, tmp_path):
  c, m, v = tiny
  sd = torch_port.flax_to_torch(v)
  np.savez(tmp_path / "w.npz", **sd)
  state = convert_torch.load_state_dict(str(tmp_path / "w.npz"))
  convert_torch.convert(state, c, str(tmp_path / "run"))
  config2, v2 = checkpoints.restore_for_inference(str(tmp_path / "run"))
  assert config2.model.variant == "full" and config2.geometry.n_hmap == 20
  for a, b in zip(jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(v2)):
    np.testing.assert_array_equal(a, b)
