"""bench/: every benchmark runs on a tiny config and writes what it promises, every record says
where and when it was measured, and docs/benchmarks.md cites only what is in the repository.

Functional only: nothing here checks a speed. bench/speed.py and bench/gpu.sh run as commands
on `configs/carla.py:smoke` (tiny widths, 128x72 images, 32x32 BEV) with one timed call each
and XLA's optimisations off (slow: they start a process); the other benchmarks (datagen,
pipeline, stage_times, profile_ops, bf16_forms) run in-process on tiny sizes. They measure
nothing but execute the code paths the full-size runs use.
"""
import datetime
import functools
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

import fakes
import helpers
import jax
import pytest
from absl import app
from helpers import ROOT

from sbevnet_jax import cli, config_lib, models


def _bench_env() -> dict:
  """A benchmark child's environment: compile fast, CPU only (tests/helpers.child_env)."""
  return helpers.child_env(JAX_DISABLE_MOST_OPTIMIZATIONS="1")


BENCH = os.path.join(ROOT, "bench")
RESULTS = os.path.join(BENCH, "results")
sys.path.insert(0, BENCH)

import bf16_forms  # noqa: E402
import common as bench_common  # noqa: E402  (bench/common.py)
import datagen  # noqa: E402
import profile_ops  # noqa: E402
import speed  # noqa: E402
import stage_times  # noqa: E402
import vs_reference  # noqa: E402

KEYS = list(bench_common.PROVENANCE_KEYS)      # first in every record

_spec = importlib.util.spec_from_file_location("bench_pipeline", os.path.join(BENCH, "pipeline.py"))
bench_pipeline = importlib.util.module_from_spec(_spec)   # bench/pipeline.py, not the package's
_spec.loader.exec_module(bench_pipeline)

# The benchmarks a user or maintainer runs (with the command each states), and their helpers.
COMMANDS = {"speed.py": "python bench/speed.py", "gpu.sh": "bash bench/gpu.sh",
            "datagen.py": "python bench/datagen.py", "pipeline.py": "python bench/pipeline.py",
            "stage_times.py": "python bench/stage_times.py",
            "profile_ops.py": "python bench/profile_ops.py",
            "bf16_forms.py": "python bench/bf16_forms.py",
            "vs_reference.py": "python bench/vs_reference.py"}
HELPERS = ("common.py", "vs_reference_child.py", "reference_shims.py")
WITH_FLAGS = (speed, datagen, bench_pipeline, stage_times, profile_ops, bf16_forms, vs_reference)
DATE = re.compile(r"^\d{4}-\d\d-\d\d(T\d\d:\d\d(:\d\d)?Z)?$")
HASH = re.compile(r"[0-9a-f]{7,40}")

REQUIRED = ("median_s", "compile_s", "peak_rss_gb", "gflop", "device")
FAST = ["--runs=1", "--warmup=0", "--nomatmul"]


def _speed(tmp_path, *args, timeout=600, config="configs/carla.py:smoke", env=None):
  out = tmp_path / "speed.json"
  cmd = [sys.executable, "bench/speed.py", f"--config={config}", f"--out={out}", *args]
  r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                     env=_bench_env() if env is None else env)
  return r, (json.loads(out.read_text()) if out.exists() else None)


