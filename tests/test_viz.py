"""viz: palette, top-view orientation, authors' PNG orientation, paletted label PNGs, legends
and their marks, BEV pictures (metre scale, ego vehicle, dimming), titles, panels, GIF."""
import numpy as np
import pytest
from PIL import Image, ImageDraw

from sbevnet_jax import charts, geometry, viz
from sbevnet_jax import config_lib as common
from sbevnet_jax.studies import condition, plots

GRID = geometry.BEVGrid(1, 39, -19, 19, 8, 0.9, -0.1)


def test_palette_named_colours_at_carla_ids_and_distinct():
  assert viz.PALETTE.shape == (256, 3) and viz.PALETTE.dtype == np.uint8
  assert viz.CARLA_CLASS_IDS == common.CARLA_CLASSES
  for name, cid in common.CARLA_CLASSES.items():
    assert tuple(viz.PALETTE[cid]) == viz.NAMED_COLOURS[name]
  assert tuple(viz.PALETTE[0]) == (0, 0, 0)
  first = {tuple(c) for c in viz.PALETTE[:viz.N_PALETTE_CLASSES]}
  assert len(first) == viz.N_PALETTE_CLASSES          # every raw id 0..24 has its own colour


def test_palette_for_kitti_moves_named_colours():
  pal = viz.palette_for(common.KITTI_CLASSES)
  assert tuple(pal[2]) == viz.NAMED_COLOURS["road"]
  assert tuple(pal[5]) == viz.NAMED_COLOURS["car"]
  assert tuple(pal[7]) == viz.NAMED_COLOURS["sidewalk"]   # id 7 is road in CARLA, sidewalk here
  assert tuple(viz.PALETTE[7]) == viz.NAMED_COLOURS["road"]
  with pytest.raises(ValueError, match="'car' has id 300"):
    viz.palette_for({"car": 300})


def test_colorize_top_view_orientation():
  n = 6
  label = np.zeros((n, n), np.int32)
  label[0, n - 1] = 7      # far left  (Y = 0 lateral min, X = n-1 farthest) -> picture top left
  label[n - 1, 0] = 10     # near right -> picture bottom right
  label[2, 1] = 8
  pic = viz.colorize(label)
  assert pic.shape == (n, n, 3) and pic.dtype == np.uint8
  assert tuple(pic[0, 0]) == viz.NAMED_COLOURS["road"]
  assert tuple(pic[n - 1, n - 1]) == viz.NAMED_COLOURS["car"]
  assert tuple(pic[n - 1 - 1, 2]) == viz.NAMED_COLOURS["sidewalk"]   # row n-1-X, column Y
  assert (pic.reshape(-1, 3) == 0).all(-1).sum() == n * n - 3


def test_authors_png_is_transpose_and_round_trips(tmp_path):
  rng = np.random.default_rng(0)
  label = rng.integers(0, 25, size=(5, 7))
  stored = viz.to_authors_png(label)
  assert stored.shape == (7, 5) and stored[3, 1] == label[1, 3]    # file rows = depth X
  viz.save_png(tmp_path / "x.png", stored)
  back = np.asarray(Image.open(tmp_path / "x.png")).T               # the authors' loader: .T
  np.testing.assert_array_equal(back, label)
  with pytest.raises(ValueError, match="uint8"):
    viz.to_authors_png(np.full((2, 2), 300))


def test_label_png_is_the_layouts_top_view_with_the_palette(tmp_path):
  """The ids PNG: same orientation as the colourised layout, shows its colours when opened,
  and gives the ids back."""
  rng = np.random.default_rng(1)
  label = rng.integers(0, 25, size=(6, 9))
  np.testing.assert_array_equal(viz.from_top_view(viz.top_view(label)), label)
  pal = viz.palette_for(common.KITTI_CLASSES)
  path = tmp_path / "x_ids.png"
  viz.save_label_png(path, label, pal)
  img = Image.open(path)
  assert img.mode == "P" and img.size == (6, 9)                     # W = lateral Y, H = depth X
  np.testing.assert_array_equal(np.asarray(img), viz.top_view(label))   # pixel values: the ids
  np.testing.assert_array_equal(np.asarray(img.convert("RGB")), viz.colorize(label, pal))
  np.testing.assert_array_equal(viz.read_label_png(path), label)
  with pytest.raises(ValueError, match="uint8"):
    viz.save_label_png(path, np.full((2, 2), 300))
  viz.save_png(tmp_path / "grey.png", viz.to_authors_png(label))
  with pytest.raises(ValueError, match="not a paletted label PNG"):
    viz.read_label_png(tmp_path / "grey.png")


