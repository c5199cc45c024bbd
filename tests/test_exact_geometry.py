"""`model.exact_geometry` tables in closed form, and the reference's slips without it.

The convention under test (geometry.feature_index): feature index o is centred on image pixel
4o (continuous 4o + 0.5), which is where the backbone's stride-2 layers put it; the stereo-BEV
map is the x4 align_corners=True upsample of the (column/4, level) plane, level l being
disparity 4l. docs/geometry.md describes both slips and the numbers.
"""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from sbevnet_jax import config_lib as common
from sbevnet_jax import geometry as G
from sbevnet_jax import models
from sbevnet_jax.data.synthetic import render
from sbevnet_jax.models import bev
from sbevnet_jax.models.features import FeatureExtractor
from tools import geometry_slips

CAM = G.CARLA_CAMERA                                               # configs/carla.py
GRID = G.BEVGrid(1.0, 39.0, -19.0, 19.0, 100, 0.9, -0.1)
W, H, MAXD, HEIGHT = 512, 288, 64, 1.5
W4, H4 = W // 4, H // 4
from helpers import ROOT  # noqa: E402  (tests/helpers.py)

FIXTURE = os.path.join(ROOT, "..", "shared", "parity", "carla")


@pytest.mark.slow
def test_backbone_centres_feature_o_on_image_pixel_4o():
  """The basis of the convention: with point-symmetric kernels (and no ReLU clipping, pyramid
  pools off), d feature[o] / d image is symmetric about image index 4o, not 4o + 1.5."""
  c = common.base_config()
  common.tiny_model(c)
  m = c.model
  fe = FeatureExtractor(tuple(m.backbone_widths), tuple(m.backbone_blocks), tuple(m.spp_pools),
                        m.spp_channels, m.lastconv_channels, m.feat_channels)
  img = jnp.zeros((1, 128, 128, 3), jnp.float32)
  v = models.module_init(fe, 0, img, train=False)
  flat = traverse_util.flatten_dict(v["params"])
  for path, p in flat.items():
    p = np.asarray(p)
    spp = path[0].startswith("branch")
    if path[-1] == "kernel":
      p = (p + p[::-1, ::-1]) / 2                                # k(-a) = k(a)
    elif path[-1] == "scale" and spp:
      p = 0 * p
    elif path[-1] == "bias":
      p = np.full_like(p, 0.0 if spp else 50.0)                  # every ReLU active
    flat[path] = jnp.asarray(p)
  v = {"params": traverse_util.unflatten_dict(flat), "batch_stats": v["batch_stats"]}
  r0, c0 = 16, 15
  jac = jax.grad(lambda x: fe.apply(v, x, train=False)[0, r0, c0].sum())(img)
  a = np.abs(np.asarray(jac[0]).sum(-1))
  assert a[0].max() == 0 and a[-1].max() == 0 and a[:, 0].max() == 0   # not truncated
  rows, cols = np.meshgrid(np.arange(128), np.arange(128), indexing="ij")
  centre = (a * rows).sum() / a.sum(), (a * cols).sum() / a.sum()
  np.testing.assert_allclose(centre, (4 * r0, 4 * c0), atol=1e-3)
  np.testing.assert_allclose(G.feature_index(4 * c0 + 0.5), c0)     # = feature_index's claim


# --------------------------------------------------------------------------- feature IPM


def _ipm_bev(feat, ipm_m, exact, stride=4):
  """The model's feature-IPM step: in-graph table + gather. feat [h, w, K] -> [n, n, K]."""
  h, w = feat.shape[:2]
  table = G.ipm_table(jnp.asarray(ipm_m, jnp.float32)[None], GRID.n, h, w, xnp=jnp,
                      exact=exact, stride=stride)
  return np.asarray(bev.warp_to_bev(jnp.asarray(feat)[None], table, GRID.n))[0]


