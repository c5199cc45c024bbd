"""bench/vs_reference.py: exits 2 in one line without torch or the checkout; the shims import
the authors' network (when torch and the mirrored checkout are here) and a --smoke run
measures both sides; config checks name the field; the summaries, tables and the paired
protocol. Tests that start a process are marked slow."""
import importlib.util
import json
import os
import subprocess
import sys

import pytest
from helpers import ROOT

from sbevnet_jax import cli, config_lib, geometry

SCRIPT = os.path.join(ROOT, "bench", "vs_reference.py")
sys.path.insert(0, os.path.join(ROOT, "bench"))
import reference_shims  # noqa: E402

HAVE_TORCH = all(importlib.util.find_spec(p) is not None for p in ("torch", "torchgeometry"))
# The authors' public repository, if this machine has it (a bare mirror or a checkout).
MIRROR = os.environ.get("SBEVNET_REFERENCE_MIRROR", os.path.join(
    os.sep, "work", ".mirror", "divamgupta+sbevnet-stereo-layout-estimation", "repo"))
CHECKOUT = os.environ.get("SBEVNET_REFERENCE_REPO", "")

_BLOCK_TORCH = (
    "import importlib.abc, runpy, sys\n"
    "class B(importlib.abc.MetaPathFinder):\n"
    "  def find_spec(self, name, path=None, target=None):\n"
    "    if name.split('.')[0] in ('torch', 'torchgeometry'):\n"
    "      raise ImportError(name)\n"
    "sys.meta_path.insert(0, B())\n"
    "import importlib.util\n"
    "_find = importlib.util.find_spec\n"
    "importlib.util.find_spec = lambda n, *a: None if n.split('.')[0] in ('torch', "
    "'torchgeometry') else _find(n, *a)\n"
    "sys.argv = [sys.argv[1]] + sys.argv[2:]\n"
    "runpy.run_path(sys.argv[0], run_name='__main__')\n")


def _run(args, *, block_torch=False, timeout=120):
  cmd = [sys.executable] + (["-c", _BLOCK_TORCH] if block_torch else []) + [SCRIPT] + args
  return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _one_line(proc) -> str:
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert len(lines) == 1, proc.stderr
  assert lines[0].startswith("bench/vs_reference.py: ")
  return lines[0]


def _main(*args) -> int:
  """vs_reference's main in-process, with its flags parsed (and reset after): its exit status."""
  import vs_reference as vr
  rest = cli.parse_flags(vr.FLAGS, ["bench/vs_reference.py", *args], vr.__doc__)
  try:
    vr.main(rest)
  except SystemExit as e:
    return e.code
  finally:
    vr.FLAGS.unparse_flags()
  return 0


def test_without_torch_it_says_so_and_exits_2(tmp_path, monkeypatch, capsys):
  find = importlib.util.find_spec
  monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: (
      None if name.split(".")[0] in ("torch", "torchgeometry") else find(name, *a)))
  assert _main("--reference_repo", str(tmp_path)) == 2
  (line,) = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
  assert line.startswith("bench/vs_reference.py: ")
  assert "torch" in line and "not installed" in line and ".[reference]" in line


@pytest.mark.slow
def test_without_torch_the_command_says_so_and_exits_2(tmp_path):
  proc = _run(["--reference_repo", str(tmp_path)], block_torch=True)
  assert proc.returncode == 2
  line = _one_line(proc)
  assert "torch" in line and "not installed" in line and ".[reference]" in line


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_TORCH, reason="torch/torchgeometry not installed")
def test_without_the_checkout_it_says_so_and_exits_2(tmp_path):
  proc = _run(["--reference_repo", str(tmp_path)])
  assert proc.returncode == 2
  line = _one_line(proc)
  assert f"--reference_repo={str(tmp_path)!r}" in line
  assert "network_sbevnet.py" in line
  proc = _run([])
  assert proc.returncode == 2 and "--reference_repo is required" in _one_line(proc)


