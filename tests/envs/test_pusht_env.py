"""Push-T env behaviour against independent references (closed forms, float64 recomputation).

All physics goes through one compiled batched step (batch 4) to keep compile time down.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.pusht import geometry, render as render_lib

B = 4


@pytest.fixture(scope="module")
def env():
  return envs.make("pusht")


@pytest.fixture(scope="module")
def fns(env):
  return dict(step=jax.jit(jax.vmap(env.step)), reset_to=jax.jit(jax.vmap(env.reset_to_state)),
              vec=jax.jit(jax.vmap(env.state_vector)))


def _states(rows):
  return jnp.asarray(np.asarray(rows, np.float32).reshape(B, 5))


# ---- independent float64 geometry ------------------------------------------------------
def _world_polys64(pose):
  pose = np.asarray(pose, np.float64)
  c, s = np.cos(pose[2]), np.sin(pose[2])
  rot = np.array([[c, -s], [s, c]])
  return [np.asarray(p, np.float64) @ rot.T + pose[:2] for p in geometry.BLOCK_POLYS]


def _area64(poly):
  x, y = poly[:, 0], poly[:, 1]
  return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _cross(u, v):
  return u[0] * v[1] - u[1] * v[0]


def _clip64(subject, clip):
  """Convex polygon ∩ convex polygon (Sutherland-Hodgman against each edge of `clip`)."""
  ccw = _cross(clip[1] - clip[0], clip[2] - clip[1]) > 0
  out = list(subject)
  for i in range(len(clip)):
    a, b = clip[i], clip[(i + 1) % len(clip)]
    side = lambda p: _cross(b - a, p - a) * (1 if ccw else -1)  # >= 0: inside
    inp, out = out, []
    for j in range(len(inp)):
      p, q = inp[j - 1], inp[j]
      sp, sq = side(p), side(q)
      if sq >= 0:
        if sp < 0:
          out.append(p + (q - p) * sp / (sp - sq))
        out.append(q)
      elif sp >= 0:
        out.append(p + (q - p) * sp / (sp - sq))
    if not out:
      return 0.0
  return _area64(np.array(out)) if len(out) >= 3 else 0.0


def coverage64(pose, goal=geometry.GOAL_POSE):
  return sum(_clip64(p, q) for p in _world_polys64(pose) for q in _world_polys64(goal)) / 6300.0


def _step_many(fns, s, actions):
  out = []
  for a in actions:
    s = fns["step"](s, jnp.asarray(a, jnp.float32))
    out.append(s)
  return s, out


# ---- coverage, reward, success -----------------------------------------------------------
def test_coverage_matches_float64_polygon_clipping(env, fns):
  rng = np.random.default_rng(0)
  goal = geometry.GOAL_POSE
  poses = []
  for _ in range(7):
    # Poses near the goal so the intersections are non-trivial.
    poses.append(goal + np.array([*rng.uniform(-40, 40, 2), rng.uniform(-0.8, 0.8)]))
  poses.append([420.0, 80.0, 2.0])  # far away: no overlap
  rows = [[60.0, 450.0, *p] for p in poses]
  covs = np.concatenate([np.asarray(fns["reset_to"](_states(rows[i:i + B])).metrics["coverage"])
                         for i in (0, B)])
  ref = np.array([coverage64(p) for p in poses])
  assert ref[:7].min() > 0.05 and ref[7] == 0.0  # the checks are not vacuous
  np.testing.assert_allclose(covs, ref, atol=2e-5)


def test_coverage_closed_forms_and_reward(env, fns):
  """Goal-frame translations of the goal T have closed-form overlaps."""
  g = geometry.GOAL_POSE
  ax = np.array([np.cos(g[2]), np.sin(g[2])])    # goal-local x in the world
  ay = np.array([-np.sin(g[2]), np.cos(g[2])])   # goal-local y
  dx, dy = 10.0, 12.0
  poses = [g, [*(g[:2] + dx * ax), g[2]], [*(g[:2] + dy * ay), g[2]],
           [*(g[:2] + 1.0 * ay), g[2]]]
  expected = [1.0, ((120 - dx) * 30 + (30 - dx) * 90) / 6300, 1 - 120 * dy / 6300,
              1 - 120 * 1.0 / 6300]
  s = fns["reset_to"](_states([[60.0, 450.0, *p] for p in poses]))
  cov = np.asarray(s.metrics["coverage"])
  np.testing.assert_allclose(cov, expected, atol=2e-5)
  np.testing.assert_allclose(np.asarray(s.metrics["reward"]), np.clip(np.array(expected) / 0.95, 0, 1),
                             atol=3e-5)
  np.testing.assert_array_equal(np.asarray(s.reward), np.asarray(s.metrics["reward"]))
  # success is coverage > 0.95: the 1-px offset (0.981) succeeds, the others below 0.95 don't.
  np.testing.assert_array_equal(np.asarray(s.metrics["success"]), [1.0, 0.0, 0.0, 1.0])


def test_keypoint_and_state_observations(env, fns):
  rows = [[100.0, 120.0, 300.0, 250.0, 0.3], [400.0, 60.0, 150.0, 350.0, 6.0],
          [256.0, 256.0, 200.0, 200.0, 0.0], [50.0, 450.0, 333.0, 123.0, 3.5]]
  s = fns["reset_to"](_states(rows))
  for i, r in enumerate(rows):
    c, sn = np.cos(r[4]), np.sin(r[4])
    kp = geometry.BLOCK_KEYPOINTS_LOCAL @ np.array([[c, -sn], [sn, c]]).T + np.array(r[2:4])
    expect = np.concatenate([kp.reshape(-1), r[:2]])
    np.testing.assert_allclose(np.asarray(s.obs["keypoints"][i]), expect, atol=1e-3)
    np.testing.assert_allclose(np.asarray(s.obs["state"][i]), r, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(s.obs["agent_pos"][i]), np.float32(r[:2]))


# ---- reset -----------------------------------------------------------------------------------
def test_reset_to_state_round_trip_and_angle_wrap(env, fns):
  v = np.array([[12.5, 500.25, 256.0, 256.0, 0.7853982], [300.0, 20.0, 150.5, 420.0, 6.2],
                [1.0, 2.0, 3.0, 4.0, 0.0], [250.0, 250.0, 100.0, 400.0, 3.0]], np.float32)
  s = fns["reset_to"](jnp.asarray(v))
  np.testing.assert_array_equal(np.asarray(fns["vec"](s)), v)
  np.testing.assert_array_equal(np.asarray(s.obs["state"]), v)
  assert not np.any(np.asarray(s.done)) and np.all(np.asarray(s.info["step"]) == 0)
  # Angles outside [0, 2 pi) come back wrapped, the same physical pose.
  v2 = v.copy()
  v2[:, 4] = v[:, 4] - 2 * np.pi
  back = np.asarray(fns["vec"](fns["reset_to"](jnp.asarray(v2))))
  np.testing.assert_allclose(back, v, atol=2e-6)


def test_legacy_reset_to_state_rotates_about_cog():
  env = envs.make("pusht", legacy_reset_to_state=True)
  reset_vec = jax.jit(lambda v: env.state_vector(env.reset_to_state(v)))
  pose = np.asarray(reset_vec(jnp.array([100.0, 100.0, 300.0, 250.0, 1.1])), np.float64)[2:]
  # pymunk: position set at angle 0 puts the CoG at position + cog; then the angle is set
  # by rotating about the CoG, which therefore stays there.
  c, s = np.cos(pose[2]), np.sin(pose[2])
  cog_world = pose[:2] + np.array([[c, -s], [s, c]]) @ geometry.BLOCK_COG
  np.testing.assert_allclose(cog_world, [300.0, 250.0 + 45.0], atol=1e-3)
  np.testing.assert_allclose(pose[2], 1.1, atol=1e-6)
  # The value gym-pusht's docstring gives for reset_to_state [0, 10, 20, 30, 1].
  out = reset_vec(jnp.array([0.0, 10.0, 20.0, 30.0, 1.0]))
  np.testing.assert_allclose(np.asarray(out), [0.0, 10.0, 57.866196, 50.686398, 1.0], atol=1e-3)


@pytest.mark.parametrize("legacy", [True, False])
def test_reset_distribution(legacy):
  env = envs.make("pusht", legacy_reset=legacy)
  s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(1), 2000))
  vec = np.asarray(jax.vmap(env.state_vector)(s), np.float64)
  agent, pose = vec[:, :2], vec[:, 2:]
  assert agent.min() >= 50 and agent.max() <= 450
  assert agent.min() < 52 and agent.max() > 448  # covers the range
  assert pose[:, 2].min() >= 0 and pose[:, 2].max() < 2 * np.pi
  assert pose[:, 2].min() < 0.02 and pose[:, 2].max() > 2 * np.pi - 0.02
  if legacy:  # the sampled position is where the CoG sits at angle 0: CoG = p + (0, 45)
    c, sn = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    pt = np.stack([pose[:, 0] - sn * 45, pose[:, 1] + c * 45], -1) - [0.0, 45.0]
  else:
    pt = pose[:, :2]
  assert pt.min() >= 100 - 1e-3 and pt.max() <= 400 + 1e-3
  assert pt.min() < 102 and pt.max() > 398
  assert not np.any(np.asarray(s.done))


def test_integer_reset():
  env = envs.make("pusht", integer_reset=True, legacy_reset=False)
  vec = np.asarray(jax.jit(jax.vmap(lambda k: env.state_vector(env.reset(k))))(
      jax.random.split(jax.random.PRNGKey(2), 64)))
  np.testing.assert_array_equal(vec[:, :4], np.round(vec[:, :4]))


# ---- physics ---------------------------------------------------------------------------------
def _pd64(p, target, n_sub, kp=100.0, kv=20.0, dt=0.01):
  p, v, out = np.asarray(p, np.float64), np.zeros(2), []
  for k in range(n_sub):
    v = v + (kp * (target - p) - kv * v) * dt
    p = p + v * dt
    if (k + 1) % 10 == 0:
      out.append(p.copy())
  return np.array(out)


def test_agent_pd_tracking_matches_discrete_recursion(env, fns):
  """The kinematic agent follows the reference's PD recursion exactly, walls or not."""
  rows = [[100.0, 100.0, 400.0, 380.0, 0.0], [480.0, 60.0, 150.0, 380.0, 0.5],
          [60.0, 400.0, 380.0, 150.0, 2.0], [300.0, 80.0, 100.0, 300.0, 4.0]]
  # Targets beyond the wall faces (x, y = 504 / 7): the agent does not collide with walls.
  targets = np.array([[160.0, 40.0], [512.0, 2.0], [0.0, 500.0], [380.0, 80.0]])
  s = fns["reset_to"](_states(rows))
  block0 = np.asarray(s.pipeline_state.block_pose)
  s, traj = _step_many(fns, s, [targets] * 12)
  got = np.stack([np.asarray(x.pipeline_state.agent_pos) for x in traj], 1)
  for i in range(B):
    ref = _pd64(rows[i][:2], targets[i], 120)
    np.testing.assert_allclose(got[i], ref, atol=2e-3)
  # The block was never touched: bit-identical pose.
  np.testing.assert_array_equal(np.asarray(s.pipeline_state.block_pose), block0)
  assert got[1, :, 0].max() > 505 and got[2, :, 0].min() < 6  # it did pass the wall faces