def test_exact_feature_ipm_reads_each_cells_ground_point():
  """Features holding their own image position (4c + 0.5, 4r + 0.5) read back, in every cell,
  the projection of the cell's ground point; the reference reads u (W/4)/(W/4-1) - 1.5."""
  rr, cc = np.meshgrid(np.arange(H4), np.arange(W4), indexing="ij")
  ramps = np.stack([4 * cc + 0.5, 4 * rr + 0.5], -1).astype(np.float32)
  vec = G.ipm_m_vector(G.ground_homography(CAM, GRID, HEIGHT), H, W)
  x, y = G.bev_cell_points(GRID)
  u, v, _ = G.project_points(CAM, GRID, x, y, 0.0, HEIGHT)
  inside = (u > 4) & (u < W - 8) & (v > 4) & (v < H - 8)
  assert inside.sum() > 3000
  got = _ipm_bev(ramps, vec, exact=True)
  np.testing.assert_allclose(got[..., 0][inside], u[inside], atol=0.02)
  np.testing.assert_allclose(got[..., 1][inside], v[inside], atol=0.02)
  ref = _ipm_bev(ramps, vec, exact=False)
  du, dv = ref[..., 0] - u, ref[..., 1] - v
  np.testing.assert_allclose(du[inside], (u / (W4 - 1) - 1.5)[inside], atol=0.02)
  np.testing.assert_allclose(dv[inside], (v / (H4 - 1) - 1.5)[inside], atol=0.02)
  slip = geometry_slips.reference_slips(CAM, GRID, W, H, MAXD, HEIGHT)["ipm_feat"]
  np.testing.assert_allclose(du[inside], slip["du"][inside], atol=0.02)
  np.testing.assert_allclose(dv[inside], slip["dv"][inside], atol=0.02)
  assert dv[inside].max() > 2.0                                  # rows: up to 2.5 px below


@pytest.mark.parametrize("cell", [(50, 60), (30, 45), (70, 75)])
def test_feature_at_a_ground_points_image_position_lands_in_its_cell(cell):
  """A feature at the sample nearest a ground point's image position, with a camera whose
  principal point makes that point's projection fall exactly on the sample: exact IPM puts
  it in the point's cell (value 1); the reference misses it by its documented slip."""
  x, y = G.bev_cell_points(GRID)
  z, lat = x[cell] - GRID.ext_x, y[cell] - GRID.ext_y
  u0, v0 = CAM.cx + CAM.f * lat / z, CAM.cy + CAM.f * HEIGHT / z
  c0, r0 = int(round(G.feature_index(u0))), int(round(G.feature_index(v0)))
  cam = G.Camera(CAM.f, CAM.cx + 4 * c0 + 0.5 - u0, CAM.cy + 4 * r0 + 0.5 - v0, CAM.tx)
  u, v, _ = G.project_points(cam, GRID, x[cell], y[cell], 0.0, HEIGHT)
  np.testing.assert_allclose([G.feature_index(u), G.feature_index(v)], [c0, r0], atol=1e-9)
  vec = G.ipm_m_vector(G.ground_homography(cam, GRID, HEIGHT), H, W)
  feat = np.zeros((H4, W4, 1), np.float32)
  feat[r0, c0] = 1.0
  got = _ipm_bev(feat, vec, exact=True)[..., 0]
  assert np.unravel_index(got.argmax(), got.shape) == cell
  assert got[cell] == pytest.approx(1.0, abs=2e-3)
  ref = _ipm_bev(feat, vec, exact=False)[..., 0]
  hit = np.unravel_index(ref.argmax(), ref.shape)
  slip = geometry_slips.reference_slips(cam, GRID, W, H, MAXD, HEIGHT)["ipm_feat"]
  yy, xx = np.meshgrid(np.arange(GRID.n), np.arange(GRID.n), indexing="ij")
  miss = np.hypot(yy + slip["dY"] - cell[0], xx + slip["dX"] - cell[1])   # cells reading it
  want = np.unravel_index(np.nanargmin(miss), miss.shape)
  assert abs(hit[0] - want[0]) <= 1 and abs(hit[1] - want[1]) <= 1, (hit, want)
  assert hit[1] > cell[1]        # cells read image points below theirs (nearer ground), so
                                 # the feature of P shows up farther out than P
  assert ref[cell] < 0.9


def test_exact_rgb_ipm_is_the_synthetic_top_ipm():
  """Stride 1: the exact table is how our data's `top_ipm` pictures are made (and the
  predictor's RGB IPM, which copies them), so the RGB IPM we compute has no slip."""
  cam = G.Camera(G.CARLA_CAMERA.f * 192 / 512, 96.0, 56.0, 0.2)          # configs/synthetic.py
  grid = G.BEVGrid(1.0, 39.0, -19.0, 19.0, 48, 0.9, -0.1)
  img = np.random.default_rng(0).integers(0, 256, (112, 192, 3)).astype(np.uint8)
  m = G.ground_homography(cam, grid, HEIGHT)
  idx, w = G.ipm_table(G.ipm_m_vector(m, 112, 192).astype(np.float64), 48, 112, 192, exact=True)
  ours = (img.reshape(-1, 3)[idx].astype(np.float64) * w[..., None]).sum(1).reshape(48, 48, 3)
  stored = render.ipm_picture(img, m, 48).transpose(1, 0, 2)    # file [X, Y] -> [Y, X]
  diff = np.abs(np.rint(ours) - stored.astype(np.float64))
  assert diff.max() <= 1 and (diff == 0).mean() > 0.99
  assert (w.sum(-1) > 0).mean() > 0.3


