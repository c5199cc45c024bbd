"""sharding helpers: compiling ahead of time."""
import collections

import jax
import jax.numpy as jnp
import numpy as np

from sbevnet_jax import host_malloc, sharding


def test_aot_compile_returns_a_working_executable_after_releasing_the_heap(monkeypatch):
  """`aot_compile` trims the C heap after compiling; the executable it returns still runs."""
  calls = []
  real = host_malloc.release_freed_heap
  monkeypatch.setattr(host_malloc, "release_freed_heap", lambda: calls.append(1) or real())
  f = sharding.aot_compile(jax.jit(lambda x: x * 2 + 1), jnp.arange(3.0))
  np.testing.assert_array_equal(f(jnp.arange(3.0)), [1.0, 3.0, 5.0])
  assert calls == [1]
  assert isinstance(real(), bool)


def test_aot_compile_reuses_a_program_only_for_an_equal_key_and_signature(monkeypatch):
  """A keyed program is compiled once per (key, options, argument signature); another key,
  shape or dtype compiles anew, the oldest beyond `_KEEP` is dropped, and an unhashable key is
  never reused."""
  monkeypatch.setattr(sharding, "_PROGRAMS", collections.OrderedDict())
  lowered = []

  class Counting:
    def __init__(self, f):
      self.jitted = jax.jit(f)

    def lower(self, *args):
      lowered.append(args)
      return self.jitted.lower(*args)

  double, triple = Counting(lambda x: x * 2), Counting(lambda x: x * 3)
  a = sharding.aot_compile(double, jnp.arange(3.0), key=("double", 1))
  assert sharding.aot_compile(double, jnp.ones(3), key=("double", 1)) is a     # same signature
  assert len(lowered) == 1
  b = sharding.aot_compile(triple, jnp.arange(3.0), key=("triple", 1))         # another key
  np.testing.assert_array_equal(b(jnp.arange(3.0)), [0.0, 3.0, 6.0])
  assert sharding.aot_compile(double, jnp.arange(4.0), key=("double", 1)) is not a   # shape
  assert sharding.aot_compile(double, jnp.arange(3), key=("double", 1)) is not a     # dtype
  assert sharding.aot_compile(double, jnp.arange(3.0), key=("double", 1),
                              opt_level=0) is not a                           # options
  assert len(lowered) == 5
  assert len(sharding._PROGRAMS) <= sharding._KEEP                            # oldest dropped
  assert sharding.aot_compile(double, jnp.arange(3.0), key=("double", 1)) is not a
  assert len(lowered) == 6
  sharding.aot_compile(double, jnp.arange(3.0), key=[1])                      # unhashable
  sharding.aot_compile(double, jnp.arange(3.0), key=[1])
  assert len(lowered) == 8
  sharding.aot_compile(double, jnp.arange(3.0))                               # no key
  assert len(lowered) == 9


def test_equal_optimiser_settings_give_one_object_so_states_share_programs():
  from sbevnet_jax import config_lib, training
  c = config_lib.base_config()
  assert training.make_optimizer(c) is training.make_optimizer(config_lib.with_seed(c, 5))
  assert config_lib.program_key(c) == config_lib.program_key(config_lib.with_seed(c, 5))
  neutral = config_lib.apply_overrides(c, {"data.num_workers": 3, "train.log_every": 7})
  assert config_lib.program_key(neutral) == config_lib.program_key(c)
  c2 = config_lib.apply_overrides(c, {"optim.lr": 0.5})
  assert training.make_optimizer(c2) is not training.make_optimizer(c)
  assert config_lib.program_key(c2) != config_lib.program_key(c)
