"""Model blocks and variants on a tiny configuration (same architecture, fewer channels)."""
import fakes
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from sbevnet_jax import geometry, models
from sbevnet_jax.models import bev, cost_volume, layers
from sbevnet_jax.models import sbevnet as sbevnet_module

tiny_config = fakes.tiny_model_config


random_batch = fakes.random_batch


@pytest.fixture(scope="module")
def full_model():
  c = tiny_config("full")
  m = models.build_model(c)
  return c, m, models.init_variables(m, jax.random.key(0), c)


# (the Pseudo-LiDAR variants have their own outputs: tests/test_pseudo_lidar.py)
@pytest.mark.slow
@pytest.mark.parametrize("variant", sbevnet_module.SBEVNET_VARIANTS)
def test_every_variant_outputs_normalised_bev_log_probs(variant):
  c = tiny_config(variant, n_hmap=20)                       # 20: not divisible by 16
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(1), c)
  lp, aux = jax.jit(lambda v, b: m.apply(v, b, train=False))(v, random_batch(c))
  np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0, atol=1e-5)
  _assert_inference_outputs(variant, lp, aux)


def _assert_inference_outputs(variant, lp, aux):
  """The inference forward's shapes and the branches `variant` runs (tiny_config, n=20)."""
  assert lp.shape == (2, 20, 20, 6)
  assert ("bev_stereo" in aux) == (variant != "ipm_unet")
  # SBEVNet-CMD's IPM branch (features and head) runs only in training
  assert ("bev_ipm_feats" in aux) == (variant in ("stereo+feat_ipm", "full"))
  assert "log_probs_ipm" not in aux
  head_in = {"stereo": 16, "stereo+rgb_ipm": 19, "stereo+feat_ipm": 24, "full": 27, "cmd": 16,
             "ipm_unet": 3}[variant]
  assert aux["bev_concat"].shape[-1] == head_in


@pytest.mark.parametrize("variant", sbevnet_module.SBEVNET_VARIANTS)
def test_every_variant_has_the_output_shapes_and_aux_of_its_branches(variant):
  """The forward traced, not compiled (jax.eval_shape): shapes, the branches each variant
  runs and the head's input width, for the fast tier."""
  c = tiny_config(variant, n_hmap=20)
  m = models.build_model(c)
  v = models.variable_shapes(m)
  lp, aux = jax.eval_shape(lambda v, b: m.apply(v, b, train=False), v, random_batch(c))
  _assert_inference_outputs(variant, lp, aux)
  keys = m.spec.input_keys
  assert ("ipm_m" in keys) == (variant in ("stereo+feat_ipm", "full"))
  assert ("right" in keys) == (variant != "ipm_unet")
  (_, train_aux), _ = jax.eval_shape(
      lambda v, b: m.apply(v, b, train=True, mutable=["batch_stats"]), v, random_batch(c))
  assert ("log_probs_ipm" in train_aux) == (variant == "cmd")


@pytest.mark.slow
@pytest.mark.parametrize("variant", models.VARIANTS)
def test_inference_reads_only_the_inputs_the_variant_needs(variant):
  c = tiny_config(variant)
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(1), c)
  keys = m.spec.input_keys
  assert ("ipm_m" in keys) == (variant in ("stereo+feat_ipm", "full"))    # not cmd
  assert ("right" in keys) == (variant != "ipm_unet")
  batch = {k: x for k, x in random_batch(c).items() if k in keys}
  lp, _ = jax.jit(lambda v, b: m.apply(v, b, train=False))(v, batch)
  assert lp.shape[:3] == (2, 20, 20)
  if variant == "cmd":       # training still needs the IPM inputs, and says so
    with pytest.raises(ValueError, match="batch has no 'ipm_m'"):
      m.apply(v, batch, train=True, mutable=["batch_stats"])


