"""Registry behaviour and an interface smoke test of every registered env."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs


def test_pusht_is_registered_and_make_builds_it():
  assert "pusht" in envs.registered()
  env = envs.make("pusht")
  assert isinstance(env, envs.Env)
  cfg = envs.default_config("pusht")
  assert dataclasses.is_dataclass(cfg)
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.episode_length = 3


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
  """jit + vmap reset/step over a batch of 2 for a whole (shortened) episode: shapes,
  finiteness, done. Episodes are cut to SMOKE_STEPS: MJX envs cost ~1 s per step on 2 CPU cores."""
  env = envs.make(name, episode_length=min(envs.default_config(name).episode_length, SMOKE_STEPS))
  batch, n = 2, env.episode_length
  lo, hi = np.asarray(env.action_low), np.asarray(env.action_high)
  assert lo.shape == hi.shape == (env.action_size,)
  assert env.control_dt > 0 and isinstance(env.score_metric, str)

  @jax.jit
  def run(key):
    s0 = jax.vmap(env.reset)(jax.random.split(key, batch))

    def body(s, k):
      a = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
      s = jax.vmap(env.step)(s, a)
      return s, (s.done, s.reward, s.metrics[env.score_metric])

    s, (done, reward, score) = jax.lax.scan(body, s0, jax.random.split(key, n))
    return s0, s, done, reward, score

  s0, s, done, reward, score = run(jax.random.PRNGKey(0))
  for st in (s0, s):
    assert set(st.obs) == set(env.observation_shapes)
    for k, shape in env.observation_shapes.items():
      assert st.obs[k].shape == (batch,) + tuple(shape), k
      assert np.all(np.isfinite(np.asarray(st.obs[k], np.float32))), k
    assert st.reward.shape == (batch,) and st.done.shape == (batch,)
    for v in st.metrics.values():
      assert v.shape == (batch,) and np.all(np.isfinite(v))
    assert np.all(np.isfinite(np.asarray(jax.vmap(env.state_vector)(st))))
  assert not np.any(s0.done)
  done = np.asarray(done)
  early = getattr(env.config, "terminate_on_success", False) or getattr(env, "terminates_early", False)
  assert not np.any(done[: n - 1]) or early
  assert np.all(np.diff(done.astype(np.int32), axis=0) >= 0)  # once done, done for good
  assert np.all(done[n - 1])
  np.testing.assert_array_equal(np.asarray(s.info["step"]), n)
  np.testing.assert_array_equal(np.asarray(reward[-1]), np.asarray(s.reward))
  img = jax.jit(env.render)(jax.tree.map(lambda x: x[0], s))
  assert img.dtype == jnp.uint8 and img.ndim == 3 and img.shape[-1] == 3
