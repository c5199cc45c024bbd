"""The self-supervised photometric stereo loss: the disparity warp, SSIM, smoothness, the
automask, its minimum at the true disparity of a rendered pair, and training without labels."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbevnet_jax import losses, models, sampling
from tests import fakes


def _image(rng, b=1, h=6, w=20, c=3):
  return jnp.asarray(rng.random((b, h, w, c)), jnp.float32)


@pytest.mark.parametrize("d", [0, 1, 3, 7])
def test_constant_integer_disparity_shifts_the_image_by_exactly_d_columns(d):
  right = _image(np.random.default_rng(d))
  warped, valid = sampling.warp_by_disparity(right, jnp.full(right.shape[:3], float(d)))
  np.testing.assert_array_equal(np.asarray(warped)[:, :, d:], np.asarray(right)[:, :, :20 - d])
  np.testing.assert_array_equal(np.asarray(valid)[0, 0], np.arange(20) >= d)


def test_fractional_disparity_interpolates_linearly_along_the_row():
  right = jnp.asarray(np.arange(10, dtype=np.float32)[None, None, :, None] ** 2)  # (1,1,10,1)
  warped, valid = sampling.warp_by_disparity(right, jnp.full((1, 1, 10), 2.25))
  u = np.arange(10) - 2.25
  # fraction .75
  want = np.where(u >= 0, (np.floor(u) ** 2) * 0.25 + ((np.floor(u) + 1) ** 2) * 0.75, 0)
  np.testing.assert_allclose(np.asarray(warped)[0, 0, 3:, 0], want[3:], rtol=1e-6)
  assert not bool(valid[0, 0, 2]) and bool(valid[0, 0, 3])


def test_warp_gradient_in_disparity_is_minus_the_image_slope():
  right = jnp.asarray(np.arange(8, dtype=np.float32)[None, None, :, None] * 3.0)   # slope 3
  g = jax.grad(lambda d: jnp.sum(sampling.warp_by_disparity(right, d)[0][:, :, 3:6]))(
      jnp.full((1, 1, 8), 1.5))
  np.testing.assert_allclose(np.asarray(g)[0, 0, 3:6], -3.0, rtol=1e-6)


def test_ssim_dissimilarity_is_zero_for_equal_images_and_grows_with_noise():
  rng = np.random.default_rng(0)
  x = _image(rng, h=12, w=12)
  assert float(jnp.max(losses.ssim_dissimilarity(x, x))) < 1e-6
  small = losses.ssim_dissimilarity(x, x + 0.05 * _image(rng, h=12, w=12)).mean()
  large = losses.ssim_dissimilarity(x, _image(rng, h=12, w=12)).mean()
  assert 0 < float(small) < float(large) <= 1


def test_photometric_error_is_the_weighted_sum_of_its_two_terms():
  rng = np.random.default_rng(1)
  x, y = _image(rng), _image(rng)
  l1 = np.abs(np.asarray(x) - np.asarray(y)).mean(-1)
  np.testing.assert_allclose(losses.photometric_error(x, y, alpha=0.0), l1, rtol=1e-6)
  ssim = np.asarray(losses.ssim_dissimilarity(x, y)).mean(-1)
  np.testing.assert_allclose(losses.photometric_error(x, y, alpha=0.85),
                             0.85 * ssim + 0.15 * l1, rtol=1e-5)


def test_smoothness_is_zero_for_constant_disparity_and_weaker_across_image_edges():
  img = np.zeros((1, 4, 8, 3), np.float32)
  assert float(losses.edge_aware_smoothness(jnp.full((1, 4, 8), 5.0), jnp.asarray(img))) == 0
  disp = np.ones((1, 4, 8), np.float32)
  disp[:, :, 4:] = 3.0                                      # a step between columns 3 and 4
  flat = float(losses.edge_aware_smoothness(jnp.asarray(disp), jnp.asarray(img)))
  img[:, :, 4:] = 1.0                                       # an image edge at the same place
  edge = float(losses.edge_aware_smoothness(jnp.asarray(disp), jnp.asarray(img)))
  assert flat > 0 and np.isclose(edge, flat * np.exp(-1.0), rtol=1e-5)
  # scale-free: the same step at twice the disparities costs the same
  np.testing.assert_allclose(losses.edge_aware_smoothness(jnp.asarray(2 * disp), jnp.asarray(img)),
                             edge, rtol=1e-5)


def test_a_textured_pair_scores_lowest_at_its_true_disparity():
  rng = np.random.default_rng(2)
  right = _image(rng, h=8, w=40)
  d = 5
  left = np.asarray(right).copy()
  left[:, :, d:] = np.asarray(right)[:, :, :-d]
  scores = {s: float(losses.photometric_loss(jnp.asarray(left), right,
                                             jnp.full((1, 8, 40), float(s)),
                                             smoothness_weight=0.0)[0]) for s in range(2, 9)}
  others = min(v for s, v in scores.items() if s != d)
  assert min(scores, key=scores.get) == d and scores[d] < 0.02 * others, scores


def test_automask_drops_pixels_the_unwarped_image_explains_better():
  rng = np.random.default_rng(3)
  right = _image(rng, h=8, w=40)
  left = np.asarray(right).copy()
  left[:, 4:, 3:] = np.asarray(right)[:, 4:, :-3]          # bottom rows: disparity 3
  disp = jnp.full((1, 8, 40), 3.0)                          # top rows: truly 0, wrongly 3
  _, on = losses.photometric_loss(jnp.asarray(left), right, disp, smoothness_weight=0.0)
  _, off = losses.photometric_loss(jnp.asarray(left), right, disp, smoothness_weight=0.0,
                                   automask=False)
  assert float(on["photo"]) < 0.25 * float(off["photo"])
  assert 0.35 < float(on["photo_frac"]) < 0.5 < float(off["photo_frac"])


def _config(variant="stereo", photometric=1.0):
  c = fakes.tiny_run_config()
  c.model.variant, c.model.n_classes = variant, 11
  c.loss.disparity_weight = 0.0
  c.loss.photometric_weight = photometric
  return c


def test_true_disparity_of_a_rendered_pair_beats_shifts_of_one_pixel():
  c = _config()
  b = fakes.rendered_batch(c, 2)
  left, right = losses.unnormalize(b["left"]), losses.unnormalize(b["right"])
  true = jnp.asarray(b["disparity"])
  # Pixels with unknown disparity (the sky, 0) and the occluded left border take the true map's
  # value 0 in every candidate, so only the known disparities move.
  known = np.asarray(b["disparity"] > 0)
  score = lambda shift: float(losses.photometric_loss(
      left, right, true + shift * known, automask=False, smoothness_weight=0.0)[0])
  s0, lo, hi = score(0.0), score(-1.0), score(1.0)
  assert s0 < lo and s0 < hi, (lo, s0, hi)


@pytest.mark.slow
def test_photometric_weight_adds_the_head_and_trains_without_disparity_in_the_batch():
  c = _config()
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(0), c)
  assert "disparity_head" in v["params"]
  batch = jax.tree.map(jnp.asarray, fakes.rendered_batch(c, c.optim.batch_size))
  del batch["disparity"]                                      # never read by this loss
  # No visible BEV cell: the cross-entropy is 0 and gives no gradient, so what the real train
  # step (one compilation) moves, the photometric loss alone moved (Adam moves a parameter
  # only where its gradient was ever non-zero).
  batch["mask"] = jnp.zeros_like(batch["mask"])
  hist, state = fakes.train_steps(m, c, v, batch, 2, 3e-3, with_state=True)
  assert all(h["finite"] == 1 and np.isfinite(h["photo"]) for h in hist)
  assert "disp_l1" not in hist[0] and 0 < hist[0]["photo_frac"] <= 1 and hist[0]["ce"] == 0
  assert hist[1]["photo"] != hist[0]["photo"]                  # the disparity head moved
  moved = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), state.params, v["params"])
  # it reaches the head, the 3-D refinement and the feature extractor, and not the BEV head
  for name in ("disparity_head", "cost_vol_refine", "feature_extraction"):
    assert max(jax.tree.leaves(moved[name])) > 0, name
  bev = [k for k in moved if k not in ("disparity_head", "cost_vol_refine",
                                        "feature_extraction")]
  assert bev and max(max(jax.tree.leaves(moved[k])) for k in bev) == 0, bev


def test_the_train_step_traces_without_disparity_in_the_batch():
  """The whole train step (forward, the photometric loss, gradients, Adam) traced, not
  compiled, on a batch without `disparity`: nothing in it reads the label."""
  import functools

  from sbevnet_jax import training
  c = _config()
  m = models.build_model(c)
  v = models.variable_shapes(m)
  batch = fakes.rendered_batch(c, 2)
  del batch["disparity"]
  tx = training.make_optimizer(c)
  state = jax.eval_shape(lambda v: training.create_train_state(v, tx, jax.random.key(0)), v)
  _, metrics = jax.eval_shape(functools.partial(training.train_step, model=m, config=c),
                              state, batch)
  assert {"photo", "photo_smooth", "photo_frac"} <= set(metrics) and "disp_l1" not in metrics


def test_photometric_loss_is_ignored_by_a_variant_without_a_cost_volume():
  c = _config("ipm_unet")
  assert "disparity_head" not in models.variable_shapes(models.build_model(c))["params"]


def test_negative_photometric_weight_is_refused_naming_the_field():
  from sbevnet_jax import errors, validate
  c = _config(photometric=-1.0)
  c.data.dataset_json = "x/dataset.json"
  with pytest.raises(errors.ConfigError, match=r"loss.photometric_weight=-1.0"):
    validate.check_config(c, training=True)
