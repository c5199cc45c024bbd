"""Geometry of the synthetic generator: disparity, BEV labels, visibility, IPM."""
import cv2
import numpy as np
import pytest

from sbevnet_jax import geometry
from sbevnet_jax.data import authors_format as af
from sbevnet_jax.data.synthetic import render, textures, writer
from sbevnet_jax.data.synthetic import scene as sc
from sbevnet_jax.predict import cameras

# CARLA's field of view at 128 x 72, a 32 x 32 BEV over CARLA's range.
GEOM = writer.resolve_geometry(None, 128, 72, 32)


def _opts(**kw):
  return writer.Options(GEOM, noise_std=kw.pop("noise_std", 0.0), **kw)


def _view():
  return writer.sample_view(_opts(), None)


def _grid():
  return writer.grid_of(GEOM)


def _straight_road():
  return [sc.Road("line", 0.0, -1.75, 0.0, half_w=3.5, lane_w=3.5, lanes=1, sidewalk_w=2.0)]


def _light():
  return dict(sun=np.array([0.3, 0.4, 0.866]), sun_gain=0.6, ambient=0.45, exposure=1.0,
              tint=(1.0, 1.0, 1.0), sky_top=(0.25, 0.45, 0.8), haze=(0.75, 0.8, 0.85))


def _sample(scene):
  return writer.render_sample(scene, _view(), _grid(), _opts(), np.random.default_rng(0))


def test_default_geometry_is_carla_scaled():
  g = writer.resolve_geometry()
  assert (g["image_w"], g["image_h"], g["n_hmap"], g["max_disp"]) == (192, 112, 48, 32)
  assert g["f"] == pytest.approx(geometry.CARLA_CAMERA.f * 192 / 512)
  assert (g["cx"], g["cy"], g["tx"]) == (96.0, 56.0, 0.2)
  assert (g["camera_ext_x"], g["camera_ext_y"], g["camera_height"]) == (0.9, -0.1, 1.5)


def _warp_right_to_left(right, disp):
  """left_hat[v, i] = right[v] read at index position i - d (pixel centres, bilinear)."""
  h, w = disp.shape
  pos = np.arange(w)[None, :] - disp
  i0 = np.floor(pos).astype(int)
  f = (pos - i0)[..., None]
  ok = (i0 >= 0) & (i0 + 1 < w)
  rows = np.arange(h)[:, None]
  a = right[rows, np.clip(i0, 0, w - 1)]
  b = right[rows, np.clip(i0 + 1, 0, w - 1)]
  return a * (1 - f) + b * f, ok


def test_disparity_warp_reproduces_left():
  opts = _opts()
  scene, view, s = writer.make_sample(opts, "train", 3)
  left, right = s["left"].astype(np.float64), s["right"].astype(np.float64)
  disp = s["disparity"]
  # occlusion by left-right consistency against the right camera's own depth
  _, t_right = render.render_view(scene, view, True, 1)
  d_right = render.disparity_from_depth(t_right, view)
  h, w = disp.shape
  col = np.clip(np.rint(np.arange(w)[None, :] - disp).astype(int), 0, w - 1)
  consistent = np.abs(d_right[np.arange(h)[:, None], col] - disp) < 0.5
  errs = {}
  for name, dd in (("exact", disp), ("zero", np.zeros_like(disp)), ("plus1", disp + 1),
                   ("minus1", disp - 1)):
    warped, ok = _warp_right_to_left(right, dd)
    valid = ok & consistent & (disp > 0.5)
    errs[name] = np.abs(warped - left)[valid].mean()
  assert valid.mean() > 0.3
  assert errs["exact"] < 0.3 * errs["zero"], errs
  assert errs["exact"] < 0.7 * errs["plus1"] and errs["exact"] < 0.7 * errs["minus1"], errs


