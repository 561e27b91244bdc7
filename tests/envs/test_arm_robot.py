"""The arm robot (envs/arm/robot.py) against independent references.

MJX on CPU compiles slowly and, for this 15-DOF contact model, steps slowly (~1 s per control
step on the shared 2-core CPU, vmap does not amortise it), so: kinematics-only checks (FK, IK)
run batched at B = 16; dynamics (grasp/lift/drop, random rollout) go through the arm_pick_place
env's control step (Robot.control_step plus the task's metrics), compiled exactly as the env's
own tests compile it (conftest.env_jit of vmap(.) at batch BD = 2, default config), so the test
run's compilation cache (tests/conftest.py) hands the compiled program on.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from conftest import env_jit
from envs.arm import common
from envs.arm import robot as robot_lib

B = 16
BD = 2
CUBE_HALF = 0.0225
PARK = np.array([0.5, 0.55, CUBE_HALF, 1, 0, 0, 0], np.float32)  # cube out of the way


# ---- independent Panda forward kinematics (modified DH, Craig convention) ---------------
_DH = [  # (a_{i-1}, d_i, alpha_{i-1})
    (0.0, 0.333, 0.0), (0.0, 0.0, -np.pi / 2), (0.0, 0.316, np.pi / 2), (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2), (0.0, 0.0, np.pi / 2), (0.088, 0.0, np.pi / 2)]


def _tf(a, d, alpha, theta):
  ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
  return np.array([[ct, -st, 0, a], [st * ca, ct * ca, -sa, -d * sa],
                   [st * sa, ct * sa, ca, d * ca], [0, 0, 0, 1]])


def _dh_tcp(q):
  t = np.eye(4)
  for (a, d, alpha), th in zip(_DH, q):
    t = t @ _tf(a, d, alpha, th)
  t = t @ _tf(0.0, 0.107, 0.0, -np.pi / 4)  # flange, then the hand's -45 deg about z
  t = t @ _tf(0.0, 0.1034, 0.0, 0.0)        # TCP between the finger pads
  return t[:3, 3], t[:3, :3]


@pytest.fixture(scope="module")
def env():
  return envs.make("arm_pick_place")


@pytest.fixture(scope="module")
def rob(env):
  return env.robot


@pytest.fixture(scope="module")
def fns(env, rob):
  return dict(
      step=env_jit(jax.vmap(env.step)),
      rts=env_jit(jax.vmap(env.reset_to_state)),
      ik=env_jit(jax.vmap(rob.ik)),
      fk=env_jit(jax.vmap(rob.forward_kinematics)),
      self_contacts=env_jit(jax.vmap(rob.robot_self_contacts)))


def _kin_data(rob, qs):
  """Batched data with arm posture (and servo targets) ``qs`` [B, 7], for kinematics only
  (skips compiling mjx.forward, which the kinematic tests do not need)."""
  d = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(qs),) + x.shape), rob._data0)
  qs = jnp.asarray(qs, jnp.float32)
  return d.replace(qpos=d.qpos.at[:, :7].set(qs), ctrl=d.ctrl.at[:, :7].set(qs))


def _reset(env, fns, cube_qpos):
  """Batched env state at rest with the cube at ``cube_qpos`` [BD, 7], the gripper open and the
  pad far from the cube."""
  vecs = np.stack([env.make_state_vector(c, grip=0.0, pad_xy=(0.3, -0.25)) for c in cube_qpos])
  return fns["rts"](jnp.asarray(vecs))


def _rollout(fns, s, targets, grips, yaw=None):
  """Control steps of the env: TCP targets [T, BD, 3], gripper commands [T, BD], yaw [BD]."""
  yaw = np.zeros(BD) if yaw is None else yaw
  for target, grip in zip(targets, grips):
    a = np.concatenate([target, yaw[:, None], np.asarray(grip)[:, None]], -1)
    s = fns["step"](s, jnp.asarray(a, jnp.float32))
  return s


def test_fk_matches_dh(rob, fns):
  rng = np.random.default_rng(3)
  qs = rng.uniform(robot_lib.ARM_LOWER, robot_lib.ARM_UPPER, size=(B, 7)).astype(np.float32)
  qs[0], qs[1] = 0.0, robot_lib.HOME
  d = _kin_data(rob, qs)
  pos, rot = fns["fk"](d)
  for i in range(B):
    pos_ref, rot_ref = _dh_tcp(qs[i].astype(np.float64))
    np.testing.assert_allclose(np.asarray(pos[i]), pos_ref, atol=1e-3)
    np.testing.assert_allclose(np.asarray(rot[i]), rot_ref, atol=1e-3)
  # Closed form at q = 0: the TCP straight above the base, offset forward by a7.
  np.testing.assert_allclose(_dh_tcp(np.zeros(7))[0],
                             [0.088, 0, 0.333 + 0.316 + 0.384 - 0.107 - 0.1034], atol=1e-9)


def test_ik_reaches_workspace_and_respects_limits(rob, fns):
  """The controller's IK iterations (from HOME) converge on 16 targets over the table."""
  rng = np.random.default_rng(0)
  targets = jnp.asarray(rng.uniform([0.3, -0.3, 0.05], [0.7, 0.3, 0.4], size=(B, 3)), jnp.float32)
  d = _kin_data(rob, np.tile(robot_lib.HOME, (B, 1)))
  yaw = jnp.zeros(B)
  for _ in range(12):  # 12 control steps' worth of IK (2 iterations each)
    q = fns["ik"](d, targets, yaw)
    d = d.replace(ctrl=d.ctrl.at[:, :7].set(q), qpos=d.qpos.at[:, :7].set(q))
  pos, rot = fns["fk"](d)
  err = np.linalg.norm(np.asarray(pos) - np.asarray(targets), axis=-1)
  assert err.max() < 5e-3, err
  assert np.all(np.asarray(rot)[:, 2, 2] < -0.99)  # gripper points down
  q = np.asarray(q)
  assert np.all(q >= robot_lib.ARM_LOWER) and np.all(q <= robot_lib.ARM_UPPER)
  assert np.isfinite(q).all()


