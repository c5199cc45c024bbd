"""Subprocess body for tests/test_train_distributed.py: trains the fake model a few steps and
writes the final params of this process to OUT/params_<process>.npz.

Usage: python tests/train_worker.py OUT WORKDIR   (device count / processes come from the env:
XLA_FLAGS=--xla_force_host_platform_device_count=2, or JAX_COORDINATOR_ADDRESS /
JAX_NUM_PROCESSES / JAX_PROCESS_ID for one process per "host").
"""
import os
import sys

sys.path[:0] = [os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                os.path.dirname(os.path.abspath(__file__))]

import numpy as np  # noqa: E402

from sbevnet_jax import sharding, training  # noqa: E402


def main(out_dir, workdir):
  sharding.maybe_initialize_distributed()
  import fakes
  import jax
  c = fakes.fake_config()
  c.optim.num_epochs = 1
  c.optim.lr = 1e-3
  sources = (fakes.FakeSource(16), fakes.FakeSource(4, seed=1))
  res = training.train_and_evaluate(c, workdir, model=fakes.FakeSBEVNet(), sources=sources)
  state = res["state"]
  flat = {jax.tree_util.keystr(k): np.asarray(jax.device_get(v)) for k, v in
          jax.tree_util.tree_flatten_with_path({"params": state.params,
                                                "batch_stats": state.batch_stats})[0]}
  mesh = sharding.make_mesh()
  init = training.init_state(fakes.FakeSBEVNet(), c, sources[0][0], mesh,
                              training.make_optimizer(c))
  flat["__moved"] = np.float64(max(
      float(np.abs(np.asarray(jax.device_get(a)) - np.asarray(jax.device_get(b))).max())
      for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(init.params))))
  flat["__steps"] = np.int32(res["step"])
  flat["__devices"] = np.int32(jax.device_count())
  flat["__miou"] = np.float64(res["miou"])
  np.savez(os.path.join(out_dir, f"params_{jax.process_index()}.npz"), **flat)


if __name__ == "__main__":
  main(sys.argv[1], sys.argv[2])