def test_disparity_of_ground_is_closed_form():
  scene = sc.empty_scene(_straight_road(), light=_light())
  s = _sample(scene)
  v = _view()
  rows = np.arange(v.image_h)
  vc = rows + 0.5
  below = vc > v.cam.cy + 1
  depth = v.cam.f * v.height / (vc[below] - v.cam.cy)      # ground seen by row v
  want = v.cam.f * v.cam.tx / depth
  np.testing.assert_allclose(s["disparity"][below, v.image_w // 2], want, rtol=1e-6)
  assert np.all(s["disparity"][vc < v.cam.cy] == 0)         # sky: unknown


def test_car_at_known_position_in_top_seg_and_image(tmp_path):
  scene = sc.empty_scene(_straight_road(), light=_light())
  x0, y0, length, width = 15.0, 2.3, 4.4, 1.8
  sc.add_car(scene, x0, y0, 0.0, length, width, color=(0.9, 0.0, 0.0))
  s = _sample(scene)
  writer.write_sample(str(tmp_path), "train", 0, s)
  got = af.decode_label(str(tmp_path / writer.rel_path("train", "top_seg", 0)))
  g = _grid()
  X = np.arange(g.n)
  Y = np.arange(g.n)
  xs = g.xmin + X * (g.xmax - g.xmin) / g.n        # lower-edge points, by hand
  ys = g.ymin + Y * (g.ymax - g.ymin) / g.n
  in_x = (xs >= x0 - length / 2) & (xs <= x0 + length / 2)
  in_y = (ys >= y0 - width / 2) & (ys <= y0 + width / 2)
  want = in_y[:, None] & in_x[None, :]             # [Y, X]
  assert want.sum() >= 4
  np.testing.assert_array_equal(got == sc.CAR, want)
  # the ground around it is the road / sidewalk / other of the road layout
  assert got[g.cell_of(20.0, -1.75)] == sc.ROAD
  assert got[g.cell_of(20.0, 4.5)] == sc.SIDEWALK
  assert got[g.cell_of(20.0, 12.0)] == sc.OTHER
  # the car appears in the left image where the pinhole model puts it: its near face spans
  # columns cx + f (y -+ w/2 - ext_y) / (x - l/2 - ext_x)
  v = _view()
  d = x0 - length / 2 - v.ext_x
  u_lo = v.cam.cx + v.cam.f * (y0 - width / 2 - v.ext_y) / d
  u_hi = v.cam.cx + v.cam.f * (y0 + width / 2 - v.ext_y) / d
  row = int(v.cam.cy + v.cam.f * (v.height - 0.6) / d)
  red = (s["left"][row, :, 0].astype(int) - s["left"][row, :, 1]) > 60
  cols = np.nonzero(red)[0]
  assert abs(cols.min() - u_lo) <= 1.5 and abs(cols.max() + 1 - u_hi) <= 1.5, (cols, u_lo, u_hi)
  # and the mask sees the car's near cells
  assert s["mask"][want].any()


def test_semantic_image_labels_what_each_pixel_sees(tmp_path):
  scene = sc.empty_scene(_straight_road(), light=_light())
  x0, y0, length, width = 15.0, 2.3, 4.4, 1.8
  sc.add_car(scene, x0, y0, 0.0, length, width, color=(0.9, 0.0, 0.0))
  sc.add_building(scene, 20.0, -12.0, 0.0, 6.0, 4.0, 8.0)        # y -14..-10, left of the road
  s = _sample(scene)
  seg, disp = s["seg"], s["disparity"]
  v = _view()
  assert seg.shape == (v.image_h, v.image_w) and seg.dtype == np.uint8
  # the sky (no hit, disparity 0) is 0
  assert np.all(seg[disp == 0] == 0) and (disp == 0).sum() > 100
  # ground pixels: the class of the ground point their ray reaches (closed form for z = 0)
  rows, cols = np.mgrid[0:v.image_h, 0:v.image_w]
  vc, uc = rows + 0.5, cols + 0.5
  below = vc > v.cam.cy + 0.5
  depth = np.where(below, v.cam.f * v.height / np.maximum(vc - v.cam.cy, 1e-9), np.inf)
  on_ground = below & np.isclose(v.cam.f * v.cam.tx / depth, disp, rtol=1e-6)
  gx = v.ext_x + depth
  gy = v.ext_y + (uc - v.cam.cx) * depth / v.cam.f
  want, _ = sc.ground_class(scene.roads, gx[on_ground], gy[on_ground])
  np.testing.assert_array_equal(seg[on_ground], want)
  assert {sc.ROAD, sc.SIDEWALK, sc.OTHER} <= set(np.unique(want))
  # the car's red pixels are car, the building's face is building
  red = (s["left"][..., 0].astype(int) - s["left"][..., 1]) > 60
  assert red.sum() > 20 and np.mean(seg[red] == sc.CAR) > 0.95
  u_b = v.cam.cx + v.cam.f * (-12.0 - v.ext_y) / (18.0 - v.ext_x)   # the near face's centre
  row_b = int(v.cam.cy + v.cam.f * (v.height - 4.0) / (18.0 - v.ext_x))
  assert seg[row_b, int(u_b)] == sc.BUILDING
  # every label in the image is one of the scene's
  assert set(np.unique(seg)) <= {0, sc.ROAD, sc.SIDEWALK, sc.CAR, sc.BUILDING}
  # the file round-trips through the reader as int32 `seg`
  writer.write_sample(str(tmp_path), "train", 0, s)
  got = af.decode_seg(str(tmp_path / writer.rel_path("train", "rgb_seg", 0)), v.image_w,
                      v.image_h)
  np.testing.assert_array_equal(got, seg.astype(np.int32))


def test_cells_behind_a_building_are_masked():
  scene = sc.empty_scene(_straight_road(), light=_light())
  sc.add_building(scene, 12.0, -0.1, 0.0, 4.0, 6.0, 10.0)    # x 10..14, y -3.1..2.9
  s = _sample(scene)
  g = _grid()
  mask, label = s["mask"], s["label"]
  x, y = geometry.bev_cell_points(g)
  behind = (x > 16) & (np.abs(y + 0.1) < 1.0)
  front = (x > 3) & (x < 9) & (np.abs(y + 0.1) < 1.0)
  v = _view()
  fov, _ = cameras.field_of_view(v.cam, g, v.image_w, v.image_h, v.height)
  aside = (x > 4) & (x < 12) & (y > 6) & (y < 9) & fov      # clear of the building's shadow
  assert behind.sum() > 10 and front.sum() > 3 and aside.sum() > 5
  assert not mask[behind].any()
  assert mask[front].all()
  assert mask[aside].all()
  # the facade is visible (label building)
  facade = (label == sc.BUILDING) & (x < 11)
  assert facade.any() and mask[facade].all()
  # the same scene without the building: those cells are seen
  s2 = _sample(sc.empty_scene(_straight_road(), light=_light()))
  assert s2["mask"][behind].all()


def test_visibility_is_within_image():
  s = _sample(sc.empty_scene(_straight_road(), light=_light()))
  v, g = _view(), _grid()
  fov, _ = cameras.field_of_view(v.cam, g, v.image_w, v.image_h, v.height)
  np.testing.assert_array_equal(s["mask"], fov)     # flat ground: visible = inside the image


def test_top_ipm_matches_warp_through_top_ipm_m(tmp_path):
  scene, view, s = writer.make_sample(_opts(), "train", 1)
  writer.write_sample(str(tmp_path), "train", 1, s)
  vec = af.decode_ipm_m(str(tmp_path / writer.rel_path("train", "top_ipm_m", 1)))
  m, h, w = geometry.homography_from_ipm_m(vec)
  assert (h, w) == (view.image_h, view.image_w)
  shift = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])     # index -> continuous pixel
  n = GEOM["n_hmap"]
  warp = cv2.warpPerspective(s["left"], m @ shift, (n, n), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)   # rows r, cols q
  file_ipm = cv2.imread(str(tmp_path / writer.rel_path("train", "top_ipm", 1)))[:, :, ::-1]
  diff = np.abs(file_ipm.astype(int) - warp[:, ::-1].astype(int))   # file col Y = n-1-q
  assert diff.mean() < 1.0 and np.percentile(diff, 99) <= 4
  # M agrees with the closed-form inverse of the parity README
  g = _grid()
  c = view.cam
  a0, b0 = g.ymin - g.ext_y + g.dy * (n - 1), g.xmin - g.ext_x
  minv = np.array([[-c.f * g.dy, c.cx * g.dx, c.f * a0 + c.cx * b0],
                   [0, c.cy * g.dx, c.f * view.height + c.cy * b0], [0, g.dx, b0]])
  np.testing.assert_allclose(np.linalg.inv(m) / np.linalg.inv(m)[2, 2], minv / b0, rtol=1e-5,
                             atol=1e-6)