@pytest.mark.slow
@fakes.same_program(fakes.SYNTHETIC_SMOKE)
def test_speed_forward_train_pipeline_write_the_json_keys(tmp_path):
  # The default's smoke config at its batch size, compiled as train.py compiles it (XLA's
  # default optimisation): the program test_train_smoke.py trains, compiled once for both.
  cache = tmp_path / "cache"
  r, rec = _speed(tmp_path, "--plan=forward:1,train:3,pipeline:2", *FAST,
                  f"--cache_dir={cache}", "--pipeline_samples=4", "--pipeline_batches=2",
                  "--workers=0",
                  f"--config.data.dataset_json={tmp_path / 'absent' / 'dataset.json'}",
                  config="configs/synthetic.py:smoke", env=helpers.child_env())
  assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
  assert rec["device"].startswith("cpu") and rec["jax"] and rec["jaxlib"]
  assert list(rec)[:len(KEYS)] == KEYS    # where and when, first
  assert rec["commit"] == bench_common.git_commit()[0] and rec["accelerator"] is None
  by_what = {x["what"]: x for x in rec["results"]}
  assert set(by_what) == {"forward", "train", "pipeline"}
  for x in rec["results"]:
    assert all(k in x for k in REQUIRED if k != "device"), x
    assert x["median_s"] > 0 and x["peak_rss_gb"] > 0
  fwd, train, pipe = by_what["forward"], by_what["train"], by_what["pipeline"]
  # XLA's cost analysis counts the convolutions; a train step does several forwards' work.
  assert fwd["gflop"] > 0.05 and train["gflop"] > 2 * fwd["gflop"]
  assert fwd["frames_per_s"] == pytest.approx(1 / fwd["median_s"], rel=1e-2)
  assert train["samples_per_s"] == pytest.approx(3 / train["median_s"], rel=1e-2)
  assert train["loss_finite"] and train["batch"] == 3 and train["dtype"] == "float32"
  for x in (fwd, train):         # the allocator's cost per call (sbevnet_jax/host_malloc.py)
    assert x["kernel_cpu_median_s"] >= 0 and isinstance(x["page_faults_median"], int)
  assert rec["malloc"] in ("system", "tcmalloc")
  assert "ratio_to_reference" not in fwd                  # not the reference's configuration
  # The pipeline rendered its data in the config's geometry and decoded real batches.
  assert os.path.exists(pipe["dataset_json"]) and str(cache) in pipe["dataset_json"]
  assert pipe["runs_by_workers"][0]["workers"] == 0 and pipe["samples_per_s"] > 0
  assert pipe["runs_by_workers"][0]["cpu_s_per_sample"] > 0
  assert pipe["pipeline_over_train"] == pytest.approx(
      pipe["samples_per_s"] / train["samples_per_s"], rel=0.06)


@pytest.mark.slow
def test_speed_rejects_unknown_what_with_the_flag_name(tmp_path):
  r, rec = _speed(tmp_path, "--what=backward", *FAST, timeout=120)
  assert r.returncode != 0 and rec is None
  assert "--what" in r.stderr and "backward" in r.stderr


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_gpu_script_python_part_runs_on_cpu_with_a_tiny_config(tmp_path):
  out = tmp_path / "gpu.json"
  env = _bench_env() | {"SBEVNET_BENCH_ALLOW_CPU": "1", "PYTHON": sys.executable,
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
  assert "parity" not in rec and rec["platform"] == "cpu" and DATE.match(rec["date"])
  for x in rec["results"]:
    assert all(k in x for k in REQUIRED if k != "device") and x["gflop"] > 0


@pytest.mark.slow
def test_gpu_script_refuses_to_run_without_a_gpu_unless_allowed(tmp_path):
  if shutil.which("nvidia-smi"):
    pytest.skip("a GPU is visible here")
  env = _bench_env() | {"PYTHON": sys.executable}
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


# ----------------------------------------------------------------------------- provenance


def _git(repo, *args):
  subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args],
                 check=True, capture_output=True)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_commit_is_head_and_dirty_means_a_tracked_file_changed(tmp_path):
  repo = tmp_path / "repo"
  repo.mkdir()
  _git(repo, "init", "-q")
  (repo / "a.txt").write_text("1")
  (repo / "results").mkdir()
  (repo / "results" / "r.json").write_text("{}")
  _git(repo, "add", "a.txt", "results/r.json")
  _git(repo, "commit", "-q", "-m", "one")
  head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                        text=True, check=True).stdout.strip()
  assert bench_common.git_commit(str(repo)) == (head, False)
  (repo / "new.txt").write_text("untracked files do not count")
  assert bench_common.git_commit(str(repo)) == (head, False)
  (repo / "results" / "r.json").write_text('{"a study": "writes its results"}')
  assert bench_common.git_commit(str(repo)) == (head, False)   # output, not code
  (repo / "a.txt").write_text("2")
  assert bench_common.git_commit(str(repo)) == (head, True)
  # not a checkout, or only a folder inside one: nothing to name
  (repo / "sub").mkdir()
  assert bench_common.git_commit(str(repo / "sub")) == ("unknown", None)
  assert bench_common.git_commit(str(tmp_path / "plain")) == ("unknown", None)


