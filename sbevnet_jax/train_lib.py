"""The SBEVNet training loop as a library: `train_and_evaluate(config, workdir)`.

Pieces, each small and testable alone:

* `TrainState` + `make_optimizer` + `create_train_state`.
* `train_step(state, batch, *, model, tx, config)`: pure; `compile_train_step` jit-compiles it
  once over a 1-axis ('data',) device mesh: the batch is sharded along the batch axis
  (`NamedSharding(mesh, P('data'))`), the state replicated, the state buffers donated. Under
  this form XLA computes BatchNorm statistics and gradients over the *global* batch (no
  `axis_name`), so 1 device, N devices and N processes give the same step.
* `TrainBatches`: the deterministic map step -> global batch (a seeded permutation per
  epoch); each process loads only its own rows. The data position is a function of the step,
  so a resumed run sees exactly the batches the uninterrupted one would have seen.
* `eval_step` / `run_eval`: masked confusion matrix over the test split (`eval_lib`'s
  protocol and IoU), per-class IoU.
* `is_collapsed`: the authors' check (one class > 85% of the predicted BEV cells).
* `MetricWriter`: JSONL + TensorBoard (tensorboardX), process 0 only.

Start-up precedence (`restore_or_init`): resume from `workdir/checkpoints` if it holds a
complete step; else `config.init_from` (params and batch_stats of another run directory, fresh
optimizer); else a fresh initialisation from `config.seed`.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import os
import time
from typing import Any, Callable, Iterator, Mapping, Sequence

from absl import logging
import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
import tqdm

from sbevnet_jax import checkpoints
from sbevnet_jax import eval_lib
from sbevnet_jax import losses

TRAIN_KEYS = ("left", "right", "ipm_rgb", "ipm_m", "cam", "label", "mask")
COLLAPSED_FILE = "COLLAPSED.json"


class NonFiniteError(FloatingPointError):
  """A non-finite loss or gradient norm; the state of the step before it is kept."""


class TrainingCollapsed(RuntimeError):
  """The authors' collapse check fired: one class covers most predicted BEV cells."""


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
  return optax.constant_schedule(float(config.optim.lr))


def make_optimizer(config: ml_collections.ConfigDict) -> optax.GradientTransformation:
  """Adam(lr, b1, b2), with global-norm clipping first when `optim.grad_clip > 0`."""
  o = config.optim
  adam = optax.adam(learning_rate(config), b1=float(o.b1), b2=float(o.b2))
  if float(o.grad_clip) > 0:
    return optax.chain(optax.clip_by_global_norm(float(o.grad_clip)), adam)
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


def make_mesh(devices: Sequence[Any] | None = None) -> Mesh:
  """A 1-axis ('data',) mesh over all devices of all processes."""
  devices = jax.devices() if devices is None else list(devices)
  return Mesh(np.asarray(devices), ("data",))


def compile_train_step(model: Any, config: ml_collections.ConfigDict, mesh: Mesh):
  """`train_step` jitted once: batch sharded over 'data', state replicated and donated."""
  replicated = NamedSharding(mesh, P())
  step = functools.partial(train_step, model=model, config=config)
  return jax.jit(step, in_shardings=(replicated, NamedSharding(mesh, P("data"))),
                 out_shardings=(replicated, replicated), donate_argnums=(0,))


def aot_compile(jitted, *args, opt_level: int = -1):
  """`jitted.lower(*args).compile()`: compiled exactly once, for these shapes and shardings.

  `opt_level` >= 0 sets XLA's backend optimisation level for this function only (0 compiles
  the CPU code several times faster and runs it somewhat slower: right for run-once init and
  for smoke runs; -1 keeps XLA's default).
  """
  options = None if opt_level < 0 else {"xla_backend_optimization_level": int(opt_level)}
  return jitted.lower(*args).compile(compiler_options=options)


def abstract_batch(sample: Mapping[str, Any], global_batch: int, mesh: Mesh) -> dict:
  """ShapeDtypeStructs of a global batch of `sample`s, sharded along the batch axis."""
  sharding = NamedSharding(mesh, P("data"))
  return {k: jax.ShapeDtypeStruct((global_batch,) + np.shape(v), np.asarray(v).dtype,
                                  sharding=sharding) for k, v in sample.items()}


