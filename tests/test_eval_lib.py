"""eval_lib: the authors' masked-IoU protocol, padding, compile-once step, ensembles, distances."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from sbevnet_jax import config_lib as common
from sbevnet_jax import eval_lib, geometry, metrics

N, C = 4, 25
CARLA = common.CARLA_CLASSES     # road 7, sidewalk 8, car 10, building 1, vegetation 9


def _config(n=N, bins=(2.0, 10.0, 20.0)):
  c = common.base_config()
  c.geometry.n_hmap = n
  c.eval.distance_bins_m = bins
  return c


class EchoModel(nn.Module):
  """Fake model honouring the contract: predicts the id stored in ipm_rgb[..., 0]."""
  n_classes: int = C

  @nn.compact
  def __call__(self, batch, *, train=False):
    scale = self.param("scale", nn.initializers.ones, ())
    ids = batch["ipm_rgb"][..., 0].astype(jnp.int32)
    logits = 10.0 * scale * jax.nn.one_hot(ids, self.n_classes)
    return jax.nn.log_softmax(logits, -1), {}


class FixedLogits(nn.Module):
  """Fake model with fixed per-cell logits (a parameter), the same for every sample."""
  n: int = N
  n_classes: int = C

  @nn.compact
  def __call__(self, batch, *, train=False):
    logits = self.param("logits", nn.initializers.zeros, (self.n, self.n, self.n_classes))
    b = batch["left"].shape[0]
    return jax.nn.log_softmax(jnp.broadcast_to(logits, (b,) + logits.shape), -1), {}


def _batch(labels, preds, masks, valid=None):
  labels, preds = np.asarray(labels, np.int32), np.asarray(preds)
  b, n = labels.shape[0], labels.shape[1]
  ipm = np.zeros((b, n, n, 3), np.float32)
  ipm[..., 0] = preds
  out = {"left": np.zeros((b, 8, 8, 3), np.float32), "right": np.zeros((b, 8, 8, 3), np.float32),
         "ipm_rgb": ipm, "ipm_m": np.zeros((b, 11), np.float32),
         "cam": np.zeros((b, 4), np.float32),
         "label": labels, "mask": np.asarray(masks, bool), "index": np.arange(b, dtype=np.int32)}
  if valid is not None:
    out["valid"] = np.asarray(valid, bool)
  return out


def _echo_vars():
  return {"params": {"scale": jnp.ones(())}, "batch_stats": {}}


# ---------------------------------------------------------------------------- hand-computed IoU


def test_confusion_matrix_against_hand_counts():
  # sample 0: road/car mix; sample 1 fully masked (must count nothing).
  label = np.array([[[7, 7], [10, 10]], [[7, 7], [7, 7]]])
  pred = np.array([[[7, 10], [10, 8]], [[10, 10], [10, 10]]])
  mask = np.array([[[1, 1], [1, 1]], [[0, 0], [0, 0]]], bool)
  cm = jax.jit(metrics.confusion_matrix, static_argnames=("n_classes", "n_rings"))(
      jnp.asarray(pred), jnp.asarray(label), jnp.asarray(mask), jnp.zeros((2, 2), jnp.int32),
      n_classes=C, n_rings=1)
  cm = np.asarray(cm)[0]
  assert cm.shape == (C + 1, C) and cm.sum() == 4
  assert cm[7, 7] == 1 and cm[7, 10] == 1 and cm[10, 10] == 1 and cm[10, 8] == 1
  tp, fp, fn = metrics.tp_fp_fn(cm)
  assert (tp[7], fp[7], fn[7]) == (1, 0, 1)         # road: IoU 1/2
  assert (tp[10], fp[10], fn[10]) == (1, 1, 1)      # car: IoU 1/3
  assert (tp[8], fp[8], fn[8]) == (0, 1, 0)         # sidewalk absent from GT, predicted: IoU 0
  m = metrics.named_metrics(cm, CARLA)
  assert m["iou"]["road"] == pytest.approx(0.5)
  assert m["iou"]["car"] == pytest.approx(1 / 3)
  assert m["iou"]["sidewalk"] == 0.0 and "sidewalk" not in m["undefined"]
  # building and vegetation: never in GT nor predicted -> undefined, 0 as in the authors' code
  assert m["undefined"] == ["building", "vegetation"]
  assert m["miou"] == pytest.approx((0.5 + 1 / 3) / 5)


def test_ids_outside_classes_are_false_positives_only():
  cm = np.asarray(metrics.confusion_matrix(
      jnp.array([[[7, 7]]]), jnp.array([[[255, 7]]]), jnp.ones((1, 1, 2), bool),
      jnp.zeros((1, 2), jnp.int32), n_classes=C, n_rings=1))[0]
  assert cm[C, 7] == 1                              # the "outside" ground-truth row
  tp, fp, fn = metrics.tp_fp_fn(cm)
  assert (tp[7], fp[7], fn[7]) == (1, 1, 0)


# ---------------------------------------------------------------------------- the loop


def _random_split(rng, n_samples, n=N):
  labels = rng.choice([0, 1, 7, 8, 9, 10, 3], size=(n_samples, n, n))
  preds = np.where(rng.random((n_samples, n, n)) < 0.7, labels,
                   rng.choice([1, 7, 8, 9, 10], size=(n_samples, n, n)))
  masks = rng.random((n_samples, n, n)) < 0.8
  masks[2] = False                                  # one fully masked sample
  return labels, preds, masks


def _numpy_reference(labels, preds, masks, class_ids):
  """The authors' loop, per sample in numpy, summed over the split."""
  out = {}
  for name, cid in class_ids.items():
    tp = fp = fn = 0
    for g, p, m in zip(labels, preds, masks):
      g, p = g[m], p[m]
      tp += np.sum((p == cid) & (g == cid))
      fp += np.sum((p == cid) & (g != cid))
      fn += np.sum((p != cid) & (g == cid))
    out[name] = tp / (tp + fp + fn + 1e-12)
  return out


