"""Times the inference forward, one full train step, or the input pipeline, into one JSON record.

  python bench/speed.py --config=configs/carla.py --what=forward --batch_size=1 [--out=OUT.json]
  python bench/speed.py --config=configs/carla.py --what=train --batch_size=3
  python bench/speed.py --config=configs/carla.py --what=pipeline --batch_size=3 --workers=0,2
  python bench/speed.py --config=configs/carla.py \
      --plan=forward:1,forward:8,train:3,train:12 --dtypes=float32,bfloat16 \
      --parity=FIXTURE_DIR --out=OUT.json                     # what bench/gpu.sh runs

`forward` times `sbevnet_jax.predict.inference.make_predict_fn` (what predict.py runs), `train` the
jitted `training.compile_train_step` that train.py runs (loss, gradients, Adam update,
BatchNorm statistics), both on a random batch; `pipeline` the grain input pipeline alone
(`data.pipeline.train_dataset` over the authors'-layout reader; with no dataset at the
config's path it renders a small synthetic one in the config's geometry), with and without
worker processes. Each forward or train item is compiled once (`compile_s`: lowering + XLA
compile), called `--warmup` times untimed, then `--runs` times, each blocked until ready. The
record holds the median, min, max and every call's seconds, the process CPU seconds and the
kernel CPU seconds and minor page faults per call, XLA's cost-analysis FLOPs and the achieved
GFLOP/s, peak memory (process RSS; the device's peak on accelerators), XLA's static buffer
sizes, the device, the library versions and `bench/common.py`'s provenance (commit, CPU or
device, date). On the CPU a float32 2048^3 matmul is timed in the same process (`--matmul`),
before the items and after each call, and at the reference configuration (CARLA sizes,
float32, forward batch 1 / train batch 3) the record gives the time as a ratio to the
authors' network measured once on the project's machine (`bench/common.py` REFERENCE_CPU).
`--parity=FIXTURE_DIR` first runs the parity check and the bf16 forward's error against
float32 on the fixture (`forward_error`). Model sizes and dtype come from the config
(`--config.model.dtype=bfloat16` or `--dtypes=...`). Results: docs/benchmarks.md.
"""
from __future__ import annotations

import copy
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# bench/ is not a package: its scripts find the repository and each other through sys.path.
sys.path[:0] = [ROOT, os.path.join(ROOT, "bench")]

import common as bc  # noqa: E402  (bench/common.py)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

import sbevnet_jax  # noqa: E402,F401  (applies the CPU XLA flags before jax is imported)
from sbevnet_jax import cli, config_lib, models, parity, sharding, training  # noqa: E402
from sbevnet_jax.data import authors_format as af  # noqa: E402
from sbevnet_jax.data import pipeline as pl  # noqa: E402
from sbevnet_jax.data import synthetic  # noqa: E402
from sbevnet_jax.models import torch_port  # noqa: E402
from sbevnet_jax.predict import inference  # noqa: E402

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
_CONFIG = cli.DEFINE_config("config", os.path.join(ROOT, "configs", "carla.py"),
                            "config (configs/x.py[:arg] or a run directory); fields "
                            "overridable as --config.model.dtype=bfloat16", **_F)
_WHAT = flags.DEFINE_string("what", "forward", "forward | train | pipeline (comma list allowed)",
                            **_F)
_BATCH = flags.DEFINE_integer("batch_size", 0, "batch size (0: 1 for forward, optim.batch_size "
                              "otherwise)", **_F)
_PLAN = flags.DEFINE_string("plan", "", "comma list of what:batch items (overrides --what and "
                            "--batch_size), e.g. forward:1,train:3", **_F)
_DTYPES = flags.DEFINE_string("dtypes", "", "comma list of model.dtype values to run each "
                              "forward/train item in (default: the config's)", **_F)
_WARMUP = flags.DEFINE_integer("warmup", 1, "untimed calls after compiling", **_F)
_RUNS = flags.DEFINE_integer("runs", 0, "timed calls (0: 5 for forward, 3 for train)", **_F)
_MATMUL = flags.DEFINE_bool("matmul", True, "time a float32 2048^3 matmul in the same run", **_F)
_PRECISION = flags.DEFINE_enum("precision", "default", ["default", "high", "highest"],
                               "jax_default_matmul_precision for the timed functions", **_F)
_PARITY = flags.DEFINE_string("parity", "", "fixture dir: run the parity check first "
                              "(highest matmul precision) and its bf16 forward error "
                              "(default: none)", **_F)