def put_replicated(tree: Any, mesh: Mesh) -> Any:
  """Host values (identical on every process) -> arrays replicated over the mesh."""
  sharding = NamedSharding(mesh, P())

  def put(x):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

  return jax.tree.map(put, tree)


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict:
  """This process's rows of a global batch -> global arrays sharded along the batch axis."""
  sharding = NamedSharding(mesh, P("data"))
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
          for k, v in batch.items()}


# ----------------------------------------------------------------------------- data


def train_subset(n: int, fraction: float, seed: int = 0) -> np.ndarray:
  """Indices of a seeded subset (`round(fraction * n)`, at least 1) of a split of size n.

  The subset seed is fixed (0) and independent of `config.seed`, so all seeds of an ensemble
  at the same `train_fraction` train on the same samples, and a smaller fraction's subset is
  contained in a larger one's.
  """
  if not 0.0 < fraction <= 1.0:
    raise ValueError(f"config.train_fraction={fraction}: must be in (0, 1]")
  k = max(1, int(round(fraction * n)))
  return np.sort(np.random.default_rng(seed).permutation(n)[:k])


def stack(samples: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> dict:
  return {k: np.stack([np.asarray(s[k]) for s in samples]) for k in keys}


class TrainBatches:
  """Deterministic global batches: step -> rows of a seeded per-epoch permutation.

  Global batch g of epoch e holds `indices[perm_e[g*B:(g+1)*B]]` (drop remainder); process p
  of P loads rows [p*B/P, (p+1)*B/P) of it.
  """

  def __init__(self, source: Any, *, indices: np.ndarray, global_batch: int, seed: int,
               process_index: int = 0, process_count: int = 1, keys=TRAIN_KEYS,
               num_threads: int = 2):
    if global_batch % process_count:
      raise ValueError(f"config.optim.batch_size={global_batch} is not divisible by the "
                       f"{process_count} processes")
    self.source, self.indices, self.global_batch = source, np.asarray(indices), global_batch
    self.seed, self.keys = int(seed), tuple(keys)
    self.local = global_batch // process_count
    self.offset = process_index * self.local
    self.steps_per_epoch = len(self.indices) // global_batch
    if self.steps_per_epoch == 0:
      raise ValueError(f"{len(self.indices)} training samples make no batch of "
                       f"config.optim.batch_size={global_batch}")
    self.num_threads = num_threads

  def position(self, step: int) -> dict:
    return {"epoch": step // self.steps_per_epoch, "batch_in_epoch": step % self.steps_per_epoch}

  @functools.lru_cache(maxsize=4)
  def _perm(self, epoch: int) -> np.ndarray:
    return np.random.default_rng([self.seed, epoch]).permutation(len(self.indices))

  def local_indices(self, step: int) -> np.ndarray:
    pos = self.position(step)
    start = pos["batch_in_epoch"] * self.global_batch + self.offset
    return self.indices[self._perm(pos["epoch"])[start:start + self.local]]

  def batch(self, step: int) -> dict:
    return stack([self.source[int(i)] for i in self.local_indices(step)], self.keys)

  def iterate(self, start: int, stop: int, prefetch: int = 2) -> Iterator[tuple[int, dict]]:
    """(step, local batch) for steps in [start, stop), loaded `prefetch` steps ahead."""
    with concurrent.futures.ThreadPoolExecutor(max(1, self.num_threads)) as pool:
      pending = {}
      for s in range(start, min(stop, start + prefetch)):
        pending[s] = pool.submit(self.batch, s)
      for s in range(start, stop):
        nxt = s + prefetch
        if nxt < stop:
          pending[nxt] = pool.submit(self.batch, nxt)
        yield s, pending.pop(s).result()


def eval_batches(source: Any, *, per_device: int, n_devices: int, process_index: int = 0,
                 process_count: int = 1, limit: int = 0,
                 keys=TRAIN_KEYS) -> Iterator[dict]:
  """The whole split in order, in global batches of per_device * n_devices samples.

  The last batch is padded with copies of the last sample, marked `valid = False`.
  """
  n = len(source) if limit <= 0 else min(limit, len(source))
  gb = per_device * n_devices
  local = gb // process_count
  for start in range(0, n, gb):
    rows = np.arange(start + process_index * local, start + (process_index + 1) * local)
    valid = rows < n
    samples = [source[int(min(r, n - 1))] for r in rows]
    out = stack(samples, keys)
    out["valid"] = valid
    yield out


# ----------------------------------------------------------------------------- eval


def eval_step(variables: Mapping, batch: Mapping[str, jax.Array], *, model: Any,
              n_classes: int) -> dict:
  """Masked confusion matrix, predicted-class histogram (all cells) and the argmax map.

  The confusion matrix is `eval_lib`'s (the authors' protocol, one distance ring):
  int32 [C + 1, C], row C = ground-truth ids outside [0, C).
  """
  log_probs, _ = model.apply(variables, batch, train=False)
  pred = jnp.argmax(log_probs, axis=-1).astype(jnp.int32)                  # (B, N, N)
  rings = jnp.zeros(pred.shape[1:], jnp.int32)
  cm = eval_lib.confusion_matrix(pred, batch["label"], eval_lib.counted_mask(batch), rings,
                                 n_classes=n_classes, n_rings=1)[0]
  hist = jnp.einsum("bnmc,b->c", jax.nn.one_hot(pred, n_classes), batch["valid"].astype(
      jnp.float32))
  return {"confusion": cm, "pred_hist": hist, "pred": pred}


def compile_eval_step(model: Any, n_classes: int, mesh: Mesh):
  replicated = NamedSharding(mesh, P())
  fn = functools.partial(eval_step, model=model, n_classes=n_classes)
  return jax.jit(fn, in_shardings=(replicated, NamedSharding(mesh, P("data"))),
                 out_shardings={"confusion": replicated, "pred_hist": replicated,
                                "pred": replicated})


def run_eval(eval_fn, variables, batches: Iterator[dict], mesh: Mesh, n_classes: int,
             n_images: int = 0, desc: str = "eval") -> dict:
  """Sums confusion matrices over `batches`; keeps the first `n_images` samples for pictures."""
  cm = np.zeros((n_classes + 1, n_classes), np.int64)
  hist = np.zeros((n_classes,), np.float64)
  images, n_samples = [], 0
  for batch in tqdm.tqdm(batches, desc=desc, leave=False, disable=jax.process_index() != 0):
    out = jax.device_get(eval_fn(variables, shard_batch(batch, mesh)))
    cm += out["confusion"]
    hist += out["pred_hist"]
    n_samples += int(batch["valid"].sum())
    for i in range(len(batch["valid"])):
      if len(images) < n_images and batch["valid"][i] and jax.process_index() == 0:
        images.append({k: batch[k][i] for k in ("left", "ipm_rgb", "label", "mask")}
                      | {"pred": out["pred"][i]})
  return {"confusion": cm, "pred_hist": hist, "images": images, "n_samples": n_samples}


def eval_metrics(cm: np.ndarray, config: ml_collections.ConfigDict) -> dict:
  """'miou' and 'iou/<name>' over `config.eval.class_ids` (eval_lib's protocol), and the pixel
  accuracy inside the mask."""
  out = eval_lib.flat_metrics(cm, eval_lib.class_ids_of(config))
  out["accuracy"] = float(np.trace(cm[:-1]) / max(cm.sum(), 1))
  return out


def is_collapsed(pred_hist: np.ndarray, threshold: float = 0.85) -> tuple[bool, int, float]:
  """The authors' check: does one class take more than `threshold` of the predicted cells?"""
  hist = np.asarray(pred_hist, np.float64)
  frac = float(hist.max() / max(hist.sum(), 1.0))
  return frac > threshold, int(hist.argmax()), frac


# ----------------------------------------------------------------------------- logging


class MetricWriter:
  """JSONL (`metrics.jsonl`) + TensorBoard events (`tb/`) in the run dir; process 0 only."""

  def __init__(self, run_dir: str, resume_step: int = 0, enabled: bool = True):
    self.enabled = enabled
    self.path = os.path.join(run_dir, "metrics.jsonl")
    self.tb = None
    if not enabled:
      return
    os.makedirs(run_dir, exist_ok=True)
    self._truncate_after(resume_step)
    from tensorboardX import SummaryWriter  # imported here: only process 0 needs it
    self.tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=resume_step or None)

  def _truncate_after(self, step: int) -> None:
    """Drops records past the resumed step (written by a run killed after its last save)."""
    if not os.path.exists(self.path):
      return
    with open(self.path) as f:
      keep = [l for l in f if l.strip() and json.loads(l).get("step", 0) <= step]
    with open(self.path, "w") as f:
      f.writelines(keep)

  def scalars(self, step: int, values: Mapping[str, float]) -> None:
    if not self.enabled:
      return
    rec = {"step": int(step), "time": time.time()} | {k: float(v) for k, v in values.items()}
    with open(self.path, "a") as f:
      f.write(json.dumps(rec) + "\n")
    for k, v in values.items():
      self.tb.add_scalar(k, float(v), int(step))

  def image(self, step: int, name: str, picture: np.ndarray) -> None:
    if self.enabled:
      self.tb.add_image(name, np.asarray(picture, np.uint8), int(step), dataformats="HWC")

  def close(self) -> None:
    if self.tb is not None:
      self.tb.close()


# ----------------------------------------------------------------------------- distributed


def maybe_initialize_distributed() -> bool:
  """`jax.distributed.initialize` from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
  JAX_PROCESS_ID when those are set (one process per host); a no-op otherwise or if done."""
  addr = os.environ.get("JAX_COORDINATOR_ADDRESS")
  if not addr or jax.distributed.is_initialized():
    return False
  try:
    n, pid = int(os.environ["JAX_NUM_PROCESSES"]), int(os.environ["JAX_PROCESS_ID"])
  except KeyError as e:
    raise RuntimeError(f"JAX_COORDINATOR_ADDRESS={addr} is set but {e.args[0]} is not; set "
                       "JAX_NUM_PROCESSES and JAX_PROCESS_ID too") from None
  jax.distributed.initialize(addr, num_processes=n, process_id=pid)
  return True


# ----------------------------------------------------------------------------- sources


class Subset:
  """`source` restricted to `indices` (random access)."""

  def __init__(self, source: Any, indices: Sequence[int]):
    self.source, self.indices = source, np.asarray(indices)

  def __len__(self) -> int:
    return len(self.indices)

  def __getitem__(self, i: int) -> dict:
    return self.source[int(self.indices[i])]


def ensure_dataset(config: ml_collections.ConfigDict) -> str:
  """The dataset.json path. With `data.generate_if_missing` (the synthetic config) the data
  package renders the dataset when absent and checks that an existing one has the config's
  geometry; otherwise a missing file stops the run with where to put the authors' data."""
  path = config.data.dataset_json
  if config.data.generate_if_missing:
    if jax.process_index() == 0:
      from sbevnet_jax.data.synthetic import writer  # heavy; only for synthetic data
      writer.ensure_dataset(config)
    _barrier("dataset")
  if not os.path.exists(path):
    raise FileNotFoundError(
        f"config.data.dataset_json={path!r} does not exist. Download the authors' data "
        "(https://huggingface.co/datasets/divamgupta/sbevnet_data) and unzip it so that this "
        f"file exists (e.g. datasets/{config.name}/dataset.json), or pass "
        "--config.data.dataset_json=/path/to/dataset.json; docs/data.md describes the layout.")
  return path


def open_sources(config: ml_collections.ConfigDict) -> tuple[Any, Any]:
  """(train, test) random-access sources of the configured dataset."""
  from sbevnet_jax.data import authors_format
  ensure_dataset(config)
  return (authors_format.AuthorsDataset.from_config(config, "train"),
          authors_format.AuthorsDataset.from_config(config, "test"))


def _barrier(name: str) -> None:
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices(name)


# ----------------------------------------------------------------------------- restore / init


def _zeros_like_batch(sample: Mapping[str, np.ndarray]) -> dict:
  return {k: np.zeros((1,) + np.shape(v), np.asarray(v).dtype) for k, v in sample.items()}


def init_state(model: Any, config: ml_collections.ConfigDict, sample: Mapping, mesh: Mesh,
               tx: optax.GradientTransformation) -> TrainState:
  """A fresh replicated state from `config.seed` (the same on every process).

  The zero batch is an argument of the jitted init, not a closure constant: as a constant, XLA
  would constant-fold the whole forward pass at compile time (minutes on a CPU).
  """
  replicated = NamedSharding(mesh, P())
  dummy = put_replicated(_zeros_like_batch(sample), mesh)
  rng = put_replicated(np.asarray(jax.random.PRNGKey(int(config.seed))), mesh)

  def init(r, batch):
    init_rng, state_rng = jax.random.split(r)
    variables = model.init(init_rng, batch, train=False)
    return create_train_state(variables, tx, state_rng)

  return aot_compile(jax.jit(init, out_shardings=replicated), rng, dummy, opt_level=0)(rng, dummy)


def _train_items(state: TrainState) -> dict:
  return {"opt_state": state.opt_state, "rng": state.rng, "step": state.step}


def save_state(mngr, state: TrainState, meta: Mapping) -> None:
  checkpoints.save(mngr, int(jax.device_get(state.step)), variables=state.variables,
                   train=_train_items(state), meta=meta)


def restore_or_init(mngr, model: Any, config: ml_collections.ConfigDict, sample: Mapping,
                    mesh: Mesh, tx: optax.GradientTransformation) -> tuple[TrainState, str]:
  """Precedence: resume from this run's checkpoints > `config.init_from` > fresh init."""
  state = init_state(model, config, sample, mesh, tx)
  step = mngr.latest_step()
  if step is not None:
    variables, train, _ = checkpoints.restore(mngr, step, variables=state.variables,
                                              train=_train_items(state))
    state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"],
                          opt_state=train["opt_state"], rng=train["rng"], step=train["step"])
    return state, f"resumed from step {step}"
  if config.init_from:
    variables, src_step = checkpoints.restore_variables(config.init_from)
    _check_same_structure(variables["params"], state.params, config.init_from)
    variables = put_replicated(variables, mesh)
    state = state.replace(params=variables["params"], batch_stats=variables["batch_stats"],
                          opt_state=jax.jit(tx.init, out_shardings=NamedSharding(mesh, P()))(
                              variables["params"]))
    return state, f"initialised from {config.init_from} (step {src_step})"
  return state, f"fresh initialisation (seed {config.seed})"


