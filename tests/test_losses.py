"""Masked cross-entropy and CMD loss against hand computations."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sbevnet_jax import config_lib as common
from sbevnet_jax import losses


def _log_probs(rng, shape):
  return jax.nn.log_softmax(jnp.asarray(rng.normal(size=shape), jnp.float32), axis=-1)


def test_masked_ce_matches_hand_value():
  lp = np.log(np.array([[[[0.5, 0.25, 0.25], [0.1, 0.8, 0.1]],
                         [[0.2, 0.2, 0.6], [1 / 3, 1 / 3, 1 / 3]]]], np.float32))  # (1,2,2,3)
  labels = np.array([[[0, 1], [2, 0]]])
  mask = np.array([[[True, True], [False, True]]])
  loss, n = losses.masked_cross_entropy(jnp.asarray(lp), jnp.asarray(labels), jnp.asarray(mask))
  want = -(np.log(0.5) + np.log(0.8) + np.log(1 / 3)) / 3
  np.testing.assert_allclose(loss, want, rtol=1e-6)
  assert float(n) == 3


def test_masked_ce_ignores_labels_outside_mask():
  rng = np.random.default_rng(0)
  lp = _log_probs(rng, (2, 8, 8, 5))
  labels = rng.integers(0, 5, size=(2, 8, 8))
  mask = rng.random((2, 8, 8)) < 0.5
  other = np.where(mask, labels, rng.integers(0, 5, size=labels.shape))
  other_far = np.where(mask, labels, 999)  # out-of-range ids under the mask are harmless
  a, _ = losses.masked_cross_entropy(lp, jnp.asarray(labels), jnp.asarray(mask))
  b, _ = losses.masked_cross_entropy(lp, jnp.asarray(other), jnp.asarray(mask))
  c, _ = losses.masked_cross_entropy(lp, jnp.asarray(other_far), jnp.asarray(mask))
  assert float(a) == float(b) == float(c)
  # ... and its gradient there is exactly zero.
  g = jax.grad(lambda x: losses.masked_cross_entropy(x, jnp.asarray(labels),
                                                     jnp.asarray(mask))[0])(lp)
  assert np.all(np.asarray(g)[~mask] == 0) and np.any(np.asarray(g)[mask] != 0)
  # Changing a visible label does change the loss.
  flip = labels.copy()
  y, x = np.argwhere(mask[0])[0]
  flip[0, y, x] = (flip[0, y, x] + 1) % 5
  d, _ = losses.masked_cross_entropy(lp, jnp.asarray(flip), jnp.asarray(mask))
  assert float(d) != float(a)


def test_masked_ce_empty_mask_is_zero_not_nan():
  lp = _log_probs(np.random.default_rng(1), (1, 4, 4, 3))
  loss, n = losses.masked_cross_entropy(lp, jnp.zeros((1, 4, 4), jnp.int32),
                                        jnp.zeros((1, 4, 4), bool))
  assert float(loss) == 0.0 and float(n) == 0.0


def test_first_k_l1_hand_value_and_k_all():
  ipm = np.arange(2 * 2 * 3, dtype=np.float32).reshape(1, 2, 1, 6) / 4  # (1,2,1,6)
  st = np.zeros((1, 2, 1, 8), np.float32)
  st[..., 0] = 1.0
  got = losses.first_k_l1(jnp.asarray(ipm), jnp.asarray(st), k=2)
  want = np.mean(np.abs(ipm[..., :2] - st[..., :2]))
  np.testing.assert_allclose(got, want, rtol=1e-6)
  got_all = losses.first_k_l1(jnp.asarray(ipm), jnp.asarray(st), k=-1)
  np.testing.assert_allclose(got_all, np.mean(np.abs(ipm - st[..., :6])), rtol=1e-6)
  with pytest.raises(ValueError, match="cmd_k"):
    losses.first_k_l1(jnp.asarray(ipm), jnp.asarray(st), k=7)


def test_first_k_l1_stop_grad_ipm():
  ipm, st = jnp.ones((1, 2, 2, 3)), jnp.zeros((1, 2, 2, 3))
  g_free = jax.grad(lambda a: losses.first_k_l1(a, st, 2))(ipm)
  g_stop = jax.grad(lambda a: losses.first_k_l1(a, st, 2, stop_grad_ipm=True))(ipm)
  assert float(jnp.abs(g_free).sum()) > 0 and float(jnp.abs(g_stop).sum()) == 0


def test_cmd_total_is_weighted_sum_of_hand_parts():
  rng = np.random.default_rng(2)
  c = common.base_config()
  c.model.variant, c.model.cmd_k = "cmd", 3
  c.loss.cmd_ce_stereo_weight, c.loss.cmd_ce_ipm_weight, c.loss.cmd_l1_weight = 1.0, 0.5, 2.0
  lp, lp_ipm = _log_probs(rng, (2, 4, 4, 5)), _log_probs(rng, (2, 4, 4, 5))
  aux = {"log_probs_ipm": lp_ipm,
         "bev_ipm_feats": jnp.asarray(rng.normal(size=(2, 4, 4, 4)), jnp.float32),
         "bev_stereo": jnp.asarray(rng.normal(size=(2, 4, 4, 6)), jnp.float32)}
  labels = rng.integers(0, 5, size=(2, 4, 4))
  mask = rng.random((2, 4, 4)) < 0.7
  batch = {"label": jnp.asarray(labels), "mask": jnp.asarray(mask)}
  total, parts = losses.sbevnet_loss(lp, aux, batch, c)

  def ce(l):
    picked = np.take_along_axis(np.asarray(l), labels[..., None], -1)[..., 0]
    return -picked[mask].mean()

  l1 = np.abs(np.asarray(aux["bev_ipm_feats"])[..., :3]
              - np.asarray(aux["bev_stereo"])[..., :3]).mean()
  np.testing.assert_allclose(parts["ce"], ce(lp), rtol=1e-5)
  np.testing.assert_allclose(parts["ce_ipm"], ce(lp_ipm), rtol=1e-5)
  np.testing.assert_allclose(parts["cmd_l1"], l1, rtol=1e-5)
  np.testing.assert_allclose(total, ce(lp) + 0.5 * ce(lp_ipm) + 2.0 * l1, rtol=1e-5)
  # Non-cmd variants use the plain masked CE only.
  c.model.variant = "full"
  total_full, parts_full = losses.sbevnet_loss(lp, aux, batch, c)
  np.testing.assert_allclose(total_full, ce(lp), rtol=1e-5)
  assert "cmd_l1" not in parts_full


def test_cmd_without_ipm_head_names_the_missing_key():
  c = common.base_config()
  c.model.variant = "cmd"
  lp = _log_probs(np.random.default_rng(3), (1, 2, 2, 3))
  batch = {"label": jnp.zeros((1, 2, 2), jnp.int32), "mask": jnp.ones((1, 2, 2), bool)}
  with pytest.raises(KeyError, match="log_probs_ipm"):
    losses.sbevnet_loss(lp, {}, batch, c)


def test_smooth_l1_and_epe_on_hand_made_maps():
  np.testing.assert_allclose(losses.smooth_l1(jnp.array([0.0, 0.5, -0.5, 1.0, -3.0])),
                             [0.0, 0.125, 0.125, 0.5, 2.5])
  target = np.array([[[2.0, 4.0], [10.0, 0.0]]], np.float32)   # 0 = unknown
  pred = np.array([[[2.5, 1.0], [10.0, 7.0]]], np.float32)     # errors 0.5, -3, 0, (7)
  l1, epe, n = losses.disparity_loss(jnp.asarray(pred), jnp.asarray(target), max_disp=16)
  np.testing.assert_allclose(l1, (0.125 + 2.5 + 0.0) / 3, rtol=1e-6)
  np.testing.assert_allclose(epe, (0.5 + 3.0 + 0.0) / 3, rtol=1e-6)
  assert float(n) == 3


def test_unknown_and_out_of_range_disparities_contribute_nothing():
  rng = np.random.default_rng(4)
  target = rng.uniform(0.5, 15.0, size=(2, 6, 8)).astype(np.float32)
  target[:, :2] = 0.0                                           # unknown
  target[:, 2, :3] = 20.0                                       # beyond max_disp = 16
  known = (target > 0) & (target < 16)
  pred = rng.uniform(0, 16, size=target.shape).astype(np.float32)
  other = np.where(known, pred, pred + 100.0)
  a = losses.disparity_loss(jnp.asarray(pred), jnp.asarray(target), 16)
  b = losses.disparity_loss(jnp.asarray(other), jnp.asarray(target), 16)
  np.testing.assert_allclose(a[0], b[0], rtol=1e-6)
  np.testing.assert_allclose(a[1], b[1], rtol=1e-6)
  assert float(a[2]) == known.sum()
  g = jax.grad(lambda p: losses.disparity_loss(p, jnp.asarray(target), 16)[0])(jnp.asarray(pred))
  assert np.all(np.asarray(g)[~known] == 0) and np.any(np.asarray(g)[known] != 0)
  # no known pixel: 0, not NaN
  z = losses.disparity_loss(jnp.asarray(pred), jnp.zeros_like(jnp.asarray(target)), 16)
  assert float(z[0]) == 0.0 and float(z[1]) == 0.0


def test_disparity_weight_adds_the_weighted_smooth_l1_as_its_own_part():
  rng = np.random.default_rng(5)
  c = common.base_config()
  c.geometry.max_disp = 16
  lp = _log_probs(rng, (2, 4, 4, 5))
  labels = rng.integers(0, 5, size=(2, 4, 4))
  mask = rng.random((2, 4, 4)) < 0.7
  target = rng.uniform(0, 20, size=(2, 8, 12)).astype(np.float32)
  pred = rng.uniform(0, 16, size=(2, 8, 12)).astype(np.float32)
  batch = {"label": jnp.asarray(labels), "mask": jnp.asarray(mask),
           "disparity": jnp.asarray(target)}
  aux = {"disparity": jnp.asarray(pred)}
  ce, _ = losses.masked_cross_entropy(lp, jnp.asarray(labels), jnp.asarray(mask))
  l1, epe, _ = losses.disparity_loss(aux["disparity"], batch["disparity"], 16)
  c.loss.disparity_weight = 0.0
  total0, parts0 = losses.sbevnet_loss(lp, aux, batch, c)
  assert "disp_l1" not in parts0
  np.testing.assert_allclose(total0, ce, rtol=1e-6)
  c.loss.disparity_weight = 0.25
  total, parts = losses.sbevnet_loss(lp, aux, batch, c)
  np.testing.assert_allclose(total, ce + 0.25 * l1, rtol=1e-6)
  np.testing.assert_allclose(parts["disp_l1"], l1, rtol=1e-6)
  np.testing.assert_allclose(parts["disp_epe"], epe, rtol=1e-6)
  with pytest.raises(ValueError, match=r"batch has no 'disparity'.*loss.disparity_weight=0.25"):
    losses.sbevnet_loss(lp, aux, {"label": batch["label"], "mask": batch["mask"]}, c)
  with pytest.raises(KeyError, match="aux\\['disparity'\\]"):
    losses.sbevnet_loss(lp, {}, batch, c)
  c.model.variant = "ipm_unet"                                  # no cost volume: ignored
  total_ipm, parts_ipm = losses.sbevnet_loss(lp, {}, {"label": batch["label"],
                                                      "mask": batch["mask"]}, c)
  np.testing.assert_allclose(total_ipm, ce, rtol=1e-6)
