"""Times our network and the authors' PyTorch network side by side, in alternating processes.

  python bench/vs_reference.py --reference_repo PATH [--config=configs/carla.py] \
      [--rounds 3] [--items forward_f32,forward_bf16,train_f32,train_bf16] [--threads 2] \
      [--out out/vs_reference.json]
  python bench/vs_reference.py --reference_repo PATH --smoke      # small images, 1 round
  python bench/vs_reference.py --reference_repo PATH --items train_f32 --rounds 1 --pairs 6

PATH is a checkout of the authors' public repository (github.com/divamgupta/
sbevnet-stereo-layout-estimation); their network is imported from it with the stand-ins of
bench/reference_shims.py (nothing of their code is in this repository). Needs torch and
torchgeometry (`pip install -e '.[reference]'`); without them, or without the checkout, it
says so in one line and exits 2.

Every measurement runs in a fresh process (bench/vs_reference_child.py), one per item, side
and round: round r runs each item as ours then theirs, or theirs then ours, alternating, so
slow drift of the machine hits both sides alike. With --pairs N the two processes of a
(round, item) are alive together instead: each is set up and warmed up in turn (alone on the
CPUs), then they make N timed calls each, one at a time, alternating (ours-theirs,
theirs-ours, ...; a pause of PAIR_GAP_S between calls), and each pair of neighbouring calls
gives a ratio: drift slower than one pair cancels, which the per-process medians of rounds a
few minutes apart do not (a shared or throttled host's speed can drift by 1.5x within
minutes). Both sides run the same config (the reference's widths are built in, so other
widths are refused), batch, random inputs and threads: each child pins itself to the same
`--threads` CPUs (`os.sched_setaffinity`, before torch or jax is imported), torch gets
`torch.set_num_threads(T)` and OMP/MKL_NUM_THREADS=T, and XLA's CPU client sizes its
intra-op thread pool from that affinity mask (the way jax's maintainers give for limiting it,
jax-ml/jax#1539; jax 0.10 has no thread-count option, and `--intra_op_parallelism_threads` in
XLA_FLAGS aborts as an unknown flag). Either way, neither side can use more than T cores at
once.

Allocator: ours runs with what our entry points get (tcmalloc when installed, see
sbevnet_jax/host_malloc.py; SBEVNET_MALLOC=system for glibc's), theirs with
--reference_malloc (system, the default, or tcmalloc); compare like with like.

Items: forward_{f32,bf16} (batch --forward_batch, eval mode, no gradients),
train_{f32,bf16} (batch --train_batch: forward in train mode, masked NLL loss, backward, Adam
step) and, not by default, stages_f32 (batch --train_batch, --train_runs calls: the four
stages' forward in train mode + backward, each timed alone on random inputs of its shape,
reported per stage in a second table: where the train step's ratio comes from); bf16 is ours
with model.dtype=bfloat16, theirs under torch.autocast('cpu', bfloat16).
Exactly what one call is: bench/vs_reference_child.py. Reported per item: the median over
rounds of each side's per-process median call time, their ratio (ours / theirs, < 1 = we are
faster), the median of the per-round ratios (with --pairs: of the per-pair ratios, and their
range), CPU seconds per call and their ratio (steadier
than wall time when other jobs share the cores), and peak RSS (the child's ru_maxrss:
imports, model, compile and the calls). The JSON record holds every child's record, the
summary, the table and the commit, CPU and date of `bench/common.py`'s provenance. Results:
docs/benchmarks.md.
"""
from __future__ import annotations

import copy
import importlib.util
import json
import os
import platform
import select
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

import reference_shims  # noqa: E402  (bench/reference_shims.py; imports torch only when used)
from absl import flags  # noqa: E402

from sbevnet_jax import cli  # noqa: E402

ITEMS = {"forward_f32": ("forward", "float32"), "forward_bf16": ("forward", "bfloat16"),
         "train_f32": ("train", "float32"), "train_bf16": ("train", "bfloat16"),
         "stages_f32": ("stages", "float32")}
