"""predict.py (predict.runner) and the numpy API (predict.predictor) end to end: a tiny real
model saved as a run dir, three frames of a tiny synthetic test split on disk."""
import copy
import dataclasses
import os
import shutil

import cv2
import fakes
import jax
import numpy as np
import pytest
from PIL import Image

import predict
import sbevnet_jax
from sbevnet_jax import checkpoints, cli, eval_runs, geometry, models, viz
from sbevnet_jax.predict import cameras, inference, predictor, runner


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  with fakes.fast_compile():
    root = tmp_path_factory.mktemp("predict")
    c = fakes.tiny_run_config()
    variables, (run_dir,) = fakes.tiny_runs(root, c)
    yield c, variables, run_dir, root, str(root / "data" / "test")


def run_cli(*args):
  """`python predict.py ARGS` in-process (its own FlagValues, parsed and reset here)."""
  rest = cli.parse_flags(predict.FLAGS, ["predict.py", *args], predict.__doc__)
  try:
    return predict.main(rest)
  finally:
    predict.FLAGS.unparse_flags()


def frame(split, i):
  return (os.path.join(split, "rgb_left", f"{i:06d}.png"),
          os.path.join(split, "rgb_right", f"{i:06d}.png"))


def read_authors_ids(path):
  return cv2.imread(path, cv2.IMREAD_UNCHANGED).T          # authors' orientation -> [Y, X]


@pytest.mark.slow
def test_predict_gives_the_same_prediction_as_evaluate(setup, capsys):
  c, variables, run_dir, root, split = setup
  ev_out = str(root / "eval")
  eval_runs.evaluate_run_dirs([run_dir], out_dir=ev_out, save_predictions=True, num_panels=0,
                             max_samples=1, progress=False)
  out = str(root / "pred_one")
  left, right = frame(split, 0)
  run_cli("--checkpoint", run_dir, "--left", left, "--right", right, "--out", out)
  printed = capsys.readouterr().out
  assert "camera (checkpoint config)" in printed and "WARNING" not in printed
  assert "1 frame in" in printed and "'precomputed': 1" in printed
  theirs = read_authors_ids(os.path.join(ev_out, "predictions", "000000.png"))
  ours = viz.read_label_png(os.path.join(out, "000000_ids.png"))
  assert ours.shape == (16, 16)
  np.testing.assert_array_equal(ours, theirs)
  # the ids PNG shows the layout's colours in its orientation when opened
  ids_png = Image.open(os.path.join(out, "000000_ids.png"))
  palette = viz.palette_for(predictor.class_ids_of(c))
  np.testing.assert_array_equal(np.asarray(ids_png.convert("RGB")), viz.colorize(ours, palette))
  assert len(np.unique(ours)) > 1                   # a real prediction, not a constant map
  layout = np.asarray(Image.open(os.path.join(out, "000000_layout.png")))
  panel = np.asarray(Image.open(os.path.join(out, "000000_panel.png")))
  assert layout.shape[1] > layout.shape[0] and panel.shape[1] > 3 * panel.shape[0]
  # the layout picture is the written ids' top view with the field of view, scale and legend
  setup = predictor.make_setup(c, None, 64, 32)
  ids = predictor.class_ids_of(c)
  want = viz.layout_with_legend(ours, setup.fov, ids, viz.palette_for(ids), grid=setup.grid,
                                height=runner.LAYOUT_HEIGHT)
  np.testing.assert_array_equal(layout, want)
  assert layout.shape[0] == runner.LAYOUT_HEIGHT


@pytest.mark.slow
def test_folder_of_three_frames_writes_three_panels_and_one_gif(setup, capsys):
  _, _, run_dir, root, split = setup
  out = str(root / "pred_seq")
  run_cli("--checkpoint", run_dir, "--left-dir", os.path.join(split, "rgb_left"),
          "--right_dir", os.path.join(split, "rgb_right"), "--out", out, "--ipm", "compute")
  printed = capsys.readouterr().out
  assert "3 frames in" in printed and "frames/s after the first frame" in printed
  assert "'computed': 3" in printed
  files = sorted(os.listdir(out))
  assert [f for f in files if f.endswith("_panel.png")] == [
      "000000_panel.png", "000001_panel.png", "000002_panel.png"]
  assert [f for f in files if f.endswith(".gif")] == ["sequence.gif"]
  with Image.open(os.path.join(out, "sequence.gif")) as gif:
    assert gif.n_frames == 3
    panel = Image.open(os.path.join(out, "000001_panel.png"))
    assert gif.size == panel.size


