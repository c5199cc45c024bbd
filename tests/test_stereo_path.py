"""The stereo path carries parallax, in the training-mode forward (closed form).

(a) the cost volume of a right feature map shifted by k responds at level k (borders as
    documented); (b) the refinement's first convolution, which reads F_L and F_R without the
    volume, equals conv3d + train-mode BatchNorm on the built volume, forward and backward;
(c) the stereo table puts a map value at (column u, disparity d) in the cell of the ground
    point at depth f tx / d and lateral (u - cx) z / f (exact geometry), or at the documented
    offsets (the reference's table); (d) a handcrafted SBEVNet in `train=True`: shifting the
    right image moves a disparity indicator to the cells of the matching depth, and right =
    left removes it, so the right image reaches the BEV output.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from sbevnet_jax import config_lib as common
from sbevnet_jax import geometry as G
from sbevnet_jax import models, sampling
from sbevnet_jax.models import bev, cost_volume, layers
from tools import geometry_slips

HIGHEST = jax.default_matmul_precision("highest")


# --------------------------------------------------------------------------- (a) cost volume


def _shifted_pair(rng, b, h, w4, c, k):
  """F_L random; F_R = F_L shifted left by k (F_R(v) = F_L(v + k)), new content at v >= w4-k.

  So a point at left column u is at right column u - k: disparity k feature pixels.
  """
  fl = rng.standard_normal((b, h, w4, c)).astype(np.float32)
  fr = rng.standard_normal((b, h, w4, c)).astype(np.float32)
  fr[:, :, :w4 - k] = fl[:, :, k:]
  return fl, fr


@pytest.mark.parametrize("k", [0, 1, 3, 5])
def test_cost_volume_matching_response_peaks_at_the_shift(k):
  rng = np.random.default_rng(k)
  b, h, w4, c, levels = 2, 3, 12, 6, 6
  fl, fr = _shifted_pair(rng, b, h, w4, c, k)
  vol = np.asarray(cost_volume.build_cost_volume(jnp.asarray(fl), jnp.asarray(fr), levels))
  assert vol.shape == (b, levels, h, w4, 2 * c)
  left, right = vol[..., :c], vol[..., c:]
  # the halves are F_L(u) and F_R(u - l) at u >= l, zero (both) at u < l: the documented border
  for l in range(levels):
    np.testing.assert_array_equal(left[:, l, :, l:], fl[:, :, l:])
    np.testing.assert_array_equal(right[:, l, :, l:], fr[:, :, :w4 - l])
    assert not left[:, l, :, :l].any() and not right[:, l, :, :l].any()
  # matching response: cosine similarity of the two halves, undefined (-inf) where zero
  dot = (left * right).sum(-1)
  norm = np.linalg.norm(left, axis=-1) * np.linalg.norm(right, axis=-1)
  cos = np.where(norm > 0, dot / np.maximum(norm, 1e-30), -np.inf)
  best = cos.argmax(1)                                           # (B, H, W)
  np.testing.assert_array_equal(best[..., k:], k)                # every column that sees level k
  np.testing.assert_allclose(cos[:, k, :, k:], 1.0, rtol=1e-6)
  # columns u < k cannot see level k (it is zero there): their best level is below k
  assert np.all(best[..., :k] < k) and np.all(np.isinf(cos[:, k, :, :k]))


# --------------------------------------------------------------------------- (b) first 3-D conv


def _conv3d_bn_train(vol, kernel, scale, bias):
  """conv3d (lax, padding 1) + train-mode BatchNorm written out: the definition."""
  y = jax.lax.conv_general_dilated(vol, kernel, (1, 1, 1), ((1, 1),) * 3,
                                   dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                                   precision="highest")
  mean = y.mean((0, 1, 2, 3))
  var = ((y - mean) ** 2).mean((0, 1, 2, 3))
  return (y - mean) * jax.lax.rsqrt(var + layers.BN_EPS) * scale + bias, mean, var


@pytest.mark.slow
def test_volume_conv_equals_conv3d_on_the_built_volume_in_train_mode():
  rng = np.random.default_rng(0)
  b, h, w4, c, o, levels, k = 2, 4, 10, 3, 5, 4, 2
  fl, fr = (jnp.asarray(a) for a in _shifted_pair(rng, b, h, w4, c, k))
  mod = cost_volume.VolumeConvBN3D(o, levels)
  variables = models.module_init(mod, 0, fl, fr, train=False)
  params = jax.tree_util.tree_map(
      lambda p: jnp.asarray(rng.standard_normal(p.shape).astype(np.float32)), variables["params"])
  stats = variables["batch_stats"]

  def ours(fl, fr, params):
    y, upd = mod.apply({"params": params, "batch_stats": stats}, fl, fr, train=True,
                       mutable=["batch_stats"])
    return y, upd["batch_stats"]["1"]

  def reference(fl, fr, params):
    vol = cost_volume.build_cost_volume(fl, fr, levels)
    y, mean, var = _conv3d_bn_train(vol, params["0"]["kernel"], params["1"]["scale"],
                                    params["1"]["bias"])
    n = y.size // o
    return y, {"mean": 0.1 * mean, "var": 0.9 + 0.1 * var * n / (n - 1)}   # from mean 0, var 1

  with HIGHEST:
    (y1, s1), vjp1 = jax.vjp(lambda *a: ours(*a), fl, fr, params)
    (y2, s2), vjp2 = jax.vjp(lambda *a: reference(*a), fl, fr, params)
    np.testing.assert_allclose(y1, y2, atol=2e-5)
    for key in ("mean", "var"):
      np.testing.assert_allclose(s1[key], s2[key], rtol=1e-5, atol=1e-6)
    ct = jnp.asarray(rng.standard_normal(y1.shape).astype(np.float32))
    zero_stats = jax.tree_util.tree_map(jnp.zeros_like, s1)
    g1, g2 = vjp1((ct, zero_stats)), vjp2((ct, zero_stats))
  names = ("F_L", "F_R", "params")
  for name, a, b_ in zip(names, g1, g2):
    for x1, x2 in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b_)):
      scale = float(np.abs(x2).max())
      assert scale > 0, name                                     # the right image gets gradient
      np.testing.assert_allclose(x1, x2, atol=1e-4 * scale, err_msg=name)


# --------------------------------------------------------------------------- (c) stereo table

W, MAXD, N = 64, 16, 32                     # quarter plane 16 x 4 -> map 64 x 16
GRID = G.BEVGrid(1.0, 17.0, -8.0, 8.0, N, 0.0, 0.0)
F = G.CARLA_CAMERA.f / 8


def _camera_for(cell, u, d):
  """A camera that sees cell (Y, X)'s lower-edge ground point at column u, disparity d."""
  x, y = G.bev_cell_points(GRID)
  z, lat = x[cell] - GRID.ext_x, y[cell] - GRID.ext_y
  return G.Camera(F, u - F * lat / z, 16.0, d * z / F)