def _check_same_structure(got: Any, want: Any, where: str) -> None:
  got_shapes = {jax.tree_util.keystr(k): np.shape(v)
                for k, v in jax.tree_util.tree_flatten_with_path(got)[0]}
  want_shapes = {jax.tree_util.keystr(k): tuple(v.shape)
                 for k, v in jax.tree_util.tree_flatten_with_path(want)[0]}
  if got_shapes != want_shapes:
    diff = sorted(set(got_shapes.items()) ^ set(want_shapes.items()))[:6]
    raise ValueError(f"config.init_from={where!r}: its params do not fit this model "
                     f"(first differences: {diff}); check config.model in {where}/config.json")


# ----------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class Run:
  """Everything one training run holds besides the state (built once by `setup_run`)."""
  config: ml_collections.ConfigDict
  run_dir: str
  model: Any
  mesh: Mesh
  batches: TrainBatches
  train_source: Any
  test_source: Any
  total_steps: int
  step_fn: Any
  eval_fn: Any
  writer: MetricWriter
  mngr: Any
  last_saved: int = -1

  def save(self, state: TrainState, step: int) -> None:
    """Checkpoints `state` (at `step`) unless this step is already saved."""
    if step != self.last_saved:
      save_state(self.mngr, state, _meta(self, step))
      self.last_saved = step