def test_cpu_model_reads_the_model_name_and_counts_the_cpus(tmp_path):
  info = tmp_path / "cpuinfo"
  info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\n"
                  "model name\t: Intel(R) Xeon(R) Platinum 8480+\nflags\t\t: fpu amx_tile\n"
                  "processor\t: 1\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\n")
  n = os.cpu_count()
  assert bench_common.cpu_model(str(info)) == f"Intel(R) Xeon(R) Platinum 8480+, {n} CPUs, AMX"
  info.write_text("model name\t: AMD EPYC\nflags\t\t: fpu avx2\n")
  assert bench_common.cpu_model(str(info)) == f"AMD EPYC, {n} CPUs, AVX2"
  info.write_text("model name\t: AMD EPYC\n")                # no flags line: nothing claimed
  assert bench_common.cpu_model(str(info)) == f"AMD EPYC, {n} CPUs"
  fallback = bench_common.cpu_model(str(tmp_path / "missing"))    # e.g. macOS: platform's word
  assert fallback.endswith(f", {n} CPUs") and not fallback.startswith(",")


def test_the_vector_units_are_the_widest_avx_with_bf16_and_amx():
  from sbevnet_jax.provenance import vector_units
  assert vector_units("fpu sse2 avx avx2 fma".split()) == "AVX2"
  assert vector_units("avx2 avx512f avx512bw avx512_bf16".split()) == "AVX-512 + BF16"
  assert vector_units("avx2 avx512f avx512_bf16 amx_bf16 amx_tile".split()) == (
      "AVX-512 + BF16 + AMX")
  assert vector_units("avx2 avx512f".split()) == "AVX-512"
  assert vector_units("fp asimd sve".split()) == ""           # aarch64 names none of them


def test_a_recorded_cpu_string_gives_back_its_vector_units(tmp_path):
  from sbevnet_jax.provenance import cpu_model, recorded_units
  assert recorded_units("AMD EPYC, 2 CPUs, AVX-512 + BF16") == "AVX-512 + BF16"
  assert recorded_units("AMD EPYC, 2 CPUs, AVX2") == "AVX2"
  assert recorded_units("AMD EPYC, 2 CPUs") == ""                     # named none
  assert recorded_units("Some CPU, rev 2, 4 CPUs") == ""              # a comma in the name
  info = tmp_path / "cpuinfo"                                          # what cpu_model writes
  info.write_text("model name\t: AMD EPYC\nflags\t\t: avx2 avx512f avx512_bf16\n")
  assert recorded_units(cpu_model(str(info))) == "AVX-512 + BF16"


def test_every_record_gets_the_commit_the_cpu_or_device_and_the_utc_date(tmp_path, monkeypatch):
  path = tmp_path / "deep" / "rec.json"
  before = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
  out = bench_common.write_record(str(path), {"median_s": 1.5, "commit": "not mine"})
  assert json.loads(path.read_text()) == out
  # provenance first, and a record's own "commit" does not override it
  assert list(out) == [*bench_common.PROVENANCE_KEYS, "median_s"]
  assert (out["commit"], out["dirty"]) == bench_common.git_commit()
  assert out["cpu"] == bench_common.cpu_model() and out["accelerator"] is None     # the CPU here
  assert out["jax"] == jax.__version__                       # jax and jaxlib agree here
  date = datetime.datetime.strptime(out["date"], "%Y-%m-%dT%H:%M:%SZ").replace(
      tzinfo=datetime.timezone.utc)
  assert before <= date <= datetime.datetime.now(datetime.timezone.utc)
  # on an accelerator the device kind is named; a tool that ran no jax work does not start jax
  class Gpu:
    platform, device_kind = "gpu", "NVIDIA H100 80GB HBM3"
  monkeypatch.setattr(jax, "devices", lambda *a: [Gpu()])
  assert bench_common.provenance()["accelerator"] == "NVIDIA H100 80GB HBM3"
  assert bench_common.provenance(on_device=False)["accelerator"] is None
  # a long job names the code it started with, read before the checkout moved on
  started = bench_common.provenance(code=("a" * 40, True))
  assert (started["commit"], started["dirty"]) == ("a" * 40, True)


# ----------------------------------------------------------------------------- what bench/ holds


