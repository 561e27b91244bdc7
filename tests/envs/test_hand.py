"""The 16-DOF hand and its relocate task: model facts, interface, and the scripted expert."""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from conftest import env_jit
from dpjax import rollout, xla_cpu
from envs.hand import expert as expert_lib
from envs.hand import relocate

# Allegro Hand joint limits (rad), from Wonik Robotics' public URDF: fingers j0..j3, thumb j0..j3.
FINGER_LIMITS = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
THUMB_LIMITS = [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]


@pytest.fixture(scope="module")
def env():
  return relocate.HandRelocateEnv()


class Jitted:
  """One compiled copy of an env's functions, shared by a module's tests (MJX compiles slowly
  and runs op by op without jit), compiled as dpjax compiles env programs (conftest.env_jit).
  `step` of one state runs the env smoke test's program (vmap at batch 2) on two copies of it,
  so the test run's compilation cache serves one compile to both files (~25 s each for the
  hand's step on 2 CPU cores)."""

  def __init__(self, env):
    self.reset_to_state = env_jit(env.reset_to_state)
    self.state_vector = env_jit(env.state_vector)
    step2 = env_jit(jax.vmap(env.step))
    two = jax.jit(lambda *t: jax.tree.map(lambda x: jnp.stack([x, x]), t))
    first = jax.jit(lambda t: jax.tree.map(lambda x: x[0], t))
    self.step = lambda s, a: first(step2(*two(s, a)))


@pytest.fixture(scope="module")
def fns(env):
  return Jitted(env)


def test_hand_has_16_actuated_finger_joints_with_allegro_limits(env):
  m = env.mj_model
  names = [m.joint(i).name for i in range(m.njnt)]
  fingers = [n for n in names if n[:3] in ("ff_", "mf_", "rf_", "th_")]
  assert len(fingers) == 16
  expected = FINGER_LIMITS * 3 + THUMB_LIMITS
  for name, (lo, hi) in zip(fingers, expected):
    np.testing.assert_allclose(m.joint(name).range, (lo, hi), atol=1e-6, err_msg=name)
    act = m.actuator(name)
    assert act.trntype == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_trnid[act.id, 0] == m.joint(name).id
    np.testing.assert_allclose(m.actuator_ctrlrange[act.id], (lo, hi), atol=1e-6)
  assert m.nu == 22  # + 6 wrist servos


def test_only_primitives_and_only_hand_object_and_object_table_contacts(env):
  m = env.mj_model
  prim = {int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_SPHERE),
          int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_BOX)}
  ball = m.geom("ball").id
  table = m.geom("table_top").id
  hand = [i for i in range(m.ngeom) if i not in (ball, table) and m.geom_contype[i]]
  assert len(hand) == 1 + 4 * (4 + 1)  # palm; per digit 4 link capsules and a fingertip sphere
  collides = lambda a, b: bool((m.geom_contype[a] & m.geom_conaffinity[b])
                               or (m.geom_contype[b] & m.geom_conaffinity[a]))
  for i in range(m.ngeom):
    assert int(m.geom_type[i]) in prim, m.geom(i).name
  for a in hand:
    assert collides(a, ball)
    assert not collides(a, table)
    for b in hand:
      assert not collides(a, b)
  assert collides(ball, table)


def test_step_clips_actions_and_state_vector_is_exact(env, fns):
  v = env.start_vector(jnp.array([0.05, -0.02]), jnp.array([0.1, 0.0, 0.2]))
  s = fns.reset_to_state(v)
  for k, shape in env.observation_shapes.items():
    assert s.obs[k].shape == shape, k
  np.testing.assert_array_equal(np.asarray(fns.state_vector(s)), np.asarray(v))
  s2 = fns.step(s, env.action_high * 10)  # out-of-range actions are clipped
  np.testing.assert_array_equal(np.asarray(s2.pipeline_state["data"].ctrl), np.asarray(env.action_high))
  assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(s2.obs))
  assert int(s2.info["step"]) == 1
  v2 = fns.state_vector(s2)
  np.testing.assert_array_equal(np.asarray(fns.state_vector(fns.reset_to_state(v2))), np.asarray(v2))


