"""One measurement of bench/vs_reference.py in a fresh process: `vs_reference_child.py JOB.json`.

The job (written by the parent) names the side (`ours` | `theirs`), the kind (`forward` |
`train` | `stages`), the dtype, batch, warm-up and timed calls, the CPUs to run on, the config
(a JSON file) and, for `theirs`, the checkout. The process pins itself to those CPUs before torch or
jax is imported (both size their thread pools from the affinity mask then), sets torch's
intra-op threads, builds the network, makes `warmup` untimed calls and `runs` timed ones, and
writes one JSON record to job["out"]: wall and CPU seconds per call, setup time, peak RSS
after setup and at the end, the threads the process ended with.

With job["serve"] (the parent's --pairs mode) the timed calls are made on request instead: after
setup and warm-up the child writes `ready` to the file descriptor job["reply_fd"], then for each
line `call` on stdin makes one timed call and replies with a JSON line {"wall": s, "cpu": s};
on `done` (or end of input) it writes its record, all the calls it made in it, and exits.

What one call is:
  ours   forward: the jit-compiled `inference.make_predict_fn(config)` (eval mode; compiled
                  before timing) on a device-resident random batch, blocked until ready.
         train:   the jit-compiled `training.compile_train_step` (what train.py runs):
                  forward in train mode, masked cross-entropy, gradients, Adam update,
                  BatchNorm statistics; state donated; blocked until ready.
  theirs forward: `net(data)` in eval mode under `torch.no_grad()`.
         train:   `opt.zero_grad(); out = net(data)['top_seg']; F.nll_loss(out, target,
                  ignore_index=-100).backward(); opt.step()` in train mode, Adam with the
                  config's lr and betas (the authors' loss: NLLLoss2d, masked cells -100).
  stages: each of the four stages' forward in train mode (batch statistics) and backward
         (parameter gradients and the gradients of the stage inputs that carry one in the
         network; the cotangent is ones: `out.sum().backward()` for theirs), one after the other
         on random inputs of the stage's shape, each timed alone; the call is all four.
         ours:   bench/stage_times.py's stage functions (`with_backward`), one jit each.
         theirs: their modules, called as their forward calls them: `feature_extraction` on
                 both images; `build_cost_volume` then `cost_vol_refine`; `ster_bev_feats`'
                 permute + view, `dres4_2d_top`, `seg_up`, `dres4_2d_top_2` (not the BEV warp,
                 which ours' stage leaves out too); `bev_seg_head`. Gradients set to None first.
  bfloat16: ours `model.dtype=bfloat16`; theirs the forward (and loss) under
  `torch.autocast('cpu', dtype=torch.bfloat16)`, the backward and Adam outside it.
Untimed before each call of theirs: a fresh copy of `ipm_feats_m` (their IPM warp rescales it
in place on the CPU, so reusing it would scale M again on every call).
"""
from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def rss_gb() -> float:
  """Peak RSS of this process so far (Linux: KiB)."""
  return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2, 4)


def n_threads() -> int | None:
  try:
    return len(os.listdir("/proc/self/task"))
  except OSError:
    return None


def time_calls(fn, *, warmup: int, runs: int, before=None) -> tuple[list, list]:
  """Wall and CPU (process, all threads) seconds of `runs` calls after `warmup` untimed ones;
  `before()` runs untimed before every call."""
  wall, cpu = [], []
  for i in range(warmup + runs):
    if before is not None:
      before()
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    t1, c1 = time.perf_counter(), time.process_time()
    if i >= warmup:
      wall.append(t1 - t0)
      cpu.append(c1 - c0)
  return wall, cpu


def random_inputs(job: dict):
  """numpy inputs, channels-last ([B, H, W, 3] images, [B, N, N] labels and mask)."""
  import numpy as np
  b, h, w, n = job["batch"], job["image_h"], job["image_w"], job["n_hmap"]
  rng = np.random.default_rng(0)
  return {"left": rng.standard_normal((b, h, w, 3), np.float32),
          "right": rng.standard_normal((b, h, w, 3), np.float32),
          "ipm_rgb": rng.standard_normal((b, n, n, 3), np.float32),
          "ipm_m": np.tile(np.asarray(job["ipm_m"], np.float32), (b, 1)),
          "cam": np.tile(np.asarray(job["cam"], np.float32), (b, 1)),
          "label": rng.integers(0, job["n_classes"], (b, n, n)).astype(np.int32),
          "mask": rng.random((b, n, n)) < 0.7}


def timed_stages(stages: dict):
  """(call, extra) for the `stages` kind: call() runs each stage function in turn, timing each
  alone; extra(n) -> {"stage_s": {stage: [wall s of each of the last n calls]}}."""
  done = []

  def call():
    t = {}
    for name, fn in stages.items():
      t0 = time.perf_counter()
      fn()
      t[name] = time.perf_counter() - t0
    done.append(t)

  def extra(n):
    return {"stage_s": {name: [t[name] for t in done[len(done) - n:]] for name in stages}}
  return call, extra