def _stereo_bev(lowres, cam, exact):
  """The model's stereo-BEV tail without its convolutions: x4 align_corners=True upsample of
  the [W/4, D] plane, then the stereo table. lowres [W/4, D, K] -> [N, N, K]."""
  up = sampling.resize_bilinear(jnp.asarray(lowres)[None], W, MAXD, align_corners=True)
  table = G.stereo_table(cam, GRID, W, MAXD, exact)
  return np.asarray(bev.warp_to_bev(up, table, N))[0]


def _ramps(levels=MAXD // 4):
  """Quarter plane holding each sample's own (image column 4c + 0.5, disparity 4l)."""
  c, l = np.meshgrid(np.arange(W // 4), np.arange(levels), indexing="ij")
  return np.stack([4 * c + 0.5, 4.0 * l], -1).astype(np.float32)


@pytest.mark.parametrize("c0,l0,cell", [(5, 1, (14, 9)), (10, 2, (20, 5)), (10, 3, (17, 3))])
def test_stereo_table_puts_a_volume_peak_in_the_cell_of_its_depth_and_lateral(c0, l0, cell):
  u, d = 4 * c0 + 0.5, 4.0 * l0                              # where quarter sample (c0, l0) sits
  cam = _camera_for(cell, u, d)
  x, y = G.bev_cell_points(GRID)
  z = cam.f * cam.tx / d                                     # the paper's equations
  np.testing.assert_allclose([z, (u - cam.cx) * z / cam.f], [x[cell], y[cell]], atol=1e-9)
  peak = np.zeros((W // 4, MAXD // 4, 1), np.float32)
  peak[c0, l0] = 1.0
  got = _stereo_bev(peak, cam, exact=True)[..., 0]
  assert np.unravel_index(got.argmax(), got.shape) == cell
  assert got[cell] == pytest.approx(1.0, abs=1e-5)
  # the reference's table reads (u - 0.5, d - 0.5) of a map whose index o holds disparity
  # 4 o (D-1)/(max_disp-1): it misses the peak and puts it where its own reading says
  ref = _stereo_bev(peak, cam, exact=False)[..., 0]
  assert ref[cell] < 0.9
  col_up, disp_up = c0 * (W - 1) / (W // 4 - 1), l0 * (MAXD - 1) / (MAXD // 4 - 1)
  d_ref = disp_up + 0.5                                      # where the reference thinks it is
  z_ref = cam.f * cam.tx / d_ref
  y_ref = (col_up + 0.5 - cam.cx) * z_ref / cam.f
  want = GRID.cell_of(z_ref + 0.5 * GRID.dx, y_ref + 0.5 * GRID.dy)    # nearest lower edge
  hit = np.unravel_index(ref.argmax(), ref.shape)
  assert abs(hit[0] - want[0]) <= 1 and abs(hit[1] - want[1]) <= 1, (hit, want)
  assert hit != cell


def test_stereo_table_reads_every_cells_column_and_disparity():
  """Through the upsample + table, a map of linear ramps reads back each cell's own (u, d):
  exactly with exact geometry, with the documented offsets (reference_slips) without."""
  cam = G.Camera(F, 31.0, 16.0, 0.8)
  x, y = G.bev_cell_points(GRID)
  u, _, d = G.project_points(cam, GRID, x, y)
  ramps = _ramps()
  inside = (u > 1) & (u < W - 4) & (d < MAXD - 4)            # all four taps inside the map
  assert inside.sum() > 200
  got = _stereo_bev(ramps, cam, exact=True)
  np.testing.assert_allclose(got[..., 0][inside], u[inside], atol=2e-3)
  np.testing.assert_allclose(got[..., 1][inside], d[inside], atol=2e-3)
  z = cam.f * cam.tx / got[..., 1][inside]
  np.testing.assert_allclose(z, (x - GRID.ext_x)[inside], rtol=2e-3)
  np.testing.assert_allclose((got[..., 0][inside] - cam.cx) * z / cam.f, y[inside], atol=5e-3)
  ref = _stereo_bev(ramps, cam, exact=False)
  slip = geometry_slips.reference_slips(cam, GRID, W, 32, MAXD)["stereo"]
  both = inside & np.isfinite(slip["dd"]) & (d > 1)
  np.testing.assert_allclose((ref[..., 0] - u)[both], slip["du"][both], atol=2e-3)
  np.testing.assert_allclose((ref[..., 1] - d)[both], slip["dd"][both], atol=2e-3)
  # the closed form of the parity README's slip: the table reads index d - 0.5, which holds
  # disparity 4 (D-1)/(max_disp-1) (d - 0.5) (0.95 d - 0.48 at CARLA's 64, 0.8 d - 0.4 here);
  # columns: index u - 0.5 holds column 4 (u - 0.5) (W/4-1)/(W-1) + 0.5
  levels = MAXD // 4
  np.testing.assert_allclose(slip["dd"][both],
                             (4 * (levels - 1) / (MAXD - 1) * (d - 0.5) - d)[both], atol=1e-3)
  np.testing.assert_allclose(slip["du"][both],
                             (4 * (u - 0.5) * (W // 4 - 1) / (W - 1) + 0.5 - u)[both], atol=1e-3)
  assert np.abs(slip["dd"][both]).max() > 1.0 and np.abs(slip["du"][both]).max() > 1.0


# --------------------------------------------------------------------------- (d) end to end

BIG = 20.0           # BatchNorm shift that keeps every ReLU in its linear part


def _e2e_config(exact):
  c = common.base_config()
  common.tiny_model(c)
  g = c.geometry
  g.image_w, g.image_h, g.max_disp, g.n_hmap = W, 32, MAXD, N
  g.xmin, g.xmax, g.ymin, g.ymax = GRID.xmin, GRID.xmax, GRID.ymin, GRID.ymax
  g.camera_ext_x, g.camera_ext_y = GRID.ext_x, GRID.ext_y
  # f tx = 22 px m: disparity 4 (level 1, exact) at x = 5.5 m (cell column 9) and 5.5 px (where
  # the reference's table puts level 1) at x = 4 m (column 6), both on cell lower edges
  g.f, g.cx, g.cy, g.tx = F, W / 2, 16.0, 22.0 / F
  c.model.variant = "stereo"
  c.model.n_classes = 4
  c.model.exact_geometry = exact
  return c


def _centre_identity(shape, sign_split=False):
  """A kernel [..., C_in, C_out] with only its centre tap: out j <- in j (and, with
  sign_split on a [.., 2C, O] volume kernel, out j <- F_L j - F_R j)."""
  k = np.zeros(shape, np.float32)
  centre = tuple(s // 2 for s in shape[:-2])
  c_in, c_out = shape[-2:]
  if sign_split:
    c = c_in // 2
    for j in range(min(c, c_out)):
      k[centre + (j, j)], k[centre + (c + j, j)] = 1.0, -1.0
    return k
  for j in range(min(c_in, c_out)):
    k[centre + (j, j)] = 1.0
  return k


def handcrafted_variables(model, config):
  """The real tiny SBEVNet with its stereo path set to compute a disparity-match indicator.

  Backbone: centre taps only (the stride-2 layers subsample image pixel 4o), residual
  branches and pyramid pools switched off (their last BatchNorm scale and bias 0), BatchNorm
  shifted by BIG so no ReLU clips: F = per-channel affine of the image at pixel (4r, 4c).
  Refinement: the first conv computes F_L - F_R per channel (zero at the matching level),
  residual blocks off. Stereo BEV: the mean over feature rows, then centre-tap identities.
  Train-mode BatchNorm makes each channel an affine map of that difference, so a BEV cell
  whose disparity is the right image's shift reads the same value at every lateral cell.
  The head keeps its default initialisation.
  """
  v = models.init_variables(model, 0, config)
  flat = traverse_util.flatten_dict(v["params"])
  h4, c = config.geometry.image_h // 4, config.model.feat_channels
  out = {}
  for path, p in flat.items():
    name, leaf = "/".join(path[:-1]), path[-1]
    if path[0] == "bev_seg_head":
      out[path] = np.asarray(p)
      continue
    kill = (name.endswith("conv2/1") or name.startswith("feature_extraction/branch")
            or (name.startswith("cost_vol_refine/dres") and name.endswith(".2/1")
                and not name.startswith("cost_vol_refine/dres0")))
    if leaf == "scale":
      out[path] = np.full(p.shape, 0.0 if kill else 1.0, np.float32)
    elif leaf == "bias":
      out[path] = np.full(p.shape, 0.0 if kill else BIG, np.float32)
    elif name == "cost_vol_refine/dres0.0/0":
      out[path] = _centre_identity(p.shape, sign_split=True)
    elif name == "ster_bev_feats/dres4_2d_top.0/0":
      k = np.zeros(p.shape, np.float32)                         # input channel c * H4 + row
      for j in range(min(c, p.shape[-1])):
        k[1, 1, j * h4:(j + 1) * h4, j] = 1.0 / h4
      out[path] = k
    else:
      out[path] = _centre_identity(p.shape)
  return {"params": jax.tree_util.tree_map(jnp.asarray, traverse_util.unflatten_dict(out)),
          "batch_stats": v["batch_stats"]}


def _lateral_spread(bev_stereo, cam, exact):
  """Per depth column X: the spread over lateral cells of the indicator channels, at cells
  whose column sees every level (u >= 4 D + 4) and whose four map taps are inside."""
  x, y = G.bev_cell_points(GRID)
  u, _, d = G.project_points(cam, GRID, x, y)
  _, w = G.stereo_table(cam, GRID, W, MAXD, exact)
  ok = (u >= MAXD + 4) & (u < W - 4) & np.isclose(w.sum(-1), 1.0).reshape(N, N)
  f = np.asarray(bev_stereo)[0][..., :4]                          # the F_L - F_R channels
  spread = np.full(N, np.inf)
  for xi in range(N):
    rows = ok[:, xi]
    if rows.sum() >= 4:
      spread[xi] = f[rows, xi].std(0).max()
  return spread


@pytest.mark.slow
@pytest.mark.parametrize("exact", [True, False])
def test_right_image_shift_reaches_the_bev_at_the_matching_depth_in_train_mode(exact):
  c = _e2e_config(exact)
  model = models.build_model(c)
  variables = handcrafted_variables(model, c)
  cam = model.spec.camera
  k = 1                                                          # shift: 1 feature px = 4 px
  rng = np.random.default_rng(0)
  left = rng.standard_normal((1, 32, W, 3)).astype(np.float32)
  fwd = jax.jit(lambda v, b: model.apply(v, b, train=True, mutable=["batch_stats"]))
  runs = {}
  for name, right in (("shifted", np.roll(left, -4 * k, axis=2)), ("same", left)):
    batch = {"left": jnp.asarray(left), "right": jnp.asarray(right)}
    (lp, aux), _ = fwd(variables, batch)
    runs[name] = (np.asarray(lp), aux)
  # features really are the image at pixel 4o, right ones shifted by k (so the pair is exact)
  fl, fr = (np.asarray(runs["shifted"][1][key])[0] for key in ("feat_left", "feat_right"))
  np.testing.assert_allclose(fr[:, :-k], fl[:, k:], atol=1e-4)
  spread = _lateral_spread(runs["shifted"][1]["bev_stereo"], cam, exact)
  # the cells reading the map index that holds level k: exact, those at disparity 4k; the
  # reference's table reads index d - 0.5, so those at disparity (index of level k) + 0.5
  x, _ = G.bev_cell_points(GRID)
  d_cells = cam.f * cam.tx / (x[0] - GRID.ext_x)
  levels = MAXD // 4
  up_k = k * (MAXD - 1) / (levels - 1)                           # map index holding level k
  pos = (d_cells * (MAXD - 1) / (MAXD - 4)) if exact else d_cells - 0.5
  want = int(np.argmin(np.abs(pos - up_k)))
  assert want == (9 if exact else 6)                             # x = 5.5 m / 4 m (see config)
  finite = np.isfinite(spread)
  assert finite[want] and finite.sum() > 10
  got = int(np.argmin(spread))
  assert got == want, (got, want, spread)
  other = np.median(spread[finite])
  assert spread[want] < 1e-3 * other, (spread[want], other)
  # right = left: nothing matches at disparity 4k any more, the indicator there is gone ...
  same = _lateral_spread(runs["same"][1]["bev_stereo"], cam, exact)
  assert same[want] > 0.3 * other, (same[want], other)
  # ... and the network output changes: the right image reaches the log-probabilities
  assert np.abs(runs["shifted"][0] - runs["same"][0]).max() > 1e-3
  # the matching depth is where the two readings of the geometry differ: 4k vs ~5k + 0.5 px
  pos_other = d_cells - 0.5 if exact else d_cells * (MAXD - 1) / (MAXD - 4)
  assert int(np.argmin(np.abs(pos_other - up_k))) != want


@pytest.mark.slow
def test_right_image_gets_gradient_in_the_training_forward():
  """Default initialisation, train-mode loss: d loss / d right image is nonzero (the stereo
  path is connected in the path training takes), also in exact geometry."""
  for exact in (False, True):
    c = _e2e_config(exact)
    model = models.build_model(c)
    variables = models.init_variables(model, 1, c)
    rng = np.random.default_rng(1)
    left = jnp.asarray(rng.standard_normal((2, 32, W, 3)).astype(np.float32))
    right = jnp.roll(left, -4, axis=2)

    def loss(right, model=model, variables=variables, left=left):
      (lp, _), _ = model.apply(variables, {"left": left, "right": right}, train=True,
                               mutable=["batch_stats"])
      return -lp[..., 1].mean()

    g = np.asarray(jax.jit(jax.grad(loss))(right))
    assert np.isfinite(g).all() and np.abs(g).max() > 0, exact
