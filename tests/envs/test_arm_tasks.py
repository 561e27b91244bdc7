"""The arm tasks (envs/arm/block_push.py, envs/arm/pick_place.py) and their scripted experts.

MJX on the shared 2-core CPU costs seconds per arm control step and ~30 s per compile, so the
MJX env is exercised through ONE compiled reset_to_state and ONE compiled step (batch 2) per
task, shared by the module's tests (shapes, finiteness, metrics on hand-made
states, and agreement with the MuJoCo C twin over a few steps). Expert success and mode shares
run on the twin (envs/arm/native.py: same model, controller and reset states, MuJoCo C physics),
where 16-32 whole episodes take seconds. The gripper holding a cube through a lift is covered by
tests/envs/test_arm_robot.py::test_grasp_lift_and_drop.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from conftest import env_jit
from envs import experts
from envs.arm import common, native

B = 2    # MJX batch (reset_to_state and step)


def _tcp(env, data):
  return np.asarray(data.site_xpos[:, env.robot.tcp_site])


@pytest.fixture(scope="module")
def push():
  env = envs.make("arm_block_push")
  return dict(env=env, rts=env_jit(jax.vmap(env.reset_to_state)),
              step=env_jit(jax.vmap(env.step)), runner=native.NativeRunner(env))


@pytest.fixture(scope="module")
def pick():
  env = envs.make("arm_pick_place")
  return dict(env=env, rts=env_jit(jax.vmap(env.reset_to_state)),
              step=env_jit(jax.vmap(env.step)), runner=native.NativeRunner(env))


def _rts(rts, vecs):
  """reset_to_state of 2 * B vectors through the batch-B compiled function."""
  parts = [rts(jnp.asarray(vecs[i:i + B])) for i in range(0, len(vecs), B)]
  return jax.tree.map(lambda *x: jnp.concatenate(x), *parts)


def _check_twin(data, ds, tcp, tcp_native):
  """MJX env vs the MuJoCo C twin after the same actions: the controller's joint targets agree
  tightly (the IK is deterministic kinematics); the TCP mid-motion (targets 3 cm apart per step)
  within 1 cm (float32 MJX vs float64 MuJoCo C dynamics differ by a few mm in transit)."""
  np.testing.assert_allclose(np.asarray(data.ctrl), np.stack([d.ctrl for d in ds]), atol=2e-3)
  np.testing.assert_allclose(tcp, tcp_native, atol=1e-2)


def _blocks(env, a_xy, a_yaw, b_xy, b_yaw):
  h = env.config.block_half
  return np.concatenate([np.asarray(common.cube_qpos(a_xy, a_yaw, h)),
                         np.asarray(common.cube_qpos(b_xy, b_yaw, h))])


def _push_states(env):
  """Hand-made block-push states: [none in a zone, one, both in different zones, both in one]."""
  z0, z1 = env.zones
  mid = np.array([0.5, 0.0])
  off = np.array([0.0, 0.03])
  layouts = [(mid + [-0.08, 0], mid + [0.08, 0]),          # none
             (z1 + [0.02, 0.02], mid),                     # block_a in zone 1 -> p1 only
             (z1 + [0.0, -0.03], z0 + [0.03, 0.0]),        # a in zone 1, b in zone 0 -> p2
             (z0 - off, z0 + off)]                         # both in zone 0 -> p1, not p2
  return np.stack([env.make_state_vector(_blocks(env, a, 0.3, b, -0.2)) for a, b in layouts])


# ---- registry and interface --------------------------------------------------------------
def test_registered_with_experts():
  for name in ("arm_block_push", "arm_pick_place"):
    assert name in envs.registered()
    assert "scripted" in experts.experts_for(name)
  cfg = envs.default_config("arm_block_push")
  assert cfg.episode_length == 200 and envs.default_config("arm_pick_place").episode_length == 100
  env = envs.make("arm_pick_place", episode_length=7)
  assert env.episode_length == 7 and env.action_size == 5 and env.score_metric == "reward"


def test_reset_vector_distribution():
  """reset_vector (= state_vector(reset(rng)), no MJX): blocks apart, in the table's middle,
  at rest; pick-place pads far enough from the cube."""
  env = envs.make("arm_block_push")
  v = np.asarray(jax.jit(jax.vmap(env.reset_vector))(jax.random.split(jax.random.PRNGKey(0), 64)))
  q = v[:, 9:23].reshape(64, 2, 7)
  sep = np.linalg.norm(q[:, 0, :2] - q[:, 1, :2], axis=-1)
  assert sep.min() >= 0.14 - 1e-5 and sep.max() <= 0.18 + 1e-5
  assert np.all(np.abs(q[..., 2] - env.config.block_half) < 1e-6)
  assert np.all(np.abs(np.linalg.norm(q[..., 3:], axis=-1) - 1) < 1e-5)
  near_a = q[:, 0, 0] < q[:, 1, 0]
  assert 0.25 < near_a.mean() < 0.75           # either block can be the nearer one
  env = envs.make("arm_pick_place")
  v = np.asarray(jax.jit(jax.vmap(env.reset_vector))(jax.random.split(jax.random.PRNGKey(1), 64)))
  cube, pad = v[:, 9:11], v[:, -2:]
  assert np.linalg.norm(cube - pad, axis=-1).min() >= env.config.min_separation - 1e-5


def test_block_push_mjx_shapes_metrics_and_twin(push):
  env, runner = push["env"], push["runner"]
  vecs = _push_states(env)
  s = _rts(push["rts"], vecs)
  # Metrics on the hand-made states.
  np.testing.assert_array_equal(np.asarray(s.metrics["p1"]), [0, 1, 1, 1])
  np.testing.assert_array_equal(np.asarray(s.metrics["p2"]), [0, 0, 1, 0])
  np.testing.assert_array_equal(np.asarray(s.reward), [0, 0.5, 1, 0.5])
  np.testing.assert_allclose(np.asarray(jax.vmap(env.state_vector)(s)), vecs, atol=1e-6)
  for k, shape in env.observation_shapes.items():
    assert s.obs[k].shape == (2 * B,) + shape
  np.testing.assert_allclose(np.asarray(s.obs["blocks"])[2, :2], vecs[2, 9:11], atol=1e-6)
  # A few MJX steps from the first two states (pusher going down beside block_a) vs the twin.
  s2 = jax.tree.map(lambda x: x[:B], s)
  xy_a = vecs[:B, 9:11]
  ds = [runner.load(v) for v in vecs[:B]]
  for t in range(3):
    a = np.concatenate([xy_a + [-0.06, 0.0], np.full((B, 1), 0.12 - 0.03 * t)], -1)
    s2 = push["step"](s2, jnp.asarray(a, jnp.float32))
    for d, ai in zip(ds, a):
      runner.apply(d, ai)
  for k, shape in env.observation_shapes.items():
    assert s2.obs[k].shape == (B,) + shape and np.isfinite(np.asarray(s2.obs[k])).all()
  np.testing.assert_array_equal(np.asarray(s2.info["step"]), 3)
  assert not np.any(np.asarray(s2.done))
  tcp = _tcp(env, s2.pipeline_state)
  tcp_native = np.stack([d.site_xpos[env.robot.tcp_site] for d in ds])
  assert np.all(tcp[:, 2] < 0.09), tcp                       # it went down
  _check_twin(s2.pipeline_state, ds, tcp, tcp_native)
  np.testing.assert_allclose(np.asarray(s2.pipeline_state.qpos[:, 9:23]),
                             np.stack([d.qpos[9:23] for d in ds]), atol=2e-3)
  img = np.asarray(jax.jit(env.render)(jax.tree.map(lambda x: x[0], s2)))
  assert img.shape == (96, 96, 3) and img.dtype == np.uint8
  assert np.any(np.all(img == [215, 50, 50], -1)) and np.any(np.all(img == [50, 75, 215], -1))


def test_block_push_rollout_modes_from_entry_metrics(push):
  """The mode of a rollout (which block reached which zone first) is recovered from the episode
  maxima of the step-stamped entry metrics, as the batched rollout keeps them."""
  env = push["env"]
  s = _rts(push["rts"], _push_states(env))   # layouts: none / a in z1 / a z1 + b z0 / both z0
  met = jax.jit(jax.vmap(env._metrics))
  data = s.pipeline_state

  def frame(layout, step):
    one = jax.tree.map(lambda x: x[layout:layout + 1], data)
    return {k: float(v[0]) for k, v in met(one, jnp.asarray([step], jnp.int32)).items()}

  episodes = [[frame(1, 4), frame(2, 8)],     # a -> zone 1 first, then b -> zone 0: mode 1, p2
              [frame(0, 3), frame(3, 6)],     # both into zone 0 at once: a first (tie), mode 0
              [frame(0, 2), frame(0, 9)]]     # nothing entered: -1
  result = {f"max_{k}": np.array([max(f[k] for f in ep) for ep in episodes])
            for k in episodes[0][0]}
  # b first (synthetic maxima): b entered zone 1 at step 3, a entered zone 0 at step 7.
  L = env.config.episode_length + 1.0
  extra = dict(max_entry_a0=1 - 7 / L, max_entry_a1=0.0, max_entry_b0=0.0, max_entry_b1=1 - 3 / L,
               max_p2=1.0)
  result = {k: np.append(v, extra.get(k, 0.0)) for k, v in result.items()}
  np.testing.assert_array_equal(result["max_p2"], [1, 0, 0, 1])
  out = env.rollout_modes(result)
  assert out["mode"] == [1, 0, -1, 3]
  assert out["mode_shares"] == dict(zip(env.MODE_NAMES, [0.25, 0.25, 0.0, 0.25]))
  assert out["mode_shares_p2"] == dict(zip(env.MODE_NAMES, [0.0, 0.5, 0.0, 0.5]))


def test_pick_place_mjx_shapes_metrics_and_twin(pick):
  env, runner = pick["env"], pick["runner"]
  c = env.config
  h = c.cube_half
  pad = np.array([0.5, 0.2])
  cases = [  # (cube xy, cube z, gripper command, pad) -> success
      (pad + [0.02, -0.03], h, 0.0, pad),          # on the pad, open: success
      (pad + [0.07, 0.0], h, 0.0, pad),            # beside the pad
      (pad + [0.0, 0.01], h + 0.05, 0.0, pad),     # above the pad (not resting)
      (pad, h, 1.0, pad)]                          # on the pad but gripper closed
  vecs = []
  for xy, z, grip, p in cases:
    obj = np.asarray(common.cube_qpos(xy, 0.4, h)).copy()
    obj[2] = z
    vecs.append(env.make_state_vector(obj, grip=grip, pad_xy=p))
  vecs = np.stack(vecs)
  s = _rts(pick["rts"], vecs)
  np.testing.assert_array_equal(np.asarray(s.metrics["success"]), [1, 0, 0, 0])
  np.testing.assert_array_equal(np.asarray(s.metrics["on_pad"]), [1, 0, 0, 1])
  np.testing.assert_allclose(np.asarray(jax.vmap(env.state_vector)(s)), vecs, atol=1e-6)
  np.testing.assert_allclose(np.asarray(s.obs["pad"]), np.tile(pad, (2 * B, 1)), atol=1e-6)
  # MJX steps vs the twin: reach down over the (displaced) cube of state 1 with a yaw, closing.
  s2 = jax.tree.map(lambda x: x[1:1 + B], s)
  ds = [runner.load(v) for v in vecs[1:1 + B]]
  xy = vecs[1:1 + B, 9:11]
  for t in range(3):
    a = np.concatenate([xy, np.full((B, 1), 0.12 - 0.03 * t), np.full((B, 1), 0.5),
                        np.full((B, 1), t / 2)], -1)
    s2 = pick["step"](s2, jnp.asarray(a, jnp.float32))
    for d, ai in zip(ds, a):
      runner.apply(d, ai)
  for k, shape in env.observation_shapes.items():
    assert s2.obs[k].shape == (B,) + shape and np.isfinite(np.asarray(s2.obs[k])).all()
  tcp = _tcp(env, s2.pipeline_state)
  tcp_native = np.stack([d.site_xpos[env.robot.tcp_site] for d in ds])
  _check_twin(s2.pipeline_state, ds, tcp, tcp_native)
  np.testing.assert_allclose(np.asarray(s2.pipeline_state.qpos[:, 7:9]),
                             np.stack([d.qpos[7:9] for d in ds]), atol=2e-3)  # fingers
  assert np.all(tcp[:, 2] < 0.13), tcp                       # it went down (from 0.15)
  img = np.asarray(jax.jit(env.render)(jax.tree.map(lambda x: x[0], s2)))
  assert img.shape == (96, 96, 3) and img.dtype == np.uint8


# ---- experts (on the MuJoCo C twin) -------------------------------------------------------
def _expert_rollout(name, n, seed, record_every=0):
  env = envs.make(name)
  expert = experts.make_expert(env, name)
  vecs = np.asarray(jax.jit(jax.vmap(env.reset_vector))(
      jax.random.split(jax.random.PRNGKey(seed), n)))
  res = native.NativeRunner(env).rollout(expert, vecs, jax.random.PRNGKey(seed + 100),
                                         record_every=record_every)
  return env, res


@pytest.fixture(scope="module")
def push_expert_run():
  return _expert_rollout("arm_block_push", 32, 0, record_every=1)


def test_block_push_expert_success_and_modes(push_expert_run):
  env, res = push_expert_run
  assert res["success"].mean() >= 0.9, res["success"]
  assert np.all(res["first_success"][res["success"]] <= env.episode_length)
  lab = {k: np.asarray(v) for k, v in res["labels"].items()}
  counts = np.bincount(lab["mode"], minlength=4)
  assert np.all(counts >= 3), counts                         # all four modes appear (exp. 8)
  # The labels are what happened: the block pushed first reached its zone first, and it is in
  # zone `zone_first` at the end.
  t_in = np.full((len(lab["mode"]), 2), 10 ** 6)
  for t, st in res["frames"]:
    for b in range(2):
      xy = st[:, 11 + 3 * b:13 + 3 * b]
      d = np.linalg.norm(xy[:, None] - env.zones[None], axis=-1).min(-1)
      t_in[:, b] = np.where((t_in[:, b] > t) & (d < env.config.zone_radius), t, t_in[:, b])
  ok = res["success"]
  first_obs = np.argmin(t_in, axis=1)
  assert np.mean(first_obs[ok] == lab["first"][ok]) >= 0.9
  fin = np.asarray(res["final"].qpos)[:, 9:23].reshape(-1, 2, 7)[:, :, :2]
  zone_of = np.argmin(np.linalg.norm(fin[:, :, None] - env.zones[None, None], axis=-1), -1)
  zf = zone_of[np.arange(len(zone_of)), lab["first"]]
  np.testing.assert_array_equal(zf[ok], lab["zone_first"][ok])


def test_pick_place_expert_success_and_modes():
  env, res = _expert_rollout("arm_pick_place", 16, 1)
  assert res["success"].mean() >= 0.9, res["success"]
  assert res["max_grasped"].mean() >= 0.9
  for k in ("face", "side"):
    v = np.asarray(res["labels"][k])
    assert len(np.unique(v)) == 2 and np.min(np.unique(v, return_counts=True)[1]) >= 3, (k, v)
  # Released: the gripper is open at the end and the cube rests on the pad.
  fin = res["final"]
  assert np.all(np.sum(np.asarray(fin.qpos)[:, 7:9], -1)[res["success"]] > env.config.open_width)


def test_pick_place_grasp_yaw_faces():
  """The two grasp yaws of a cube are 90 degrees apart and within the action range."""
  env = envs.make("arm_pick_place")
  ex = experts.make_expert(env, "arm_pick_place")
  for yaw in np.linspace(-3, 3, 13):
    y0, y1 = float(ex.grasp_yaw(yaw, 0)), float(ex.grasp_yaw(yaw, 1))
    for y in (y0, y1):
      assert -np.pi / 2 - 1e-6 <= y <= np.pi / 2 + 1e-6
    assert abs(abs(y0 - y1) - np.pi / 2) < 1e-5
    # Finger axis at grasp yaw is parallel to a cube face normal (mod 90 degrees).
    for y in (y0, y1):
      rel = (y + ex._axis0 - yaw) % (np.pi / 2)
      assert min(rel, np.pi / 2 - rel) < 1e-5