def test_error_map_and_panel():
  n = 8
  label = np.full((n, n), 7)
  pred = label.copy()
  pred[1, 2] = 10                                   # one wrong cell inside the mask
  pred[5, 5] = 10                                   # wrong but outside the mask
  mask = np.ones((n, n), bool)
  mask[5, 5] = False
  err = viz.error_map(label, pred, mask)
  assert tuple(err[n - 1 - 2, 1]) == (220, 30, 30)
  assert tuple(err[n - 1 - 5, 5]) == (0, 0, 0)
  assert (err == 255).all(-1).sum() == n * n - 2
  left = np.zeros((16, 32, 3), np.float32)          # normalised zero = the ImageNet mean
  np.testing.assert_array_equal(viz.denormalize(left)[0, 0], [124, 116, 104])
  pic = viz.panel(left, np.zeros((n, n, 3), np.float32), label, pred, mask, common.CARLA_CLASSES,
                  grid=GRID, height=96)
  assert pic.dtype == np.uint8 and pic.ndim == 3 and pic.shape[0] > 96 + viz.TITLE_H
  bev = viz.bev_picture(viz.colorize(label), GRID, height=96)
  assert pic.shape[1] > 32 * 96 // 16 + 4 * bev.shape[1]   # left image + 4 BEV pictures + legend


def test_panel_dims_outside_the_mask_in_ground_truth_and_prediction():
  n = 8
  label = np.full((n, n), 7)
  mask = np.zeros((n, n), bool)
  mask[:, :4] = True                                # the near half (depth columns 0..3)
  pic = viz.panel(np.zeros((16, 32, 3), np.float32), None, label, label, mask,
                  common.CARLA_CLASSES, height=80)
  road = np.array(viz.NAMED_COLOURS["road"])
  dim = (road * viz.DIM).astype(np.uint8)
  # without a grid each BEV tile is the top view at 80 x 80: tiles 2 and 3 (truth, prediction)
  x0 = 80 * 32 // 16 + 4                            # after the left image and a gap
  top = pic.shape[0] - 80                           # below the title strip
  for tile in (x0, x0 + 84):
    far, near = pic[top + 10, tile + 40], pic[top + 70, tile + 40]
    assert tuple(far) == tuple(dim) and tuple(near) == tuple(road)


def test_legend_lists_every_id_in_the_picture():
  entries = viz.legend_entries(common.CARLA_CLASSES, ids=np.array([[7, 12], [3, 7]]))
  assert entries == [("unlabelled", 0), ("building", 1), ("id 3", 3), ("road", 7),
                     ("sidewalk", 8), ("vegetation", 9), ("car", 10), ("id 12", 12)]
  one = viz.legend(common.CARLA_CLASSES)
  assert one.shape[0] >= 6 * 20                      # unlabelled + five classes, one row each
  more = viz.legend(common.CARLA_CLASSES, ids=np.arange(25))
  assert more.shape[0] > one.shape[0]               # 25 rows
  two_cols = viz.legend(common.CARLA_CLASSES, ids=np.arange(25), height=120)
  assert two_cols.shape[0] == 120 and two_cols.shape[1] > one.shape[1]
  # the swatch of id 12 has its palette colour
  row = 4 + 12 * 20                                  # ids 0..24 are rows 0..24
  assert tuple(more[row + 5, 9]) == tuple(viz.PALETTE[12])