DEFAULT_ITEMS = ["forward_f32", "forward_bf16", "train_f32", "train_bf16"]

FLAGS = flags.FlagValues()
_F = dict(flag_values=FLAGS)
_CONFIG = cli.DEFINE_config("config", os.path.join(ROOT, "configs", "carla.py"),
                            "config both sides run (the reference's widths are built in); "
                            "default: configs/carla.py", **_F)
_REPO = flags.DEFINE_string("reference_repo", None, "checkout of the authors' repository "
                            "(holds sbevnet/models/network_sbevnet.py); required", **_F)
_ROUNDS = flags.DEFINE_integer("rounds", 3, "rounds; each runs every item once per side, in "
                               "alternating order", **_F)
_ITEMS = flags.DEFINE_list("items", DEFAULT_ITEMS, f"items to measure, from {','.join(ITEMS)} "
                           "(stages_f32: each stage's forward + backward in train mode, at the "
                           "train batch, timed alone; the 'Stages' table)", **_F)
_THREADS = flags.DEFINE_integer("threads", 0, "CPUs (= threads) each side runs on; 0 = all "
                                "CPUs this process may use", **_F)
_JSON = flags.DEFINE_string("out", os.path.join("out", "vs_reference.json"), "write all "
                            "records, the summary and the table here ('' = do not write)", **_F)
_SMOKE = flags.DEFINE_bool("smoke", False, "quick check: 256x256 images (the reference's "
                           "smallest), max_disp 16, n_hmap 16, 1 round, 1 timed call, no "
                           "warm-up, train batch 2", **_F)
_FBATCH = flags.DEFINE_integer("forward_batch", 1, "batch of the forward items", **_F)
_TBATCH = flags.DEFINE_integer("train_batch", 3, "batch of the train items (>= 2: the "
                               "reference's train-mode BatchNorm after its 64-px pool)", **_F)
_WARMUP = flags.DEFINE_integer("warmup", 1, "untimed calls per process before the timed ones",
                               **_F)
_FRUNS = flags.DEFINE_integer("forward_runs", 5, "timed forward calls per process", **_F)
_TRUNS = flags.DEFINE_integer("train_runs", 3, "timed train steps per process", **_F)
_TIMEOUT = flags.DEFINE_integer("timeout", 3600, "seconds one child process may take", **_F)
_PAIRS = flags.DEFINE_integer("pairs", 0, "0: each process makes its timed calls alone. N > 0: "
                              "both sides' processes stay up and make N timed calls each, "
                              "alternating one by one (replaces --forward_runs/--train_runs); "
                              "the summary adds the median of the per-pair ratios", **_F)

_MALLOC = flags.DEFINE_enum("reference_malloc", "system", ["system", "tcmalloc"],
                            "C heap allocator of the reference's processes: 'system' (glibc, as "
                            "their code runs) or 'tcmalloc' (preloaded, as ours gets it from "
                            "cli.run when installed: sbevnet_jax/host_malloc.py)", **_F)

PAIR_GAP_S = 1.0   # pause between paired calls: the idle side's spinning threads go to sleep


def fail(msg: str, code: int = 2):
  print(f"bench/vs_reference.py: {msg}", file=sys.stderr)
  raise SystemExit(code)


def check_requirements(repo: str | None) -> None:
  """One line and exit 2 when torch, torchgeometry or the checkout is missing."""
  for pkg in ("torch", "torchgeometry"):
    if importlib.util.find_spec(pkg) is None:
      fail(f"{pkg} is not installed; the authors' network needs torch and torchgeometry "
           "(pip install -e '.[reference]')")
  if not repo:
    fail(f"--reference_repo is required: {reference_shims.REPO_HINT}")
  missing = reference_shims.missing_files(repo)
  if missing:
    fail(f"--reference_repo={repo!r} is not {reference_shims.REPO_HINT} (missing "
         f"{os.path.relpath(missing[0], os.path.abspath(repo))})")