def setup_run(config: ml_collections.ConfigDict, run_dir: str, *, model: Any = None,
              sources: tuple[Any, Any] | None = None) -> Run:
  if model is None:
    from sbevnet_jax import models
    model = models.build_model(config)
  train_source, test_source = open_sources(config) if sources is None else sources
  mesh = make_mesh()
  gb = int(config.optim.batch_size)
  if gb % mesh.size:
    raise ValueError(f"config.optim.batch_size={gb} is not divisible by the {mesh.size} "
                     "devices of the data mesh")
  indices = train_subset(len(train_source), float(config.train_fraction))
  batches = TrainBatches(train_source, indices=indices, global_batch=gb, seed=int(config.seed),
                         process_index=jax.process_index(), process_count=jax.process_count(),
                         num_threads=max(1, int(config.data.get("num_workers", 0)) or 2))
  total = int(config.optim.num_epochs) * batches.steps_per_epoch
  mngr = checkpoints.make_manager(run_dir, keep=int(config.train.keep_checkpoints))
  if jax.process_index() == 0:
    checkpoints.save_config(run_dir, config)
  n_classes = int(config.model.n_classes)
  return Run(config=config, run_dir=run_dir, model=model, mesh=mesh, batches=batches,
             train_source=Subset(train_source, indices), test_source=test_source,
             total_steps=total, step_fn=compile_train_step(model, config, mesh),
             eval_fn=compile_eval_step(model, n_classes, mesh),
             writer=MetricWriter(run_dir, resume_step=mngr.latest_step() or 0,
                                 enabled=jax.process_index() == 0), mngr=mngr)


