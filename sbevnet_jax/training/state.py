"""Training state and step: `TrainState`, the optimiser, the pure train step and its
compiled data-parallel form, and the state's initialisation, restore and save."""
from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from sbevnet_jax import (
  checkpoints,
  config_lib,
  losses,
  sharding,
)

# ----------------------------------------------------------------------------- state, optimiser


@flax.struct.dataclass
class TrainState:
  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array
  tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)

  @property
  def variables(self) -> dict:
    return {"params": self.params, "batch_stats": self.batch_stats}


def learning_rate(config: ml_collections.ConfigDict) -> Callable[[Any], Any]:
  """The schedule: constant `optim.lr` (the authors' Adam without decay)."""
  return _schedule(float(config.optim.lr))


def _schedule(lr: float) -> Callable[[Any], Any]:
  return optax.constant_schedule(lr)


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Adam(lr, b1, b2), with global-norm clipping first when `optim.grad_clip > 0`.

  Equal settings give the same (stateless) object, so train states built from equal configs
  have equal tree structures and share compiled programs (`sharding.aot_compile`'s key)."""
  o = config.optim
  return _optimizer(float(o.lr), float(o.b1), float(o.b2), float(o.grad_clip))


@functools.lru_cache(maxsize=16)
def _optimizer(lr: float, b1: float, b2: float, grad_clip: float) -> optax.GradientTransformation:
  adam = optax.adam(_schedule(lr), b1=b1, b2=b2)
  if grad_clip > 0:
    return optax.chain(optax.clip_by_global_norm(grad_clip), adam)
  return adam


def create_train_state(variables: Mapping, tx: optax.GradientTransformation,
                       rng: jax.Array) -> TrainState:
  params = variables["params"]
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    batch_stats=variables.get("batch_stats", {}), opt_state=tx.init(params),
                    rng=rng, tx=tx)


# ----------------------------------------------------------------------------- train step


def train_step(state: TrainState, batch: Mapping[str, jax.Array], *, model: Any,
               config: ml_collections.ConfigDict) -> tuple[TrainState, dict]:
  """One optimiser step on a (global) batch; pure, no host transfers.

  A non-finite loss or gradient norm leaves the state unchanged (metrics['finite'] = 0), so the
  host can stop with the last good state and checkpoints intact.
  """
  def loss_fn(params):
    variables = {"params": params, "batch_stats": state.batch_stats}
    (log_probs, aux), new_vars = model.apply(variables, batch, train=True,
                                             mutable=["batch_stats"])
    loss, parts = losses.sbevnet_loss(log_probs, aux, batch, config)
    return loss, (parts, new_vars["batch_stats"])

  (loss, (parts, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  grad_norm = optax.tree.norm(grads)
  finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
  new = state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                      opt_state=opt_state)
  keep = lambda n, o: jnp.where(finite, n, o)
  new = jax.tree.map(keep, new, state.replace(step=state.step + 1))
  metrics = dict(parts, loss=loss, grad_norm=grad_norm, param_norm=optax.tree.norm(params),
                 update_norm=optax.tree.norm(updates), lr=learning_rate(config)(state.step),
                 finite=finite.astype(jnp.float32))
  return new, metrics


def compile_train_step(model: Any, config: ml_collections.ConfigDict, mesh):
  """`train_step` jitted once: batch sharded over 'data', state replicated and donated."""
  rep = sharding.replicated(mesh)
  step = functools.partial(train_step, model=model, config=config)
  return jax.jit(step, in_shardings=(rep, sharding.batch_sharding(mesh)),
                 out_shardings=(rep, rep), donate_argnums=(0,))


def compiled_train_step(model: Any, config: ml_collections.ConfigDict, mesh, state: TrainState,
                        sample: Mapping[str, Any]):
  """`compile_train_step` compiled for `state` and a global batch of `optim.batch_size`
  `sample`s: the program a run of `config` trains with, compiled once per model and
  `config_lib.program_key` (`sharding.aot_compile`'s key)."""
  batch = sharding.abstract_batch(sample, int(config.optim.batch_size), mesh)
  key = ("train_step", model, config_lib.program_key(config))
  return sharding.aot_compile(compile_train_step(model, config, mesh), state, batch,
                              opt_level=int(config.train.get("xla_opt_level", -1)), key=key)


# ----------------------------------------------------------------------------- restore / init


def _zeros_like_batch(sample: Mapping[str, np.ndarray]) -> dict:
  return {k: np.zeros((1,) + np.shape(v), np.asarray(v).dtype) for k, v in sample.items()}


def init_state(model: Any, config: ml_collections.ConfigDict, sample: Mapping, mesh,
               tx: optax.GradientTransformation) -> TrainState:
  """A fresh replicated state from `config.seed` (the same on every process).

  The zero batch is an argument of the jitted init, not a closure constant: as a constant, XLA
  would constant-fold the whole forward pass at compile time (minutes on a CPU).
  """
  rep = sharding.replicated(mesh)
  dummy = sharding.put_replicated(_zeros_like_batch(sample), mesh)
  rng = sharding.put_replicated(np.asarray(jax.random.PRNGKey(int(config.seed))), mesh)

  def init(r, batch):
    init_rng, state_rng = jax.random.split(r)
    variables = model.init(init_rng, batch, train=False)
    return create_train_state(variables, tx, state_rng)

  key = ("init", model, tx, config_lib.program_key(config))
  return sharding.aot_compile(jax.jit(init, out_shardings=rep), rng, dummy,
                              opt_level=0, key=key)(rng, dummy)


def _train_items(state: TrainState) -> dict:
  return {"opt_state": state.opt_state, "rng": state.rng, "step": state.step}


def save_state(mngr, state: TrainState, meta: Mapping) -> None:
  checkpoints.save(mngr, int(jax.device_get(state.step)), variables=state.variables,
                   train=_train_items(state), meta=meta)


def restore_or_init(mngr, model: Any, config: ml_collections.ConfigDict, sample: Mapping,
                    mesh, tx: optax.GradientTransformation) -> tuple[TrainState, str, dict]:
  """Precedence: resume from this run's checkpoints > `config.init_from` > fresh init.
  Returns (state, how, the resumed checkpoint's meta or {})."""
  state = init_state(model, config, sample, mesh, tx)
  found = checkpoints.restore_latest_good(mngr, str(os.path.dirname(str(mngr.directory))),
                                          variables=state.variables, train=_train_items(state))
  if found is not None:
    step, variables, train, meta = found
    state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"],
                          opt_state=train["opt_state"], rng=train["rng"], step=train["step"])
    return state, f"resumed from step {step}", meta
  if config.init_from:
    variables, src_step = checkpoints.restore_variables(config.init_from)
    checkpoints.check_structure(variables["params"], state.params,
                                f"config.init_from={config.init_from!r}",
                                f"; check config.model in {config.init_from}/config.json")
    variables = sharding.put_replicated(variables, mesh)
    state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"],
                          opt_state=jax.jit(tx.init, out_shardings=sharding.replicated(mesh))(
                              variables["params"]))
    return state, f"initialised from {config.init_from} (step {src_step})", {}
  return state, f"fresh initialisation (seed {config.seed})", {}