def smoke_config(config):
  """The config at the reference's smallest usable size (its 64-px pool needs 256 px)."""
  c = copy.deepcopy(config)
  with c.unlocked():
    g = c.geometry
    s_w, s_h = 256 / g.image_w, 256 / g.image_h
    g.f, g.cx, g.cy = g.f * s_w, g.cx * s_w, g.cy * s_h
    g.image_w = g.image_h = 256
    g.max_disp, g.n_hmap = 16, 16
  return c


def pick_cpus(threads: int) -> list[int]:
  avail = sorted(os.sched_getaffinity(0))
  if threads < 0 or threads > len(avail):
    fail(f"--threads={threads}: this process may use {len(avail)} CPUs ({avail})")
  return avail[:threads or len(avail)]


def make_job(config, item: str, side: str, *, cpus, tmp: str, config_json: str, repo: str,
             warmup: int, runs: dict, batches: dict, round_i: int,
             malloc: str = "system") -> dict:
  from sbevnet_jax import geometry
  kind, dtype = ITEMS[item]
  g = config.geometry
  cam = geometry.Camera(float(g.f), float(g.cx), float(g.cy), float(g.tx))
  grid = geometry.BEVGrid.from_config(g)
  ipm_m = geometry.ipm_m_vector(geometry.ground_homography(cam, grid, float(g.camera_height)),
                                int(g.image_h), int(g.image_w))
  return {"side": side, "item": item, "kind": kind, "dtype": dtype, "batch": batches[kind],
          "warmup": warmup, "runs": runs[kind], "cpus": list(cpus), "threads": len(cpus),
          "config_json": config_json, "reference_repo": os.path.abspath(repo),
          "network_args": reference_shims.network_args(config),
          "image_h": int(g.image_h), "image_w": int(g.image_w), "n_hmap": int(g.n_hmap),
          "n_classes": int(config.model.n_classes), "ipm_m": [float(v) for v in ipm_m],
          "cam": [float(v) for v in cam.as_array()], "lr": float(config.optim.lr),
          "betas": [float(config.optim.b1), float(config.optim.b2)],
          "malloc": malloc if side == "theirs" else None,
          "out": os.path.join(tmp, f"r{round_i}_{item}_{side}.json")}


def child_env(job: dict) -> dict:
  """The child's environment: this process's (ours: its allocator too, see host_malloc),
  thread counts, PYTHONPATH; theirs with job["malloc"] ('system' or 'tcmalloc')."""
  from sbevnet_jax import host_malloc
  env, threads = dict(os.environ), job["threads"]
  if job["side"] == "theirs":
    env = (host_malloc.preload_env(env) if job.get("malloc") == "tcmalloc" else None) \
        or host_malloc.system_env(env)
  for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    env[var] = str(threads)
  env["PYTHONPATH"] = os.pathsep.join([ROOT] + [p for p in [env.get("PYTHONPATH")] if p])
  return env


def _child_argv(job: dict) -> tuple[list, str]:
  """Writes the job file; returns the child's command line and the path of its log."""
  stem = job["out"][:-5]
  with open(stem + ".job.json", "w") as f:
    json.dump(job, f)
  return [sys.executable, os.path.join(HERE, "vs_reference_child.py"), stem + ".job.json"], \
      stem + ".log"


def _child_record(job: dict, ok: bool, error: str, log: str) -> dict:
  """The child's record when it ended well (`ok`, and it wrote one), else an error record
  with the end of its log."""
  if ok and os.path.exists(job["out"]):
    with open(job["out"]) as f:
      return json.load(f)
  with open(log) as f:
    tail = f.read()[-2000:]
  return {"side": job["side"], "item": job["item"], "error": error, "log_tail": tail}


def run_child(job: dict, tmp: str, timeout: int) -> dict:
  argv, log = _child_argv(job)
  try:
    with open(log, "w") as out:
      proc = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT,
                            env=child_env(job), timeout=timeout, cwd=ROOT)
    rc = proc.returncode
  except subprocess.TimeoutExpired:
    rc = "timeout"
  return _child_record(job, rc == 0, f"exit {rc}", log)


