"""bench/speed.py and bench/gpu.sh run end to end on a tiny config and write the promised JSON.

Functional only: nothing here checks a speed. The runs use `configs/carla.py:smoke` (tiny
widths, 128x72 images, 32x32 BEV) with one timed call each and XLA's optimisations off, so
they measure nothing but still execute every code path the full-size runs use.
"""
import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "bench"))

import common as bench_common  # noqa: E402  (bench/common.py)

REQUIRED = ("median_s", "compile_s", "peak_rss_gb", "gflop", "device")
FAST = ["--runs=1", "--warmup=0", "--nomatmul"]


def _env():
  env = dict(os.environ, JAX_DISABLE_MOST_OPTIMIZATIONS="1", JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  return env


def _speed(tmp_path, *args, timeout=600):
  out = tmp_path / "speed.json"
  cmd = [sys.executable, "bench/speed.py", "--config=configs/carla.py:smoke", f"--json={out}",
         *args]
  r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=_env())
  return r, (json.loads(out.read_text()) if out.exists() else None)


def test_speed_forward_train_pipeline_write_the_json_keys(tmp_path):
  cache = tmp_path / "cache"
  r, rec = _speed(tmp_path, "--plan=forward:1,train:2,pipeline:2", *FAST,
                  f"--cache_dir={cache}", "--pipeline_samples=4", "--pipeline_batches=2",
                  "--workers=0", f"--config.data.dataset_json={tmp_path / 'absent' / 'dataset.json'}")
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
  assert rec["device"].startswith("cpu") and rec["jax"] and rec["jaxlib"]
  by_what = {x["what"]: x for x in rec["results"]}
  assert set(by_what) == {"forward", "train", "pipeline"}
  for x in rec["results"]:
    assert all(k in x for k in REQUIRED if k != "device"), x
    assert x["median_s"] > 0 and x["peak_rss_gb"] > 0
  fwd, train, pipe = by_what["forward"], by_what["train"], by_what["pipeline"]
  # XLA's cost analysis counts the convolutions; a train step does several forwards' work.
  assert fwd["gflop"] > 0.05 and train["gflop"] > 2 * fwd["gflop"]
  assert fwd["frames_per_s"] == pytest.approx(1 / fwd["median_s"], rel=1e-2)
  assert train["samples_per_s"] == pytest.approx(2 / train["median_s"], rel=1e-2)
  assert train["loss_finite"] and train["batch"] == 2 and train["dtype"] == "float32"
  assert "ratio_to_reference" not in fwd                  # not the reference's configuration
  # The pipeline rendered its data in the config's geometry and decoded real batches.
  assert os.path.exists(pipe["dataset_json"]) and str(cache) in pipe["dataset_json"]
  assert pipe["runs_by_workers"][0]["workers"] == 0 and pipe["samples_per_s"] > 0
  assert pipe["runs_by_workers"][0]["cpu_s_per_sample"] > 0
  assert pipe["pipeline_over_train"] == pytest.approx(
      pipe["samples_per_s"] / train["samples_per_s"], rel=0.06)


def test_speed_rejects_unknown_what_with_the_flag_name(tmp_path):
  r, rec = _speed(tmp_path, "--what=backward", *FAST, timeout=120)
  assert r.returncode != 0 and rec is None
  assert "--what" in r.stderr and "backward" in r.stderr


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_gpu_script_python_part_runs_on_cpu_with_a_tiny_config(tmp_path):
  out = tmp_path / "gpu.json"
  env = _env() | {"SBEVNET_BENCH_ALLOW_CPU": "1", "PYTHON": sys.executable,
                  "SBEVNET_BENCH_CONFIG": "configs/carla.py:smoke",
                  "SBEVNET_BENCH_PLAN": "forward:2", "SBEVNET_BENCH_DTYPES": "float32,bfloat16",
                  "SBEVNET_BENCH_PARITY": "none", "SBEVNET_BENCH_EXTRA": " ".join(FAST)}
  r = subprocess.run(["bash", "bench/gpu.sh", str(out)], cwd=ROOT, capture_output=True,
                     text=True, timeout=600, env=env)
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
  assert "devices" in r.stdout and "parity skipped" not in r.stdout   # "none" skips silently
  rec = json.loads(out.read_text())
  assert [(x["what"], x["batch"], x["dtype"]) for x in rec["results"]] == [
      ("forward", 2, "float32"), ("forward", 2, "bfloat16")]
  assert "parity" not in rec and rec["platform"] == "cpu"
  for x in rec["results"]:
    assert all(k in x for k in REQUIRED if k != "device") and x["gflop"] > 0


def test_gpu_script_refuses_to_run_without_a_gpu_unless_allowed(tmp_path):
  if shutil.which("nvidia-smi"):
    pytest.skip("a GPU is visible here")
  env = _env() | {"PYTHON": sys.executable}
  env.pop("SBEVNET_BENCH_ALLOW_CPU", None)
  r = subprocess.run(["bash", "bench/gpu.sh", str(tmp_path / "x.json")], cwd=ROOT,
                     capture_output=True, text=True, timeout=60, env=env)
  assert r.returncode == 3 and "no NVIDIA GPU" in r.stderr
  assert not (tmp_path / "x.json").exists()


def test_ratio_to_reference_is_normalised_by_the_matmul_rate():
  ref = bench_common.REFERENCE_CPU
  mm = {"gflops": ref["matmul_gflops"] / 2}               # a machine at half the speed
  r = bench_common.ratio_to_reference("forward", 2 * ref["forward"]["seconds"], 1, mm)
  assert r["ratio_to_reference"] == pytest.approx(1.0)    # twice the time there = the same
  assert r["meets_target"] is False                        # 1.0 > the 0.95 forward target
  r = bench_common.ratio_to_reference("train", ref["train"]["seconds"], 3,
                                      {"gflops": ref["matmul_gflops"]})
  assert r["ratio_to_reference"] == pytest.approx(1.0) and r["meets_target"] is True
  # CPU-time form: 4 CPU seconds at 2x the per-CPU-second matmul rate = 8 s of reference work.
  r = bench_common.ratio_to_reference("forward", 1.0, 1, {"gflops": 1.0, "gflop_per_cpu_s": (
      2 * ref["forward"]["seconds"] * ref["matmul_gflops"] / 4.0)}, cpu_seconds=4.0)
  assert r["ratio_cpu_time"] == pytest.approx(2.0, rel=1e-3)
  assert bench_common.ratio_to_reference("train", 1.0, 12, mm) == {}   # other batch: no ratio
  assert bench_common.ratio_to_reference("forward", 1.0, 1, None) == {}


def test_paired_ratio_uses_each_calls_own_matmul_rate():
  ref = bench_common.REFERENCE_CPU
  t, g = ref["forward"]["seconds"], ref["matmul_gflops"]
  r = bench_common.paired_ratio("forward", [2 * t, 4 * t, 3 * t], [g / 2, g / 4, g / 2], 1)
  assert r["ratios_paired"] == pytest.approx([1.0, 1.0, 1.5], rel=1e-3)
  assert r["ratio_paired"] == pytest.approx(1.0, rel=1e-3)       # the median
  assert bench_common.paired_ratio("forward", [t], [g], 8) == {}


def test_summarize_reports_the_median_of_the_timed_runs():
  s = bench_common.summarize([3.0, 1.0, 2.0, 10.0, 2.5])
  assert s["median_s"] == 2.5 and s["min_s"] == 1.0 and s["max_s"] == 10.0 and s["runs"] == 5
