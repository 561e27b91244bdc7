"""Registry behaviour and an interface smoke test of every registered env."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from conftest import env_jit


def test_pusht_is_registered_and_make_builds_it():
  assert "pusht" in envs.registered()
  env = envs.make("pusht")
  assert isinstance(env, envs.Env)
  cfg = envs.default_config("pusht")
  assert dataclasses.is_dataclass(cfg)
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.episode_length = 3


def test_importing_envs_prints_nothing():
  # mujoco-mjx prints two "Failed to import warp" lines when NVIDIA Warp is absent (the CPU
  # machines); envs swallows exactly those, so logs hold only dpjax's own lines.
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  r = subprocess.run([sys.executable, "-c",
                      "import envs, mujoco.mjx.warp as w; print(w.WARP_INSTALLED)"],
                     capture_output=True, text=True, cwd=root, timeout=120,
                     env=dict(os.environ, PYTHONPATH=root))
  assert r.returncode == 0, r.stderr
  assert r.stdout in ("False\n", "True\n"), r.stdout  # only the script's own line


def test_unknown_env_lists_registered_names():
  with pytest.raises(ValueError) as e:
    envs.make("no_such_env")
  assert "no_such_env" in str(e.value) and "pusht" in str(e.value)
  with pytest.raises(ValueError):
    envs.default_config("no_such_env")


def test_unknown_config_key_is_named():
  with pytest.raises(ValueError) as e:
    envs.make("pusht", episode_lenght=10)
  assert "episode_lenght" in str(e.value)


def test_overrides_are_applied():
  env = envs.make("pusht", episode_length=7, image_obs=True, render_size=32)
  assert env.episode_length == 7
  assert env.observation_shapes["image"] == (32, 32, 3)
  assert envs.default_config("pusht").episode_length == 300  # defaults untouched


def test_register_custom_factory():
  @dataclasses.dataclass(frozen=True)
  class Cfg:
    x: int = 1  # a test value

  built = []
  envs.register("_test_dummy", lambda c: built.append(c) or c, default_config=Cfg)
  try:
    assert "_test_dummy" in envs.registered()
    assert envs.make("_test_dummy", x=5).x == 5 and built[-1] == Cfg(5)
    with pytest.raises(ValueError, match="y"):
      envs.make("_test_dummy", y=2)
  finally:
    from envs import registry
    registry._FACTORIES.pop("_test_dummy")
    registry._DEFAULTS.pop("_test_dummy")


SMOKE_STEPS = 3


@pytest.mark.parametrize("name", envs.registered())
def test_smoke_batched_episode(name):
  """jit + vmap reset and step over a batch of 2 with the env's default config: shapes,
  finiteness, and done at the step cap. MJX envs cost ~1 s per step and ~20 s per compile on 2
  CPU cores, so SMOKE_STEPS steps run from reset, then the episode's last step from a state
  whose step counter is one short of the cap. reset and step are compiled the way the env
  tests compile them (conftest.env_jit of vmap(.) at batch 2, default config), so the test run's
  compilation cache (tests/conftest.py) hands the programs on instead of compiling them again."""
  env = envs.make(name)
  batch, n = 2, env.episode_length
  lo, hi = np.asarray(env.action_low), np.asarray(env.action_high)
  assert lo.shape == hi.shape == (env.action_size,)
  assert env.control_dt > 0 and isinstance(env.score_metric, str) and n > SMOKE_STEPS
  reset, step = env_jit(jax.vmap(env.reset)), env_jit(jax.vmap(env.step))

  def check(st):
    assert set(st.obs) == set(env.observation_shapes)
    for k, shape in env.observation_shapes.items():
      assert st.obs[k].shape == (batch,) + tuple(shape), k
      assert np.all(np.isfinite(np.asarray(st.obs[k], np.float32))), k
    assert st.reward.shape == (batch,) and st.done.shape == (batch,)
    for v in st.metrics.values():
      assert v.shape == (batch,) and np.all(np.isfinite(v))
    assert np.all(np.isfinite(np.asarray(jax.vmap(env.state_vector)(st))))

  key_reset, key_act = jax.random.split(jax.random.PRNGKey(0))
  s = s0 = reset(jax.random.split(key_reset, batch))
  check(s0)
  assert not np.any(s0.done)
  early = getattr(env.config, "terminate_on_success", False) or getattr(env, "terminates_early", False)
  for k in jax.random.split(key_act, SMOKE_STEPS):
    a = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
    s = step(s, a)
    check(s)
    assert not np.any(s.done) or early
  np.testing.assert_array_equal(np.asarray(s.info["step"]), SMOKE_STEPS)
  # The step cap: the step from counter n - 1 ends the episode, and it stays ended.
  s = s.replace(info=dict(s.info, step=jnp.full((batch,), n - 1, jnp.int32)))
  for t in (n, n + 1):
    s = step(s, a)
    check(s)
    assert np.all(np.asarray(s.done)), t
    np.testing.assert_array_equal(np.asarray(s.info["step"]), t)
  img = jax.jit(env.render)(jax.tree.map(lambda x: x[0], s))
  assert img.dtype == jnp.uint8 and img.ndim == 3 and img.shape[-1] == 3