# ----------------------------------------------------------------------------- ours


def setup_ours(job: dict):
  sys.path.insert(0, os.path.dirname(HERE))
  import jax

  import sbevnet_jax  # noqa: F401  (the CPU XLA flags, before jax is imported)
  from sbevnet_jax import config_lib, models, training
  from sbevnet_jax.predict import inference
  config = config_lib.load_config(job["config_json"])
  with config.unlocked():
    config.model.dtype = job["dtype"]
    config.optim.batch_size = job["batch"]
  model = models.build_model(config)
  variables = models.init_variables(model, 0, config)
  inputs = random_inputs(job)
  t0 = time.perf_counter()
  if job["kind"] == "forward":
    batch = jax.device_put({k: inputs[k] for k in ("left", "right", "ipm_rgb", "ipm_m", "cam")})
    variables = jax.device_put(variables)
    compiled = inference.make_predict_fn(config).lower(variables, batch).compile()
    compile_s = time.perf_counter() - t0
    return (lambda: jax.block_until_ready(compiled(variables, batch))), None, compile_s, \
        lambda n: {}
  if job["kind"] == "stages":
    sys.path.insert(0, HERE)
    import stage_times as st  # bench/stage_times.py
    x = st.stage_inputs(model.spec, job["batch"])
    calls = {}
    for name, fn in st.stage_fns(model.spec, train=True).items():
      calls[name.split(" ")[0]] = jax.jit(st.with_backward(name, fn)).lower(variables, x).compile()
    compile_s = time.perf_counter() - t0
    call, extra = timed_stages({k: (lambda c=c: jax.block_until_ready(c(variables, x)))
                                for k, c in calls.items()})
    return call, None, compile_s, extra
  try:                                   # the mesh helpers moved from training to sharding
    from sbevnet_jax import sharding as sh
  except ImportError:
    sh = training
  mesh = sh.make_mesh()
  tx = training.make_optimizer(config)
  rng = jax.random.key_data(jax.random.key(0))
  state = sh.put_replicated(training.create_train_state(variables, tx, rng), mesh)
  batch = sh.shard_batch(inputs, mesh)
  jitted = training.compile_train_step(model, config, mesh)
  if hasattr(sh, "aot_compile"):          # train.py's compile (frees the compiler's heap)
    compiled = sh.aot_compile(jitted, state, batch)
  else:
    compiled = jitted.lower(state, batch).compile()
  compile_s = time.perf_counter() - t0
  holder = {"state": state}

  def step():
    holder["state"], holder["metrics"] = compiled(holder["state"], batch)
    jax.block_until_ready(holder["metrics"])

  def extra(n):
    return {"loss": float(jax.device_get(holder["metrics"]["loss"]))}
  return step, None, compile_s, extra


# ----------------------------------------------------------------------------- theirs


def setup_theirs(job: dict):
  import numpy as np
  import torch
  import torch.nn.functional as F  # noqa: N812 (torch's own spelling)
  torch.set_num_threads(job["threads"])
  sys.path.insert(0, HERE)
  import reference_shims
  module = reference_shims.load_network(job["reference_repo"])
  net = module.SBEVNet(**job["network_args"])
  inputs = random_inputs(job)
  nchw = lambda x: torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, 1)))
  ipm_m = torch.from_numpy(inputs["ipm_m"])
  data = {"input_imgs": [nchw(inputs["left"]), nchw(inputs["right"])],
          "ipm_rgb": nchw(inputs["ipm_rgb"]), "ipm_feats_m": ipm_m.clone()}
  if not job["network_args"]["fixed_cam_confs"]:
    data["cam_confs"] = torch.from_numpy(inputs["cam"])
  bf16 = job["dtype"] == "bfloat16"

  def fresh_m():
    data["ipm_feats_m"] = ipm_m.clone()

  def autocast():
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
  if job["kind"] == "forward":
    net.eval()

    def forward():
      with torch.no_grad(), autocast():
        out = net(data)["top_seg"]
      return out
    return forward, fresh_m, 0.0, lambda n: {}
  net.train()
  if job["kind"] == "stages":
    call, extra = timed_stages(reference_stages(module, net, job))
    return call, None, 0.0, extra
  opt = torch.optim.Adam(net.parameters(), lr=job["lr"], betas=tuple(job["betas"]))
  target = torch.from_numpy(np.where(inputs["mask"], inputs["label"], -100).astype(np.int64))
  holder = {}

  def step():
    opt.zero_grad()
    with autocast():
      out = net(data)["top_seg"]
      loss = F.nll_loss(out.float(), target, ignore_index=-100)
    loss.backward()
    opt.step()
    holder["loss"] = loss.detach()

  return step, fresh_m, 0.0, lambda n: {"loss": float(holder["loss"])}