def test_grasp_lift_and_drop(env, fns):
  rng = np.random.default_rng(1)
  xy = rng.uniform([0.4, -0.15], [0.6, 0.15], size=(BD, 2)).astype(np.float32)
  s = _reset(env, fns, [np.asarray(common.cube_qpos(p, 0.0, CUBE_HALF)) for p in xy])
  at = lambda z: np.concatenate([xy, np.full((BD, 1), z)], -1)
  plan = ([(at(0.12), 0.0)] * 5 + [(at(CUBE_HALF), 0.0)] * 3 + [(at(CUBE_HALF), 1.0)] * 2
          + [(at(CUBE_HALF + 0.10), 1.0)] * 3)
  s = _rollout(fns, s, [p for p, _ in plan], [np.full(BD, g) for _, g in plan])
  d = s.pipeline_state
  cube_pos = np.asarray(d.qpos[:, 9:12])
  tcp, _ = fns["fk"](d)
  tcp = np.asarray(tcp)
  # Lifted 10 cm with the hand (a little slip allowed) and still between the fingers.
  assert np.all(cube_pos[:, 2] > CUBE_HALF + 0.08), cube_pos[:, 2]
  assert np.all(np.linalg.norm(cube_pos - tcp, axis=-1) < 0.015)
  fingers = np.asarray(d.qpos[:, 7:9])
  assert np.all(np.abs(fingers - CUBE_HALF) < 0.005), fingers  # pads pressed on the cube faces
  np.testing.assert_array_equal(np.asarray(s.metrics["grasped"]), 1)
  # Opening drops it back onto the table.
  drop = [(at(CUBE_HALF + 0.10), 0.0)] * 3
  s = _rollout(fns, s, [p for p, _ in drop], [np.full(BD, g) for _, g in drop])
  cube_pos = np.asarray(s.pipeline_state.qpos[:, 9:12])
  assert np.all(cube_pos[:, 2] < CUBE_HALF + 0.01), cube_pos[:, 2]
  np.testing.assert_array_equal(np.asarray(s.metrics["grasped"]), 0)


def test_random_rollout_finite_no_self_contact(env, rob, fns):
  """Random actions over the whole action box (TCP targets at its corners included, any yaw and
  gripper command): no self-contact, finite states, joints within their limits."""
  rng = np.random.default_rng(2)
  s = _reset(env, fns, np.tile(PARK, (BD, 1)))
  n = 6
  lo, hi = np.asarray(env.action_low), np.asarray(env.action_high)
  acts = rng.uniform(lo, hi, size=(n, BD, len(lo)))
  acts[:2, :, :3] = np.stack([lo[:3], hi[:3]])[:, None]  # two corners of the reachable box
  for a in acts:
    s = fns["step"](s, jnp.asarray(a, jnp.float32))
    assert int(jnp.sum(fns["self_contacts"](s.pipeline_state))) == 0
  d = s.pipeline_state
  assert np.isfinite(np.asarray(d.qpos)).all() and np.isfinite(np.asarray(d.qvel)).all()
  q = np.asarray(d.qpos[:, :7])
  assert np.all(q >= robot_lib.ARM_LOWER - 0.02) and np.all(q <= robot_lib.ARM_UPPER + 0.02)
  # No robot-robot geom pair is even a collision candidate (filtered at compile time).
  m = rob.mj_model
  mask = rob.robot_geom_mask
  for i in np.flatnonzero(mask):
    for j in np.flatnonzero(mask):
      if i < j:
        assert not ((m.geom_contype[i] & m.geom_conaffinity[j])
                    or (m.geom_contype[j] & m.geom_conaffinity[i])), (i, j)
