"""sbevnet-jax: SBEVNet (stereo bird's-eye-view layout estimation) in JAX/Flax.

`sbevnet_jax.make_predict_fn(config)` gives a jit-compiled `predict(variables, batch)`
(`sbevnet_jax.predict.inference`; everything about prediction is in `sbevnet_jax.predict`);
see README.md. Importing the package before jax applies the CPU XLA flags of
`sbevnet_jax.xla_flags` (opt out with SBEVNET_NO_XLA_FLAGS=1).
"""
from sbevnet_jax import xla_flags as _xla_flags

_xla_flags.apply()

__version__ = "0.1.0"


def __getattr__(name):
  if name == "make_predict_fn":
    # Lazy: `import sbevnet_jax` must stay light (it runs before jax, to set the XLA flags).
    from sbevnet_jax.predict.inference import make_predict_fn
    return make_predict_fn
  raise AttributeError(f"module 'sbevnet_jax' has no attribute {name!r}")