_JSON = flags.DEFINE_string("out", "", "write the results here (default: not written)", **_F)
_DATASET = flags.DEFINE_string("dataset_json", "", "pipeline: dataset to read (default: the "
                               "config's; if missing, a synthetic one in the config's geometry "
                               "is rendered under --cache_dir)", **_F)
_CACHE = flags.DEFINE_string("cache_dir", "data/bench", "where the pipeline's synthetic data go",
                             **_F)
_SAMPLES = flags.DEFINE_integer("pipeline_samples", 24, "training samples rendered when needed",
                                **_F)
_WORKERS = flags.DEFINE_string("workers", "0,2", "pipeline: grain worker counts to time", **_F)
_PBATCHES = flags.DEFINE_integer("pipeline_batches", 16, "pipeline: timed batches per setting",
                                 **_F)


# ----------------------------------------------------------------------------- forward / train


def with_dtype(config, dtype: str | None):
  c = copy.deepcopy(config)
  if dtype:
    with c.unlocked():
      c.model.dtype = dtype
  return c


def default_batch(config, what: str) -> int:
  return 1 if what == "forward" else int(config.optim.batch_size)


def compile_forward(config, batch_size: int):
  """The jit-compiled inference function (`make_predict_fn`) on a random batch:
  (call() -> log-probabilities, compiled, compile seconds)."""
  model = models.build_model(config)
  variables = jax.device_put(models.init_variables(model, 0, config))
  inputs = bc.random_batch(model.spec, batch_size)
  batch = jax.device_put({k: inputs[k] for k in model.spec.input_keys})   # what inference reads
  compiled, compile_s = bc.compile_timed(inference.make_predict_fn(config), variables, batch)
  return (lambda: compiled(variables, batch)), compiled, compile_s


def bench_forward(config, batch_size: int, *, warmup: int, runs: int) -> dict:
  """The jit-compiled inference function (`make_predict_fn`) on a random batch."""
  call, compiled, compile_s = compile_forward(config, batch_size)
  cpu, kernel, paired = [], [], _paired()
  times = bc.time_calls(call, warmup=warmup, runs=runs, desc=f"forward b{batch_size}",
                        cpu_out=cpu, kernel_out=kernel, between=paired)
  rec = _timing_record(compiled, compile_s, times, cpu, kernel)
  rec["_paired_rates"] = paired.rates if paired else []
  rec["frames_per_s"] = round(batch_size / rec["median_s"], 3)
  return rec


def compile_train(config, batch_size: int):
  """`training.compile_train_step` (exactly train.py's step) on a random batch:
  (call() -> metrics, advancing the state; compiled; compile seconds)."""
  config = copy.deepcopy(config)
  with config.unlocked():
    config.optim.batch_size = batch_size
  model = models.build_model(config)
  mesh = sharding.make_mesh()
  tx = training.make_optimizer(config)
  variables = models.init_variables(model, 0, config)
  state = sharding.put_replicated(
      training.create_train_state(variables, tx, jax.random.key_data(jax.random.key(0))), mesh)
  batch = sharding.shard_batch(bc.random_batch(model.spec, batch_size), mesh)  # inputs, labels
  compiled, compile_s = bc.compile_timed(training.compile_train_step(model, config, mesh),
                                         state, batch)
  holder = {"state": state}

  def step():
    holder["state"], metrics = compiled(holder["state"], batch)
    return metrics
  return step, compiled, compile_s


def bench_train(config, batch_size: int, *, warmup: int, runs: int) -> dict:
  """`compile_train`'s step timed; the record says whether the last loss was finite."""
  step, compiled, compile_s = compile_train(config, batch_size)
  cpu, kernel, paired, last = [], [], _paired(), {}

  def call():
    last["metrics"] = step()
    return last["metrics"]
  times = bc.time_calls(call, warmup=warmup, runs=runs, desc=f"train b{batch_size}",
                        cpu_out=cpu, kernel_out=kernel, between=paired)
  loss = float(jax.device_get(last["metrics"]["loss"]))
  rec = _timing_record(compiled, compile_s, times, cpu, kernel)
  rec["_paired_rates"] = paired.rates if paired else []
  rec["samples_per_s"] = round(batch_size / rec["median_s"], 3)
  rec["loss_finite"] = bool(loss == loss and abs(loss) != float("inf"))
  return rec


