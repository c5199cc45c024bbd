"""Data parallelism: 2 devices in one process and 2 processes (one CPU device each, on
loopback) end with the same parameters as 1 device on the same global batches.

Each configuration runs in fresh subprocesses (the device count is fixed when jax starts).
"""
import os
import subprocess
import sys

import helpers
import numpy as np
import pytest

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train_worker.py")


def _launch(out_dir, workdir, env):
  os.makedirs(out_dir, exist_ok=True)
  return subprocess.Popen([sys.executable, WORKER, str(out_dir), str(workdir)], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait(procs, timeout=240):
  for p in procs:
    out, _ = p.communicate(timeout=timeout)
    assert p.returncode == 0, out[-3000:]


def _load(path):
  with np.load(path) as z:
    return {k: z[k] for k in z.files}


def _assert_close(a, b):
  assert set(a) == set(b)
  for k in a:
    if not k.startswith("__"):
      # Same math, different reduction order across devices: float32 rounding only.
      np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)


@pytest.mark.slow
def test_two_devices_and_two_processes_match_one_device(tmp_path):
  single = _launch(tmp_path / "single", tmp_path / "w_single", helpers.child_env())
  double = _launch(tmp_path / "double", tmp_path / "w_double",
                   helpers.child_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"))
  _wait([single, double])
  port = helpers.free_port()
  procs = [_launch(tmp_path / "procs", tmp_path / "w_procs",
                   helpers.child_env(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                     JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(i)))
           for i in range(2)]
  _wait(procs)
  one = _load(tmp_path / "single" / "params_0.npz")
  two = _load(tmp_path / "double" / "params_0.npz")
  p0, p1 = (_load(tmp_path / "procs" / f"params_{i}.npz") for i in range(2))
  assert int(one["__devices"]) == 1 and int(two["__devices"]) == 2 and int(p0["__devices"]) == 2
  _assert_close(one, two)
  _assert_close(one, p0)
  _assert_close(p0, p1)
  assert abs(float(one["__miou"]) - float(p0["__miou"])) < 1e-6
  # Four steps really moved the parameters (the comparison is not between initial states),
  # and the two processes wrote one shared checkpoint.
  assert int(one["__steps"]) == int(p0["__steps"]) == 4
  assert float(one["__moved"]) > 1e-3
  assert os.path.exists(tmp_path / "w_procs" / "checkpoints" / "4" / "commit_success.txt") or \
      os.path.exists(tmp_path / "w_procs" / "checkpoints" / "4" / "_CHECKPOINT_METADATA")