def test_ipm_shows_ground_texture_at_cell_points():
  """The decoded IPM at cell (Y, X) shows the ground texture at that cell's metric point."""
  light = dict(_light(), sun=np.array([0.0, 0.0, 1.0]))
  scene = sc.empty_scene(_straight_road(), light=light, tex_seed=5)
  s = _sample(scene)
  ipm = af.normalize_rgb(s["ipm_file"]).transpose(1, 0, 2)     # [Y, X] as the reader does
  g = _grid()
  x, y = geometry.bev_cell_points(g)
  off = np.random.default_rng(scene.tex_seed).uniform(-500, 500, 2)
  tex, _ = textures.ground(x.reshape(-1), y.reshape(-1), scene.roads, scene.style, off)
  tex = tex.reshape(g.n, g.n, 3).mean(-1)
  near = s["mask"] & (x < 12)
  got = ipm.mean(-1)
  corr = np.corrcoef(got[near], tex[near])[0, 1]
  corr_t = np.corrcoef(got.T[near], tex[near])[0, 1]
  assert near.sum() > 30
  assert corr > 0.8, corr
  assert corr_t < 0.5, corr_t


def test_samples_are_deterministic_and_towns_differ():
  opts = _opts(noise_std=1.0)
  a = writer.make_sample(opts, "train", 2)[2]
  b = writer.make_sample(opts, "train", 2)[2]
  for k in ("left", "right", "label", "mask", "disparity"):
    np.testing.assert_array_equal(a[k], b[k])
  assert writer.town_of("train", 0).name != writer.town_of("test", 0).name
  tr = [writer.town_of("train", i) for i in range(4)]
  te = writer.town_of("test", 0)
  assert all(t.lane_w[1] <= te.lane_w[0] for t in tr)           # disjoint layout ranges
  assert all(t.building_h[1] <= te.building_h[0] for t in tr)
  assert not set(te.facade_colors) & {c for t in tr for c in t.facade_colors}


