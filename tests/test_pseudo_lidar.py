"""The Pseudo-LiDAR baselines: the lifting in closed form, both variants' outputs and training,
and the refusal of data without front-view labels."""
import fakes
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbevnet_jax import geometry, losses, models
from sbevnet_jax.models import pseudo_lidar as pl

# 1 m x 1 m cells: x 1..39 (X), y -19..19 (Y), camera at (0.9, -0.1), 1.5 m high
GRID = geometry.BEVGrid(1.0, 39.0, -19.0, 19.0, 38, 0.9, -0.1)
EDGES = (-1.0, 0.2, 1.0, 2.0, 4.0)
CAM = np.array([50.0, 32.0, 16.0, 0.5], np.float32)          # f, cx, cy, tx; 64 x 32 image


def test_lifting_puts_a_point_in_its_cell_and_height_bin():
  # A point 10 m ahead of the camera (x = 10.9), seen at pixel (row 15, column 44): centre
  # (44.5, 15.5), so y = -0.1 + (44.5 - 32) 10 / 50 = 2.4 -> Y = 21, X = floor(9.9) = 9,
  # z = 1.5 - (15.5 - 16) 10 / 50 = 1.6 -> bin 2 ([1, 2) m); its disparity f tx / 10 = 2.5.
  # Column 45 (y = 2.6) falls into the same cell; row 25 at 10 m is z = -0.4 -> bin 0.
  disp = np.zeros((2, 32, 64), np.float32)
  rgb = np.zeros((2, 32, 64, 3), np.float32)
  disp[0, 15, 44], rgb[0, 15, 44] = 2.5, (0.3, -0.2, 0.7)
  disp[0, 15, 45], rgb[0, 15, 45] = 2.5, (0.1, 0.0, 0.1)
  disp[0, 25, 40] = 2.5               # y = -0.1 + 8.5 * 0.2 = 1.6 -> Y 20; z = -0.4 -> bin 0
  disp[0, 0, 10] = 0.01                # 2.5 km away: dropped
  disp[0, 31, 32] = 25.0               # depth 1: x 1.9 -> X 0, y -0.09 -> Y 18, z 1.19 -> bin 2
  # sample 1: the same pixel, a camera with twice the baseline sees the point at twice d
  cams = np.stack([CAM, CAM * np.array([1, 1, 1, 2], np.float32)])
  disp[1, 15, 44] = 5.0
  feats, counts = jax.jit(pl.rasterize_points, static_argnums=(3, 4, 5))(
      jnp.asarray(disp), jnp.asarray(rgb), jnp.asarray(cams), GRID, 1.5, EDGES)
  counts = np.asarray(counts)
  assert counts.shape == (2, 38, 38, 4) and feats.shape == (2, 38, 38, 7)
  want = np.zeros_like(counts)
  want[0, 21, 9, 2] = 2
  want[0, 20, 9, 0] = 1
  want[0, 18, 0, 2] = 1
  want[1, 21, 9, 2] = 1
  np.testing.assert_array_equal(counts, want)
  np.testing.assert_allclose(feats[0, 21, 9, :4], np.log1p([0, 0, 2, 0]), rtol=1e-6)
  np.testing.assert_allclose(feats[0, 21, 9, 4:], [0.2, -0.1, 0.4], rtol=1e-6)
  assert float(jnp.abs(feats[0, 5, 5]).sum()) == 0.0                 # empty cell: zeros


def test_points_outside_the_grid_or_the_bins_are_dropped():
  x = jnp.array([[0.5, 39.5, 10.0, 10.0, 10.0, 38.99]])
  y = jnp.array([[0.0, 0.0, -19.5, 0.0, 0.0, 18.99]])
  z = jnp.array([[0.0, 0.0, 0.0, 4.0, -1.0, 3.99]])
  cell, k = pl.point_cells(x, y, z, jnp.ones_like(x, bool), GRID, EDGES)
  np.testing.assert_array_equal(cell, [[-1, -1, -1, -1, 19 * 38 + 9, 37 * 38 + 37]])
  np.testing.assert_array_equal(k, [[-1, -1, -1, -1, 0, 3]])


def test_scores_projection_averages_the_points_of_a_cell():
  disp = np.zeros((1, 32, 64), np.float32)
  disp[0, 15, 44] = disp[0, 15, 45] = 2.5                     # both in cell (21, 9)
  scores = np.zeros((1, 32, 64, 3), np.float32)
  scores[0, 15, 44] = (-1.0, -2.0, -3.0)
  scores[0, 15, 45] = (-3.0, -2.0, -1.0)
  mean, count = pl.project_scores(jnp.asarray(disp), jnp.asarray(scores), jnp.asarray(CAM),
                                  GRID, 1.5, EDGES)
  assert float(count.sum()) == 2 and float(count[0, 21, 9]) == 2
  np.testing.assert_allclose(mean[0, 21, 9], [-2.0, -2.0, -2.0])


def smoke_config(variant):
  """The smoke config with a Pseudo-LiDAR variant, its depth network on the ground truth (the
  photometric loss is the SBEVNet variants'; these variants do not read it)."""
  return fakes.label_smoke_config(variant, n_classes=11)


