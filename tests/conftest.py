"""One XLA compilation cache for the whole test session.

Most of the suite's time is XLA compiling the same tiny programs again: every training run of
a test builds the same train step, every evaluation the same forward. JAX's persistent
compilation cache, in a directory shared by this session's xdist workers and by the
subprocesses the CLI tests start (it is set through the environment, before jax is imported),
compiles each distinct program once. A cache hit gives the same executable, so no result can
change; the directory is new for every session, so no test sees another session's programs.
(Without a size limit JAX writes entries unlocked: a worker reading an entry while the other
writes it gets JAX's "Error reading persistent compilation cache entry" warning and compiles
the program itself, never a wrong executable. A limit would need the `filelock` package.)
"""
import os
import shutil
import tempfile

# The first process to load this file (pytest's controller, before it starts the xdist workers,
# which inherit its environment) makes the directory and is the one that removes it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="sbevnet-jax-test-xla-cache-")
  os.environ["SBEVNET_TEST_CACHE_OWNER"] = str(os.getpid())
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


def pytest_unconfigure(config):
  if os.environ.get("SBEVNET_TEST_CACHE_OWNER") == str(os.getpid()):
    shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


import logging  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _keep_log_levels():
  """A tool run in-process may set absl's verbosity (its logger's level) for the rest of the
  process; later tests that read log records (caplog) must not depend on which tool ran before
  them in the same worker, so every test ends with the levels it started with."""
  loggers = [logging.getLogger(), logging.getLogger("absl")]
  levels = [lg.level for lg in loggers]
  yield
  for lg, level in zip(loggers, levels):
    lg.setLevel(level)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
  """An uninterrupted run of the fake model (`fakes.fake_train_config`), the reference the
  fault and preemption tests compare interrupted runs with."""
  import fakes
  return fakes.train_fake(fakes.fake_train_config(), tmp_path_factory.mktemp("straight") / "run")