def test_bench_holds_the_maintained_benchmarks_each_stating_its_command():
  """bench/ is the benchmarks a user or maintainer runs, each tested here, and their helpers;
  an experiment whose conclusion is written down belongs in git's history, not here."""
  entries = [e for e in os.listdir(BENCH) if not e.startswith((".", "__"))]
  assert sorted(e for e in entries if os.path.isdir(os.path.join(BENCH, e))) == ["results"]
  assert sorted(e for e in entries if e != "results") == sorted([*COMMANDS, *HELPERS])
  for name, command in COMMANDS.items():
    with open(os.path.join(BENCH, name)) as f:
      head = f.read(4000)
    assert command in head, f"bench/{name}: its docstring does not give `{command} ...`"


@pytest.mark.parametrize("module", WITH_FLAGS, ids=lambda m: m.__name__)
def test_every_benchmark_has_help_with_a_description_and_every_flag_documented(module, capsys):
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(module.FLAGS, [module.__name__, "--help"], module.__doc__)
  assert e.value.code == 0
  out = capsys.readouterr().out
  first = out.splitlines()[0]
  assert first and first.endswith(".") and len(first) < 100, first   # one line: what it does
  own = [n for n in module.FLAGS if "." not in n and n not in ("flagfile", "undefok")]
  assert own
  for n in own:
    (line,) = [l for l in out.split("\n  --") if l.startswith((n + ":", "[no]" + n + ":"))]
    assert "default" in line or "required" in line, f"--{n}: {line}"


def test_every_committed_record_names_its_commit_cpu_and_date():
  """bench/results/ holds one current record per benchmark and configuration; each says which
  commit, CPU or device and date it was measured at, and its name carries no commit."""
  names = sorted(os.listdir(RESULTS))
  assert names
  for name in names:
    assert name.endswith(".json") and not HASH.search(name), name
    with open(os.path.join(RESULTS, name)) as f:
      rec = json.load(f)
    assert re.fullmatch(r"[0-9a-f]{40}", rec["commit"]), (name, rec["commit"])
    assert rec["dirty"] in (True, False, None) and rec["cpu"] and DATE.match(rec["date"]), name
    assert "accelerator" in rec, name


def test_benchmarks_doc_cites_only_files_in_the_repository_and_every_record():
  """docs/benchmarks.md: every path it names exists, every record in bench/results/ is cited,
  and commits appear only in the current-figures table (the rest of the history is git's)."""
  with open(os.path.join(ROOT, "docs", "benchmarks.md")) as f:
    text = f.read()
  paths = set(re.findall(r"\b((?:bench|docs|configs|sbevnet_jax|tests|tools)/[\w./-]*\w)", text))
  assert paths
  for p in paths:
    assert os.path.exists(os.path.join(ROOT, p)), p
  cited = set(re.findall(r"`([\w-]+\.json)`", text))          # records named bare
  assert cited == set(os.listdir(RESULTS)), cited ^ set(os.listdir(RESULTS))
  lines = text.splitlines()
  start = next(i for i, l in enumerate(lines) if l.startswith("## Current figures"))
  end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("## "))
  for i, line in enumerate(lines):
    if HASH.search(line):
      assert start < i < end and line.startswith("|"), (i + 1, line)


# ----------------------------------------------------------------------------- in-process tools


run_tool = functools.partial(helpers.run_tool, guard=False)
@pytest.fixture(scope="module")
def smoke_config():
  return config_lib.load_config(os.path.join(ROOT, "configs", "carla.py") + ":smoke")