@pytest.mark.slow
def test_numpy_api_reuses_one_compiled_function_per_camera(setup):
  c, variables, _, _, split = setup
  pred_fn = predictor.Predictor(c, variables)
  left = [runner.load_rgb(frame(split, i)[0]) for i in range(3)]
  right = [runner.load_rgb(frame(split, i)[1]) for i in range(3)]
  cam = geometry.Camera.from_config(c.geometry)
  cam = dataclasses.replace(cam, f=cam.f * 1.0625)          # a camera no other test uses
  before = inference.TRACE_COUNTS["class_predict"]
  outs = [pred_fn(l, r, cam) for l, r in zip(left, right)]
  assert inference.TRACE_COUNTS["class_predict"] == before + 1        # 3 frames, one trace
  o = outs[0]
  assert o.probs.shape == (16, 16, 25) and o.probs.dtype == np.float32
  np.testing.assert_allclose(o.probs.sum(-1), 1.0, rtol=1e-5)
  np.testing.assert_array_equal(o.label, o.probs.argmax(-1))
  np.testing.assert_array_equal(o.color, viz.colorize(o.label))
  assert o.setup.warnings == []                                      # 6% is within tolerance
  assert not np.array_equal(outs[0].probs, outs[1].probs)            # frames differ
  # the same camera given for 2x images: resized to the network size, same table, no retrace
  big = [np.repeat(np.repeat(a, 2, 0), 2, 1) for a in (left[0], right[0])]
  cam2 = geometry.Camera(cam.f * 2, cam.cx * 2, cam.cy * 2, cam.tx)
  o2 = predictor.predict_frame(c, variables, *big, cam2)
  assert o2.setup.camera == o.setup.camera and o2.setup.resize.scale == (0.5, 0.5)
  assert inference.TRACE_COUNTS["class_predict"] == before + 1
  # a new camera is a new stereo table: one more trace, and a warning that says by how much
  far = predictor.predict_frame(c, variables, left[0], right[0], dataclasses.replace(cam, tx=0.3))
  assert inference.TRACE_COUNTS["class_predict"] == before + 2
  assert any("baseline 0.300 m vs 0.200 m (+50.0%" in w for w in far.setup.warnings)


@pytest.mark.slow
def test_mismatched_camera_warns(setup, capsys):
  c, _, run_dir, root, split = setup
  g = c.geometry
  left, right = frame(split, 1)
  run_cli("--checkpoint", run_dir, "--left", left, "--right", right, "--out", str(root / "warn"),
          "--camera", f"{g.f * 1.0625},{g.cx},{g.cy},0.3", "--camera-height", "1.8")
  printed = capsys.readouterr().out
  assert "WARNING: camera (--camera" in printed
  assert "baseline 0.300 m vs 0.200 m (+50.0%, tolerance ±10%)" in printed
  assert "height 1.80 m vs 1.50 m (+20.0%, tolerance ±10%)" in printed
  assert "focal length" not in printed                # 6.25% is inside its tolerance
  assert os.path.exists(str(root / "warn" / "000001_panel.png"))


def test_impossible_camera_refuses(setup):
  c, _, run_dir, root, split = setup
  left, right = frame(split, 2)
  out = root / "refused"
  with pytest.raises(cameras.CameraError) as e:       # cli.run prints it and exits 2
    run_cli("--checkpoint", run_dir, "--left", left, "--right", right, "--out", str(out),
            "--camera", f"{c.geometry.f},32,16,40")
  msg = str(e.value)
  assert "max_disp=16" in msg and "stereo table would be empty" in msg
  assert not any(f.endswith(".png") for f in os.listdir(out)) if out.exists() else True


@pytest.mark.slow
def test_user_pngs_of_another_size(setup, tmp_path, capsys):
  """A pair of 'own' PNGs at 2x the network size, outside any dataset layout."""
  c, _, run_dir, _, split = setup
  paths = []
  for side, src in zip(("l", "r"), frame(split, 0)):
    img = Image.open(src).resize((128, 64))
    paths.append(str(tmp_path / f"my_{side}.png"))
    img.save(paths[-1])
  g = c.geometry
  run_cli("--checkpoint", run_dir, "--left", paths[0], "--right", paths[1], "--out",
          str(tmp_path / "out"), "--camera", f"{g.f * 2},{g.cx * 2},{g.cy * 2},{g.tx}")
  printed = capsys.readouterr().out
  assert "images 128x64 -> resize to 64x32" in printed and "'computed': 1" in printed
  assert "WARNING" not in printed
  assert viz.read_label_png(str(tmp_path / "out" / "my_l_ids.png")).shape == (16, 16)
  shutil.rmtree(tmp_path / "out")