class _Server:
  """A child in paired mode (vs_reference_child.py with job["serve"]): one timed call per
  `call`; replies on a pipe of its own (its stdout and stderr go to the log)."""

  def __init__(self, job: dict):
    self.job, self.buf = job, b""
    self.r, w = os.pipe()
    argv, self.log_path = _child_argv(dict(job, serve=True, reply_fd=w))
    self.log = open(self.log_path, "w")
    self.proc = subprocess.Popen(
        argv, stdin=subprocess.PIPE, stdout=self.log, stderr=subprocess.STDOUT, text=True,
        env=child_env(job), cwd=ROOT, pass_fds=(w,))
    os.close(w)

  def readline(self, timeout: float) -> str | None:
    """The child's next reply line, or None when it exited or `timeout` passed first."""
    deadline = time.monotonic() + timeout
    while b"\n" not in self.buf:
      left = deadline - time.monotonic()
      if left <= 0 or not select.select([self.r], [], [], left)[0]:
        return None
      chunk = os.read(self.r, 4096)
      if not chunk:
        return None
      self.buf += chunk
    line, self.buf = self.buf.split(b"\n", 1)
    return line.decode()

  def send(self, line: str) -> bool:
    try:
      self.proc.stdin.write(line + "\n")
      self.proc.stdin.flush()
      return True
    except (BrokenPipeError, OSError):
      return False

  def call(self, timeout: float) -> float | None:
    line = self.readline(timeout) if self.send("call") else None
    return json.loads(line)["wall"] if line else None

  def finish(self, timeout: float, ok: bool) -> dict:
    """Ends the child (`done`, or a kill when `ok` is False) and returns its record."""
    if ok:
      self.send("done")
      try:
        self.proc.stdin.close()
        rc = self.proc.wait(timeout)
      except (subprocess.TimeoutExpired, OSError):
        ok = False
    if not ok:
      self.proc.kill()
      rc = self.proc.wait()
    os.close(self.r)
    self.log.close()
    return _child_record(self.job, ok and rc == 0,
                         f"exit {rc}" if ok else "failed or timed out in paired mode",
                         self.log_path)


def run_pairs(jobs: dict, first: str, n: int, timeout: int) -> tuple[dict, list]:
  """Both sides' children up at once, N alternating timed calls each (`first` starts).

  Returns ({side: record}, [{"ours_s", "theirs_s", "first"}, ...]). Each child is set up and
  warmed up while the other is idle. A side that exits or does not answer within `timeout`
  seconds (setup, or one call) ends the pairs: it is killed and gets an error record; the
  other side ends normally, its record holding the calls it made."""
  order = (first, "theirs" if first == "ours" else "ours")
  servers, healthy = {}, {}
  for side in order:
    servers[side] = _Server(jobs[side])
    healthy[side] = servers[side].readline(timeout) == "ready"
    if not healthy[side]:
      break
  pairs = []
  started = len(healthy) == 2 and all(healthy.values())
  for j in range(n if started else 0):
    t, sides = {}, (order if j % 2 == 0 else order[::-1])
    for side in sides:
      time.sleep(PAIR_GAP_S)
      t[side] = servers[side].call(timeout)
      healthy[side] = t[side] is not None
      if not healthy[side]:
        break
    if not all(healthy.values()):
      break
    pairs.append({"ours_s": t["ours"], "theirs_s": t["theirs"], "first": sides[0]})
  recs = {side: servers[side].finish(timeout, healthy[side]) for side in servers}
  for side in order:
    recs.setdefault(side, {"side": side, "item": jobs[side]["item"],
                           "error": "not started: the other side failed", "log_tail": ""})
  return recs, pairs


def _median(recs, key):
  vals = [r[key] for r in recs if key in r and r[key] is not None]
  return statistics.median(vals) if vals else None