def test_jittered_cameras_are_stored_per_sample():
  opts = _opts(jitter_camera=True)
  cams = []
  for i in range(3):
    _, view, s = writer.make_sample(opts, "train", i)
    cams.append(s["cam"])
    m, _, _ = geometry.homography_from_ipm_m(s["ipm_m"])
    np.testing.assert_allclose(m, geometry.ground_homography(view.cam, _grid(), view.height),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s["cam"], view.cam.as_array())
  assert len({tuple(c) for c in cams}) == 3


def test_texture_scales_the_surface_noise_and_default_is_unchanged():
  scene = sc.sample_scene(np.random.default_rng(3), sc.TRAIN_TOWNS[0])
  view = _view()
  img1, t1 = render.render_view(scene, view, False, 1)
  img_default, _ = render.render_view(scene, view, False, 1, texture=1.0)
  np.testing.assert_array_equal(img1, img_default)            # 1.0 is the default look
  flat, t0 = render.render_view(scene, view, False, 1, texture=0.0)
  strong, _ = render.render_view(scene, view, False, 1, texture=2.0)
  np.testing.assert_array_equal(t0, t1)                       # geometry does not change
  ground = np.isfinite(t1) & (np.arange(t1.shape[0])[:, None] > t1.shape[0] * 0.7)
  # local contrast on the ground (horizontal pixel differences) grows with the texture
  def contrast(img):
    return np.abs(np.diff(img, axis=1))[ground[:, 1:]].mean()
  assert contrast(flat) < contrast(img1) < contrast(strong)