def _paired():
  """A PairedMatmul on the CPU when --matmul is on (None elsewhere: no ratio there)."""
  if not FLAGS.is_parsed() or not _MATMUL.value or jax.devices()[0].platform != "cpu":
    return None
  return bc.PairedMatmul()


def _timing_record(compiled, compile_s: float, times, cpu=(), kernel=()) -> dict:
  rec = {"compile_s": round(compile_s, 3)} | bc.summarize(times, cpu, kernel)
  rec["gflop"] = bc.cost_gflop(compiled)
  rec["gflops_per_s"] = (round(rec["gflop"] / rec["median_s"], 1) if rec["gflop"] else None)
  rec["peak_rss_gb"] = bc.peak_rss_gb()
  rec["device_peak_gb"] = bc.device_peak_gb()
  rec["xla_memory"] = bc.memory_analysis_gb(compiled)
  return rec


# ----------------------------------------------------------------------------- pipeline


def pipeline_dataset(config) -> str:
  """The dataset the pipeline benchmark reads: the flag's, the config's, or a cached render."""
  if _DATASET.value:
    if not os.path.exists(_DATASET.value):
      raise FileNotFoundError(f"--dataset_json={_DATASET.value}: no such file")
    return _DATASET.value
  if os.path.exists(config.data.dataset_json):
    return config.data.dataset_json
  g = config.geometry
  out = os.path.join(_CACHE.value, f"{config.name}_{g.image_w}x{g.image_h}_n{g.n_hmap}_"
                     f"{_SAMPLES.value}")
  path = os.path.join(out, "dataset.json")
  if not os.path.exists(path):
    print(f"config.data.dataset_json={config.data.dataset_json!r} does not exist: rendering "
          f"{_SAMPLES.value} synthetic samples in its geometry into {out}", flush=True)
    synthetic.generate(out, num_train=_SAMPLES.value, num_test=1, geometry=config.geometry,
                       overwrite=True)
  return path


def time_pipeline(source, batch_size: int, workers: int, n_batches: int) -> dict:
  ds = pl.train_dataset(source, global_batch=batch_size, seed=0, num_steps=n_batches + 1,
                        num_workers=workers, prefetch=4, process_index=0, process_count=1)
  t0, c0 = time.perf_counter(), time.process_time()
  it = iter(ds)
  next(it)
  t1 = time.perf_counter()
  for _ in range(n_batches):
    next(it)
  t2, c2 = time.perf_counter(), time.process_time()
  if hasattr(it, "close"):
    it.close()
  n = n_batches * batch_size
  rec = {"workers": workers, "startup_s": round(t1 - t0, 3),
         "samples_per_s": round(n / (t2 - t1), 2)}
  if workers == 0:
    # Over all n_batches + 1 batches, from before the iterator exists: the read threads run
    # up to `prefetch` batches ahead, so a window that starts after the first batch can miss
    # the decoding of the batches it then times (all of them when n_batches <= prefetch).
    rec["cpu_s_per_sample"] = round((c2 - c0) / (n + batch_size), 6)
  return rec


def bench_pipeline(config, batch_size: int) -> dict:
  path = pipeline_dataset(config)
  source = af.AuthorsDataset(path, "train", af.ReaderSpec.from_config(config))
  rows = [time_pipeline(source, batch_size, int(w), _PBATCHES.value)
          for w in _WORKERS.value.split(",") if w.strip()]
  rec = {"dataset_json": path, "runs_by_workers": rows, "timed_batches": _PBATCHES.value,
         "samples_per_s": max(r["samples_per_s"] for r in rows), "peak_rss_gb": bc.peak_rss_gb()}
  cpu = [r["cpu_s_per_sample"] for r in rows if "cpu_s_per_sample" in r]
  if cpu and cpu[0] > 0:
    # Decoding is per-sample work with no shared state: with k workers on k free cores the
    # rate is about k / (CPU seconds per sample). An estimate, not a measurement.
    rec["estimated_samples_per_s_16_workers"] = round(16 / cpu[0], 1)
  rec["median_s"] = round(batch_size / rec["samples_per_s"], 5)   # seconds per batch
  rec["compile_s"], rec["gflop"] = 0.0, None
  return rec


# ----------------------------------------------------------------------------- driver