def summarize(item: str, ours: list, theirs: list, pairs: list | None = None) -> dict:
  """Medians per side and their ratios; `pairs` (--pairs mode): the per-pair ratios."""
  out = {"item": item, "kind": ITEMS[item][0], "dtype": ITEMS[item][1]}
  for side, recs in (("ours", ours), ("theirs", theirs)):
    ok = [r for r in recs if "error" not in r]
    out[side] = {"rounds_ok": len(ok), "rounds_failed": len(recs) - len(ok),
                 "median_s": _median(ok, "median_s"), "cpu_median_s": _median(ok, "cpu_median_s"),
                 "cpu_per_wall": _median(ok, "cpu_per_wall"),
                 "peak_rss_gb": _median(ok, "peak_rss_gb"),
                 "rss_after_setup_gb": _median(ok, "rss_after_setup_gb"),
                 "setup_s": _median(ok, "setup_s"),
                 "per_round_s": [r.get("median_s") for r in recs]}
  o, t = out["ours"]["median_s"], out["theirs"]["median_s"]
  out["ratio_of_medians"] = o / t if o and t else None
  co, ct = out["ours"]["cpu_median_s"], out["theirs"]["cpu_median_s"]
  out["cpu_ratio_of_medians"] = co / ct if co and ct else None
  by_round = [a["median_s"] / b["median_s"] for a, b in zip(ours, theirs)
              if "error" not in a and "error" not in b]
  out["per_round_ratios"] = by_round
  out["median_of_round_ratios"] = statistics.median(by_round) if by_round else None
  by_pair = [p["ours_s"] / p["theirs_s"] for p in pairs or []]
  out["per_pair_ratios"] = by_pair
  out["median_of_pair_ratios"] = statistics.median(by_pair) if by_pair else None
  ro, rt = out["ours"]["peak_rss_gb"], out["theirs"]["peak_rss_gb"]
  out["peak_rss_ratio"] = ro / rt if ro and rt else None
  if out["kind"] == "stages":
    out["stages"] = summarize_stages(ours, theirs, bool(pairs))
  return out


def summarize_stages(ours: list, theirs: list, paired: bool) -> dict:
  """{stage: {ours_s, theirs_s, ratio, per_pair_ratios, median_of_pair_ratios}} from the
  records' `stage_s` (per call): medians over rounds of the per-process medians; `paired`:
  the k-th call of one side against the k-th of the other, per round."""
  ok = [(a, b) for a, b in zip(ours, theirs) if "stage_s" in a and "stage_s" in b]
  names = list(ok[0][0]["stage_s"]) if ok else []
  out = {}
  for name in names:
    med = {side: statistics.median(statistics.median(rec["stage_s"][name]) for rec in recs)
           for side, recs in (("ours", [a for a, _ in ok]), ("theirs", [b for _, b in ok]))}
    by_pair = [x / y for a, b in ok for x, y in zip(a["stage_s"][name], b["stage_s"][name])] \
        if paired else []
    out[name] = {"ours_s": med["ours"], "theirs_s": med["theirs"],
                 "ratio": med["ours"] / med["theirs"], "per_pair_ratios": by_pair,
                 "median_of_pair_ratios": statistics.median(by_pair) if by_pair else None}
  return out


def _f(v, fmt=".3f", unit=""):
  """`v` formatted, with its unit, or a bare dash when there is no value."""
  return "–" if v is None else format(v, fmt) + unit


def _paired(s: dict) -> str:
  r = s.get("per_pair_ratios") or []
  if not r:
    return "–"
  return f"**{_f(s['median_of_pair_ratios'])}** ({min(r):.3f}-{max(r):.3f}, {len(r)})"