def test_rgb_ipm_table_is_the_exact_table():
  """The predictor computes the RGB IPM as the data's `top_ipm` files are made, whatever
  model.exact_geometry says (the pictures never had the feature warp's slip)."""
  m = G.ground_homography(CAM, GRID, HEIGHT)
  idx, w = G.rgb_ipm_table(m, GRID.n, H, W)
  idx2, w2 = G.ipm_table(G.ipm_m_vector(m, H, W).astype(np.float64), GRID.n, H, W, exact=True)
  img = np.random.default_rng(1).uniform(size=H * W).astype(np.float64)
  a, b = (img[idx] * w).sum(-1), (img[idx2] * w2).sum(-1)
  np.testing.assert_allclose(a, b, atol=1e-3)                   # same taps up to float32 floors
  assert (w.sum(-1) > 0).sum() > 3000


def test_exact_ipm_table_honours_the_width_m_was_made_for():
  """ipm_m[10] != the network width (M made for another resolution): exact tables rescale the
  continuous point, so the table for (M at 2W, features of W) equals that of (M at W)."""
  vec = G.ipm_m_vector(G.ground_homography(CAM, GRID, HEIGHT), H, W).astype(np.float64)
  m2 = G.ground_homography(CAM.scaled(2.0, 2.0), GRID, HEIGHT)
  vec2 = G.ipm_m_vector(m2, 2 * H, 2 * W).astype(np.float64)
  a = G.ipm_table(vec, GRID.n, H4, W4, exact=True, stride=4)
  b = G.ipm_table(vec2, GRID.n, H4, W4, exact=True, stride=4)
  np.testing.assert_array_equal(a[0], b[0])
  np.testing.assert_allclose(a[1], b[1], atol=1e-4)


# --------------------------------------------------------------------------- stereo tables


def test_exact_stereo_table_in_graph_equals_numpy():
  cams = jnp.asarray(CAM.as_array()[None])
  idx, w = G.stereo_table(CAM, GRID, W, MAXD, True)
  idx2, w2 = G.stereo_table_xnp(cams, GRID, W, MAXD, jnp, exact=True)
  w2 = np.asarray(w2[0])
  same = (np.asarray(idx2[0]) == idx) | (w2 == 0) & (w == 0)
  assert same.mean() > 0.999                                     # float32 vs float64 floors
  np.testing.assert_allclose(w2, w, atol=2e-3)
  # and the reference path stays what it was (the grid the fixture recorded)
  ri, rw = G.stereo_table(CAM, GRID, W, MAXD)
  gi, gw = G.stereo_table_xnp(cams, GRID, W, MAXD, jnp)
  assert (np.asarray(gi[0]) == ri).mean() > 0.999


def test_exact_tables_differ_from_the_reference_by_the_documented_slips():
  """At CARLA's config: stereo disparity read 0.5 .. 2.5 px too small, columns 0 .. 3 px left;
  feature IPM up to 2.5 px right / below (the parity README's +4 px under the 4x4-block
  reading); the README's average IPM slip (+2.0, +2.3 px) under that reading."""
  s = geometry_slips.reference_slips(CAM, GRID, W, H, MAXD, HEIGHT)
  st, ip = s["stereo"], s["ipm_feat"]
  assert -2.5 < np.nanmin(st["dd"]) < -2.4 and -0.53 < np.nanmax(st["dd"]) < -0.5
  assert -3.01 < np.nanmin(st["du"]) < -2.99 and np.nanmax(st["du"]) < 0.01
  assert np.nanmin(ip["du"]) > -1.51 and 2.5 < np.nanmax(ip["du"]) < 2.55
  area = geometry_slips.reference_slips(CAM, GRID, W, H, MAXD, HEIGHT,
                                        feature_centre=2.0)["ipm_feat"]
  assert np.nanmean(area["du"]) == pytest.approx(2.0, abs=0.05)
  assert np.nanmean(area["dv"]) == pytest.approx(2.3, abs=0.1)
  assert 3.9 < max(np.nanmax(area["du"]), np.nanmax(area["dv"])) < 4.1
  # the IPM slip grows with depth (rows compress at range): cells nearer, by distance
  rows = {(b, r): mx for b, r, mx, *_ in geometry_slips.slip_summary(s, GRID)}
  feat = {r: v for (b, r), v in rows.items() if b == "ipm_feat"}
  assert feat["1-5 m"] < 0.5 < feat["10-20 m"] < 5 < feat["30-39 m"]