def test_datagen_and_pipeline_benchmarks_write_their_records(tmp_path, capsys):
  out = tmp_path / "data"
  rec_path = tmp_path / "datagen.json"
  assert run_tool(datagen, "--dataset_dir", str(out), "--num_train", "4", "--num_test", "1",
                  "--size", "32x24", "--n_hmap", "8", "--workers", "1", "--out", str(rec_path)) == 0
  rec = json.loads(rec_path.read_text())
  assert rec["samples"] == 5 and rec["seconds"] > 0 and rec["cpu_seconds"] > 0
  assert list(rec)[:len(KEYS)] == KEYS and rec["accelerator"] is None
  assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == rec
  assert (out / "dataset.json").exists()                 # --dataset_dir kept
  pipe_path = tmp_path / "pipeline.json"
  assert run_tool(bench_pipeline, "--dataset_json", str(out / "dataset.json"), "--batch_size",
                  "2", "--batches", "1", "--workers", "0", "--out", str(pipe_path)) == 0
  pipe = json.loads(pipe_path.read_text())
  assert pipe["image"] == "32x24" and pipe["n_hmap"] == 8 and DATE.match(pipe["date"])
  assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == pipe
  (row,) = pipe["runs"]
  assert row["workers"] == 0 and row["samples_per_s"] > 0 and row["cpu_s_per_sample"] >= 0
  with pytest.raises(app.UsageError, match="--dataset_json is required"):
    run_tool(bench_pipeline)


@pytest.mark.slow
def test_speed_compares_the_bf16_forward_with_float32_stage_by_stage():
  """What `speed.py --parity` (and so bench/gpu.sh) reports as the bf16 forward's error."""
  c = fakes.tiny_run_config()
  with fakes.fast_compile():
    model = models.build_model(c)
    v = models.init_variables(model, 0, c)
    batch = bench_common.random_batch(model.spec, 1)
    batch = {k: batch[k] for k in model.spec.input_keys}
    rec = speed.compare_dtypes(c, v, batch, "bfloat16")
  assert {"feat_left", "cost_refined", "bev_stereo", "logits", "top_seg"} <= set(rec["stages"])
  assert rec["top_seg_max_abs_vs_float32"] > 0           # bf16 rounds
  assert 0.0 <= rec["argmax_agreement"] <= 1.0 and rec["forward_s_low"] > 0
  assert "top_seg_max_abs_vs_fixture" not in rec          # no reference given
  assert all(0 < st["rel"] < 1 for st in rec["stages"].values())   # bf16: percent-level


@pytest.mark.slow
def test_stage_times_times_every_stage_and_the_whole_forward(smoke_config, tmp_path):
  out = tmp_path / "stages.json"
  with fakes.fast_compile():
    assert run_tool(stage_times, f"--config={ROOT}/configs/carla.py:smoke", "--runs=1",
                    "--nomatmul", f"--out={out}") == 0
  rec = json.loads(out.read_text())
  assert rec["mode"] == "forward" and rec["batch"] == 1 and rec["commit"] and rec["cpu"]
  rows = rec["stages"]
  spec = models.spec_from_config(smoke_config)
  assert list(rows) == list(stage_times.stage_fns(spec)) + [stage_times.WHOLE]
  for name, r in rows.items():
    assert r["median_s"] > 0 and r["gflop"] and r["gflop"] > 0, name
  # the stages are the whole forward's parts: their FLOPs add up to about its FLOPs
  parts = sum(r["gflop"] for k, r in rows.items() if k != stage_times.WHOLE)
  assert parts == pytest.approx(rows[stage_times.WHOLE]["gflop"], rel=0.25)


@pytest.mark.slow
def test_stage_times_train_mode_times_forward_and_backward_and_the_train_step(smoke_config):
  model = models.build_model(smoke_config)
  spec = model.spec
  with fakes.fast_compile():
    rows = stage_times.time_stages(smoke_config, runs=1, train=True, batch=2)
    # the same stages' training-mode forward alone (dense tail), on the same inputs
    v = models.init_variables(model, 0, smoke_config)
    x = stage_times.stage_inputs(spec, 2)
    fwd = {name: bench_common.cost_gflop(jax.jit(fn).lower(v, x).compile())
           for name, fn in stage_times.stage_fns(spec, train=True).items()}
  assert list(rows) == list(fwd) + [stage_times.WHOLE_TRAIN]
  for name in fwd:
    # a backward costs about two forwards: a stage timed without its backward fails this
    assert rows[name]["gflop"] > 2 * fwd[name], name
    assert rows[name]["median_s"] > 0
  # the stages with their backward are the train step's parts (it adds the loss and Adam)
  parts = sum(r["gflop"] for k, r in rows.items() if k != stage_times.WHOLE_TRAIN)
  assert parts == pytest.approx(rows[stage_times.WHOLE_TRAIN]["gflop"], rel=0.25)


