"""A tiny model and dataset that honour the model and batch contracts, for fast loop tests.

FakeSBEVNet reads `ipm_rgb` (and `left`, pooled) through a conv + BatchNorm, so it has params
and batch_stats and trains in a few steps; FakeSource makes samples whose label is a function of
`ipm_rgb` (learnable) with a random visibility mask.
"""
import json
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sbevnet_jax import config_lib as common
from sbevnet_jax import geometry, sharding, training
from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data.synthetic import writer

CLASSES = (1, 7, 8)  # building, road, sidewalk (CARLA ids)


class FakeSBEVNet(nn.Module):
  n_classes: int = 25
  width: int = 4
  variant: str = "full"
  collapse: bool = False        # True: predicts class 0 everywhere (collapse-check tests)

  @nn.compact
  def __call__(self, batch, *, train: bool):
    x = batch["ipm_rgb"]                                                     # (B, N, N, 3)
    b, n, _, _ = x.shape
    img = jnp.mean(batch["left"], axis=(1, 2))[:, None, None, :]            # (B, 1, 1, 3)
    h = nn.Conv(self.width, (3, 3), use_bias=False, name="conv")(x + 0.1 * img)
    h = nn.BatchNorm(use_running_average=not train, momentum=0.9, name="bn")(h)
    feats = nn.relu(h)
    logits = nn.Conv(self.n_classes, (1, 1), name="head")(feats)
    if self.collapse:
      logits = 0.0 * logits + jnp.zeros((self.n_classes,)).at[0].set(50.0)
    aux = {"bev_stereo": feats, "bev_ipm_feats": h}
    if self.variant == "cmd":
      aux["log_probs_ipm"] = jax.nn.log_softmax(
          nn.Conv(self.n_classes, (1, 1), name="ipm_head")(h), axis=-1)
    return jax.nn.log_softmax(logits, axis=-1), aux


class FakeSource:
  """Random-access samples; label = CLASSES[argmax of ipm_rgb channels]."""

  def __init__(self, n: int, *, image_hw=(16, 32), n_hmap=8, seed=0, nan_index=None):
    self.n, self.image_hw, self.n_hmap = n, image_hw, n_hmap
    self.seed, self.nan_index = seed, nan_index

  def __len__(self):
    return self.n

  def __getitem__(self, i):
    i = int(i)
    if not 0 <= i < self.n:
      raise IndexError(i)
    rng = np.random.default_rng([self.seed, i])
    h, w = self.image_hw
    n = self.n_hmap
    ipm = rng.normal(size=(n, n, 3)).astype(np.float32)
    if i == self.nan_index:
      ipm[0, 0, 0] = np.nan
    label = np.asarray(CLASSES, np.int32)[np.argmax(np.nan_to_num(ipm), axis=-1)]
    return {"left": rng.normal(size=(h, w, 3)).astype(np.float32),
            "right": rng.normal(size=(h, w, 3)).astype(np.float32),
            "ipm_rgb": ipm, "label": label, "mask": rng.random((n, n)) < 0.7,
            "ipm_m": np.zeros((11,), np.float32), "cam": np.zeros((4,), np.float32),
            "index": np.int32(i)}


def fake_config(**train):
  c = common.base_config()
  c.name = "fake"
  c.geometry.n_hmap = 8            # FakeSource's BEV grid (the evaluator's distance rings)
  c.optim.batch_size = 4
  c.optim.num_epochs = 2
  c.optim.lr = 1e-2
  c.train.log_every = 1
  c.train.checkpoint_every = 2
  c.train.check_degenerate = False
  c.train.collapse_samples = 4
  c.train.log_images = 1
  c.eval.class_ids = {"building": 1, "road": 7, "sidewalk": 8}
  c.data.num_workers = 0           # in-process (a worker process costs ~10-20 s to start)
  for k, v in train.items():
    c.train[k] = v
  return c


# --- a tiny real model saved as run dirs, and a tiny synthetic test split (entry-point tests)