@pytest.mark.slow
def test_cmd_trains_both_heads_and_infers_with_stereo_head():
  c = tiny_config("cmd")
  m = models.build_model(c)
  v = models.init_variables(m, jax.random.key(2), c)
  assert "ipm_seg_head" in v["params"] and "bev_seg_head" in v["params"]
  b = random_batch(c)
  (lp, aux), upd = jax.jit(lambda v, b: m.apply(v, b, train=True, mutable=["batch_stats"]))(v, b)
  assert aux["log_probs_ipm"].shape == lp.shape
  assert aux["bev_ipm_feats"].shape[-1] == 8 and aux["bev_stereo"].shape[-1] == 16
  # the IPM head does not influence the inference output
  v2 = jax.tree_util.tree_map(lambda a: a, v)
  v2["params"] = dict(v["params"], ipm_seg_head=jax.tree_util.tree_map(jnp.zeros_like,
                                                                         v["params"]["ipm_seg_head"]))
  infer = jax.jit(lambda v, b: m.apply(v, b, train=False)[0])
  np.testing.assert_array_equal(infer(v, b), infer(v2, b))


def test_cmd_k_larger_than_channels_is_refused():
  c = tiny_config("cmd")
  c.model.cmd_k = 9                                    # tiny feat_channels = 8
  with pytest.raises(ValueError, match="model.cmd_k=9"):
    models.build_model(c)
  c.model.cmd_k = -1                                   # "all channels" is allowed
  assert models.build_model(c).spec.k == 8


def test_wrong_image_size_is_a_clear_error_before_compiling(full_model):
  c, m, v = full_model
  b = random_batch(c)
  b["left"] = b["left"][:, :, :60]
  with pytest.raises(ValueError, match=r"batch\['left'\] has shape \(2, 32, 60, 3\)"):
    jax.jit(lambda v, b: m.apply(v, b, train=False)).lower(v, b)


def test_camera_putting_bev_behind_it_is_refused():
  c = tiny_config()
  c.geometry.camera_ext_x = 5.0                        # xmin = 1 m is behind the camera
  with pytest.raises(ValueError, match="xmin=1.0"):
    models.build_model(c)
  c = tiny_config()
  c.geometry.image_w = 66
  with pytest.raises(ValueError, match="geometry.image_w=66"):
    models.build_model(c)


@pytest.mark.slow
def test_per_sample_cameras_equal_fixed_camera_when_identical(full_model):
  c, m, v = full_model
  m2 = models.build_model(tiny_config("full", fixed_cam=False))
  b = random_batch(c)
  f1 = jax.jit(lambda b: m.apply(v, b, train=False)[1]["bev_stereo"])
  f2 = jax.jit(lambda b: m2.apply(v, b, train=False)[1]["bev_stereo"])
  fwd = lambda mod, b: (f1 if mod is m else f2)(b)
  out_fixed = fwd(m, b)
  scale = np.abs(out_fixed).max()                      # untrained: tiny activations
  np.testing.assert_allclose(fwd(m2, b), out_fixed, atol=1e-5 * scale)
  b["cam"][1, 3] *= 1.3                                # another baseline for sample 1 only
  out_changed = fwd(m2, b)
  np.testing.assert_allclose(out_changed[0], out_fixed[0], atol=1e-5 * scale)
  assert np.abs(out_changed[1] - out_fixed[1]).max() > 0.1 * scale


@pytest.mark.slow
def test_inference_runs_the_stereo_bev_tail_only_where_the_table_reads(full_model):
  c, m, v = full_model
  s = m.spec
  plan = bev.make_tail_plan(*geometry.stereo_table(s.camera, s.grid, s.image_w, s.max_disp),
                            s.image_w, s.max_disp)
  assert plan.pixels_b.size < plan.nbr_a.shape[0] < s.image_w * s.max_disp
  # non-trivial running statistics, so the sparse path's BatchNorm is exercised
  rng = np.random.default_rng(1)
  v = jax.tree.map(lambda x: x, v)
  v["batch_stats"] = jax.tree.map(
      lambda x: jnp.asarray(rng.uniform(0.5, 1.5, x.shape), jnp.float32), v["batch_stats"])
  aux = jax.jit(lambda b: m.apply(v, b, train=False)[1])(random_batch(c))
  table = geometry.stereo_table(s.camera, s.grid, s.image_w, s.max_disp)
  dense = bev.warp_to_bev(aux["bev_stereo_prewarp"], table, s.n)    # the full map's tail
  scale = float(np.abs(dense).max())
  assert scale > 0
  np.testing.assert_allclose(aux["bev_stereo"], dense, atol=1e-5 * scale)