def _batches(labels, preds, masks, bs, pad_last=False):
  for s in range(0, len(labels), bs):
    sl = slice(s, s + bs)
    b = _batch(labels[sl], preds[sl], masks[sl])
    if pad_last:
      b = eval_lib.pad_batch(b, bs)                 # pipeline-style padding with valid=False
    yield b


@pytest.mark.parametrize("pad_last", [False, True])
def test_split_not_multiple_of_batch_counts_every_sample_once(pad_last):
  rng = np.random.default_rng(0)
  labels, preds, masks = _random_split(rng, 7)
  cfg = _config()
  res = eval_lib.run_evaluation([EchoModel()], [_echo_vars()],
                                _batches(labels, preds, masks, 3, pad_last), cfg, progress=False)
  assert res.frames == 7
  cm = res.split_confusion(0)
  assert cm.sum() == masks.sum()
  ref = _numpy_reference(labels, preds, masks, CARLA)
  m = metrics.named_metrics(cm, metrics.class_ids_of(cfg))
  for name in CARLA:
    assert m["iou"][name] == pytest.approx(ref[name], abs=1e-9)
  assert m["miou"] == pytest.approx(np.mean(list(ref.values())), abs=1e-9)


def test_eval_step_compiles_once_across_batches_and_calls():
  rng = np.random.default_rng(1)
  labels, preds, masks = _random_split(rng, 5)
  cfg = _config()
  model = EchoModel(n_classes=C)
  eval_lib.run_evaluation([model], [_echo_vars()], _batches(labels, preds, masks, 2), cfg,
                          progress=False)
  traced = eval_lib.TRACE_COUNTS["eval_step"]
  res = eval_lib.run_evaluation([model], [_echo_vars()], _batches(labels, preds, masks, 2), cfg,
                                progress=False)
  # 3 batches (the last padded); the second call traces nothing
  assert eval_lib.TRACE_COUNTS["eval_step"] == traced
  assert res.frames == 5 and res.frames_per_s > 0


def test_fake_model_gives_expected_table():
  # 2 samples of 4x4, everything visible. GT: top half road (7), bottom half car (10).
  labels = np.zeros((2, N, N), np.int32)
  labels[:, :2], labels[:, 2:] = 7, 10
  preds = labels.copy()
  preds[0, 0, :2] = 8         # 2 road cells -> sidewalk
  preds[1, 3, 3] = 1          # 1 car cell -> building
  preds[1, 2, 0] = 9          # 1 car cell -> vegetation
  masks = np.ones((2, N, N), bool)
  cfg = _config()
  res = eval_lib.run_evaluation([EchoModel()], [_echo_vars()],
                                _batches(labels, preds, masks, 2), cfg, names=["fake"],
                                progress=False)
  rep = eval_lib.report(res)
  iou = rep["models"]["fake"]["iou"]
  assert iou["road"] == pytest.approx(14 / 16)
  assert iou["car"] == pytest.approx(14 / 16)
  assert iou["sidewalk"] == iou["building"] == iou["vegetation"] == 0.0
  assert rep["models"]["fake"]["miou"] == pytest.approx(2 * 14 / 16 / 5)
  table = eval_lib.markdown_table(rep)
  assert table.splitlines()[0] == ("| method | mIoU | road | sidewalk | car | building | "
                                   "vegetation |")
  assert table.splitlines()[2] == "| fake | 35.00 | 87.50 | 0.00 | 87.50 | 0.00 | 0.00 |"