def same_step(variant):
  """The mark of the tests that train `smoke_config(variant)` (`fakes.same_program`)."""
  return fakes.same_program(f"{variant}_step")




@pytest.mark.slow
@pytest.mark.parametrize("variant", [pytest.param(v, marks=same_step(v))
                                     for v in pl.PSEUDO_LIDAR_VARIANTS])
def test_variant_trains_with_finite_decreasing_loss(variant):
  c = smoke_config(variant)
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(0), c)
  p = v["params"]["pseudo_lidar_net"]
  assert {"feature_extraction", "cost_vol_refine", "disparity_head"} <= set(p)
  assert ("bev_seg_head" in p) == (variant == "pseudo_lidar_unet")
  assert ({"fv_seg_head", "empty_cell"} <= set(p)) == (variant == "pseudo_lidar_seg")
  b = c.optim.batch_size
  batch = fakes.rendered_batch(c, b)
  n, h, w = c.geometry.n_hmap, c.geometry.image_h, c.geometry.image_w
  lp, aux = jax.jit(lambda v, b: m.apply(v, b, train=False))(v, batch)
  assert lp.shape == (b, n, n, 11) and aux["disparity"].shape == (b, h, w)
  np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, atol=1e-5)
  hist = fakes.train_steps(m, c, v, batch, 6)     # the program a run of `c` trains with
  assert all(np.isfinite(list(h.values())).all() for h in hist), hist
  assert {"ce", "disp_l1", "disp_epe"} <= set(hist[0])
  assert ("fv_ce" in hist[0]) == (variant == "pseudo_lidar_seg")
  assert hist[-1]["loss"] < hist[0]["loss"], [h["loss"] for h in hist]
  want = hist[0]["ce"] + hist[0]["disp_l1"] + hist[0].get("fv_ce", 0.0)   # weights 1
  np.testing.assert_allclose(hist[0]["loss"], want, rtol=1e-5)


@pytest.mark.slow
@same_step("pseudo_lidar_unet")
def test_lifting_takes_no_gradient_to_the_depth_network():
  """With no pixel of known disparity, the depth network's own loss is 0, and the real train
  step moves the BEV head but no parameter of the depth network: the lifted points carry no
  gradient back to it (Adam moves a parameter only where its gradient was ever non-zero)."""
  c = smoke_config("pseudo_lidar_unet")
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(1), c)
  batch = fakes.rendered_batch(c, c.optim.batch_size)
  batch["disparity"] = np.zeros_like(batch["disparity"])         # 0: unknown everywhere
  hist, state = fakes.train_steps(m, c, v, batch, 2, with_state=True)
  assert all(h["finite"] == 1 and h["disp_l1"] == 0 for h in hist) and hist[0]["ce"] > 0
  moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                       state.params["pseudo_lidar_net"], v["params"]["pseudo_lidar_net"])
  for name in ("disparity_head", "cost_vol_refine", "feature_extraction"):
    assert max(jax.tree.leaves(moved[name])) == 0, name
  assert max(jax.tree.leaves(moved["bev_seg_head"])) > 0


def test_seg_variant_refuses_data_without_rgb_seg():
  c = smoke_config("pseudo_lidar_seg")
  m = models.build_model(c)
  v = models.variable_shapes(m)
  batch = jax.tree.map(jnp.asarray, fakes.rendered_batch(c, 1))
  del batch["seg"]

  def loss(v, b):
    (lp, aux), _ = m.apply(v, b, train=True, mutable=["batch_stats"])
    return losses.sbevnet_loss(lp, aux, b, c)[0]

  with pytest.raises(ValueError, match=r"no 'seg'.*'rgb_seg'.*pseudo_lidar_seg"):
    jax.eval_shape(loss, v, batch)
  del batch["disparity"]
  c.model.variant = "pseudo_lidar_unet"
  with pytest.raises(ValueError, match=r"no 'disparity'.*loss.pseudo_lidar_disparity_weight"):
    jax.eval_shape(loss, v, batch)


def test_bad_height_edges_are_refused():
  c = smoke_config("pseudo_lidar_unet")
  c.model.pl_height_edges = (0.0, 2.0, 1.0)
  with pytest.raises(ValueError, match="model.pl_height_edges"):
    models.build_model(c)


@pytest.mark.slow
@same_step("pseudo_lidar_seg")
def test_seg_variant_end_to_end_and_probe_of_its_volume(tmp_path):
  """configs/synthetic.py:smoke through training (rgb_seg reaches the loss through the
  pipeline), then the disparity probe on the run it wrote."""
  from sbevnet_jax import probe, training
  c = smoke_config("pseudo_lidar_seg")
  c.data.dataset_json = str(tmp_path / "data" / "dataset.json")
  c.data.synthetic.num_train, c.data.synthetic.num_test = 6, 2
  c.data.synthetic.workers = 0
  c.workdir_root = str(tmp_path / "runs")
  out = training.train_and_evaluate(c)
  assert out["step"] == 2 and np.isfinite(out["miou"])
  res = probe.run_probe(out["run_dir"], steps=2, bn_batches=1, log_every=1)
  assert res["variant"] == "pseudo_lidar_seg" and np.isfinite(res["epe"])