@pytest.mark.slow
def test_profile_ops_attributes_instructions_to_stages(smoke_config, tmp_path):
  with fakes.fast_compile():
    fn, compiled = profile_ops.build(smoke_config, "forward", 1)
    index = profile_ops.hlo_index(compiled.as_text())
    with tempfile.TemporaryDirectory() as d:
      events, counts = profile_ops.profile(fn, 1, d)
  total, by_stage, by_class, rows = profile_ops.summarize_profile(events, counts, index, 1)
  assert total > 0 and rows and index
  assert any(k.startswith("forward:feature_extraction") for k in by_stage), by_stage
  assert not any(k.startswith("backward:") for k in by_stage)
  assert any("conv" in k for k in by_class), by_class
  out = tmp_path / "profile.json"                        # the command writes the same sums
  with fakes.fast_compile():
    assert run_tool(profile_ops, f"--config={ROOT}/configs/carla.py:smoke", "--runs=1",
                    "--top=3", f"--out={out}") == 0
  rec = json.loads(out.read_text())
  assert rec["what"] == "forward" and rec["hlo_total_s"] > 0 and rec["top"]
  assert any(k.startswith("forward:feature_extraction") for k in rec["by_stage_s"])
  assert rec["commit"] and rec["cpu"] and DATE.match(rec["date"])


@pytest.mark.slow
def test_bf16_forms_times_every_form_and_their_errors(tmp_path, capsys):
  """bench/bf16_forms.py in-process on a tiny shape: every form is timed and compared with the
  float32 convolution (float32 within float32 rounding, the bf16 forms within bf16's, and not
  exact), the matmul yardstick is measured, the table has a row per form."""
  out = tmp_path / "forms.json"
  assert run_tool(bf16_forms, "--flag_sets=inprocess", "--shapes=tiny", "--runs=1",
                  "--matmul=64", "--out", str(out)) == 0
  rec = json.loads(out.read_text())
  rows = rec["results"]["inprocess"]["rows"]
  assert [r["form"] for r in rows] == list(bf16_forms.FORMS)
  err = {r["form"]: r["max_rel_err"] for r in rows}
  assert err["conv_f32"] < 1e-5
  for form in bf16_forms.FORMS[1:]:
    assert 1e-5 < err[form] < 3e-2, (form, err[form])
  assert all(r["gflops_per_s"] > 0 and r["gflop"] == pytest.approx(2 * 8 * 12 * 4 * 6 * 9 / 1e9)
             for r in rows)
  assert set(rec["results"]["inprocess"]["matmul"]) == {"float32", "bf16_f32acc"}
  assert set(rec["cpu_features"]) == set(bf16_forms.CPU_FEATURES)
  assert list(rec)[:len(KEYS)] == KEYS
  assert len([l for l in rec["table"].splitlines() if l.startswith("| tiny")]) == 5
  assert run_tool(bf16_forms, "--flag_sets=nosuch", "--shapes=tiny") == 2
  assert "unknown ['nosuch']" in capsys.readouterr().err


def test_bf16_forms_reads_cpu_features(tmp_path):
  info = tmp_path / "cpuinfo"
  info.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f amx_tile amx_bf16\n"
                  "processor\t: 1\nflags\t\t: fpu\n")
  assert bf16_forms.cpu_features(str(info)) == {"amx_bf16": True, "amx_tile": True,
                                                "avx512_bf16": False, "avx512f": True}
  assert not any(bf16_forms.cpu_features(str(tmp_path / "missing")).values())


@pytest.mark.slow
def test_bf16_forms_runs_each_flag_set_in_its_own_process(tmp_path):
  """The child of each flag set runs with that set's XLA flags and nothing of this process's."""
  from sbevnet_jax import xla_flags
  project = bf16_forms.run_set("project", "tiny", 1, 0, str(tmp_path))
  onednn = bf16_forms.run_set("onednn", "tiny", 1, 0, str(tmp_path))
  assert "error" not in project and "error" not in onednn, (project, onednn)
  assert all(f in project["xla_flags"] for f in xla_flags.CPU_FLAGS)
  assert onednn["xla_flags"] == "--xla_cpu_use_onednn=true"
  assert len(project["rows"]) == len(bf16_forms.FORMS) and project["matmul"] == {}