def test_options_of_an_existing_dataset_must_match(tmp_path):
  path = writer.generate(str(tmp_path / "d"), num_train=1, num_test=1, image_w=64, image_h=48,
                         n_hmap=16, workers=0, progress=False, supersample=1, texture=0.5)
  writer.check_options_match(path, {"texture": 0.5, "num_train": 99})   # counts may differ
  with pytest.raises(ValueError, match=r"other generator options .*'texture': \(0.5, 2.0\)"):
    writer.check_options_match(path, {"texture": 2.0})


def test_bounce_moves_the_horizon_and_height_but_no_disparity():
  base = writer.sample_view(_opts(), None)
  assert writer.bounce(base, _opts(), np.random.default_rng(0)) is base     # off by default
  opts = _opts(pitch_jitter=0.05, height_jitter=0.1)
  views = [writer.bounce(base, opts, np.random.default_rng(i)) for i in range(20)]
  dv = np.array([v.cam.cy - base.cam.cy for v in views])
  dh = np.array([v.height - base.height for v in views])
  assert np.abs(dv).max() <= 0.05 * base.image_h and np.abs(dv).max() > 0.02 * base.image_h
  assert np.abs(dh).max() <= 0.1 and np.abs(dh).max() > 0.04
  assert all(v.cam.f == base.cam.f and v.cam.tx == base.cam.tx for v in views)
  # a sample keeps its exact disparity (f tx / depth) and stores its own camera
  scene = sc.sample_scene(np.random.default_rng(3), sc.TRAIN_TOWNS[0])
  s = writer.render_sample(scene, views[0], _grid(), opts, np.random.default_rng(0))
  _, t = render.render_view(scene, views[0], False, 1)
  np.testing.assert_allclose(s["disparity"], render.disparity_from_depth(t, views[0]))
  assert s["cam"][2] == pytest.approx(views[0].cam.cy)
  a = writer.make_sample(opts, "train", 5)[1]
  b = writer.make_sample(opts, "train", 5)[1]
  assert a == b and a.cam.cy != base.cam.cy                  # deterministic per sample


def test_the_default_config_refuses_towns_rendered_with_another_baseline(tmp_path):
  from sbevnet_jax import config_lib, errors
  from sbevnet_jax.data import pipeline
  from sbevnet_jax.data.synthetic import __main__ as cli
  c = config_lib.load_config("configs/synthetic.py")
  g = dict(c.geometry.to_dict(), tx=0.2)               # CARLA's baseline, the config's rest
  path = writer.generate(str(tmp_path / "d"), num_train=1, num_test=1, geometry=g,
                         workers=0, progress=False, supersample=1)
  c.data.dataset_json = path
  c.data.generate_if_missing = False                   # pointed at a folder it did not render
  with pytest.raises(errors.ConfigError) as e:
    pipeline.open_split(c, "train")
  text = str(e.value)
  assert "geometry.tx: dataset 0.2, config 0.8" in text
  assert "--overwrite --config=CONFIG" in text and "--config.geometry.tx=0.2" in text
  # the renderer's command line renders what a config trains: its geometry and options
  cli.FLAGS(["prog", "--out", str(tmp_path / "x")])
  try:
    opts = cli.options(config_lib.load_config("configs/synthetic.py"), cli.FLAGS)
  finally:
    cli.FLAGS.unparse_flags()
  assert float(opts["geometry"].tx) == 0.8 and opts["num_train"] == 600
  assert (opts["image_w"], opts["image_h"], opts["n_hmap"]) == (None, None, None)