@pytest.mark.slow
def test_inference_takes_the_sparse_tail(full_model, monkeypatch):
  """The log-probabilities-only forward computes fewer FLOPs than with the dense tail (so the
  sparse path is the one used, and jit drops the unused full map)."""
  c, m, v = full_model
  b = random_batch(c)

  def flops():
    ca = jax.jit(lambda b: m.apply(v, b, train=False)[0]).lower(b).compile().cost_analysis()
    return float((ca[0] if isinstance(ca, (list, tuple)) else ca)["flops"])

  sparse = flops()
  monkeypatch.setattr(sbevnet_module, "_tail_plan", lambda *args: None)
  dense = flops()
  s = m.spec
  plan = bev.make_tail_plan(*geometry.stereo_table(s.camera, s.grid, s.image_w, s.max_disp),
                            s.image_w, s.max_disp)
  # the two tail convs' saving: (map pixels - pixels computed) x 9 x C x C x 2 FLOPs each
  ch = s.bev_channels
  saved = (2 * s.image_w * s.max_disp - plan.nbr_a.shape[0] - plan.pixels_b.size) * 9 * ch * ch * 2
  assert dense - sparse > 0.5 * saved


@pytest.mark.slow
def test_train_mode_updates_batch_stats(full_model):
  c, m, v = full_model
  (_, _), upd = jax.jit(lambda v, b: m.apply(v, b, train=True, mutable=["batch_stats"]))(
      v, random_batch(c))
  before = jax.tree_util.tree_leaves(v["batch_stats"])
  after = jax.tree_util.tree_leaves(upd["batch_stats"])
  assert len(before) == len(after) and any(not np.allclose(a, b) for a, b in zip(before, after))


def test_conv3x3x3_as_2d_convs_equals_conv3d():
  x = fakes.normal(3, (2, 5, 6, 7, 4))
  mod = layers.Conv3x3x3(3)
  v = models.module_init(mod, 4, x)
  ours = mod.apply(v, x)
  ref = jax.lax.conv_general_dilated(x, v["params"]["kernel"], (1, 1, 1), [(1, 1)] * 3,
                                     dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                     precision="highest")
  np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_cost_volume_levels_shift_right_features():
  fl = fakes.normal(5, (1, 3, 8, 2))
  fr = fakes.normal(6, (1, 3, 8, 2))
  vol = np.asarray(cost_volume.build_cost_volume(fl, fr, 4))
  assert vol.shape == (1, 4, 3, 8, 4)
  for d in range(4):
    np.testing.assert_array_equal(vol[0, d, :, d:, :2], fl[0, :, d:])
    np.testing.assert_array_equal(vol[0, d, :, d:, 2:], fr[0, :, :8 - d])
    np.testing.assert_array_equal(vol[0, d, :, :d], 0)


@pytest.mark.slow
@pytest.mark.parametrize("n_levels,w", [(4, 9), (6, 5)])   # W < D: shifts past the edge
def test_volume_conv_equals_conv3d_of_built_cost_volume_values_and_gradients(n_levels, w):
  fl, fr = fakes.normal(11, (2, 5, w, 3)), fakes.normal(12, (2, 5, w, 3))
  kernel, probe = fakes.normal(13, (3, 3, 3, 6, 4)), fakes.normal(14, (2, n_levels, 5, w, 4))

  def ref(fl, fr, kernel):
    vol = cost_volume.build_cost_volume(fl, fr, n_levels)
    return jax.lax.conv_general_dilated(vol, kernel, (1, 1, 1), [(1, 1)] * 3,
                                        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                        precision="highest")

  def ours(fl, fr, kernel):
    with jax.default_matmul_precision("highest"):
      return cost_volume.volume_conv3x3x3(fl, fr, kernel, n_levels)

  np.testing.assert_allclose(ours(fl, fr, kernel), ref(fl, fr, kernel), atol=1e-4)
  loss = lambda f: lambda *a: jnp.sum(f(*a) * probe)
  g_ours = jax.grad(loss(ours), argnums=(0, 1, 2))(fl, fr, kernel)
  g_ref = jax.grad(loss(ref), argnums=(0, 1, 2))(fl, fr, kernel)
  for a, b in zip(g_ours, g_ref):
    np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-4)


