"""The batched rollout and the receding-horizon policy on hand-made envs and action sequences."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import State

T_CAP = 12


class LineEnv:
  """x' = x + a[0]; reward = x / 10; success once x >= 5; episode capped at T_CAP steps."""

  episode_length = T_CAP
  action_size = 1
  score_metric = "reward"

  def _state(self, x, step):
    x = jnp.asarray(x, jnp.float32)
    metrics = {"reward": x / 10.0, "success": (x >= 5.0).astype(jnp.float32), "x": x}
    return State(pipeline_state=x, obs={"x": x[None]}, reward=x / 10.0, done=step >= T_CAP,
                 metrics=metrics, info={"step": step})

  def reset(self, rng):
    del rng
    return self._state(0.0, jnp.int32(0))

  def reset_to_state(self, vec):
    return self._state(vec[0], jnp.int32(0))

  def state_vector(self, state):
    return state.pipeline_state[None]

  def step(self, state, action):
    return self._state(state.pipeline_state + action[0], state.info["step"] + 1)


class TablePolicy:
  """Plays a fixed [N, T] action table, one column per control step."""

  def __init__(self, table):
    self.table = jnp.asarray(table, jnp.float32)

  def init(self, env_state):
    return jnp.zeros((), jnp.int32)

  def act(self, params, t, env_state, key):
    return t + 1, self.table[:, t, None]


def _reference_metrics(table, n_steps):
  """Per-episode metrics recomputed in float64 numpy from the action table."""
  out = {k: [] for k in ("score", "success", "length", "smoothness", "jerk", "max_x")}
  for acts in np.asarray(table, np.float64):
    x, xs = 0.0, []
    for t in range(min(n_steps, T_CAP)):
      x += acts[t]
      xs.append(x)
    a = acts[:len(xs)]
    out["score"].append(max(xs) / 10)
    out["success"].append(max(xs) >= 5)
    out["length"].append(len(xs))
    out["smoothness"].append(np.mean(np.diff(a) ** 2))
    out["jerk"].append(np.mean((a[3:] - 3 * a[2:-1] + 3 * a[1:-2] - a[:-3]) ** 2))
    out["max_x"].append(max(xs))
  return {k: np.asarray(v) for k, v in out.items()}