def normal(seed: int, shape) -> jax.Array:
  """Standard-normal float32 test values drawn with numpy: nothing compiled (each shape of
  `jax.random.normal` called outside jit is a compilation of its own, seconds on a CPU)."""
  return jnp.asarray(np.random.default_rng(seed).standard_normal(shape).astype(np.float32))


def tiny_config(variant: str = "full", *, n_hmap: int = 16, image_w: int = 64,
                image_h: int = 32, max_disp: int = 16, n_classes: int = 25,
                fixed_cam: bool = True):
  """The real architecture at tiny widths (`config_lib.tiny_model`): 64x32 images with CARLA's
  field of view (the camera scaled), max_disp 16, a 16x16 BEV grid, by default; the one tiny
  config of the tests."""
  c = common.base_config()
  common.tiny_model(c)
  g = c.geometry
  s = image_w / geometry.CARLA_IMAGE_SIZE[0]
  g.image_w, g.image_h, g.max_disp, g.n_hmap = image_w, image_h, max_disp, n_hmap
  g.f, g.cx, g.cy = geometry.CARLA_CAMERA.f * s, image_w / 2, image_h / 2
  g.fixed_cam = fixed_cam
  c.model.variant, c.model.n_classes = variant, n_classes
  return c


def same_program(name: str):
  """Marks the tests that compile one program, named `name`: pytest-xdist runs them in one
  worker, one after the other (`--dist loadgroup`), so the first one's compilation serves
  the others (in-process, or from conftest.py's compilation cache)."""
  import pytest
  return pytest.mark.xdist_group(name)


LABEL_SMOKE_STEREO = "label_smoke_stereo"    # label_smoke_config("stereo")'s train step
SYNTHETIC_SMOKE = "synthetic_smoke_step"     # configs/synthetic.py:smoke's train step


def label_smoke_config(variant: str = "stereo", n_classes: int | None = None):
  """configs/synthetic.py:smoke with `variant` and its depth loss on the ground-truth
  disparity alone: no proxy to compute and no photometric loss, a smaller train step to
  compile than the default's (for tests of mechanics that do not depend on the depth
  signal)."""
  from configs import synthetic
  c = synthetic.get_config("smoke")
  c.model.variant = variant
  if n_classes is not None:
    c.model.n_classes = n_classes
  c.loss.disparity_key = "disparity"
  c.loss.photometric_weight = 0.0
  return c


def tiny_model_config(variant: str = "full", **kw):
  """`tiny_config` with a 20 x 20 BEV grid (not a multiple of 16) and 6 classes: the model
  tests' config."""
  return tiny_config(variant, **{"n_hmap": 20, "n_classes": 6, **kw})


def tiny_run_config():
  """`tiny_config` as a run: named "tiny", distance bins within its 38 m."""
  c = tiny_config()
  c.name = "tiny"
  c.eval.distance_bins_m = (10.0, 20.0, 30.0)
  return c


def random_batch(config, b=2, seed=0):
  """`models.dummy_batch` with random images and IPM picture."""
  from sbevnet_jax import models
  batch = models.dummy_batch(config, b)
  rng = np.random.default_rng(seed)
  for k in ("left", "right", "ipm_rgb"):
    batch[k] = rng.standard_normal(batch[k].shape).astype(np.float32)
  return batch


def tiny_runs(root, c, seeds=(0,)):
  """Renders a 3-sample test split into root/data (sets c.data.dataset_json) and saves one
  initialised model as root/runs/ckpt_<seed> for each seed (the same weights in each).
  Returns (variables, run dirs). Call under `fast_compile()`."""
  from sbevnet_jax import checkpoints, models
  from sbevnet_jax.data import synthetic
  c.data.dataset_json = synthetic.generate(str(root / "data"), num_train=0, num_test=3,
                                           geometry=c.geometry, workers=0, progress=False,
                                           supersample=1)
  variables = models.init_variables(models.build_model(c), jax.random.key(0), c)
  dirs = [checkpoints.save_for_inference(str(root / "runs" / f"ckpt_{s}"), c, variables)
          for s in seeds]
  return variables, dirs