def test_a_pair_of_two_sizes_is_an_error_naming_the_files(setup, tmp_path):
  _, _, run_dir, _, split = setup
  right = str(tmp_path / "small_right.png")
  Image.open(frame(split, 0)[1]).resize((32, 16)).save(right)
  # refused before the checkpoint is restored (runner.check_pairs)
  with pytest.raises(ValueError, match=r"000000\.png is 64x32 but .*small_right\.png is 32x16: "
                     r"the two images of a stereo pair must have one size"):
    run_cli("--checkpoint", run_dir, "--left", frame(split, 0)[0], "--right", right,
            "--out", str(tmp_path / "out"))


@pytest.mark.slow
def test_cmd_predicts_from_the_stereo_branch_without_any_ipm(setup, capsys):
  """SBEVNet-CMD at inference: no IPM is computed or read; the probabilities are the stereo
  head's, as make_predict_fn gives them on a batch that holds every input."""
  c, _, full_run, root, split = setup
  cmd = copy.deepcopy(c)
  cmd.model.variant = "cmd"
  with fakes.fast_compile():
    v = models.init_variables(models.build_model(cmd), jax.random.key(1), cmd)
    run_dir = checkpoints.save_for_inference(str(root / "runs" / "cmd"), cmd, v)
    left, right = (runner.load_rgb(p) for p in frame(split, 0))
    out = predictor.Predictor(cmd, v)(left, right)
    assert out.ipm_rgb is None and "ipm_rgb" not in out.setup.input_keys
    assert out.setup.ipm_table is None and out.setup.ipm_m is None
    full_batch = models.dummy_batch(cmd, 1)
    batch, _ = predictor.prepare_batch(out.setup, left, right)
    full_batch.update(batch)
    want = np.exp(np.asarray(sbevnet_jax.make_predict_fn(cmd)(v, full_batch))[0])
    np.testing.assert_allclose(out.probs, want, rtol=1e-5, atol=1e-6)
    run_cli("--checkpoint", run_dir, "--left", frame(split, 0)[0], "--right", frame(split, 0)[1],
            "--out", str(root / "pred_cmd"))
  assert "IPM {'none': 1}" in capsys.readouterr().out
  # the full variant's panel, written here (xdist may run the other tests on another worker)
  run_cli("--checkpoint", full_run, "--left", frame(split, 0)[0], "--right", frame(split, 0)[1],
          "--out", str(root / "pred_full"))
  with_ipm = Image.open(str(root / "pred_full" / "000000_panel.png")).size
  without = Image.open(str(root / "pred_cmd" / "000000_panel.png")).size
  assert without[0] < with_ipm[0] and without[1] <= with_ipm[1]   # no IPM tile (nor its title)


def test_precomputed_ipm_found_next_to_authors_layout(setup, tmp_path):
  split = setup[4]
  found = runner.precomputed_ipm(os.path.join(split, "rgb_left", "000000.png"))
  assert found is not None and found[0].shape == (16, 16, 3) and found[1].shape == (11,)
  img = tmp_path / "000000.png"
  Image.new("RGB", (64, 32)).save(img)
  assert runner.precomputed_ipm(str(img)) is None


def test_pair_folders(tmp_path):
  for side, names in (("l", ["b.png", "a.png", "notes.txt"]), ("r", ["y.png", "x.png"])):
    (tmp_path / side).mkdir()
    for n in names:
      (tmp_path / side / n).write_bytes(b"")
  pairs = runner.pair_folders(str(tmp_path / "l"), str(tmp_path / "r"))
  assert [(os.path.basename(a), os.path.basename(b)) for a, b in pairs] == [
      ("a.png", "x.png"), ("b.png", "y.png")]
  (tmp_path / "r" / "z.png").write_bytes(b"")
  with pytest.raises(ValueError, match="has 2 images but --right_dir .* has 3"):
    runner.pair_folders(str(tmp_path / "l"), str(tmp_path / "r"))


def test_load_rgb_names_the_file(tmp_path):
  bad = tmp_path / "bad.png"
  bad.write_bytes(b"not a png")
  with pytest.raises(ValueError, match=r"bad\.png: unreadable image"):
    runner.load_rgb(str(bad))
  with pytest.raises(FileNotFoundError, match=r"gone\.png: image not found"):
    runner.load_rgb(str(tmp_path / "gone.png"))