# ---------------------------------------------------------------------------- ensembles


def _fixed_vars(logits):
  return {"params": {"logits": jnp.asarray(logits, jnp.float32)}, "batch_stats": {}}


def test_ensemble_of_two_copies_equals_the_model():
  rng = np.random.default_rng(2)
  logits = rng.normal(size=(N, N, C)) * 3
  labels, _, masks = _random_split(rng, 3)
  batches = list(_batches(labels, labels, masks, 2))
  cfg = _config()
  model = FixedLogits()
  res = eval_lib.run_evaluation([model, model], [_fixed_vars(logits)] * 2, batches, cfg,
                                names=["a", "b"], progress=False)
  assert res.names == ["a", "b", "ensemble"]
  np.testing.assert_array_equal(res.confusion[2], res.confusion[0])
  single = eval_lib.run_evaluation([model], [_fixed_vars(logits)], batches, cfg, progress=False)
  np.testing.assert_array_equal(res.confusion[2], single.confusion[0])
  rep = eval_lib.report(res)
  assert rep["seed_std"]["miou"] == 0.0 and rep["ensemble_gain"]["miou"] == 0.0


def test_ensemble_averages_probabilities_not_labels():
  # Members A and B agree, member C disagrees strongly. Rows 0-1 (GT road): A, B say road 0.9,
  # C says car 0.9999: mean probability road 0.6 (a geometric mean / log-prob average would say
  # car). Rows 2-3 (GT car): A, B say road 0.51, C car 0.99: mean probability car 0.66 (a label
  # vote would say road).
  def logits(p_road_top, p_road_bottom):
    lg = np.full((N, N, C), -30.0)
    p = np.empty((N, N))
    p[:2], p[2:] = p_road_top, p_road_bottom
    lg[..., 7], lg[..., 10] = np.log(p), np.log(1 - p)
    return lg
  members = [logits(0.9, 0.51), logits(0.9, 0.51), logits(1e-4, 0.01)]
  labels = np.full((1, N, N), 10)
  labels[:, :2] = 7
  batches = [_batch(labels, labels, np.ones((1, N, N), bool))]
  model = FixedLogits()
  res = eval_lib.run_evaluation([model] * 3, [_fixed_vars(m) for m in members], batches,
                                _config(), progress=False)
  ens = metrics.named_metrics(res.split_confusion(3), CARLA)
  assert ens["iou"]["road"] == 1.0 and ens["iou"]["car"] == 1.0
  assert metrics.named_metrics(res.split_confusion(0), CARLA)["iou"]["car"] == 0.0


def test_padding_rows_with_real_content_are_not_counted():
  # A pipeline may pad by repeating a sample; valid=False must keep it out of every count.
  rng = np.random.default_rng(3)
  labels, preds, masks = _random_split(rng, 3)
  masks[:] = True
  batch = _batch(labels, preds, masks, valid=[True, True, False])
  res = eval_lib.run_evaluation([EchoModel()], [_echo_vars()], [batch], _config(), progress=False)
  assert res.frames == 2 and res.split_confusion(0).sum() == 2 * N * N


# ---------------------------------------------------------------------------- distance curves


def test_cell_distances_and_rings():
  cfg = _config(n=4, bins=(5.0, 20.0))
  d = metrics.cell_distances(cfg)
  cfg.eval.distance_bins_m = (5.0, float(d[1, 2]))  # a cell exactly at d belongs to "within d"
  # cell (Y=1, X=2): lower edge x = 1 + 2 * 38/4 = 20, y = -19 + 38/4 = -9.5; camera (0.9, -0.1)
  assert d[1, 2] == pytest.approx(np.hypot(20 - 0.9, -9.5 + 0.1))
  x, y = geometry.bev_cell_points(geometry.BEVGrid.from_config(cfg.geometry))
  np.testing.assert_allclose(d, np.hypot(x - 0.9, y + 0.1))
  rings = metrics.ring_ids(cfg)
  np.testing.assert_array_equal(rings, (d > 5.0).astype(int) + (d > d[1, 2]))
  assert rings[1, 2] == 1


