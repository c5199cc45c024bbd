"""host_malloc: which allocator an entry point's process gets, and the one re-execution."""
import os
import subprocess
import sys

import pytest
from helpers import ROOT

from sbevnet_jax import host_malloc

PROBE = """
import os, sys
from absl import flags
from sbevnet_jax import cli, host_malloc
def main(argv):
  print("allocator", host_malloc.allocator(), "argv", argv[1:],
        "mark", os.environ.get(host_malloc.REEXEC_MARK),
        "released", host_malloc.allocator() != "tcmalloc" or host_malloc.release_freed_heap())
cli.run(main, flags.FlagValues(), "probe")
"""


def test_preload_env_puts_tcmalloc_first_and_keeps_other_preloads(monkeypatch):
  monkeypatch.setattr(sys, "platform", "linux")
  env = {"LD_PRELOAD": "/opt/libfoo.so /old/libtcmalloc.so.4", "HOME": "/h"}
  out = host_malloc.preload_env(env, lib="/usr/lib/libtcmalloc_minimal.so.4")
  assert out["LD_PRELOAD"] == "/usr/lib/libtcmalloc_minimal.so.4 /opt/libfoo.so"
  assert out["HOME"] == "/h" and env["LD_PRELOAD"] == "/opt/libfoo.so /old/libtcmalloc.so.4"
  assert host_malloc.preload_env(dict(env, SBEVNET_MALLOC="system"), lib="/x.so") is None
  monkeypatch.setattr(host_malloc, "find_tcmalloc", lambda: None)
  assert host_malloc.preload_env(env) is None                  # not installed: nothing changes
  monkeypatch.setattr(sys, "platform", "darwin")
  assert host_malloc.preload_env(env, lib="/x.so") is None


def test_system_env_takes_tcmalloc_out():
  assert host_malloc.system_env({"LD_PRELOAD": "/a/libtcmalloc.so.4:/b/libc2.so"}) == \
      {"LD_PRELOAD": "/b/libc2.so"}
  assert host_malloc.system_env({"LD_PRELOAD": "/a/libtcmalloc_minimal.so.4", "X": "1"}) == \
      {"X": "1"}


def test_reexec_replaces_the_process_once_with_tcmalloc(monkeypatch):
  calls = []
  monkeypatch.setattr(os, "execve", lambda *a: calls.append(a))
  monkeypatch.setattr(host_malloc, "find_tcmalloc", lambda: "/lib/libtcmalloc_minimal.so.4")
  monkeypatch.setattr(host_malloc, "allocator", lambda: "system")
  monkeypatch.setattr(sys, "platform", "linux")
  monkeypatch.setattr(sys, "orig_argv", ["python3", "-m", "tool", "--flag=1"])
  for var in ("SBEVNET_MALLOC", host_malloc.REEXEC_MARK, "LD_PRELOAD"):
    monkeypatch.delenv(var, raising=False)
  host_malloc.reexec_with_tcmalloc()
  (exe, argv, env), = calls
  assert exe == sys.executable and argv == [sys.executable, "-m", "tool", "--flag=1"]
  assert env["LD_PRELOAD"] == "/lib/libtcmalloc_minimal.so.4"
  assert env[host_malloc.REEXEC_MARK] == "1"
  # never twice, never against the user's choice, never when it is already loaded
  monkeypatch.setenv(host_malloc.REEXEC_MARK, "1")
  host_malloc.reexec_with_tcmalloc()
  monkeypatch.delenv(host_malloc.REEXEC_MARK)
  monkeypatch.setenv("SBEVNET_MALLOC", "system")
  host_malloc.reexec_with_tcmalloc()
  monkeypatch.delenv("SBEVNET_MALLOC")
  monkeypatch.setattr(host_malloc, "allocator", lambda: "tcmalloc")
  host_malloc.reexec_with_tcmalloc()
  assert len(calls) == 1


def test_allocator_reads_this_process_mappings(tmp_path):
  maps = open("/proc/self/maps").read() if os.path.exists("/proc/self/maps") else ""
  assert host_malloc.allocator() == ("tcmalloc" if "tcmalloc" in maps else "system")
  line = "7f00-7f10 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/{}\n"
  with_tc, without = tmp_path / "with", tmp_path / "without"
  with_tc.write_text(line.format("libc.so.6") + line.format("libtcmalloc_minimal.so.4.5.10"))
  without.write_text(line.format("libc.so.6") + line.format("libm.so.6"))
  assert host_malloc.allocator(str(with_tc)) == "tcmalloc"
  assert host_malloc.allocator(str(without)) == "system"
  assert host_malloc.allocator(str(tmp_path / "absent")) == "system"   # not Linux


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="LD_PRELOAD is Linux's")
def test_an_entry_point_runs_under_tcmalloc_exactly_when_it_is_installed(tmp_path):
  """A real process through cli.run: tcmalloc when installed (re-executed once, flags kept),
  the system allocator otherwise or with SBEVNET_MALLOC=system."""
  script = tmp_path / "probe.py"
  script.write_text(PROBE)
  env = host_malloc.system_env(dict(os.environ, PYTHONPATH=ROOT))
  env.pop(host_malloc.REEXEC_MARK, None)
  env.pop("SBEVNET_MALLOC", None)
  run = lambda e: subprocess.run([sys.executable, str(script), "--verbose"], env=e, cwd=ROOT,
                                 capture_output=True, text=True, timeout=120)
  out = run(env)
  assert out.returncode == 0, out.stderr
  if host_malloc.find_tcmalloc():
    assert out.stdout.split() == ["allocator", "tcmalloc", "argv", "[]", "mark", "1",
                                  "released", "True"]   # tcmalloc's own release was found
  else:
    assert out.stdout.split() == ["allocator", "system", "argv", "[]", "mark", "None",
                                  "released", "True"]
  out = run(dict(env, SBEVNET_MALLOC="system"))
  assert out.stdout.split()[:2] == ["allocator", "system"], out.stderr
