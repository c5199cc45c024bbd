"""sharding helpers: compiling ahead of time."""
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