def test_bev_picture_scale_and_ego_vehicle():
  """A cell lands where the metre scale says; the ego triangle's tip is at the camera."""
  n = 10
  grid = geometry.BEVGrid(5.0, 45.0, -20.0, 20.0, n, 0.0, 0.0)   # KITTI-like: camera 5 m back
  label = np.full((n, n), 7)
  label[7, 2] = 10                   # y in [8, 12) m, x in [13, 17) m
  pic = viz.bev_picture(viz.colorize(label), grid, height=200)
  assert pic.shape[0] == 200
  car = np.array(viz.NAMED_COLOURS["car"])
  rows, cols = np.nonzero((pic == car).all(-1))
  # the grid is g x g pixels from column `left` on; its top row is x = 45 m
  road = (pic == viz.NAMED_COLOURS["road"]).all(-1)
  left = np.nonzero(road[5])[0].min()
  g = int(road[:, left].sum())                       # rows 0..g-1, columns left..left+g-1
  assert road[:g, left:left + g].mean() > 0.95 and not road[g:, left].any()
  grey = np.array(viz.OUTSIDE_GRID_COLOUR)
  band_rows = np.nonzero((pic[:, left:left + g] == grey).all(-1).any(1))[0]
  assert band_rows.min() <= g + 1                    # the band starts right below the grid
  to_m = lambda r, c: (45.0 - 40.0 * (r + 0.5) / g, -20.0 + 40.0 * (c - left + 0.5) / g)
  x, y = to_m(rows.mean(), cols.mean())
  assert abs(x - 15.0) < 1.0 and abs(y - 10.0) < 1.0
  # the band reaches down to the camera at x = 0: 5 m of 40 m below the grid (+ the marker)
  assert band_rows.max() - g + 1 >= round(g * 5 / 40)
  # the ego triangle (white, black outline) sits at the lateral centre, inside the band
  white = np.nonzero((pic[g:band_rows.max() + 1, left:left + g] == 255).all(-1))
  assert abs(white[1].mean() - g / 2) < 2
  tip_row = g + white[0].min()
  assert abs(tip_row - g * (45.0 - 0.0) / 40.0) <= 2
  # tick labels are drawn left of the grid and below the band (dark pixels there)
  assert (pic[:g, :left - 2] < 100).any() and (pic[band_rows.max() + 2:] < 100).any()
  # without a grid: the top view alone, scaled
  plain = viz.bev_picture(viz.colorize(label), None, height=50)
  assert plain.shape == (50, 50, 3)


def test_dim_outside_and_outline():
  m = np.zeros((5, 5), bool)
  m[1:4, 1:4] = True
  expected = m.copy()
  expected[2, 2] = False
  np.testing.assert_array_equal(viz.outline(m), expected)
  pic = np.full((5, 5, 3), 200, np.uint8)
  out = viz.dim_outside(pic, m)
  assert tuple(out[0, 0]) == (90, 90, 90) and tuple(out[2, 2]) == (200, 200, 200)
  assert tuple(out[1, 1]) == viz.OUTLINE_COLOUR


def test_titles_wrap_and_a_row_shares_one_strip_height():
  tiles = viz.titled_row([(np.zeros((10, 10, 3), np.uint8), "prediction"),
                          (np.zeros((10, 10, 3), np.uint8), viz.IPM_TITLE)], 60)
  assert len(viz.title_lines(viz.IPM_TITLE, 60)) >= 2
  assert tiles[0].shape == tiles[1].shape == (60 + viz.TITLE_H + (
      len(viz.title_lines(viz.IPM_TITLE, 60)) - 1) * viz.TITLE_LINE_H, 60, 3)
  one = viz.titled(np.zeros((10, 20, 3), np.uint8), "left image", 30)
  assert one.shape == (30 + viz.TITLE_H, 60, 3)          # a title that fits: one line
  assert viz.wrap_text("a b c", 1e6, viz._font(12)) == ["a b c"]


@pytest.fixture
def drawn(monkeypatch):
  """The texts the pictures draw (every ImageDraw.text call), as one string."""
  seen = []
  original = ImageDraw.ImageDraw.text

  def text(self, xy, t, *args, **kwargs):
    seen.append(t)
    return original(self, xy, t, *args, **kwargs)

  monkeypatch.setattr(ImageDraw.ImageDraw, "text", text)
  return lambda: " ".join(seen)


def test_legend_names_its_marks():
  plain = viz.legend(common.CARLA_CLASSES)
  marked = viz.legend(common.CARLA_CLASSES, marks=[viz.mark_outside("the field of view"),
                                                   viz.MARK_GRID_BORDER, viz.MARK_EGO])
  assert marked.shape[0] > plain.shape[0] and marked.shape[1] >= viz.MARKS_WIDTH
  assert "outside the field of view" in viz.mark_outside("the field of view")[1]
  fixed = viz.legend(common.CARLA_CLASSES, height=240, marks=[viz.MARK_EGO])
  assert fixed.shape[0] == 240
  # the line mark is drawn in the colour of the grid border on the image
  assert (marked == viz.GRID_BORDER_COLOUR).all(-1).any()