def test_rollout_metrics_match_hand_computed_values():
  from dpjax import rollout
  rng = np.random.default_rng(0)
  table = np.stack([
      np.ones(20),                               # reaches x = 5 at step 5, then keeps going
      np.linspace(-1, 1, 20) ** 2,               # smooth, slow
      rng.uniform(-2, 2, 20),                    # jerky
      np.r_[np.full(3, 2.0), np.full(17, -1.0)],  # peaks early: score is the max, not the last
  ])
  res = jax.jit(lambda: rollout.rollout(LineEnv(), TablePolicy(table), None, jax.random.PRNGKey(0),
                                        len(table), n_steps=20))()
  ref = _reference_metrics(table, 20)
  np.testing.assert_allclose(res["score"], ref["score"], rtol=1e-5, atol=1e-6)
  np.testing.assert_array_equal(res["success"], ref["success"])
  np.testing.assert_array_equal(res["length"], ref["length"])  # frozen at the cap (12 < 20)
  np.testing.assert_allclose(res["smoothness"], ref["smoothness"], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(res["jerk"], ref["jerk"], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(res["max_x"], ref["max_x"], rtol=1e-6)
  summary = rollout.summarize(res)
  assert summary["success_rate"] == np.mean(ref["success"])
  np.testing.assert_allclose(summary["mean_score"], ref["score"].mean(), rtol=1e-5)


def test_recorded_trajectory_is_what_the_policy_saw_and_did():
  from dpjax import rollout
  table = np.tile(np.arange(1.0, 21.0), (2, 1))
  res = jax.jit(lambda: rollout.rollout(LineEnv(), TablePolicy(table), None, jax.random.PRNGKey(0),
                                        2, n_steps=15, record=True))()
  traj = res["trajectory"]
  x_before = np.concatenate([[0.0], np.cumsum(np.arange(1.0, 15.0))])  # obs at frame t
  x_before[T_CAP:] = x_before[T_CAP]  # finished episodes stay frozen where they ended
  np.testing.assert_allclose(traj["obs"]["x"][:, 0, 0], x_before[:15])
  np.testing.assert_allclose(traj["action"][:, 0, 0], np.arange(1.0, 16.0))
  np.testing.assert_array_equal(traj["alive"][:, 0], np.arange(15) < T_CAP)
  # success is flagged on the frame whose action first reaches x >= 5: 1+2+3 = 6 at frame 2.
  assert np.flatnonzero(traj["success"][:, 0])[0] == 2


def test_kept_states_are_the_first_episodes_recorded_states():
  """keep_states=k (what the eval CLI renders its strip and videos from) returns the recorded
  state vectors of the first k episodes and their final states, and leaves every per-episode
  metric as without it."""
  from dpjax import rollout
  table = np.stack([np.arange(1.0, 21.0), -np.ones(20), np.full(20, 0.5)])
  run = lambda **kw: jax.jit(lambda: rollout.rollout(
      LineEnv(), TablePolicy(table), None, jax.random.PRNGKey(0), 3, n_steps=15, **kw))()
  kept, rec, plain = run(keep_states=2), run(record=True), run()
  assert kept["kept_states"].shape == (15, 2, 1) and "trajectory" not in kept
  np.testing.assert_array_equal(kept["kept_states"], rec["trajectory"]["state"][:, :2])
  x_before = np.concatenate([[0.0], np.cumsum(-np.ones(14))])
  x_before[T_CAP:] = x_before[T_CAP]
  np.testing.assert_allclose(kept["kept_states"][:, 1, 0], x_before)
  # The states after the last step: the episodes end at the cap, x = the sum of T_CAP actions.
  np.testing.assert_allclose(kept["kept_final"][:, 0], table[:2, :T_CAP].sum(1))
  for k, v in plain.items():
    np.testing.assert_array_equal(kept[k], v)


def test_chunk_policy_executes_receding_horizon_from_the_current_observation():
  """Chunks start at index n_obs - 1 and are replanned every n_action steps (the reference rule)."""
  from dpjax.data.normalize import Normalizer
  from dpjax.policy import ChunkConfig, ChunkPolicy

  chunk_cfg = ChunkConfig(obs_keys=("x",), n_obs=2, n_action=3, horizon=8)
  class Probe(ChunkPolicy):
    def predict_chunk(self, params, cond, key):
      # chunk[k] = 100 * (newest observation) + k: identifies both the plan time and the index.
      newest = cond[:, -1:]
      return (100.0 * newest + jnp.arange(8.0)[None, :])[..., None]

  ident = Normalizer.fit({"obs": np.zeros((2, 1)), "action": np.zeros((2, 1))},
                         {"obs": "identity", "action": "identity"})
  policy = Probe(None, ident, chunk_cfg, action_dim=1)
  env = LineEnv()
  res = jax.jit(lambda: rollout_with(env, policy))()
  actions = np.asarray(res["trajectory"]["action"][:, 0, 0])
  xs = np.asarray(res["trajectory"]["obs"]["x"][:, 0, 0])
  for t in range(9):
    plan_t = (t // 3) * 3
    k = 1 + t - plan_t   # executed index: n_obs - 1 = 1, then 2, 3
    np.testing.assert_allclose(actions[t], 100.0 * xs[plan_t] + k, rtol=1e-6)


def _ensemble_probe(n_action=3, coef=0.01):
  """A chunk policy on LineEnv whose plan is a nonlinear function of the newest observation and
  the chunk index, wrapped in temporal ensembling."""
  from dpjax.data.normalize import Normalizer
  from dpjax.policy import ChunkConfig, ChunkPolicy, with_temporal_ensemble

  class Probe(ChunkPolicy):
    def predict_chunk(self, params, cond, key):
      newest = cond[:, -1:]
      return (0.7 * jnp.sin(3.0 * newest + jnp.arange(6.0)[None, :]) + 0.3)[..., None]

  ident = Normalizer.fit({"obs": np.zeros((2, 1)), "action": np.zeros((2, 1))},
                         {"obs": "identity", "action": "identity"})
  cfg = ChunkConfig(obs_keys=("x",), n_obs=2, n_action=n_action, horizon=6)
  return with_temporal_ensemble(Probe(None, ident, cfg, action_dim=1), coef)


def _act_reference(x0, coef, n_steps, k=5):
  """ACT's temporal ensembling as its authors wrote it, in float64: a table of every plan's
  actions by the step they are for; at step t the plans made at t-k+1 .. t are weighted
  exp(-coef * arange(n)) from the oldest, normalised."""
  plans = np.zeros((n_steps, n_steps + k))
  x, actions = float(x0), []
  for t in range(n_steps):
    plans[t, t:t + k] = 0.7 * np.sin(3.0 * x + np.arange(1, 6)) + 0.3  # chunk[1:6] from step t
    rows = plans[max(0, t - k + 1):t + 1, t]
    w = np.exp(-coef * np.arange(len(rows)))
    actions.append(float(np.sum(w / w.sum() * rows)))
    x += actions[-1]
  return np.asarray(actions)


def test_temporal_ensemble_matches_act_weighted_mean_of_overlapping_plans():
  """Every step plans a chunk; the executed action is ACT's weighted mean over the last
  horizon - n_obs + 1 plans of that step, fed back through the env (so an error compounds).
  Checked per episode against a float64 re-implementation, for ACT's coefficient, a strong one,
  zero (a plain mean) and a negative one (newer plans weigh more)."""
  from dpjax import rollout
  env, n = LineEnv(), 11
  starts = jnp.asarray([[0.0], [0.4], [-1.3]])
  for coef in (0.01, 0.5, 0.0, -0.3):
    pol = _ensemble_probe(coef=coef)
    res = jax.jit(lambda: rollout.rollout(env, pol, None, jax.random.PRNGKey(0), 3, n_steps=n,
                                          record=True, init_states=starts))()
    got = np.asarray(res["trajectory"]["action"][:, :, 0])
    for i, x0 in enumerate(np.asarray(starts[:, 0])):
      np.testing.assert_allclose(got[:, i], _act_reference(x0, coef, n), rtol=2e-5, atol=2e-6,
                                 err_msg=f"coef={coef}, episode {i}")


def test_temporal_ensemble_limits():
  """A huge coefficient executes the first plan open loop for its 5 actions (only the oldest
  plan counts); n_action plays no part in ensembling; a non-finite coefficient, or one so negative
  that the weights overflow, is refused."""
  import pytest
  from dpjax import rollout
  from dpjax.policy import with_temporal_ensemble
  env = LineEnv()
  run = lambda pol: np.asarray(jax.jit(lambda: rollout.rollout(
      env, pol, None, jax.random.PRNGKey(0), 1, n_steps=9, record=True))()[
          "trajectory"]["action"][:, 0, 0])
  oldest = run(_ensemble_probe(coef=80.0))
  np.testing.assert_allclose(oldest[:5], 0.7 * np.sin(np.arange(1, 6)) + 0.3, rtol=1e-6)
  np.testing.assert_array_equal(run(_ensemble_probe(n_action=1)), run(_ensemble_probe(n_action=5)))
  # Off again: the receding horizon's actions (replanned every n_action = 3 steps).
  plain = run(with_temporal_ensemble(_ensemble_probe(coef=0.5), None))
  np.testing.assert_allclose(plain[:3], 0.7 * np.sin(np.arange(1, 4)) + 0.3, rtol=1e-6)
  assert not np.allclose(plain, run(_ensemble_probe(coef=0.5)))
  with pytest.raises(ValueError, match="finite"):
    with_temporal_ensemble(_ensemble_probe(), float("nan"))
  # 5 plans: the newest weighs exp(20 * 4) at -20, still a float32; exp(21 * 4) is refused.
  assert np.all(np.isfinite(run(_ensemble_probe(coef=-20.0))))
  with pytest.raises(ValueError, match="overflows float32 weights over 5 plans"):
    with_temporal_ensemble(_ensemble_probe(), -21.0)


def rollout_with(env, policy):
  from dpjax import rollout
  return rollout.rollout(env, policy, None, jax.random.PRNGKey(0), 1, n_steps=9, record=True)


def test_evaluations_lower_one_program_however_the_parameters_are_placed():
  """Restored (one device), from a train state (replicated over the data mesh) or sliced out of
  a vmapped set (uncommitted): eval.on_one_device makes them one placement, so an evaluation of
  any of them lowers to the same program text, the compilation cache's key (it once compiled
  the in-loop evaluation of a vmapped set again, 9 s on 2 CPU cores)."""
  from jax.sharding import Mesh, NamedSharding, PartitionSpec
  from dpjax.eval import on_one_device
  params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(3)}
  mesh = Mesh(np.array(jax.devices()[:1]), ("data",))
  placed = {
      "uncommitted": jax.tree.map(lambda x: jnp.stack([x, x])[1], params),
      "one device": jax.device_put(params, jax.devices()[0]),
      "replicated": jax.device_put(params, NamedSharding(mesh, PartitionSpec())),
  }
  fn = jax.jit(lambda p, x: jnp.tanh(x @ p["w"] + p["b"]))
  x = jnp.ones((4, 2))
  texts = {k: fn.lower(p, x).as_text() for k, p in placed.items()}
  assert len(set(texts.values())) > 1  # the placements do change the program text
  texts = {k: fn.lower(on_one_device(p), x).as_text() for k, p in placed.items()}
  assert len(set(texts.values())) == 1, sorted(texts)
  for p in placed.values():
    moved = on_one_device(p)
    for a, b in zip(jax.tree.leaves(moved), jax.tree.leaves(params)):
      assert isinstance(a.sharding, jax.sharding.SingleDeviceSharding)
      np.testing.assert_array_equal(a, b)