def test_help_describes_the_tool_and_every_flag(capsys):
  import vs_reference as vr
  with pytest.raises(SystemExit) as e:
    cli.parse_flags(vr.FLAGS, ["bench/vs_reference.py", "--help"], vr.__doc__)
  assert e.value.code == 0
  out = capsys.readouterr().out
  assert out.splitlines()[0] == ("Times our network and the authors' PyTorch network "
                                 "side by side, in alternating processes.")
  entries = out.split("\n  --")[1:]
  for flag in ("reference_repo", "config", "rounds", "items", "threads", "out", "smoke",
               "forward_batch", "train_batch", "warmup", "forward_runs", "train_runs", "timeout",
               "pairs", "reference_malloc"):
    (line,) = [e for e in entries if e.startswith((flag + ":", "[no]" + flag + ":"))]
    assert "default" in line or "required" in line, line


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_TORCH, reason="torch/torchgeometry not installed")
def test_bad_flags_exit_2_naming_the_flag(tmp_path):
  repo = tmp_path / "ref"                 # passes the file check; nothing is imported from it
  os.makedirs(repo / "sbevnet" / "models")
  for f in reference_shims.REFERENCE_FILES:
    (repo / "sbevnet" / "models" / f).write_text("")
  for args, want in ((["--items=forward_f32,backward"], "--items=forward_f32,backward"),
                     (["--threads=999"], "--threads=999"),
                     (["--train_batch=1"], "--train_batch=1"),
                     (["--config.model.bev_channels=16"], "model.bev_channels=16")):
    proc = _run(["--reference_repo", str(repo)] + args)
    assert proc.returncode == 2, (args, proc.stderr)
    assert want in _one_line(proc)


def test_config_checks_name_the_field():
  c = config_lib.load_config(os.path.join(ROOT, "configs", "carla.py"))
  reference_shims.check_config(c)                       # the reference's own config passes
  args = reference_shims.network_args(c)
  assert args == dict(image_w=512, image_h=288, xmin=1.0, xmax=39.0, ymin=-19.0, ymax=19.0,
                      n_hmap=100, max_disp=64, cx=256.0, cy=144.0,
                      f=geometry.CARLA_CAMERA.f, tx=0.2,
                      camera_ext_x=0.9, camera_ext_y=-0.1, n_classes_seg=25, do_ipm_rgb=True,
                      do_ipm_feats=True, fixed_cam_confs=True, reduce_mode="concat")
  for field, value, match in (("model.bev_channels", 16, r"model.bev_channels=16"),
                              ("model.variant", "cmd", r"model.variant='cmd'"),
                              ("geometry.image_h", 128, r"geometry.image_h=128"),
                              ("geometry.n_hmap", 40, r"geometry.n_hmap=40")):
    bad = config_lib.load_config(os.path.join(ROOT, "configs", "carla.py"))
    section, name = field.split(".")
    bad[section][name] = value
    with pytest.raises(reference_shims.ReferenceError, match=match):
      reference_shims.check_config(bad)
  stereo = config_lib.load_config(os.path.join(ROOT, "configs", "carla.py"))
  stereo.model.variant = "stereo"
  a = reference_shims.network_args(stereo)
  assert (a["do_ipm_rgb"], a["do_ipm_feats"]) == (False, False)