def markdown(summaries: list, batches: dict, threads: int, malloc: dict | None = None) -> str:
  head = ("| item | batch | ours median | theirs median | ours / theirs | per-round ratios | "
          "paired calls: median ratio (range, n) | ours CPU s/call | theirs CPU s/call | "
          "CPU ratio | ours peak RSS | theirs peak RSS | RSS ratio |")
  lines = [head, "|" + "---|" * 13]
  for s in summaries:
    o, t = s["ours"], s["theirs"]
    fails = ("" if not (o["rounds_failed"] or t["rounds_failed"]) else
             f" (failed rounds: ours {o['rounds_failed']}, theirs {t['rounds_failed']})")
    lines.append(
        f"| {s['item']}{fails} | {batches[s['kind']]} | {_f(o['median_s'], unit=' s')} | "
        f"{_f(t['median_s'], unit=' s')} | **{_f(s['ratio_of_medians'])}** | "
        f"{', '.join(_f(r) for r in s['per_round_ratios']) or '–'} | {_paired(s)} | "
        f"{_f(o['cpu_median_s'])} | "
        f"{_f(t['cpu_median_s'])} | {_f(s['cpu_ratio_of_medians'])} | "
        f"{_f(o['peak_rss_gb'], '.2f', ' GB')} | "
        f"{_f(t['peak_rss_gb'], '.2f', ' GB')} | {_f(s['peak_rss_ratio'], '.2f')} |")
  alloc = (f"; C allocator: ours {malloc['ours']}, theirs {malloc['theirs']}" if malloc else "")
  lines.append(f"\n{threads} thread(s) per side{alloc}; ours / theirs < 1: ours is faster or "
               "smaller.")
  for s in summaries:
    if s.get("stages"):
      lines += [f"\nStages ({s['item']}, batch {batches['stages']}: forward in train mode + "
                "backward, each stage timed alone)\n",
                "| stage | ours median | theirs median | ours / theirs | paired calls: median "
                "ratio (range, n) |", "|" + "---|" * 5]
      for name, st in s["stages"].items():
        lines.append(f"| {name} | {_f(st['ours_s'], unit=' s')} | {_f(st['theirs_s'], unit=' s')}"
                     f" | **{_f(st['ratio'])}** | {_paired(st)} |")
  return "\n".join(lines)