def test_success_needs_the_ball_held_near_the_target(env, fns):
  """Hand-made states: the ball placed on the target counts only after hold_steps steps."""
  target = jnp.array([0.0, 0.0, env.config.ball_radius])  # a target on the table
  v = env.start_vector(jnp.array([0.0, 0.0]), target)
  s = fns.reset_to_state(v)
  assert float(s.metrics["distance"]) < 1e-6 and float(s.metrics["success"]) == 0.0
  step = fns.step
  hold = jnp.asarray(s.pipeline_state["data"].ctrl)
  for i in range(env.config.hold_steps):
    assert float(s.metrics["success"]) == 0.0, i
    s = step(s, hold)
  assert float(s.metrics["success"]) == 1.0
  far = fns.reset_to_state(env.start_vector(jnp.array([0.1, 0.1]), target))
  assert float(far.metrics["distance"]) == pytest.approx(np.hypot(0.1, 0.1), abs=1e-5)


@pytest.fixture(scope="module")
def expert_rollout(env):
  """8 episodes of the scripted expert, with their trajectories (one compile, ~40 s on CPU),
  compiled as dpjax.collect compiles it."""
  ex = expert_lib.RelocateExpert(env)
  run = xla_cpu.jit(lambda k: rollout.rollout(env, ex, None, k, 8, record=True))
  return ex, jax.device_get(run(jax.random.PRNGKey(11)))


def test_reset_distribution(env, expert_rollout):
  _, r = expert_rollout
  c = env.config
  ball, target = r["trajectory"]["obs"]["object_pos"][0], r["trajectory"]["obs"]["target_pos"][0]
  np.testing.assert_allclose(ball[:, 2], c.ball_radius, atol=1e-6)
  assert np.all(np.abs(ball[:, :2]) <= c.ball_range) and np.ptp(ball[:, 0]) > 0.02
  assert np.all((target[:, 2] >= c.target_z[0]) & (target[:, 2] <= c.target_z[1]))
  assert np.all(np.abs(target[:, :2]) <= c.target_xy_range)


def test_top_camera_sees_the_table_and_the_ball_where_geometry_puts_them(env, expert_rollout):
  """The 'top' model camera (envs/camera.py; the hand model has no materials, which mjx.ray
  needs a placeholder for) at (0, 0, 0.9) looking straight down: a pixel whose camera-frame ray
  is (x, y, -1) meets the table z = 0 at depth 0.9 |(x, y, 1)| and world (0.9 y, -0.9 x), and
  the ball's top (z = 2 r) over its centre, lit from straight above, in its unshaded colour."""
  from envs import camera
  S = 32
  _, r = expert_rollout
  ball = r["trajectory"]["obs"]["object_pos"][0, 0]                 # episode 0's reset
  small = relocate.HandRelocateEnv(relocate.RelocateConfig(render_size=S))
  state = jax.jit(small.reset_to_state)(jnp.asarray(r["trajectory"]["state"][0, 0]))
  rgb, depth = map(np.asarray, jax.jit(lambda s: small.render_camera(s, "top"))(state))
  assert rgb.shape == (S, S, 3) and rgb.dtype == np.uint8 and depth.shape == (S, S)
  d = camera.pixel_directions(45.0, S).astype(np.float64)
  x, y = d[..., 0] / -d[..., 2], d[..., 1] / -d[..., 2]
  norm = np.sqrt(x * x + y * y + 1)
  table = 0.9 * norm
  assert np.all(depth <= table + 1e-3)                      # nothing seen through the table
  on_table = np.abs(depth - table) < 1e-3
  assert 0.5 < on_table.mean() < 0.99, on_table.mean()      # the hand and ball cover the rest
  top = 0.9 - 2 * small.config.ball_radius
  hit = np.hypot(top * y - ball[0], -top * x - ball[1])     # ray's offset from the ball's axis
  i = np.unravel_index(np.argmin(hit), hit.shape)
  assert hit[i] < 0.01, hit[i]
  # a sphere's height falls as offset^2 / 2r off the apex
  assert depth[i] == pytest.approx(top * norm[i], abs=hit[i] ** 2 / small.config.ball_radius + 1e-3)
  want = np.floor(small.mj_model.geom_rgba[small.mj_model.geom("ball").id, :3] * 255)
  np.testing.assert_allclose(rgb[i].astype(float), want, atol=8)
  assert small.camera_names == ("front", "top")