def parse_plan(config) -> list[tuple[str, int]]:
  if _PLAN.value:
    items = []
    for item in _PLAN.value.split(","):
      what, _, b = item.strip().partition(":")
      items.append((what, int(b) if b else default_batch(config, what)))
  else:
    items = [(w.strip(), _BATCH.value or default_batch(config, w.strip()))
             for w in _WHAT.value.split(",")]
  for what, b in items:
    if what not in ("forward", "train", "pipeline"):
      raise app.UsageError(f"--what/--plan: {what!r} is not forward, train or pipeline")
    if b <= 0:
      raise app.UsageError(f"--batch_size/--plan: batch {b} for {what} must be positive")
  return items


def is_reference_config(config, dtype: str | None) -> bool:
  """The configuration the reference timings were taken at (CARLA sizes and widths, float32)."""
  ref = config_lib.base_config()
  ref.model.variant = "full"
  return (models.spec_from_config(with_dtype(config, dtype)) == models.spec_from_config(ref))


def run_item(config, what: str, batch: int, dtype: str | None) -> dict:
  c = with_dtype(config, dtype)
  head = {"what": what, "batch": batch, "config": c.name,
          "image": f"{c.geometry.image_w}x{c.geometry.image_h}", "n_hmap": c.geometry.n_hmap,
          "variant": c.model.variant}
  if what == "pipeline":
    return head | bench_pipeline(c, batch)
  head["dtype"] = c.model.dtype
  runs = _RUNS.value or (5 if what == "forward" else 3)
  print(f"[speed] {what} batch {batch} {c.model.dtype} ...", flush=True)
  with jax.default_matmul_precision(_PRECISION.value):
    fn = bench_forward if what == "forward" else bench_train
    rec = fn(c, batch, warmup=_WARMUP.value, runs=runs)
  return head | rec


# ----------------------------------------------------------------------------- parity, bf16 error

PARITY_STAGES = ("feat_left", "cost_refined", "bev_stereo", "bev_ipm_feats", "unet_out",
                 "seg_head_pre_classify", "logits")


def _stage_outputs(config, variables, batch):
  """Stage outputs (float32 numpy) of one inference forward, and its time after compiling."""
  model = models.build_model(config)
  fn = jax.jit(lambda v, b: model.apply(v, b, train=False))
  jax.block_until_ready(fn(variables, batch))              # compile + run once
  t0 = time.perf_counter()
  log_probs, aux = jax.block_until_ready(fn(variables, batch))
  dt = time.perf_counter() - t0
  host = {k: np.asarray(aux[k], np.float32) for k in PARITY_STAGES if k in aux}
  host["top_seg"] = np.asarray(log_probs, np.float32)
  return host, dt


def compare_dtypes(config, variables, batch, dtype: str = "bfloat16",
                   reference_top: np.ndarray | None = None) -> dict:
  """The `model.dtype=DTYPE` forward against the float32 one, both at matmul precision
  'highest': per stage the max and mean |DTYPE - float32| and the max relative to the stage's
  max |float32| (`stages`), how often the arg-max class agrees, both forwards' times; with
  `reference_top` (log-probabilities [B, N, N, C]) also both forwards' max error against it."""
  low = copy.deepcopy(config)
  with low.unlocked():
    low.model.dtype = dtype
  with jax.default_matmul_precision("highest"):
    ref, t_ref = _stage_outputs(config, variables, batch)
    got, t_low = _stage_outputs(low, variables, batch)
  stages = {}
  for k in ref:
    d = np.abs(got[k].astype(np.float64) - ref[k])
    stages[k] = {"max_abs": float(d.max()), "mean_abs": float(d.mean()),
                 "rel": float(d.max() / max(float(np.abs(ref[k]).max()), 1e-12))}
  rec = {"dtype": dtype, "stages": stages,
         "top_seg_max_abs_vs_float32": stages["top_seg"]["max_abs"],
         "argmax_agreement": float(np.mean(got["top_seg"].argmax(-1) == ref["top_seg"].argmax(-1))),
         "forward_s_float32": round(t_ref, 3), "forward_s_low": round(t_low, 3),
         "platform": jax.devices()[0].platform}
  if reference_top is not None:
    rec["top_seg_max_abs_vs_fixture"] = float(np.abs(got["top_seg"] - reference_top).max())
    rec["float32_top_seg_max_abs_vs_fixture"] = float(np.abs(ref["top_seg"] - reference_top).max())
  return rec