def compile_steps(run: Run, state: TrainState, sample: Mapping[str, Any]) -> None:
  """Replaces the jitted train and eval steps by their compiled forms (once per run)."""
  c, mesh = run.config, run.mesh
  opt = int(c.train.get("xla_opt_level", -1))
  t0 = time.time()
  run.step_fn = aot_compile(run.step_fn, state, abstract_batch(sample, run.batches.global_batch,
                                                               mesh), opt_level=opt)
  eval_sample = dict(sample, valid=np.bool_(True))
  run.eval_fn = aot_compile(run.eval_fn, state.variables,
                            abstract_batch(eval_sample, int(c.eval.batch_size) * mesh.size, mesh),
                            opt_level=opt)
  logging.info("compiled the train and eval steps in %.1f s", time.time() - t0)


def _meta(run: Run, step: int) -> dict:
  return dict(run.batches.position(step), seed=int(run.config.seed), name=run.config.name,
              total_steps=run.total_steps, saved_at=time.time())


def log_eval(run: Run, step: int, variables: Any) -> dict:
  """Periodic evaluation on the test split: per-class IoU, mIoU, and a few pictures."""
  c = run.config
  batches = eval_batches(run.test_source, per_device=int(c.eval.batch_size),
                         n_devices=run.mesh.size, process_index=jax.process_index(),
                         process_count=jax.process_count(),
                         limit=int(c.eval.get("max_samples", 0)))
  out = run_eval(run.eval_fn, variables, batches, run.mesh, int(c.model.n_classes),
                 n_images=int(c.train.get("log_images", 3)), desc=f"eval @ {step}")
  metrics = eval_metrics(out["confusion"], c)
  run.writer.scalars(step, {f"eval/{k}": v for k, v in metrics.items()})
  if jax.process_index() == 0 and out["images"]:
    _log_pictures(run, step, out["images"])
  return metrics


