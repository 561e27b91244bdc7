"""Shared fixtures: tiny synthetic datasets and a tiny model configuration."""
from __future__ import annotations

import os
import shutil
import sys
import tempfile

import numpy as np
import pytest

# One XLA:CPU thread per test process (set before jax is imported). The suite runs as two pytest
# workers on the 2-core CI machine (README: pytest -n 2); with XLA's default thread pools each
# worker would oversubscribe the cores, and MJX programs were seen to stall for many minutes
# with every thread waiting (a 64-episode hand rollout: stalled past 15 min, 15 s with these
# flags). Every token must be a --flag: XLA ignores all flags after a bare token (the JAX FAQ's
# "intra_op_parallelism_threads=1" was one, and it dropped any flag a test appended after it).
_XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false"
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _XLA_ONE_THREAD).strip()

# One persistent XLA compilation cache per test run, shared by both workers and by the
# subprocesses tests start (they inherit the environment). Many tests compile the same program
# again (a resumed run and its uninterrupted twin, one config trained from three dataset formats,
# the eval CLI and the in-process Evaluator): on 2 CPU cores compiling dominates, and a second
# compile of identical HLO loads from the cache. The directory is fresh for each run (keyed by
# xdist's run id, else the process id) and removed at the end, so no run depends on another.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  _run_id = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
  os.environ["JAX_COMPILATION_CACHE_DIR"] = os.path.join(
      tempfile.gettempdir(), f"dpjax_tests_jax_cache_{_run_id}")
  os.environ["DPJAX_TESTS_OWN_JAX_CACHE"] = "1"

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
  sys.path.insert(0, ROOT)


def env_jit(fn):
  """`jit(fn)` for a program that steps MJX envs in a test, compiled so that every test file
  running the same program shares one compile through the run's compilation cache.

  The HLO jax emits for a program depends on what the process traced before it: jitted helpers
  it calls (jnp.clip, jnp.where, ...) are emitted as one shared function or as several depending
  on jax's tracing caches, which renumbers the module's functions and so changes its cache key.
  The arm's step, traced by test_env_registry.py's smoke test and again after test_arm_robot.py's
  IK test in the same worker, missed the cache under two keys and compiled twice (~50 s each). So
  the program is traced from cleared tracing caches and compiled ahead of time (a compiled
  program does not depend on those caches, so clearing them for the next one costs it nothing),
  once per argument signature, with `dpjax.xla_cpu`'s options as dpjax compiles env programs.
  (Compiling these at LLVM -O0 instead was measured too: the arm step compiled 10% faster and ran
  4x slower, so the tests keep the default level.)"""
  import jax
  from dpjax import xla_cpu
  options = xla_cpu.compiler_options()
  compiled = {}

  def call(*args):
    leaves, tree = jax.tree.flatten(args)
    sig = (tree, tuple(jax.typeof(x) for x in leaves))
    if sig not in compiled:
      jax.clear_caches()
      compiled[sig] = jax.jit(fn, compiler_options=options).lower(*args).compile()
    return compiled[sig](*args)

  return call


# The tests' U-Net: one level (no down- or upsampling; those are tested in tests/nets against
# references). Its programs compile in about half the time of a two-level (16, 32) net's: on 2
# CPU cores the train state's init 10.4 s against 22.7 s, the train step 9.0 s against 19.4 s.
TINY_NET = dict(down_dims=(16,), kernel_size=3, n_groups=4, step_embed_dim=16)
# The same net as command-line flags, for the CLI, grid and scaling tests.
TINY_NET_FLAGS = [f"--{k}=" + (",".join(map(str, v)) if isinstance(v, tuple) else str(v))
                  for k, v in TINY_NET.items()]


def tiny_config(**kw):
  from dpjax.config import TrainConfig
  base = dict(obs_keys=("state",), n_obs=2, n_action=4, horizon=8, **TINY_NET,
              batch_size=32, num_steps=6, warmup_steps=2, log_every=3, ckpt_every=3, val_every=0,
              val_ratio=0.0, num_train_timesteps=20, num_inference_steps=5)
  base.update(kw)
  return TrainConfig(**base)


def write_bimodal(path, n_episodes=40, length=12, seed=0):
  """One observation, two valid action chunks: half the episodes act +a, half -a, every frame."""
  from dpjax.data import EpisodeStore
  eps = []
  for i in range(n_episodes):
    sign = 1.0 if i % 2 == 0 else -1.0
    # The observation carries no information about the mode: it is constant (min == max, which
    # the normaliser must also survive).
    obs = np.tile([0.3, -0.2], (length, 1))
    act = np.tile(sign * np.array([0.8, 0.5]), (length, 1))
    eps.append({"obs/state": obs.astype(np.float32), "action": act.astype(np.float32)})
  store = EpisodeStore.from_episodes(eps, {"env": "synthetic_bimodal", "seed": seed})
  store.save(str(path))
  return str(path)


def write_random(path, n_episodes=8, length=20, obs_dim=3, act_dim=2, seed=0):
  from dpjax.data import EpisodeStore
  rng = np.random.default_rng(seed)
  eps = [{"obs/state": rng.standard_normal((length, obs_dim)).astype(np.float32),
          "action": rng.standard_normal((length, act_dim)).astype(np.float32)}
         for _ in range(n_episodes)]
  EpisodeStore.from_episodes(eps, {"env": "synthetic"}).save(str(path))
  return str(path)


@pytest.fixture
def random_dataset(tmp_path):
  return write_random(tmp_path / "data")


# The slowest files first (longest first, as measured on 2 cores): `pytest -n 2 --dist loadfile`
# hands files to the workers in collection order, so a slow file collected last would run alone
# at the end while the other worker idles. test_env_registry.py also compiles the arm's reset and
# step first, which the arm test files then load from the run's compilation cache.
_SLOW_FIRST = ("test_env_registry.py", "test_train.py", "test_arm_robot.py", "test_image_policy.py",
               "test_hand.py", "test_grid.py", "test_arm_tasks.py", "test_pusht_e2e.py",
               "test_seeds.py", "test_formats.py", "test_pusht_env.py", "test_pusht_expert.py",
               "test_sweep_report.py", "test_arm_camera.py")


def pytest_collection_modifyitems(config, items):
  rank = {name: i for i, name in enumerate(_SLOW_FIRST)}
  items.sort(key=lambda item: rank.get(os.path.basename(str(item.fspath)), len(rank)))


def pytest_sessionfinish(session, exitstatus):
  # The controller (or a run without xdist) removes the cache it created; workers leave it.
  if os.environ.get("DPJAX_TESTS_OWN_JAX_CACHE") and not os.environ.get("PYTEST_XDIST_WORKER"):
    shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


def pytest_configure(config):
  # pytest-xdist (3.6+) reorders the files by their number of tests unless told not to, which
  # would undo _SLOW_FIRST.
  if hasattr(config.option, "loadscopereorder"):
    config.option.loadscopereorder = False