# --------------------------------------------------------------------------- the model


def _tiny(exact, fixed_cam=True):
  c = common.base_config()
  common.tiny_model(c)
  g = c.geometry
  g.image_w, g.image_h, g.max_disp, g.n_hmap = 64, 32, 16, 16
  g.f, g.cx, g.cy = G.CARLA_CAMERA.f / 8, 32.0, 16.0
  g.fixed_cam = fixed_cam
  c.model.n_classes = 4
  c.model.exact_geometry = exact
  return c


@pytest.mark.slow
def test_flag_changes_only_the_tables():
  """Same weights, flag on/off: every stage before the warps is bitwise equal, the warped
  stereo and IPM features are what the exact / reference tables make of the same maps, and
  the inference tail (stereo-table pixels only) and per-sample cameras use the exact table."""
  from fakes import fast_compile
  cfg_ref, cfg_ex, cfg_ex_cam = _tiny(False), _tiny(True), _tiny(True, fixed_cam=False)
  specs = [models.spec_from_config(c) for c in (cfg_ref, cfg_ex, cfg_ex_cam)]
  assert [s.exact_geometry for s in specs] == [False, True, True]
  model_ref, model_ex, model_cam = (models.SBEVNet(s) for s in specs)
  variables = models.init_variables(model_ref, 3, cfg_ref)
  batch = models.dummy_batch(cfg_ref, 1)
  rng = np.random.default_rng(0)
  for k in ("left", "right", "ipm_rgb"):
    batch[k] = rng.standard_normal(batch[k].shape).astype(np.float32)
  with fast_compile():
    outs = [jax.jit(lambda v, b, m=m: m.apply(v, b, train=False))(variables, batch)
            for m in (model_ref, model_ex, model_cam)]
  (lp_r, aux_r), (lp_e, aux_e), (lp_c, aux_c) = outs
  for key in ("feat_left", "feat_right", "cost_refined", "bev_stereo_prewarp"):
    np.testing.assert_array_equal(aux_r[key], aux_e[key], err_msg=key)
  s = specs[1]
  prewarp = aux_e["bev_stereo_prewarp"]
  for exact, aux in ((False, aux_r), (True, aux_e)):
    table = G.stereo_table(s.camera, s.grid, s.image_w, s.max_disp, exact)
    np.testing.assert_allclose(aux["bev_stereo"], bev.warp_to_bev(prewarp, table, s.n),
                               atol=1e-5)
    h4, w4 = aux["feat_left"].shape[1:3]
    t = G.ipm_table(batch["ipm_m"], s.n, h4, w4, exact=exact, stride=4)
    np.testing.assert_allclose(aux["bev_ipm_feats"], bev.warp_to_bev(aux["feat_left"], t, s.n),
                               atol=1e-4)
  for key in ("bev_stereo", "bev_ipm_feats"):
    scale = np.abs(aux_e[key]).max()
    assert np.abs(aux_r[key] - aux_e[key]).max() > 0.05 * scale > 0, key
  np.testing.assert_allclose(aux_c["bev_stereo"], aux_e["bev_stereo"], atol=1e-3)
  np.testing.assert_allclose(lp_c, lp_e, atol=1e-3)


def test_exact_geometry_refuses_too_few_levels():
  c = _tiny(True)
  c.geometry.max_disp = 4
  with pytest.raises(ValueError, match="geometry.max_disp=4"):
    models.spec_from_config(c)
  c.model.exact_geometry = False
  models.spec_from_config(c)                                     # the reference's table is fine


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists(os.path.join(FIXTURE, "fixture.npz")),
                    reason="../shared/parity/carla not beside the checkout")
def test_parity_fails_with_exact_geometry(monkeypatch):
  """The flag does change the network: with it on, the fixture's stages up to the warps still
  match and the warped features and top_seg do not."""
  from sbevnet_jax import parity
  make = parity.config_from_fixture

  def exact_config(meta):
    c = make(meta)
    c.model.exact_geometry = True
    return c

  monkeypatch.setattr(parity, "config_from_fixture", exact_config)
  results, _, ok = parity.run(FIXTURE, verbose=False)
  assert not ok and results["top_seg"][0] > 0.1
  for stage in ("feat_left", "cost_refined", "bev_stereo_prewarp"):
    assert results[stage][0] < 1e-3, stage
  assert results["bev_stereo"][0] > 0.1 and results["bev_ipm_feats"][0] > 0.1
