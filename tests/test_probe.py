"""The disparity probe: its scores on hand-made maps, a short run on a smoke checkpoint, and
its refusals."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import synthetic
from sbevnet_jax import checkpoints, cli, models, probe
from sbevnet_jax.data.synthetic import writer
from sbevnet_jax.models.disparity import DisparityHead


def test_three_pixel_and_kitti_errors_on_hand_made_maps():
  # true d:      1     10    50    62    20    0 (unknown)  70 (>= max_disp)
  # error:       3.5   3.2   2.9   3.05  0.5   9            9
  target = np.array([[[1.0, 10.0, 50.0, 62.0], [20.0, 0.0, 70.0, 30.0]]], np.float32)
  pred = np.array([[[4.5, 13.2, 47.1, 65.05], [20.5, 9.0, 61.0, 30.0]]], np.float32)
  s = probe.disparity_error_sums(jnp.asarray(pred), jnp.asarray(target), max_disp=64)
  m = probe.disparity_metrics(jax.device_get(s))
  # scored: 1, 10, 50, 62, 20, 30 -> errors 3.5, 3.2, 2.9, 3.05, 0.5, 0
  assert m["n_pixels"] == 6
  np.testing.assert_allclose(m["epe"], (3.5 + 3.2 + 2.9 + 3.05 + 0.5 + 0.0) / 6, rtol=1e-5)
  # > 3 px: 1, 10, 62 -> 3 of 6
  np.testing.assert_allclose(m["bad3_pct"], 50.0, rtol=1e-6)
  # > 3 px and > 5% of d: 1 (5% = .05) and 10 (.5) yes; 62 (5% = 3.1 > 3.05) no -> 2 of 6
  np.testing.assert_allclose(m["d1_pct"], 100 * 2 / 6, rtol=1e-6)
  # 7 known pixels, one (70) outside [0, max_disp)
  np.testing.assert_allclose(m["known_outside_range_pct"], 100 / 7, rtol=1e-5)


def test_padding_samples_are_not_scored():
  target = np.full((2, 3, 4), 10.0, np.float32)
  pred = np.stack([np.full((3, 4), 10.0), np.full((3, 4), 30.0)]).astype(np.float32)
  s = probe.disparity_error_sums(jnp.asarray(pred), jnp.asarray(target), 64,
                                 valid=jnp.array([True, False]))
  m = probe.disparity_metrics(jax.device_get(s))
  assert m["n_pixels"] == 12 and m["epe"] == 0.0 and m["bad3_pct"] == 0.0


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
  root = tmp_path_factory.mktemp("probe")
  c = synthetic.get_config("smoke")
  c.data.dataset_json = str(root / "data" / "dataset.json")
  c.data.synthetic.num_train, c.data.synthetic.num_test = 4, 2
  c.data.synthetic.workers = 0
  writer.ensure_dataset(c)
  variables = models.init_variables(models.build_model(c), jax.random.key(0), c)
  run_dir = checkpoints.save_for_inference(str(root / "run"), c, variables)
  return c, run_dir, root


@pytest.mark.slow
def test_probe_cli_on_a_smoke_checkpoint_writes_finite_scores(smoke_run, capsys):
  c, run_dir, root = smoke_run
  probe.TRACE_COUNTS.clear()
  rest = cli.parse_flags(probe.FLAGS, ["probe", "--checkpoint", run_dir, "--steps", "4",
                                       "--batch-size", "2", "--out", str(root / "out"),
                                       "--log-every", "2", "--bn-batches", "2"], probe.__doc__)
  try:
    assert probe.main(rest) == 0
  finally:
    probe.FLAGS.unparse_flags()
  with open(root / "out" / "probe.json") as f:
    saved = json.load(f)
  assert f"EPE {saved['epe']:.3f} px" in capsys.readouterr().out
  for k in ("epe", "bad3_pct", "d1_pct"):
    assert np.isfinite(saved[k])
  assert 0 <= saved["bad3_pct"] <= 100 and saved["d1_pct"] <= saved["bad3_pct"]
  assert saved["test_samples"] == 2 and saved["train_samples"] == 4 and saved["steps"] == 4
  assert saved["n_pixels"] > 0.3 * 2 * c.geometry.image_h * c.geometry.image_w
  assert [h["step"] for h in saved["history"]] == [2, 4]
  assert all(np.isfinite(h["disp_l1"]) for h in saved["history"])
  # compiled once each: 4 train steps, 2 BatchNorm batches, 2 test batches
  assert (probe.TRACE_COUNTS["probe_step"] == probe.TRACE_COUNTS["probe_bn"]
          == probe.TRACE_COUNTS["probe_eval"] == 1)


def test_help_describes_the_tool_and_every_flag(capsys):
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(probe.FLAGS, ["probe", "--help"], probe.__doc__)
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert out.splitlines()[0].endswith(".") and len(out.splitlines()[0]) < 100
  for n in probe.FLAGS:
    if "." in n or n in ("flagfile", "undefok"):
      continue
    (line,) = [l for l in out.split("\n  --") if l.startswith(n + ":")]
    assert "default" in line or "required" in line, line


@pytest.mark.slow
def test_probe_does_not_train_the_frozen_model(smoke_run):
  c, run_dir, _ = smoke_run
  config, variables = checkpoints.restore_for_inference(run_dir)
  model = models.build_model(config)
  head = DisparityHead(int(config.geometry.max_disp), int(config.model.refine_channels))
  b = models.dummy_batch(config, 1)
  rng = np.random.default_rng(0)
  for k in ("left", "right"):
    b[k] = rng.normal(size=b[k].shape).astype(np.float32)
  b["disparity"] = np.full((1, config.geometry.image_h, config.geometry.image_w), 5.0, np.float32)
  b = jax.tree.map(jnp.asarray, b)
  vol = jax.eval_shape(lambda v: probe.frozen_volume(model, v, b), variables)
  hv = models.module_init(head, 0, vol, train=False)
  g_model, g_head = jax.jit(jax.grad(
      lambda v, p: probe.probe_loss(p, hv["batch_stats"], v, b, model=model, head=head)[0],
      argnums=(0, 1)))(variables, hv["params"])
  assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g_model))
  assert any(float(jnp.abs(x).max()) > 0.0 for x in jax.tree.leaves(g_head))


@pytest.mark.slow
def test_dataset_without_disparity_is_refused(smoke_run):
  c, run_dir, root = smoke_run
  with open(c.data.dataset_json) as f:
    index = json.load(f)
  for split in index.values():
    del split["disparity"]
  no_disp = os.path.join(os.path.dirname(c.data.dataset_json), "no_disparity.json")
  with open(no_disp, "w") as f:
    json.dump(index, f)
  with pytest.raises(ValueError, match=r"dataset key 'disparity'.*no_disparity.json"):
    probe.run_probe(run_dir, steps=1, dataset_json=no_disp)


@pytest.mark.slow
def test_ipm_only_run_is_refused(smoke_run, tmp_path):
  c, _, _ = smoke_run
  c2 = synthetic.get_config("smoke")
  c2.data.dataset_json = c.data.dataset_json
  c2.model.variant = "ipm_unet"
  v = models.init_variables(models.build_model(c2), jax.random.key(0), c2)
  run_dir = checkpoints.save_for_inference(str(tmp_path / "ipm"), c2, v)
  with pytest.raises(ValueError, match="model.variant='ipm_unet' has no cost volume"):
    probe.run_probe(run_dir, steps=1)


@pytest.mark.slow
def test_precise_bn_makes_eval_mode_match_the_batch_statistics(smoke_run):
  _, run_dir, _ = smoke_run
  config, variables = checkpoints.restore_for_inference(run_dir)
  model = models.build_model(config)
  head = DisparityHead(int(config.geometry.max_disp), int(config.model.refine_channels))
  b = models.dummy_batch(config, 2)
  rng = np.random.default_rng(1)
  for k in ("left", "right"):
    b[k] = rng.normal(size=b[k].shape).astype(np.float32)
  b = jax.tree.map(jnp.asarray, b)
  vol = jax.jit(lambda v: probe.frozen_volume(model, v, b))(variables)
  hv = models.module_init(head, 0, jax.ShapeDtypeStruct(vol.shape, vol.dtype), train=False)
  train_out = head.apply(hv, vol, train=True, mutable=["batch_stats"])[0][1]   # the costs
  before = head.apply(hv, vol, train=False)[1]
  stats = probe.precise_bn_stats(probe.make_bn_stats_fn(model, head), hv["params"],
                                 hv["batch_stats"], variables, [b, b])
  after = head.apply({"params": hv["params"], "batch_stats": stats}, vol, train=False)[1]
  spread = float(jnp.std(train_out))
  # the untrained volume is tiny, so the initial running statistics (0, 1) are far off ...
  assert float(jnp.abs(before - train_out).max()) > spread
  # ... and eval mode with the precise statistics is train mode (up to the unbiased variance)
  assert float(jnp.abs(after - train_out).max()) < 0.02 * spread