def test_distance_curves_partition_and_values():
  cfg = _config(n=4, bins=(15.0, 25.0))
  d = metrics.cell_distances(cfg)
  labels = np.full((1, N, N), 7)
  preds = np.where(d > 15.0, 8, 7)[None]            # right within 15 m, wrong beyond
  res = eval_lib.run_evaluation([EchoModel()], [_echo_vars()],
                                [_batch(labels, preds, np.ones((1, N, N), bool))], cfg,
                                progress=False)
  curves = metrics.distance_curves(res.confusion[0], res.edges, res.class_ids)
  assert curves["d"] == [15.0, 25.0]
  near = int((d <= 15.0).sum())
  assert curves["within"]["cells"][0] == near and curves["beyond"]["cells"][0] == N * N - near
  assert curves["within"]["iou"]["road"][0] == 1.0
  assert curves["beyond"]["iou"]["road"][0] == 0.0
  assert curves["within"]["iou"]["car"][0] is None  # never present within 15 m: undefined
  assert curves["within"]["miou"][0] == 1.0         # mean over the defined classes
  for k in range(2):
    assert curves["within"]["cells"][k] + curves["beyond"]["cells"][k] == N * N


def test_pad_batch_and_missing_keys():
  b = _batch(np.zeros((1, N, N)), np.zeros((1, N, N)), np.ones((1, N, N)))
  p = eval_lib.pad_batch(b, 3)
  assert p["label"].shape[0] == 3 and p["valid"].tolist() == [True, False, False]
  assert p["mask"][1:].sum() == 0
  with pytest.raises(ValueError, match="larger than the first batch"):
    eval_lib.pad_batch(p, 2)
  del b["mask"]
  with pytest.raises(KeyError, match="mask"):
    eval_lib._step_inputs(b, ())


def test_flushing_int32_counts_to_the_host_total_loses_nothing(monkeypatch):
  rng = np.random.default_rng(4)
  labels, preds, masks = _random_split(rng, 5)
  cfg = _config()
  run = lambda: eval_lib.run_evaluation([EchoModel()], [_echo_vars()],
                                        _batches(labels, preds, masks, 2), cfg, progress=False)
  ref = run().confusion
  monkeypatch.setattr(eval_lib, "_INT32_SAFE", 2)        # flush after every batch
  np.testing.assert_array_equal(run().confusion, ref)
  assert ref.sum() == masks.sum()


# ---------------------------------------------------------------------------- parallax control


class _StereoSpec:
  input_keys = ("left", "right", "ipm_rgb")
  uses_stereo = True


class ParallaxEcho(nn.Module):
  """Predicts the id in ipm_rgb[..., 0] where right != left, else class 0 (a model that
  needs parallax); `spec` says it reads the right image."""
  n_classes: int = C

  @property
  def spec(self):
    return _StereoSpec()

  @nn.compact
  def __call__(self, batch, *, train=False):
    scale = self.param("scale", nn.initializers.ones, ())
    ids = batch["ipm_rgb"][..., 0].astype(jnp.int32)
    differs = jnp.any(batch["right"] != batch["left"], axis=(1, 2, 3))[:, None, None]
    ids = jnp.where(differs, ids, 0)
    return jax.nn.log_softmax(10.0 * scale * jax.nn.one_hot(ids, self.n_classes), -1), {}


def test_parallax_control_scores_right_equals_left_and_reports_the_stereo_gain():
  rng = np.random.default_rng(7)
  labels, preds, masks = _random_split(rng, 4)
  cfg = _config()

  def batches():
    for b in _batches(labels, preds, masks, 2):
      b["right"] = b["left"] + 1.0                 # parallax present
      yield b

  res = eval_lib.run_evaluation([ParallaxEcho(), EchoModel()], [_echo_vars()] * 2, batches(),
                                cfg, names=["stereo", "mono"], parallax_control=True,
                                progress=False)
  # only the stereo model gets a control; no ensemble control (not every member reads right)
  assert res.names == ["stereo", "mono", "ensemble", "stereo (right=left)"]
  assert res.controls == {"stereo": "stereo (right=left)"}
  with_p = metrics.named_metrics(res.split_confusion("stereo"), CARLA)
  without = metrics.named_metrics(res.split_confusion("stereo (right=left)"), CARLA)
  # with parallax it echoes the predictions; without, it predicts class 0 everywhere
  ref = metrics.named_metrics(res.split_confusion("mono"), CARLA)
  assert with_p["miou"] == pytest.approx(ref["miou"]) and without["miou"] == 0.0
  rep = eval_lib.report(res)
  assert rep["stereo_gain"]["stereo"]["miou"] == pytest.approx(with_p["miou"])
  assert set(rep["stereo_gain"]) == {"stereo"}
  table = eval_lib.markdown_table(rep)
  assert "stereo (right=left)" in table and "**stereo gain** stereo" in table
  # without the flag, no control rows at all
  plain = eval_lib.run_evaluation([ParallaxEcho()], [_echo_vars()], batches(), cfg,
                                  progress=False)
  assert plain.names == ["member_0"] and plain.controls == {}