def _log_pictures(run: Run, step: int, images: Sequence[Mapping]) -> None:
  from sbevnet_jax import viz
  class_ids = dict(run.config.eval.class_ids)
  palette = viz.palette_for(class_ids)
  folder = os.path.join(run.run_dir, "images")
  os.makedirs(folder, exist_ok=True)
  for i, s in enumerate(images):
    pic = viz.panel(s["left"], s["ipm_rgb"], s["label"], s["pred"], s["mask"], class_ids,
                    palette, height=160, title=f"test sample {i}, step {step}")
    run.writer.image(step, f"eval/prediction_{i}", pic)
    viz.save_png(os.path.join(folder, f"step{step:07d}_sample{i}.png"), pic)


def check_collapse(run: Run, step: int, variables: Any) -> None:
  """The authors' check on the first `train.collapse_samples` training samples (eval mode)."""
  c = run.config
  n = min(int(c.train.get("collapse_samples", 100)), len(run.train_source))
  batches = eval_batches(run.train_source, per_device=int(c.eval.batch_size),
                         n_devices=run.mesh.size,
                         process_index=jax.process_index(), process_count=jax.process_count(),
                         limit=n)
  out = run_eval(run.eval_fn, variables, batches, run.mesh, int(c.model.n_classes),
                 desc="collapse check")
  collapsed, cls, frac = is_collapsed(out["pred_hist"], float(c.train.get("collapse_threshold",
                                                                          0.85)))
  run.writer.scalars(step, {"train/max_class_fraction": frac})
  if collapsed:
    info = {"step": step, "seed": int(c.seed), "class": cls, "fraction": frac}
    if jax.process_index() == 0:
      with open(os.path.join(run.run_dir, COLLAPSED_FILE), "w") as f:
        json.dump(info, f)
    raise TrainingCollapsed(
        f"training collapsed at step {step} (seed {c.seed}): class {cls} takes {frac:.1%} of "
        f"the predicted BEV cells on {n} training samples (threshold "
        f"{c.train.get('collapse_threshold', 0.85):.0%}); restart with another seed, or set "
        "--config.train.restart_on_collapse=True to do so automatically")
  logging.info("collapse check at step %d: largest class %d at %.1f%% (fine)", step, cls,
               100 * frac)