def test_straight_pushes_translate_the_block_with_the_agent(env, fns):
  """Pushes along lines through the centre of gravity translate the block without turning it,
  and the agent stays on the block's surface (no deep sinking)."""
  rows = [[256.0, 400.0, 256.0, 200.0, 0.0],            # under the stem tip, push up (-y)
          [150.0, 245.0, 256.0, 200.0, 0.0],            # left of the stem at CoG height, push +x
          [256.0, 60.0, 256.0, 330.0, np.pi],           # above the flipped stem, push +y
          [300.0, 300.0, 256.0, 200.0, 0.0]]            # idle episode, no contact
  targets = np.array([[256.0, 250.0], [300.0, 245.0], [256.0, 250.0], [300.0, 300.0]])
  s0 = fns["reset_to"](_states(rows))
  s, traj = _step_many(fns, s0, [targets] * 15)
  agent = np.stack([np.asarray(x.pipeline_state.agent_pos) for x in traj], 1)
  block = np.stack([np.asarray(x.pipeline_state.block_pose) for x in traj], 1)
  # Contact distances: agent centre minus the touched face, minus the radius.
  gap0 = (agent[0, :, 1] - 15.0) - (block[0, :, 1] + 120.0)
  gap1 = (block[1, :, 0] - 15.0) - (agent[1, :, 0] + 15.0)
  gap2 = (block[2, :, 1] - 120.0) - (agent[2, :, 1] + 15.0)
  for gap in (gap0, gap1, gap2):
    contact = gap < 0.05
    first = int(np.argmax(contact))
    assert contact[first:].all() and first <= 3, gap  # pushed from first contact on
    assert gap[first] > -2.5 and np.all(gap[first + 1:] > -0.5), gap  # sinks < 0.5 px
  np.testing.assert_allclose(block[0, :, 0], 256.0, atol=1e-3)
  np.testing.assert_allclose(block[1, :, 1], 200.0, atol=1e-3)
  np.testing.assert_allclose(block[:3, :, 2], np.broadcast_to([[0.0], [0.0], [np.pi]], (3, 15)),
                             atol=1e-5)
  np.testing.assert_allclose(block[2, :, 0], 256.0, atol=1e-3)
  # The agent settles at its target; the block ends exactly one contact away from it.
  np.testing.assert_allclose(block[0, -1, 1], 250.0 - 15.0 - 120.0, atol=0.05)
  np.testing.assert_allclose(block[1, -1, 0], 300.0 + 15.0 + 15.0, atol=0.05)
  np.testing.assert_array_equal(block[3, -1], np.float32(rows[3][2:]))