def test_volume_conv_module_has_the_conv3x3x3_parameter():
  fl = jnp.ones((1, 4, 6, 3))
  mod = cost_volume.VolumeConv3x3x3(5, 3)
  v = models.module_init(mod, 0, fl, fl)
  assert v["params"]["kernel"].shape == (3, 3, 3, 6, 5)
  vol = cost_volume.build_cost_volume(fl * 2, fl, 3)
  np.testing.assert_allclose(mod.apply(v, fl * 2, fl), layers.Conv3x3x3(5).apply(v, vol),
                             atol=1e-5)


def test_conv_transpose_matches_torch_formula():
  x = fakes.normal(7, (1, 2, 3, 4))
  mod = layers.ConvTranspose2x2(5)
  v = models.module_init(mod, 8, x)
  v = {"params": {"kernel": v["params"]["kernel"], "bias": jnp.arange(5.0)}}
  y = np.asarray(mod.apply(v, x))
  k = np.asarray(v["params"]["kernel"])
  for i, j, a, bb in [(0, 0, 0, 0), (1, 2, 1, 0), (0, 1, 1, 1)]:
    want = np.arange(5.0) + np.einsum("c,co->o", np.asarray(x)[0, i, j], k[a, bb])
    np.testing.assert_allclose(y[0, 2 * i + a, 2 * j + bb], want, atol=1e-5)


@pytest.mark.parametrize("n", [16, 25, 36, 100])
def test_unet_any_bev_size(n):
  from sbevnet_jax.models.unet import UNet
  x = jnp.ones((1, n, n, 3))
  mod = UNet(3, (4, 4, 4, 4, 4))
  v = models.module_init(mod, 9, x, train=False)
  assert jax.jit(lambda v, x: mod.apply(v, x, train=False))(v, x).shape == (1, n, n, 3)


def test_batchnorm_train_gradient_and_running_stats_follow_torch():
  x = fakes.normal(10, (3, 5, 4, 6)) * 2 + 1
  bn = layers.BatchNorm(train=True)
  v = models.module_init(bn, 11, x)
  v = {"params": {"scale": jnp.linspace(0.5, 1.5, 6), "bias": jnp.linspace(-1, 1, 6)},
       "batch_stats": v["batch_stats"]}
  dy = fakes.normal(12, x.shape)

  def ref(x, s, b):
    m, var = x.mean((0, 1, 2)), x.var((0, 1, 2))
    return (x - m) / jnp.sqrt(var + layers.BN_EPS) * s + b

  def ours(x, s, b):
    return bn.apply({"params": {"scale": s, "bias": b}, "batch_stats": v["batch_stats"]}, x,
                    mutable=["batch_stats"])[0]

  args = (x, v["params"]["scale"], v["params"]["bias"])
  np.testing.assert_allclose(ours(*args), ref(*args), atol=1e-5)
  g_ours = jax.grad(lambda *a: jnp.sum(ours(*a) * dy), argnums=(0, 1, 2))(*args)
  g_ref = jax.grad(lambda *a: jnp.sum(ref(*a) * dy), argnums=(0, 1, 2))(*args)
  for a, b in zip(g_ours, g_ref):
    np.testing.assert_allclose(a, b, atol=1e-4)
  _, upd = bn.apply(v, x, mutable=["batch_stats"])
  n = x.size // 6
  np.testing.assert_allclose(upd["batch_stats"]["mean"], 0.1 * x.mean((0, 1, 2)), atol=1e-6)
  np.testing.assert_allclose(upd["batch_stats"]["var"],
                             0.9 + 0.1 * x.var((0, 1, 2)) * n / (n - 1), atol=1e-5)
  ev = layers.BatchNorm(train=False).apply({"params": v["params"], **upd}, x)  # running stats
  np.testing.assert_allclose(ev, (x - upd["batch_stats"]["mean"]) / jnp.sqrt(
      upd["batch_stats"]["var"] + 1e-5) * v["params"]["scale"] + v["params"]["bias"], atol=1e-5)