def main(argv):
  if len(argv) > 1:
    fail(f"unexpected arguments {argv[1:]}")
  check_requirements(_REPO.value)
  bad = [i for i in _ITEMS.value if i not in ITEMS]
  if bad or not _ITEMS.value:
    fail(f"--items={','.join(_ITEMS.value)}: unknown {bad}; choose from {list(ITEMS)}")
  config = copy.deepcopy(_CONFIG.value)
  rounds, warmup = _ROUNDS.value, _WARMUP.value
  runs = {"forward": _FRUNS.value, "train": _TRUNS.value, "stages": _TRUNS.value}
  batches = {"forward": _FBATCH.value, "train": _TBATCH.value, "stages": _TBATCH.value}
  if _SMOKE.value:
    config = smoke_config(config)
    rounds, warmup = 1, 0
    runs = {"forward": 1, "train": 1, "stages": 1}
    batches["train"] = batches["stages"] = 2
  if _PAIRS.value < 0:
    fail(f"--pairs={_PAIRS.value}: must be >= 0")
  for name, v in (("rounds", rounds), ("forward_runs", runs["forward"]),
                  ("train_runs", runs["train"]), ("forward_batch", batches["forward"]),
                  ("train_batch", batches["train"])):
    if v < 1:
      fail(f"--{name}={v}: must be >= 1")
  if any(ITEMS[i][0] != "forward" for i in _ITEMS.value) and batches["train"] < 2:
    fail(f"--train_batch={batches['train']}: train-mode BatchNorm of the reference's pyramid "
         "pool needs at least 2 samples")
  try:
    reference_shims.check_config(config)
  except reference_shims.ReferenceError as e:
    fail(str(e))
  from sbevnet_jax import host_malloc
  if _MALLOC.value == "tcmalloc" and host_malloc.preload_env(dict(os.environ)) is None:
    fail("--reference_malloc=tcmalloc: no tcmalloc found (Debian/Ubuntu: apt install "
         "libtcmalloc-minimal4), or SBEVNET_MALLOC=system is set")
  cpus = pick_cpus(_THREADS.value)
  records = {i: {"ours": [], "theirs": [], "pairs": []} for i in _ITEMS.value}
  with tempfile.TemporaryDirectory(prefix="vs_reference_") as tmp:
    config_json = os.path.join(tmp, "config.json")
    with open(config_json, "w") as f:
      f.write(config.to_json())
    for r in range(rounds):
      for k, item in enumerate(_ITEMS.value):
        sides = ("ours", "theirs") if (r + k) % 2 == 0 else ("theirs", "ours")
        jobs = {side: make_job(config, item, side, cpus=cpus, tmp=tmp, config_json=config_json,
                               repo=_REPO.value, warmup=warmup, runs=runs, batches=batches,
                               round_i=r, malloc=_MALLOC.value) for side in sides}
        if _PAIRS.value:
          recs, pairs = run_pairs(jobs, sides[0], _PAIRS.value, _TIMEOUT.value)
          for p in pairs:
            p["round"] = r
            print(f"round {r + 1}/{rounds} {item} pair {len(records[item]['pairs']) + 1}: "
                  f"ours {p['ours_s']:.3f} s, theirs {p['theirs_s']:.3f} s, "
                  f"ratio {p['ours_s'] / p['theirs_s']:.3f}", flush=True)
            records[item]["pairs"].append(p)
        else:
          recs = {side: run_child(jobs[side], tmp, _TIMEOUT.value) for side in sides}
        for side in sides:
          rec = recs[side]
          rec["round"], rec["order"] = r, list(sides)
          records[item][side].append(rec)
          msg = rec.get("error") or f"{rec['median_s']:.3f} s, {rec['peak_rss_gb']:.2f} GB"
          print(f"round {r + 1}/{rounds} {item} {side}: {msg}", flush=True)
  summaries = [summarize(i, records[i]["ours"], records[i]["theirs"], records[i]["pairs"])
               for i in _ITEMS.value]
  malloc = {"ours": host_malloc.allocator(), "theirs": _MALLOC.value}
  table = markdown(summaries, batches, len(cpus), malloc)
  print("\n" + table)
  g = config.geometry
  result = {
      "host": platform.node(), "cpu_count": os.cpu_count(), "cpus": cpus,
      "threads": len(cpus), "load_avg": list(os.getloadavg()), "smoke": _SMOKE.value,
      "reference_repo": os.path.abspath(_REPO.value),
      "config": {"name": config.name, "image": [int(g.image_h), int(g.image_w)],
                 "max_disp": int(g.max_disp), "n_hmap": int(g.n_hmap),
                 "variant": config.model.variant},
      "network_args": reference_shims.network_args(config),
      "rounds": rounds, "warmup": warmup, "runs": runs, "batches": batches,
      "malloc": malloc,
      "pairs": _PAIRS.value, "pair_gap_s": PAIR_GAP_S if _PAIRS.value else None,
      "thread_control": {"both": "os.sched_setaffinity(cpus) in the child before importing "
                                 "torch/jax; OMP_NUM_THREADS=MKL_NUM_THREADS=threads",
                         "theirs": "torch.set_num_threads(threads)",
                         "ours": "XLA's CPU thread pool follows the affinity mask"},
      "summary": summaries, "records": records, "table": table}
  if _JSON.value:
    import common as bc
    bc.write_record(_JSON.value, result, on_device=False)
    print(f"wrote {_JSON.value}")
  failed = any(s[side]["rounds_failed"] for s in summaries for side in ("ours", "theirs"))
  if failed:
    for i in _ITEMS.value:
      for side in ("ours", "theirs"):
        for rec in records[i][side]:
          if "error" in rec:
            print(f"--- {i} {side} round {rec['round'] + 1}: {rec['error']}\n{rec['log_tail']}",
                  file=sys.stderr)
    raise SystemExit(1)


if __name__ == "__main__":
  cli.run(main, FLAGS, __doc__)