class fast_compile:  # noqa: N801 (read as a function: `with fast_compile():`)
  """Context manager: `jax_disable_most_optimizations` on (compile speed only), restored after."""

  def __enter__(self):
    self.old = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    return self

  def __exit__(self, *exc):
    jax.config.update("jax_disable_most_optimizations", self.old)


def rendered_batch(c, n=2):
  """n synthetic training samples rendered in config `c`'s geometry, decoded as the reader
  does (normalised images, BEV arrays in network order, disparity, front-view `seg`), stacked
  into a numpy batch."""
  opts = writer.Options(writer.resolve_geometry(c.geometry), supersample=1)
  out = []
  for i in range(n):
    _, _, s = writer.make_sample(opts, "train", i)
    out.append(dict(left=af.normalize_rgb(s["left"]), right=af.normalize_rgb(s["right"]),
                    ipm_rgb=af.normalize_rgb(s["ipm_file"]).transpose(1, 0, 2),
                    ipm_m=s["ipm_m"], cam=s["cam"], label=s["label"], mask=s["mask"],
                    disparity=s["disparity"].astype(np.float32), seg=s["seg"].astype(np.int32)))
  return {k: np.stack([o[k] for o in out]) for k in out[0]}


def train_steps(model, config, variables, batch, steps: int, lr: float | None = None,
                with_state: bool = False):
  """`steps` of the trainer's compiled train step on one batch (`training.compiled_train_step`,
  Adam at `optim.lr` unless `lr` is given), starting from `variables`; returns each step's
  metrics as floats (loss parts, loss, grad norm, ...), and with `with_state` the final train
  state too: (metrics, state). The batch must hold `optim.batch_size` samples of the keys
  the dataset gives; with the config's own lr it is the very program a run of `config`
  trains with, so a test training that config in the same session finds it compiled (in
  this process, or in the persistent compilation cache of conftest.py)."""
  if lr is not None:
    config = ml_collections.ConfigDict(config.to_dict())
    config.optim.lr = lr
  mesh = sharding.make_mesh()
  state = training.create_train_state(variables, training.make_optimizer(config),
                                      jax.random.PRNGKey(0))
  state = sharding.put_replicated(state, mesh)
  host = {k: np.asarray(v) for k, v in batch.items()}
  step = training.compiled_train_step(model, config, mesh, state,
                                      {k: v[0] for k, v in host.items()})
  device_batch = sharding.shard_batch(host, mesh)
  hist = []
  for _ in range(steps):
    state, metrics = step(state, device_batch)
    hist.append({k: float(v) for k, v in jax.device_get(metrics).items()})
  return (hist, state) if with_state else hist


# ----------------------------------------------------------------------------- training runs


def fake_train_config(**train):
  """`fake_config` (16 samples, batch 4: 4 steps per epoch, 2 epochs) keeping 3 checkpoints
  (one every 2 steps): the fault, preemption and training tests' run."""
  c = fake_config(**train)
  c.train.keep_checkpoints = 3
  return c


def train_fake(config, workdir, *, model=None, source=None, test_source=None, n_train=16,
               n_test=4, nan_index=None, **kw):
  """`training.train_and_evaluate` of the fake model on fake sources (`n_train` training
  samples, sample `nan_index` non-finite, unless `source` is given; `n_test` test samples
  unless `test_source`)."""
  sources = (source or FakeSource(n_train, nan_index=nan_index),
             test_source or FakeSource(n_test, seed=1))
  return training.train_and_evaluate(config, str(workdir), model=model or FakeSBEVNet(),
                                                sources=sources, **kw)


def assert_same_state(a, b):
  """Two training states are bitwise equal: parameters, BatchNorm statistics, optimizer state
  and step."""
  for x, y in zip(jax.tree.leaves((a.params, a.batch_stats, a.opt_state, a.step)),
                  jax.tree.leaves((b.params, b.batch_stats, b.opt_state, b.step)), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def records(run_dir):
  """The run's metrics.jsonl records."""
  with open(os.path.join(run_dir, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f]