def test_expert_grips_lifts_and_relocates_the_ball(env, expert_rollout):
  _, r = expert_rollout
  assert np.mean(r["success"]) >= 7 / 8  # measured 64/64 on other seeds (envs/hand/expert.py)
  z = r["trajectory"]["obs"]["object_pos"][..., 2]  # [T, N]
  assert np.all(z.max(0) > env.config.target_z[0] - env.config.success_radius)
  # The ball leaves the table only once the fingers have closed (it is carried, not thrown):
  # until the first finger command that is not the open hand, it lies on the table.
  fingers = r["trajectory"]["action"][..., 6:]  # [T, N, 16]
  closing = np.abs(fingers - relocate.FINGERS_OPEN).max(-1) > 1e-3
  assert np.all(closing.any(0))
  # The fingers start closing when the observed wrist has reached the grasp pose (the expert's
  # phases follow the state, not a clock): grasp point = initial ball centre.
  ex, _ = expert_rollout
  tol = ex.config.reach_tol
  yaw = np.asarray(r["final_policy_state"]["yaw"])
  ball0 = r["trajectory"]["obs"]["object_pos"][0]
  wrist = r["trajectory"]["obs"]["joint_pos"][..., :3]
  for i, t_close in enumerate(np.argmax(closing, 0)):
    assert t_close >= 5 and np.all(z[:t_close, i] < env.config.ball_radius + 0.005)
    assert z[t_close:, i].max() > env.config.ball_radius + 0.05
    c, s_ = np.cos(yaw[i]), np.sin(yaw[i])
    offset = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]]) @ expert_lib.GRASP_OFFSET
    np.testing.assert_array_less(np.abs(wrist[t_close, i] - (ball0[i] - offset)), tol)
    assert np.abs(wrist[t_close - 3, i] - (ball0[i] - offset)).max() > tol / 2  # still moving


def test_long_rollout_stays_finite_and_ball_above_table(env, expert_rollout):
  _, r = expert_rollout
  states = r["trajectory"]["state"]
  assert np.all(np.isfinite(states))
  z = r["trajectory"]["obs"]["object_pos"][..., 2]
  assert np.all(z > env.config.ball_radius - 0.01)  # no sinking through the table
  tips = r["trajectory"]["obs"]["joint_pos"][..., 6:]
  lo, hi = np.asarray(env.action_low)[6:], np.asarray(env.action_high)[6:]
  assert np.all(tips > lo - 0.1) and np.all(tips < hi + 0.1)  # no joint blown past its limit


def test_expert_uses_more_than_one_approach(env, expert_rollout):
  ex, r = expert_rollout
  modes = np.asarray(ex.episode_labels(r["final_policy_state"])["approach"])
  assert len(set(modes.tolist())) >= 2
  yaw = r["trajectory"]["obs"]["joint_pos"][-1, :, 5]
  np.testing.assert_allclose(yaw, expert_lib.YAW_MODES[modes], atol=0.35)


# ---- reorientation ---------------------------------------------------------------------------
from envs.hand import reorient  # noqa: E402


@pytest.fixture(scope="module")
def renv():
  return reorient.HandReorientEnv()


@pytest.fixture(scope="module")
def rfns(renv):
  return Jitted(renv)


def test_quat_angle_matches_float64_axis_angle():
  rng = np.random.default_rng(0)
  for _ in range(20):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = rng.uniform(0, np.pi)
    q0 = rng.normal(size=4)
    q0 /= np.linalg.norm(q0)
    dq = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis])
    q1 = np.asarray(reorient.quat_mul(jnp.asarray(q0, jnp.float32), jnp.asarray(dq, jnp.float32)))
    got = float(reorient.quat_angle(jnp.asarray(q0, jnp.float32), jnp.asarray(q1)))
    assert got == pytest.approx(ang, abs=2e-3)
    # q and -q are the same rotation
    assert float(reorient.quat_angle(jnp.asarray(q1), -jnp.asarray(q1))) == pytest.approx(0, abs=2e-3)