def test_block_is_quasi_static(env, fns):
  """Once the agent stops pushing (here: turns back mid-push), the block stops within a
  control step and then stays exactly where it is, as with pymunk's damping = 0."""
  rows = [[256.0, 400.0, 256.0, 200.0, 0.0], [150.0, 245.0, 256.0, 200.0, 0.0],
          [100.0, 200.0, 250.0, 180.0, 0.4], [256.0, 100.0, 256.0, 330.0, np.pi]]
  push = np.array([[256.0, 150.0], [400.0, 245.0], [400.0, 250.0], [256.0, 300.0]])
  s, traj = _step_many(fns, fns["reset_to"](_states(rows)), [push] * 4)
  moved = np.asarray(traj[-1].pipeline_state.block_pose) - np.asarray(traj[-2].pipeline_state.block_pose)
  assert np.all(np.linalg.norm(moved[:, :2], axis=1) > 2.0)  # every block is being pushed
  retreat = np.asarray(s.pipeline_state.agent_pos) - 5.0 * (push - np.asarray(s.pipeline_state.agent_pos))
  s, traj = _step_many(fns, s, [np.clip(retreat, 0, 512)] * 6)
  poses = np.stack([np.asarray(x.pipeline_state.block_pose) for x in traj], 1)
  # From the second control step after the turn on, nothing moves any more.
  np.testing.assert_allclose(poses[:, 1:], np.repeat(poses[:, 1:2], 5, axis=1), atol=1e-3)
  np.testing.assert_array_equal(poses[:, -1], poses[:, -2])


