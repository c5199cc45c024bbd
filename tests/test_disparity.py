"""The disparity head (soft-argmin, cost upsampling) and SBEVNet's optional disparity loss."""
import fakes
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbevnet_jax import losses, models
from sbevnet_jax.models import disparity


def test_soft_argmin_of_one_hot_cost_is_that_disparity():
  d_true = np.array([[[0, 3, 7], [12, 15, 5]]])                        # (1, 2, 3)
  cost = 60.0 * jax.nn.one_hot(d_true, 16, axis=1)                    # (1, 16, 2, 3)
  np.testing.assert_allclose(disparity.soft_argmin(cost), d_true, atol=1e-4)
  # two equal peaks: the mean of the two
  two = 60.0 * (jax.nn.one_hot(2, 16) + jax.nn.one_hot(6, 16))[None, :, None, None]
  np.testing.assert_allclose(disparity.soft_argmin(two), 4.0, atol=1e-4)


def test_upsampled_level_k_lands_on_disparity_4k():
  n_levels, max_disp = 4, 16
  for k in range(n_levels - 1):                       # interior levels: symmetric neighbours
    cost = 40.0 * jax.nn.one_hot(k, n_levels)[None, :, None, None] * jnp.ones((1, 1, 2, 3))
    up = disparity.upsample_cost(cost, max_disp)
    assert up.shape == (1, max_disp, 8, 12)
    np.testing.assert_allclose(up[0, 4 * k], 40.0, atol=1e-5)          # level k at disparity 4k
    np.testing.assert_allclose(up[0, 4 * k + 2], 20.0, atol=1e-5)      # halfway to level k + 1
    np.testing.assert_allclose(disparity.soft_argmin(up), 4.0 * k, atol=1e-3)
  # past the last level: its cost repeats (no extrapolation)
  cost = jnp.arange(n_levels, dtype=jnp.float32)[None, :, None, None] * jnp.ones((1, 1, 1, 1))
  up = disparity.upsample_cost(cost, max_disp)
  np.testing.assert_allclose(up[0, :, 0, 0], np.minimum(np.arange(16) / 4, 3), atol=1e-6)


def test_upsampling_is_bilinear_over_the_image():
  # a cost linear in the feature row (and column) reads back, at output pixel j, the feature
  # position (j + 0.5) / 4 - 0.5 (align_corners=False), clamped at the borders
  h, w = 3, 5
  rows = jnp.arange(h, dtype=jnp.float32)[:, None] * jnp.ones((1, w))
  cols = jnp.ones((h, 1)) * jnp.arange(w, dtype=jnp.float32)[None, :]
  cost = jnp.stack([rows, 10.0 * cols])[None]                          # (1, 2, h, w)
  up = disparity.upsample_cost(cost, 8)                                # (1, 8, 4h, 4w)
  want_r = np.clip((np.arange(4 * h) + 0.5) / 4 - 0.5, 0, h - 1)
  want_c = np.clip((np.arange(4 * w) + 0.5) / 4 - 0.5, 0, w - 1)
  np.testing.assert_allclose(up[0, 0], np.broadcast_to(want_r[:, None], (4 * h, 4 * w)),
                             atol=1e-5)
  np.testing.assert_allclose(up[0, 7], 10 * np.broadcast_to(want_c[None], (4 * h, 4 * w)),
                             atol=1e-4)                                # disparity 7 > 4: level 1


def tiny_config(weight=1.0, variant="full"):
  c = fakes.tiny_config(variant, n_classes=11)
  c.loss.disparity_weight = weight
  return c




def test_head_is_its_own_subtree_only_when_the_weight_is_positive():
  with_head = models.variable_shapes(models.build_model(tiny_config(1.0)))
  without = models.variable_shapes(models.build_model(tiny_config(0.0)))
  assert "disparity_head" in with_head["params"] and "disparity_head" not in without["params"]
  rest = {k: v for k, v in with_head["params"].items() if k != "disparity_head"}
  assert jax.tree.structure(rest) == jax.tree.structure(without["params"])
  # ipm_unet has no cost volume: no head, and the loss ignores the weight
  assert "disparity_head" not in models.variable_shapes(
      models.build_model(tiny_config(1.0, "ipm_unet")))["params"]


def test_model_returns_full_resolution_disparity():
  c = tiny_config(1.0)
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(0), c)
  b = fakes.rendered_batch(c, 1)
  _, aux = jax.eval_shape(lambda v, b: m.apply(v, b, train=False), v, b)
  assert aux["disparity"].shape == (1, 32, 64)
  assert aux["disparity_cost"].shape == (1, 16, 32, 64)


def test_batch_without_disparity_is_refused_at_trace_time():
  c = tiny_config(0.5)
  m = models.build_model(c)
  v = models.variable_shapes(m)
  b = fakes.rendered_batch(c, 1)
  del b["disparity"]

  def loss(v, b):
    (lp, aux), _ = m.apply(v, b, train=True, mutable=["batch_stats"])
    return losses.sbevnet_loss(lp, aux, b, c)[0]

  with pytest.raises(ValueError, match=r"no 'disparity'.*loss.disparity_weight=0.5"):
    jax.eval_shape(loss, v, b)


@pytest.mark.slow
@fakes.same_program(fakes.LABEL_SMOKE_STEREO)      # the study tests' stereo train step
def test_a_few_train_steps_reduce_the_disparity_loss():
  c = fakes.label_smoke_config("stereo")
  assert c.loss.disparity_weight > 0
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(0), c)
  batch = fakes.rendered_batch(c, c.optim.batch_size)
  assert float(losses.known_disparity(batch["disparity"], c.geometry.max_disp).mean()) > 0.3
  hist = fakes.train_steps(m, c, v, batch, 5)
  assert all(np.isfinite(h["disp_l1"]) and np.isfinite(h["disp_epe"]) for h in hist)
  assert hist[-1]["disp_l1"] < 0.8 * hist[0]["disp_l1"], [h["disp_l1"] for h in hist]