def test_reorient_reset_targets_need_a_real_turn_and_cube_rests_in_palm(renv):
  n = 2  # the batch of test_env_registry.py's smoke test, whose compiled reset this loads
  states = env_jit(jax.vmap(renv.reset))(jax.random.split(jax.random.PRNGKey(0), n))
  err = np.asarray(states.metrics["orientation_error"])
  lo, hi = renv.config.target_angle
  assert np.all(err > lo - 1e-3) and np.all(err < hi + 1e-3)
  assert np.all(np.asarray(states.metrics["dropped"]) == 0)
  assert renv.action_size == 16 and states.obs["state"].shape == (n,) + renv.observation_shapes["state"]


def test_reorient_cube_rests_in_the_cupped_hand(renv, rfns):
  """Holding the cupped pose for 1 s at several yaws: the cube is not launched, sunk or dropped."""
  for yaw in (0.0, 0.7, 2.0):
    s = rfns.reset_to_state(renv.start_vector(yaw, reorient.yaw_quat(jnp.asarray(yaw + 1.0))))
    for _ in range(20):
      s = rfns.step(s, jnp.asarray(reorient.FINGERS_CUP))
    z = float(s.obs["object_pos"][2])
    assert abs(z - (renv.palm_surface + renv.config.cube_half)) < 0.01, yaw
    assert float(s.metrics["orientation_error"]) == pytest.approx(1.0, abs=0.1)
    assert np.all(np.isfinite(np.asarray(rfns.state_vector(s))))


def test_reorient_success_and_drop_on_hand_made_states(renv, rfns):
  q = reorient.yaw_quat(jnp.asarray(0.3))
  s = rfns.reset_to_state(renv.start_vector(0.3, q))  # already at the target
  assert float(s.metrics["success"]) == 1.0 and float(s.metrics["orientation_error"]) < 1e-3
  s = rfns.reset_to_state(renv.start_vector(0.3, reorient.yaw_quat(jnp.asarray(0.3 + 0.5))))
  assert float(s.metrics["success"]) == 0.0
  assert float(s.metrics["orientation_error"]) == pytest.approx(0.5, abs=2e-3)
  v = renv.start_vector(0.0, q).at[24].set(renv.palm_surface - 0.1)  # the cube below the palm
  s = rfns.step(rfns.reset_to_state(v), jnp.asarray(reorient.FINGERS_CUP))
  assert float(s.metrics["dropped"]) == 1.0 and bool(s.done)


@pytest.mark.skipif(not os.environ.get("DPJAX_SLOW_TESTS"),
                    reason="about 90 s on 2 CPU cores; set DPJAX_SLOW_TESTS=1")
def test_mpc_expert_turns_the_cube_where_holding_still_does_not(renv):
  """A small predictive-sampling search (16 candidates, 4-step horizon) solves two reset states
  within 2 s of control; holding the cupped pose leaves the error where it was."""
  from envs.hand.expert import ReorientMPC

  class Hold:
    def init(self, s):
      return {}

    def act(self, params, ps, s, key):
      return ps, jnp.broadcast_to(jnp.asarray(reorient.FINGERS_CUP), (s.obs["joint_pos"].shape[0], 16))

  def run(policy):
    f = jax.jit(lambda k: rollout.rollout(renv, policy, None, k, 2, 40, record=True))
    return jax.device_get(f(jax.random.PRNGKey(0)))

  hold = run(Hold())["trajectory"]["obs"]["state"][..., -1]
  mpc = run(ReorientMPC(renv, n_samples=16, horizon=4))["trajectory"]["obs"]["state"][..., -1]
  np.testing.assert_allclose(hold[-1], hold[0], atol=0.1)
  assert np.all(hold[0] > 0.6)
  assert np.all(mpc[-1] < renv.config.success_angle)