def _scalar_means(history: Sequence[Mapping[str, Any]]) -> dict:
  host = jax.device_get(list(history))
  return {f"train/{k}": float(np.mean([h[k] for h in host])) for k in host[0]}


def _raise_if_nonfinite(run: Run, step: int, metrics: Mapping) -> None:
  if float(jax.device_get(metrics["finite"])) < 1.0:
    run.mngr.wait_until_finished()
    m = jax.device_get(metrics)
    raise NonFiniteError(
        f"non-finite loss or gradient at step {step} (loss {m['loss']}, grad norm "
        f"{m['grad_norm']}); the update was not applied; last good checkpoint: step "
        f"{run.mngr.latest_step()} in {checkpoints.checkpoint_dir(run.run_dir)}")


def train_loop(run: Run, state: TrainState, start: int, stop: int) -> tuple[TrainState, dict]:
  """Steps [start, stop): log, checkpoint, evaluate and check for collapse on schedule."""
  c, spe = run.config, run.batches.steps_per_epoch
  log_every, ckpt_every = int(c.train.log_every), int(c.train.checkpoint_every)
  guard = c.train.get("transfer_guard", "disallow")
  history, prev, eval_metrics_, t_log = [], None, {}, time.time()
  bar = tqdm.tqdm(total=run.total_steps, initial=start, desc=c.name, dynamic_ncols=True,
                  disable=jax.process_index() != 0)
  for step, local in run.batches.iterate(start, stop, prefetch=int(c.data.get("prefetch", 2))):
    batch = shard_batch(local, run.mesh)
    with jax.transfer_guard(guard):
      state, metrics = run.step_fn(state, batch)
    if prev is not None:
      _raise_if_nonfinite(run, step - 1, prev)
    prev, done = metrics, step + 1
    history.append(metrics)
    bar.update(1)
    if done % log_every == 0 or done == stop:
      _raise_if_nonfinite(run, step, metrics)
      scalars = _scalar_means(history)
      scalars["train/steps_per_second"] = len(history) / max(time.time() - t_log, 1e-9)
      run.writer.scalars(done, scalars)
      bar.set_postfix(loss=f"{scalars['train/loss']:.4f}",
                      sps=f"{scalars['train/steps_per_second']:.2f}")
      history, t_log = [], time.time()
    if done % ckpt_every == 0:
      _raise_if_nonfinite(run, step, metrics)   # never save past a skipped (non-finite) step
      run.save(state, done)
    if done % spe == 0:
      epoch = done // spe
      if epoch % int(c.train.eval_every_epochs) == 0 or done == run.total_steps:
        eval_metrics_ = log_eval(run, done, state.variables)
        bar.write(f"epoch {epoch} step {done}: mIoU {eval_metrics_['miou']:.4f} " + " ".join(
            f"{k[4:]} {v:.3f}" for k, v in eval_metrics_.items() if k.startswith("iou/")))
      if c.train.check_degenerate:
        check_collapse(run, done, state.variables)
  bar.close()
  if prev is not None:
    _raise_if_nonfinite(run, stop - 1, prev)
  return state, eval_metrics_