def forward_error(fixture_dir: str, dtype: str = "bfloat16") -> dict:
  """`compare_dtypes` on the parity fixture's network, weights and inputs (the reference
  weights rebuilt and converted as `python -m sbevnet_jax.parity` does)."""
  meta, arrays = parity.load_fixture(fixture_dir)
  config = parity.config_from_fixture(meta)
  model = models.build_model(config)
  template = jax.eval_shape(lambda: models.init_variables(model, 0, config))
  variables = torch_port.torch_to_flax(parity.rebuild_weights(meta["weights"]), template)
  batch = {k: jnp.asarray(v) for k, v in parity.inputs_from_fixture(meta, arrays).items()}
  return compare_dtypes(config, variables, batch, dtype,
                        np.transpose(arrays["top_seg"], (0, 2, 3, 1)))


def parity_record(fixture_dir: str) -> dict:
  t0 = time.perf_counter()
  with jax.default_matmul_precision("highest"):
    results, _, ok = parity.run(fixture_dir, verbose=True)
  rec = {"fixture": fixture_dir, "pass": bool(ok), "top_seg_max_abs": results["top_seg"][0],
         "stages_max_abs": {k: v[0] for k, v in results.items()},
         "seconds": round(time.perf_counter() - t0, 2)}
  rec["bfloat16_vs_float32"] = forward_error(fixture_dir, "bfloat16")
  return rec


def main(argv):
  del argv
  config = _CONFIG.value
  items = parse_plan(config)
  dtypes = [d.strip() for d in _DTYPES.value.split(",") if d.strip()] or [None]
  out = {"bench": "speed", "argv": sys.argv[1:], "started": time.strftime("%Y-%m-%d %H:%M:%S"),
         "load_avg_before": bc.load_avg(), "matmul_precision": _PRECISION.value}
  out |= bc.device_info()
  print(f"[speed] device {out['device']} ({out['n_devices']}), jax {out['jax']}, jaxlib "
        f"{out['jaxlib']}, load {out['load_avg_before']}", flush=True)
  if _PARITY.value:
    out["parity"] = parity_record(_PARITY.value)
  matmul = bc.matmul_gflops() if _MATMUL.value else None
  out["matmul_f32_2048"] = matmul
  results = []
  for what, batch in items:
    for dtype in (dtypes if what != "pipeline" else [None]):
      rec = run_item(config, what, batch, dtype)
      if what != "pipeline" and out["platform"] == "cpu" and is_reference_config(config, dtype):
        rec |= bc.ratio_to_reference(what, rec["median_s"], batch, matmul,
                                     rec.get("cpu_median_s"))
        rec |= bc.paired_ratio(what, rec["times_s"], rec.get("_paired_rates", []), batch)
      rec.pop("_paired_rates", None)
      results.append(rec)
      scalars = {k: v for k, v in rec.items() if not isinstance(v, (list, dict))}
      print("[speed] " + json.dumps(scalars), flush=True)
  _link_pipeline_to_train(results)
  out["results"] = results
  if _MATMUL.value and len(items) > 1:
    out["matmul_f32_2048_after"] = bc.matmul_gflops()
  out["load_avg_after"] = bc.load_avg()
  if len(results) == 1:
    out |= results[0]
  print_table(results)
  if _JSON.value:
    bc.write_record(_JSON.value, out)
    print(f"[speed] wrote {_JSON.value}")


def _link_pipeline_to_train(results: list[dict]) -> None:
  """When one run times both, how many times the train step's sample rate the pipeline gives."""
  train = [r for r in results if r["what"] == "train"]
  for r in results:
    if r["what"] == "pipeline" and train:
      r["train_samples_per_s"] = train[0]["samples_per_s"]
      r["pipeline_over_train"] = round(r["samples_per_s"] / train[0]["samples_per_s"], 1)


def print_table(results: list[dict]) -> None:
  print(f"{'what':9s} {'batch':>5s} {'dtype':9s} {'median_s':>9s} {'compile_s':>9s} "
        f"{'GFLOP':>8s} {'GFLOP/s':>8s} {'rss_GB':>7s} {'ratio':>6s}")
  for r in results:
    print(f"{r['what']:9s} {r['batch']:5d} {r.get('dtype', '-'):9s} {r['median_s']:9.4f} "
          f"{r['compile_s']:9.2f} {r['gflop'] or 0:8.1f} {r.get('gflops_per_s') or 0:8.1f} "
          f"{r['peak_rss_gb']:7.2f} "
          f"{r.get('ratio_paired', r.get('ratio_to_reference', float('nan'))):6.3f}")


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