def _wall_excess(poses):
  """[N]: how far (px) the deepest block vertex lies beyond a wall face (< 0: clear)."""
  verts = np.stack([np.concatenate(_world_polys64(q)) for q in poses])
  return np.max(np.maximum(7.0 - verts, verts - 504.0).reshape(len(poses), -1), axis=1)


def test_walls_hold_the_block_when_the_agent_squeezes_it(env, fns):
  """The agent (which passes through walls) pushes the block against a wall and keeps going
  6 px further: the wall wins, the agent sinks into the block instead."""
  rows = [[220.0, 250.0, 150.0, 250.0, np.pi / 2],   # stem tip to the left wall, push -x
          [256.0, 330.0, 256.0, 150.0, 0.0],         # bar face to the top wall, push -y
          [300.0, 240.0, 380.0, 240.0, -np.pi / 2],  # stem tip to the right wall, push +x
          [60.0, 450.0, 300.0, 300.0, 1.0]]          # idle
  # Targets 6 px past the agent position at which the block would just touch the wall.
  targets = np.array([[7 + 120 + 15 - 6, 250.0], [256.0, 7 + 120 + 15 - 6],
                      [504 - 120 - 15 + 6, 240.0], [60.0, 450.0]])
  s, traj = _step_many(fns, fns["reset_to"](_states(rows)), [targets] * 25)
  excess = np.stack([_wall_excess(np.asarray(x.pipeline_state.block_pose)) for x in traj], 1)
  assert np.all(excess[:3, -1] > -0.5)  # the blocks did reach the walls
  assert np.all(excess < 0.5), excess.max(1)
  np.testing.assert_allclose(np.asarray(s.pipeline_state.agent_pos), targets, atol=0.05)