def _checkout(tmp_path_factory) -> str:
  if CHECKOUT:
    return CHECKOUT
  if not os.path.isdir(MIRROR):
    pytest.skip("no checkout of the authors' repository (set SBEVNET_REFERENCE_REPO)")
  dest = str(tmp_path_factory.mktemp("authors"))
  archive = subprocess.run(["git", f"--git-dir={MIRROR}", "archive", "HEAD"], check=True,
                           capture_output=True).stdout
  subprocess.run(["tar", "-x", "-C", dest], input=archive, check=True)
  return dest


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
  if not HAVE_TORCH:
    pytest.skip("torch/torchgeometry not installed")
  return _checkout(tmp_path_factory)


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_TORCH, reason="torch/torchgeometry not installed")
def test_shims_let_the_reference_run_forward_and_backward(checkout):
  """In a subprocess (the shims patch torch and sys.modules): their network, built from our
  smoke config, runs a forward in eval mode and a backward + Adam step in train mode."""
  code = f"""
import sys
sys.path.insert(0, {os.path.join(ROOT, 'bench')!r})
import numpy as np, torch, torch.nn.functional as F
import reference_shims as rs
from sbevnet_jax import config_lib
import vs_reference as vr
config = vr.smoke_config(config_lib.load_config({os.path.join(ROOT, 'configs', 'carla.py')!r}))
module = rs.load_network({checkout!r})
assert 'cv2' in sys.modules and not hasattr(sys.modules['cv2'], 'imread')   # the stand-in
net = module.SBEVNet(**rs.network_args(config))
torch.manual_seed(0)
b, n = 2, config.geometry.n_hmap
data = {{'input_imgs': [torch.randn(b, 3, 256, 256), torch.randn(b, 3, 256, 256)],
        'ipm_rgb': torch.randn(b, 3, n, n),
        'ipm_feats_m': torch.tensor([[1, 0, 0, 0, 1, 0, 0, 0, 1, 256, 256]] * b,
                                    dtype=torch.float32)}}
net.eval()
with torch.no_grad():
  out = net(dict(data, ipm_feats_m=data['ipm_feats_m'].clone()))['top_seg']
assert out.shape == (b, 25, n, n), out.shape
assert torch.allclose(out.exp().sum(1), torch.ones(b, n, n), atol=1e-4)
net.train()
opt = torch.optim.Adam(net.parameters(), lr=1e-3)
before = net.bev_seg_head.classify_seg.weight.detach().clone()
loss = F.nll_loss(net(data)['top_seg'], torch.randint(0, 25, (b, n, n)))
loss.backward()
opt.step()
assert torch.isfinite(loss) and not torch.equal(before, net.bev_seg_head.classify_seg.weight)
print('ok', float(loss))
"""
  proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                        timeout=900)
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "ok" in proc.stdout


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_TORCH, reason="torch/torchgeometry not installed")
def test_smoke_run_measures_both_sides(checkout, tmp_path):
  out = tmp_path / "vs.json"
  proc = _run(["--reference_repo", checkout, "--smoke",
               "--items=forward_bf16,train_f32,stages_f32", "--threads=1", f"--out={out}"],
              timeout=3000)
  assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
  result = json.loads(out.read_text())
  assert result["smoke"] and result["threads"] == 1 and result["rounds"] == 1
  assert result["config"]["image"] == [256, 256]
  assert [s["item"] for s in result["summary"]] == ["forward_bf16", "train_f32", "stages_f32"]
  for s in result["summary"]:
    for side in ("ours", "theirs"):
      rec = result["records"][s["item"]][side][0]
      assert "error" not in rec, rec
      assert rec["affinity"] == result["cpus"] and len(rec["affinity"]) == 1
      assert rec["median_s"] > 0 and rec["peak_rss_gb"] > 0.1
      assert rec["dtype"] == s["dtype"] and rec["batch"] == (1 if s["kind"] == "forward" else 2)
    assert result["records"][s["item"]]["theirs"][0]["torch_threads"] == 1
    assert s["ratio_of_medians"] == pytest.approx(s["ours"]["median_s"] / s["theirs"]["median_s"])
  stages = result["summary"][2]["stages"]
  assert list(stages) == ["feature_extraction", "cost_vol_refine", "ster_bev_feats",
                          "bev_seg_head"]
  assert all(st["ours_s"] > 0 and st["theirs_s"] > 0 for st in stages.values())
  train = result["records"]["train_f32"]
  assert all(0.0 < train[side][0]["loss"] < 10.0 for side in ("ours", "theirs"))
  assert "| forward_bf16 | 1 |" in proc.stdout and "| train_f32 | 2 |" in proc.stdout