def train_once(config: ml_collections.ConfigDict, run_dir: str, *, model: Any = None,
               sources: tuple[Any, Any] | None = None,
               stop_after_steps: int | None = None) -> dict:
  """One seed: set up, restore or init, train to the end (or `stop_after_steps`), save."""
  t0 = time.time()
  run = setup_run(config, run_dir, model=model, sources=sources)
  try:
    sample = {k: run.train_source[0][k] for k in TRAIN_KEYS}
    state, how = restore_or_init(run.mngr, run.model, config, sample, run.mesh,
                                 make_optimizer(config))
    compile_steps(run, state, sample)
    start = int(jax.device_get(state.step))
    stop = run.total_steps if stop_after_steps is None else min(run.total_steps,
                                                                 int(stop_after_steps))
    logging.info("%s: %s; steps %d..%d of %d (%d per epoch) on %d devices, %d processes",
                 run_dir, how, start, stop, run.total_steps, run.batches.steps_per_epoch,
                 run.mesh.size, jax.process_count())
    metrics = {}
    if start < stop:
      state, metrics = train_loop(run, state, start, stop)
      run.save(state, stop)
    if stop == run.total_steps and not metrics:
      metrics = log_eval(run, stop, state.variables)
    run.mngr.wait_until_finished()
  finally:
    run.mngr.close()
    run.writer.close()
  result = dict(metrics, step=stop, run_dir=run_dir, wall_s=time.time() - t0, how=how)
  result["state"] = state
  return result


def _seed_dir(config: ml_collections.ConfigDict, workdir: str | None, attempt: int) -> str:
  if workdir is None:
    return checkpoints.default_run_dir(config)
  return workdir if attempt == 0 else f"{workdir.rstrip('/')}_seed{config.seed}"


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | None = None, *,
                       model: Any = None, sources: tuple[Any, Any] | None = None,
                       stop_after_steps: int | None = None) -> dict:
  """Trains `config` into `workdir` (default `<workdir_root>/<name>/ckpt_<seed>`), resuming.

  With `train.restart_on_collapse`, a run whose collapse check fires is abandoned (its
  directory keeps COLLAPSED.json) and training restarts from scratch with seed + 1, in the
  default directory of that seed (or `<workdir>_seed<seed>` for an explicit workdir), up to
  `train.max_collapse_restarts` times. `stop_after_steps` returns after that step (saved), as
  a job with a time limit would; running again continues.

  Returns the final eval metrics ('miou', 'iou/<class>', ...), 'step', 'run_dir', 'wall_s' and
  the final 'state'.
  """
  maybe_initialize_distributed()
  restarts = int(config.train.get("max_collapse_restarts", 3))
  for attempt in range(restarts + 1):
    run_dir = _seed_dir(config, workdir, attempt)
    if os.path.exists(os.path.join(run_dir, COLLAPSED_FILE)) and config.train.restart_on_collapse:
      logging.warning("%s collapsed earlier; moving on to the next seed", run_dir)
    else:
      try:
        return train_once(config, run_dir, model=model, sources=sources,
                          stop_after_steps=stop_after_steps)
      except TrainingCollapsed as e:
        if not config.train.restart_on_collapse or attempt == restarts:
          raise
        logging.warning("%s; restarting from scratch with seed %d", e, config.seed + 1)
    config = _with_seed(config, int(config.seed) + 1)
  raise TrainingCollapsed(f"{restarts + 1} seeds collapsed in a row")


def _with_seed(config: ml_collections.ConfigDict, seed: int) -> ml_collections.ConfigDict:
  new = ml_collections.ConfigDict(config.to_dict())
  new.seed = seed
  return new
