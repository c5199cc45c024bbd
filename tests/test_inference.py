"""make_predict_fn: one compile, the model's output, clear errors, no IPM for cmd."""
import fakes
import jax
import numpy as np
import pytest

import sbevnet_jax
from sbevnet_jax import models

random_batch = fakes.random_batch


tiny_config = fakes.tiny_model_config



@pytest.mark.slow
def test_predict_fn_matches_apply_and_compiles_once():
  c = tiny_config("cmd")
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(0), c)
  predict = sbevnet_jax.make_predict_fn(c)
  outs = [predict(v, random_batch(c, seed=s)) for s in range(3)]
  assert predict._cache_size() == 1                        # same shapes: no retrace
  direct = jax.jit(lambda v, b: m.apply(v, b, train=False)[0])(v, random_batch(c, seed=2))
  np.testing.assert_allclose(outs[2], direct, atol=1e-6)
  assert outs[0].shape == (2, 20, 20, 6)


def test_predict_fn_rejects_wrong_sizes_before_compiling():
  c = tiny_config("stereo")
  predict = sbevnet_jax.make_predict_fn(c)
  m = models.build_model(c)
  v = models.init_variables(m, 0, c)
  b = random_batch(c)
  b["right"] = np.zeros((2, 36, 64, 3), np.float32)
  with pytest.raises(ValueError, match=r"batch\['right'\]"):
    predict(v, b)


@pytest.mark.slow
def test_cmd_and_stereo_predict_without_any_ipm_input():
  """SBEVNet-CMD at inference is its stereo head: the IPM inputs are not read."""
  for variant in ("cmd", "stereo"):
    c = tiny_config(variant)
    v = models.init_variables(models.build_model(c), 0, c)
    b = random_batch(c, seed=1)
    predict = sbevnet_jax.make_predict_fn(c)
    with_ipm = predict(v, b)
    without = predict(v, {k: b[k] for k in ("left", "right", "cam")})
    np.testing.assert_array_equal(np.asarray(with_ipm), np.asarray(without))