def test_predict_panel_names_what_it_draws(drawn):
  """Titles 'left image', the IPM named as a projection, 'prediction'; the grid's border on the
  image and the dimmed cells named in the legend; no title is a bare frame name."""
  n = 8
  label = np.full((n, n), 7)
  fov = np.ones((n, n), bool)
  fov[:, :2] = False
  left = np.full((32, 64, 3), 128, np.uint8)
  lines = [[(0.0, 10.0), (63.0, 10.0)]]
  pic = viz.predict_panel(left, lines, np.zeros((n, n, 3), np.float32), label, fov,
                          common.CARLA_CLASSES, grid=GRID, height=120, title="000000")
  text = drawn()
  for words in ("left image (000000)", "IPM (left image projected onto the ground)",
                "prediction", "dimmed: outside the field of view",
                "the BEV grid's border on the ground", "the camera (ego vehicle)"):
    assert words in text, words
  assert "BEV layout" not in text and "IPM view" not in text
  assert (pic == viz.GRID_BORDER_COLOUR).all(-1).sum() > 60       # the line and its legend mark
  image_cols = pic[:, :120 * 64 // 32]
  assert not (image_cols == viz.OUTLINE_COLOUR).all(-1).any()     # not the field of view's colour
  no_ipm = viz.predict_panel(left, [], None, label, fov, common.CARLA_CLASSES, height=120)
  assert no_ipm.shape[1] < pic.shape[1]
  layout = viz.layout_with_legend(label, fov, common.CARLA_CLASSES, grid=GRID, height=200)
  assert layout.shape[0] == 200 and "outside the field of view" in drawn()


def test_eval_panel_titles_and_marks(drawn):
  n = 8
  label = np.full((n, n), 7)
  mask = np.ones((n, n), bool)
  mask[:, :2] = False
  viz.panel(np.zeros((16, 32, 3), np.float32), np.zeros((n, n, 3), np.float32), label, label,
            mask, common.CARLA_CLASSES, grid=GRID, height=120, title="sample 3")
  text = drawn()
  for words in ("left image (sample 3)", "IPM (left image projected onto the ground)",
                "ground truth", "prediction", "errors in the mask", "dimmed: outside the mask",
                "errors: wrong", "errors: right"):
    assert words in text, words


def test_gif_pads_frames_to_one_size(tmp_path):
  frames = [np.full((10, 20, 3), 40, np.uint8), np.full((14, 12, 3), 200, np.uint8)]
  path = viz.save_gif(str(tmp_path / "a.gif"), frames, fps=2)
  with Image.open(path) as gif:
    assert gif.n_frames == 2 and gif.size == (20, 14)
    assert gif.info["duration"] == 500
  with pytest.raises(ValueError, match="no pictures"):
    viz.save_gif(str(tmp_path / "b.gif"), [])


def test_distance_curves_png(tmp_path):
  curves = {"m0": {"d": [10, 20], "within": {"miou": [0.5, None]}, "beyond": {"miou": [0.3, 0.2]}}}
  charts.plot_distance_curves(curves, tmp_path / "c.png", title="t")
  assert Image.open(tmp_path / "c.png").size == (1000, 400)


def test_probe_picture_labels_each_row_by_variant_and_depth_signal(tmp_path):
  cond = {"common": {"loss.disparity_weight": {"ours": 1.0, "paper": 0.0}},
          "rows": {"stereo": {}, "cmd, no disparity loss": {"loss.disparity_weight": 0.0},
                   "stereo, photometric loss": {"loss.disparity_weight": 0.0,
                                                "loss.photometric_weight": 1.0}}}
  seeds = lambda *v: {str(i): {"bad3_pct": x} for i, x in enumerate(v)}
  rows = [{"name": "stereo", "overrides": {"model.variant": "stereo"}, "seeds": seeds(3, 4)},
          {"name": "cmd, no disparity loss", "overrides": {"model.variant": "cmd"},
           "seeds": seeds(20)},
          {"name": "stereo, photometric loss", "overrides": {"model.variant": "stereo"},
           "seeds": seeds(11, 12, 10)},
          {"name": "full", "overrides": {"model.variant": "full"}, "seeds": {}}]
  results = {"study": "probe", "rows": rows, "condition": cond}
  assert [condition.depth_signal(results, r["name"]) for r in rows[:3]] == [
      "ground-truth disparity loss", "no depth loss", "photometric loss"]
  path = tmp_path / "probe.png"
  labels = plots.plot_probe_rows(results, path, {"cmd": {"probe_carla_bad3_pct": 6.84},
                                                 "stereo": {"probe_carla_bad3_pct": 7.92}})
  assert list(labels) == ["stereo: ground-truth disparity loss (2 seeds)",
                          "cmd, no disparity loss (1 seed)", "stereo, photometric loss (3 seeds)"]
  # the paper's value only beside the row trained as the paper trained (no depth loss)
  assert list(labels.values()) == [None, 6.84, None]
  assert len(set(labels)) == len(labels)                 # every row told apart
  assert Image.open(path).size[1] > 150                  # three rows drawn, `full` has none
  assert not plots.plot_probe_rows({"study": "probe", "rows": rows[3:]}, tmp_path / "none.png")
  assert not (tmp_path / "none.png").exists()