def test_summary_ratios_and_table_from_records():
  import vs_reference as vr
  rec = lambda s, c, rss: {"median_s": s, "cpu_median_s": c, "cpu_per_wall": c / s,
                           "peak_rss_gb": rss, "rss_after_setup_gb": rss / 2, "setup_s": 1.0}
  ours = [rec(1.0, 2.0, 2.0), rec(3.0, 6.0, 2.2), rec(2.0, 4.0, 2.1)]
  theirs = [rec(2.0, 4.0, 1.0), rec(4.0, 8.0, 1.0), {"error": "exit 1", "log_tail": ""}]
  s = vr.summarize("train_bf16", ours, theirs)
  assert (s["kind"], s["dtype"]) == ("train", "bfloat16")
  assert s["ours"]["median_s"] == 2.0 and s["theirs"]["median_s"] == 3.0
  assert s["ratio_of_medians"] == pytest.approx(2.0 / 3.0)
  assert s["per_round_ratios"] == [0.5, 0.75]             # the failed round has no pair
  assert s["median_of_round_ratios"] == pytest.approx(0.625)
  assert s["cpu_ratio_of_medians"] == pytest.approx(4.0 / 6.0)
  assert s["peak_rss_ratio"] == pytest.approx(2.1 / 1.0)
  assert (s["theirs"]["rounds_ok"], s["theirs"]["rounds_failed"]) == (2, 1)
  table = vr.markdown([s], {"forward": 1, "train": 3}, 2)
  row = [l for l in table.splitlines() if l.startswith("| train_bf16")][0]
  assert row.startswith("| train_bf16 (failed rounds: ours 0, theirs 1) | 3 | 2.000 s | "
                        "3.000 s | **0.667** | 0.500, 0.750 |")
  assert "2 thread(s) per side" in table
  both = vr.markdown([s], {"forward": 1, "train": 3}, 2, {"ours": "tcmalloc", "theirs": "system"})
  assert "2 thread(s) per side; C allocator: ours tcmalloc, theirs system;" in both
  # a side with no finished round shows dashes, not a unit without a value
  none = vr.summarize("forward_bf16", ours, [{"error": "exit timeout", "log_tail": ""}] * 3)
  row = vr.markdown([none], {"forward": 1, "train": 3}, 2).splitlines()[2]
  assert row.startswith("| forward_bf16 (failed rounds: ours 0, theirs 3) | 1 | 2.000 s | – | "
                        "**–** | – |") and row.endswith("| 2.10 GB | – | – |")


@pytest.mark.slow
def test_paired_mode_alternates_calls_between_two_live_children(tmp_path, monkeypatch):
  """--pairs's protocol with our network on both sides (no torch needed): each child is set
  up, says ready, makes exactly the calls asked for, one at a time in alternating order, and
  writes a record with those calls; a child that cannot start ends the round with an error
  record and its log, without hanging."""
  import vs_reference as vr
  monkeypatch.setenv("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")   # the children compile fast
  config = vr.smoke_config(config_lib.load_config(os.path.join(ROOT, "configs", "carla.py")))
  config_json = tmp_path / "config.json"
  config_json.write_text(config.to_json())
  kw = dict(cpus=[sorted(os.sched_getaffinity(0))[0]], tmp=str(tmp_path),
            config_json=str(config_json), repo=str(tmp_path), warmup=1,
            runs={"forward": 1, "train": 1}, batches={"forward": 1, "train": 2}, round_i=0)
  a = vr.make_job(config, "forward_f32", "ours", **kw)
  b = dict(a, out=str(tmp_path / "b.json"))        # a second "ours" in the theirs slot
  recs, pairs = vr.run_pairs({"ours": a, "theirs": b}, "theirs", 3, timeout=600)
  assert [p["first"] for p in pairs] == ["theirs", "ours", "theirs"]
  for side, key in (("ours", "ours_s"), ("theirs", "theirs_s")):
    rec = recs[side]
    assert "error" not in rec, rec
    assert rec["times_s"] == [p[key] for p in pairs]     # the calls the pairs timed, no more
    assert rec["peak_rss_gb"] > 0.1 and rec["affinity"] == kw["cpus"]
  s = vr.summarize("forward_f32", [recs["ours"]], [recs["theirs"]], pairs)
  assert s["per_pair_ratios"] == [p["ours_s"] / p["theirs_s"] for p in pairs]
  assert s["median_of_pair_ratios"] == pytest.approx(sorted(s["per_pair_ratios"])[1])
  row = vr.markdown([s], {"forward": 1, "train": 2}, 1).splitlines()[2]
  r = s["per_pair_ratios"]
  assert f"| **{s['median_of_pair_ratios']:.3f}** ({min(r):.3f}-{max(r):.3f}, 3) |" in row

  broken = dict(a, config_json=str(tmp_path / "nowhere" / "missing.json"),
                out=str(tmp_path / "c.json"))
  recs, pairs = vr.run_pairs({"ours": broken, "theirs": b}, "ours", 3, timeout=600)
  assert pairs == []
  assert "error" in recs["ours"] and "nowhere" in recs["ours"]["log_tail"]
  assert recs["theirs"]["error"] == "not started: the other side failed"