@pytest.mark.parametrize("shape", [(3, 5, 4, 6), (40, 7, 2), (1, 13, 5), (2, 4, 3, 5, 8)])
def test_channel_sums_equal_the_sum_over_all_but_the_channel_axis(shape):
  """Blocked matrix-vector sums (BatchNorm's statistics and backward): any batch size, row
  counts with no divisor (13, 7) and 5-D volumes give jnp.sum's values."""
  x = np.random.default_rng(0).normal(3.0, 2.0, shape).astype(np.float32)
  got = jax.jit(layers.channel_sums)(jnp.asarray(x))
  np.testing.assert_allclose(got, x.astype(np.float64).sum(tuple(range(x.ndim - 1))),
                             rtol=1e-6, atol=1e-4)


class _BNChain(nn.Module):
  """ConvBN-ReLU layers, each BN output consumed by the next convolution: 2-D, then 3-D."""
  defer: bool
  n: int = 2
  three_d: bool = False

  @nn.compact
  def __call__(self, x):
    for i in range(self.n):
      if self.three_d:
        y = layers.ConvBN3D(6, name=f"c{i}")(x, train=True, defer=self.defer)
      else:
        y = layers.ConvBN(6, name=f"c{i}")(x, train=True, defer=self.defer)
      x = layers.relu(y) if i % 2 == 0 else y          # with and without the ReLU
    x = (layers.Conv3x3x3(4, name="out") if self.three_d else
         layers.conv2d(4, bias=True, name="out"))(x)
    return x


@pytest.mark.slow
@pytest.mark.parametrize("three_d", [False, True])
def test_pending_bn_convolution_has_the_values_and_gradients_of_the_normalised_map(three_d):
  """A convolution of a deferred BatchNorm(+ReLU) output is the convolution of its value, and
  so are the gradients (of the input, the kernels, the BN scale and bias, through the batch
  statistics), so the recomputing backward pass is right; the statistics' own gradient is
  checked against torch's formula above."""
  shape = (2, 3, 5, 6, 3) if three_d else (2, 7, 6, 3)
  x = jnp.asarray(np.random.default_rng(3).normal(1.5, 2.0, shape), jnp.float32)
  r = jnp.asarray(np.random.default_rng(4).normal(size=shape[:-1] + (4,)), jnp.float32)
  plain, deferred = _BNChain(False, 3, three_d), _BNChain(True, 3, three_d)
  v = models.module_init(plain, 0, x)
  assert jax.tree.structure(v) == jax.tree.structure(models.module_init(deferred, 0, x))

  def loss(model):
    def f(params, x):
      out, _ = model.apply({"params": params, "batch_stats": v["batch_stats"]}, x,
                           mutable=["batch_stats"])
      return jnp.sum(out * r), out
    return jax.jit(jax.value_and_grad(f, argnums=(0, 1), has_aux=True))

  (l0, out0), g0 = loss(plain)(v["params"], x)
  (l1, out1), g1 = loss(deferred)(v["params"], x)
  np.testing.assert_allclose(out1, out0, rtol=1e-6, atol=1e-6)
  flat0, flat1 = jax.tree.leaves_with_path(g0), jax.tree.leaves(g1)
  assert len(flat0) == len(flat1)
  for (path, a), b in zip(flat0, flat1):
    scale = float(jnp.max(jnp.abs(a)))
    assert scale > 0, path
    np.testing.assert_allclose(b, a, rtol=0, atol=2e-5 * scale, err_msg=str(path))


def test_pending_bn_keeps_only_the_batchnorm_inputs_for_the_backward_pass():
  """The point of `PendingBN`: the compiled gradient stores the BN inputs, not also the
  normalised maps (XLA's CPU scheduler would compute their recomputation early and keep it,
  without the tie to the incoming gradient)."""
  shape = (2, 48, 48, 6)
  x = jnp.asarray(np.random.default_rng(5).normal(size=shape), jnp.float32)
  temp = {}
  for defer in (False, True):
    model = _BNChain(defer, 8)
    v = models.module_init(model, 0, x)

    def f(params, model=model, v=v):
      out, _ = model.apply({"params": params, "batch_stats": v["batch_stats"]}, x,
                           mutable=["batch_stats"])
      return jnp.sum(out)
    temp[defer] = jax.jit(jax.grad(f)).lower(v["params"]).compile().memory_analysis() \
        .temp_size_in_bytes
  one_map = int(np.prod(shape)) * 4
  assert temp[True] <= temp[False] - 4 * one_map, (temp, one_map)