def test_long_random_rollout_stays_finite_and_on_the_board(env, fns):
  """Agent targets jump around (held 5 steps), often ramming the block into walls. Fast rams
  and squeezes can push the block's edge past a wall for a while (pymunk does so too, by
  more), but the state stays finite and the block's centre of gravity on the board."""
  rng = np.random.default_rng(3)
  s = fns["reset_to"](_states([[256, 256, 130, 150, 0.3], [256, 256, 380, 370, 2.0],
                               [256, 256, 120, 380, 4.0], [256, 256, 400, 120, 5.5]]))
  moved, prev = 0.0, np.asarray(s.pipeline_state.block_pose)
  for t in range(40):
    # Half the time aim past the block's centre of gravity towards the nearest walls.
    pose = np.asarray(s.pipeline_state.block_pose, np.float64)
    cog = pose[:, :2] + np.stack([-np.sin(pose[:, 2]), np.cos(pose[:, 2])], 1) * 45.0
    aim = cog + 80 * np.where(cog < 256, -1.0, 1.0) * rng.uniform(0.3, 1.0, (B, 2))
    target = np.where(rng.uniform(size=(B, 1)) < 0.5, aim, rng.uniform(0, 512, (B, 2)))
    s, traj = _step_many(fns, s, [np.clip(target, 0, 512)] * 5)
    for x in traj:
      p = np.asarray(x.pipeline_state.block_pose, np.float64)
      a = np.asarray(x.pipeline_state.agent_pos)
      assert np.all(np.isfinite(p)) and np.all(np.isfinite(a))
      assert np.all((a > -5) & (a < 517))
      cog = p[:, :2] + np.stack([-np.sin(p[:, 2]), np.cos(p[:, 2])], 1) * 45.0
      assert np.all((cog > 7 - 5) & (cog < 504 + 5)), cog
    moved += float(np.abs(p[:, :2] - prev[:, :2]).sum())
    prev = p
  assert moved > 200.0  # the blocks were pushed around


def test_done_at_step_cap_and_terminate_on_success_option(env, fns):
  at_goal = np.array([60.0, 450.0, *geometry.GOAL_POSE])
  away = np.array([60.0, 450.0, 300.0, 120.0, 0.5])
  hold = np.array([[60.0, 450.0]] * B)
  # Default: no early termination, even at full coverage.
  s = fns["step"](fns["reset_to"](_states([at_goal, away, at_goal, away])), hold)
  assert not np.any(np.asarray(s.done)) and np.all(np.asarray(s.metrics["success"]) == [1, 0, 1, 0])
  on = envs.make("pusht", terminate_on_success=True, episode_length=5)
  step = jax.jit(on.step)
  s_goal, s_away = on.reset_to_state(at_goal), on.reset_to_state(away)
  s_goal = step(s_goal, hold[0])
  assert bool(s_goal.done) and int(s_goal.info["step"]) == 1
  for t in range(1, 6):
    s_away = step(s_away, hold[0])
    assert bool(s_away.done) == (t == 5) and int(s_away.info["step"]) == t


# ---- rendering -------------------------------------------------------------------------------
def test_render_places_agent_block_and_goal():
  env = envs.make("pusht", render_size=128)
  v = jnp.array([100.0, 420.0, 360.0, 60.0, 0.0])
  img = np.asarray(jax.jit(env.render)(env.reset_to_state(v)))
  assert img.shape == (128, 128, 3) and img.dtype == np.uint8
  px = lambda x, y: img[int(y * 128 / 512), int(x * 128 / 512)]  # row = world y
  np.testing.assert_array_equal(px(100, 420), render_lib.AGENT_INNER)
  np.testing.assert_array_equal(px(100 + 13, 420), render_lib.AGENT)
  np.testing.assert_array_equal(px(100 + 30, 420), render_lib.WHITE)
  np.testing.assert_array_equal(px(100, 420 - 30), render_lib.WHITE)
  # T the right way up: the bar spans y in [60, 90]; the stem hangs below it.
  np.testing.assert_array_equal(px(320, 76), render_lib.BLOCK_FILL)
  np.testing.assert_array_equal(px(360, 140), render_lib.BLOCK_FILL)
  np.testing.assert_array_equal(px(330, 140), render_lib.WHITE)
  # The goal T's bar middle: local (0, 15) at the goal pose.
  g = geometry.GOAL_POSE
  gx, gy = g[0] - 15 * np.sin(g[2]), g[1] + 15 * np.cos(g[2])
  np.testing.assert_array_equal(px(gx, gy), render_lib.GOAL)
  # The agent disk covers about pi r^2 board pixels.
  blue = np.all(img == render_lib.AGENT_INNER, -1) | np.all(img == render_lib.AGENT, -1)
  assert abs(blue.sum() * (512 / 128) ** 2 - np.pi * 15 ** 2) < 0.25 * np.pi * 15 ** 2


def test_image_observation_equals_render():
  env = envs.make("pusht", image_obs=True, render_size=48)
  s = env.reset(jax.random.PRNGKey(5))
  assert s.obs["image"].shape == (48, 48, 3) and s.obs["image"].dtype == jnp.uint8
  np.testing.assert_array_equal(np.asarray(s.obs["image"]), np.asarray(env.render(s)))