def reference_stages(module, net, job: dict) -> dict:
  """Their four stages' forward (train mode) + backward, as their forward calls the modules,
  on random inputs of each stage's shape (see the module docstring)."""
  import torch
  b, h, w = job["batch"], job["image_h"], job["image_w"]
  d4, n = net.maxdisp // 4, job["n_hmap"]
  sb = net.ster_bev_feats
  g = torch.Generator().manual_seed(0)
  r = lambda *shape: torch.randn(*shape, generator=g)
  left, right = r(b, 3, h, w), r(b, 3, h, w)
  feat, feat_r = r(b, 32, h // 4, w // 4), r(b, 32, h // 4, w // 4)
  refined = r(b, 32, d4, h // 4, w // 4)
  concat = r(b, net.bev_seg_head.classify_seg.in_channels, n, n)
  grad = lambda t: t.detach().requires_grad_()

  def backward(out):
    out.sum().backward()

  def stage(fn):
    def run():
      net.zero_grad(set_to_none=True)
      fn()
    return run

  def ster_bev():
    fea = grad(refined).permute(0, 1, 3, 4, 2).contiguous()
    if sb.reduce_mode == "concat":
      fea = fea.view(b, fea.size(1) * fea.size(2), fea.size(3), fea.size(4))
    else:
      fea = fea.sum(2)
    backward(sb.dres4_2d_top_2(sb.seg_up(sb.dres4_2d_top(fea))))
  return {
      "feature_extraction": stage(lambda: backward(
          net.feature_extraction(left).sum() + net.feature_extraction(right).sum())),
      "cost_vol_refine": stage(lambda: backward(net.cost_vol_refine(
          module.build_cost_volume(grad(feat), grad(feat_r), net.maxdisp)))),
      "ster_bev_feats": stage(ster_bev),
      "bev_seg_head": stage(lambda: backward(net.bev_seg_head(grad(concat)))),
  }


def serve_calls(fn, *, warmup: int, before, reply_fd: int) -> tuple[list, list]:
  """The parent's paired mode: warm up, say `ready`, then one timed call per `call` line."""
  time_calls(fn, warmup=warmup, runs=0, before=before)
  wall, cpu = [], []
  with os.fdopen(reply_fd, "w", buffering=1) as reply:
    reply.write("ready\n")
    for line in sys.stdin:
      if line.strip() != "call":
        break
      w, c = time_calls(fn, warmup=0, runs=1, before=before)
      wall += w
      cpu += c
      reply.write(json.dumps({"wall": w[0], "cpu": c[0]}) + "\n")
  return wall, cpu


def _allocator() -> str:
  sys.path.insert(0, os.path.dirname(HERE))
  from sbevnet_jax import host_malloc
  return host_malloc.allocator()


def main(job_path: str) -> None:
  with open(job_path) as f:
    job = json.load(f)
  os.sched_setaffinity(0, job["cpus"])         # before torch / jax create thread pools
  load_before = list(os.getloadavg())
  t0 = time.perf_counter()
  setup = setup_ours if job["side"] == "ours" else setup_theirs
  fn, before, compile_s, extra = setup(job)
  setup_s = time.perf_counter() - t0
  rss_setup = rss_gb()
  if job.get("serve"):
    wall, cpu = serve_calls(fn, warmup=job["warmup"], before=before, reply_fd=job["reply_fd"])
    if not wall:
      raise SystemExit("vs_reference_child.py: the parent asked for no call")
  else:
    wall, cpu = time_calls(fn, warmup=job["warmup"], runs=job["runs"], before=before)
  rec = {"side": job["side"], "item": job["item"], "kind": job["kind"], "dtype": job["dtype"],
         "batch": job["batch"], "median_s": statistics.median(wall), "min_s": min(wall),
         "times_s": wall, "cpu_s": cpu, "cpu_median_s": statistics.median(cpu),
         "cpu_per_wall": statistics.median(c / w for c, w in zip(cpu, wall)),
         "setup_s": setup_s, "compile_s": compile_s or None, "rss_after_setup_gb": rss_setup,
         "peak_rss_gb": rss_gb(), "threads_in_process": n_threads(),
         "affinity": sorted(os.sched_getaffinity(0)), "python": platform.python_version(),
         "load_avg_before": load_before, "load_avg_after": list(os.getloadavg()),
         "malloc": _allocator()}
  rec.update(extra(len(wall)))
  if job["side"] == "theirs":
    import torch
    rec.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
  else:
    import jax
    rec.update(jax=jax.__version__, xla_flags=os.environ.get("XLA_FLAGS", ""))
  with open(job["out"], "w") as f:
    json.dump(rec, f, indent=1)


if __name__ == "__main__":
  main(sys.argv[1])