def test_child_env_gives_the_reference_the_allocator_asked_for(monkeypatch):
  """Ours inherits this process's allocator (cli.run's, host_malloc); theirs gets the system
  malloc unless --reference_malloc=tcmalloc; both get the thread counts."""
  import vs_reference as vr

  from sbevnet_jax import host_malloc
  lib = "/lib/libtcmalloc_minimal.so.4"
  monkeypatch.setenv("LD_PRELOAD", lib)
  monkeypatch.delenv("SBEVNET_MALLOC", raising=False)
  monkeypatch.setattr(host_malloc, "find_tcmalloc", lambda: lib)
  job = {"threads": 2, "side": "theirs", "malloc": "system"}
  assert "LD_PRELOAD" not in vr.child_env(job)
  assert vr.child_env(dict(job, malloc="tcmalloc"))["LD_PRELOAD"] == lib
  ours = vr.child_env(dict(job, side="ours", malloc=None))
  assert ours["LD_PRELOAD"] == lib and ours["OMP_NUM_THREADS"] == "2"
  monkeypatch.delenv("LD_PRELOAD")
  assert "LD_PRELOAD" not in vr.child_env(dict(job, side="ours", malloc=None))


def test_stages_call_times_each_stage_and_keeps_the_last_calls(monkeypatch):
  """The stages kind's call (vs_reference_child.timed_stages): every stage once per call, in
  order, each timed alone; the record keeps the stage times of the last n calls (the timed
  ones; the warm-up's are dropped). A clock reading k*k at its k-th reading makes the j-th
  timed interval 4j + 1 s, so every stage of every call has its own duration. The child itself
  runs in the torch smoke run above."""
  import itertools

  import vs_reference_child as child
  ticks = (k * k for k in itertools.count())
  monkeypatch.setattr(child.time, "perf_counter", lambda: float(next(ticks)))
  ran = []
  stages = {name: (lambda name=name: ran.append(name)) for name in ("a", "b", "c")}
  call, extra = child.timed_stages(stages)
  for _ in range(3):
    call()
  monkeypatch.undo()
  assert ran == ["a", "b", "c"] * 3
  # interval j (0-based, over calls x stages in order) lasts (2j + 1)^2 - (2j)^2 = 4j + 1
  assert extra(2)["stage_s"] == {"a": [13.0, 25.0], "b": [17.0, 29.0], "c": [21.0, 33.0]}
  assert list(extra(2)["stage_s"]) == ["a", "b", "c"]
  assert extra(3)["stage_s"]["a"] == [1.0, 13.0, 25.0]


def test_stage_summary_and_table_pair_the_same_call_of_each_side():
  import vs_reference as vr
  rec = lambda f, h: {"median_s": 1.0, "cpu_median_s": 1.0, "cpu_per_wall": 1.0,
                      "peak_rss_gb": 1.0, "rss_after_setup_gb": 1.0, "setup_s": 1.0,
                      "stage_s": {"feature_extraction": f, "bev_seg_head": h}}
  ours = [rec([1.0, 2.0, 4.0], [1.0, 1.0, 1.0])]
  theirs = [rec([2.0, 2.0, 2.0], [4.0, 2.0, 1.0])]
  pairs = [{"ours_s": 2.0, "theirs_s": 6.0}, {"ours_s": 3.0, "theirs_s": 4.0},
           {"ours_s": 5.0, "theirs_s": 3.0}]
  s = vr.summarize("stages_f32", ours, theirs, pairs)
  fe, head = s["stages"]["feature_extraction"], s["stages"]["bev_seg_head"]
  assert (fe["ours_s"], fe["theirs_s"], fe["ratio"]) == (2.0, 2.0, 1.0)
  assert fe["per_pair_ratios"] == [0.5, 1.0, 2.0] and fe["median_of_pair_ratios"] == 1.0
  assert head["per_pair_ratios"] == [0.25, 0.5, 1.0] and head["ratio"] == 0.5
  table = vr.markdown([s], {"forward": 1, "train": 3, "stages": 3}, 2)
  assert "| bev_seg_head | 1.000 s | 2.000 s | **0.500** | **0.500** (0.250-1.000, 3) |" in table
  # without pairs: medians only; a failed round is left out
  s = vr.summarize("stages_f32", ours + [{"error": "exit 1"}], theirs + [rec([9.0], [9.0])])
  assert s["stages"]["bev_seg_head"]["per_pair_ratios"] == []
  assert s["stages"]["bev_seg_head"]["ratio"] == 0.5
