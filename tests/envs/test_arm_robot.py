"""The arm robot (envs/arm/robot.py) against independent references.

MJX on CPU compiles slowly and, for this 15-DOF contact model, steps slowly (~60 ms per env
step on the shared 2-core CPU, vmap does not amortise it), so: kinematics-only checks (FK, IK)
run batched at B = 16; dynamics (grasp/lift/drop, random rollout) go through ONE compiled control
step at batch BD = 2, shared by the tests of the module.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
def rob():
  return robot_lib.Robot(objects_xml=robot_lib.cube_xml(pos=(0.5, 0.55, None)))


@pytest.fixture(scope="module")
def fns(rob):
  return dict(
      step=jax.jit(jax.vmap(rob.control_step)),
      ik=jax.jit(jax.vmap(rob.ik)),
      fk=jax.jit(jax.vmap(rob.forward_kinematics)),
      fk_d=jax.jit(jax.vmap(rob.forward_kinematics)),
      reset_d=jax.jit(jax.vmap(lambda oq: rob.reset(object_qpos=oq))),
      self_contacts=jax.jit(jax.vmap(rob.robot_self_contacts)))


def _kin_data(rob, qs):
  """Batched data with arm posture (and servo targets) ``qs`` [B, 7], for kinematics only
  (skips compiling mjx.forward, which the kinematic tests do not need)."""
  d = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(qs),) + x.shape), rob._data0)
  qs = jnp.asarray(qs, jnp.float32)
  return d.replace(qpos=d.qpos.at[:, :7].set(qs), ctrl=d.ctrl.at[:, :7].set(qs))


def _rollout(fns, d, targets, grips):
  """Run control steps; targets [T, B, 3], grips [T, B]; returns the final data."""
  yaw = jnp.zeros(BD)
  for t in range(len(targets)):
    d = fns["step"](d, jnp.asarray(targets[t], jnp.float32), jnp.asarray(grips[t], jnp.float32),
                    yaw)
  return d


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


def test_grasp_lift_and_drop(rob, fns):
  rng = np.random.default_rng(1)
  xy = rng.uniform([0.4, -0.15], [0.6, 0.15], size=(BD, 2)).astype(np.float32)
  cube = np.concatenate([xy, np.full((BD, 1), CUBE_HALF), np.tile([[1, 0, 0, 0]], (BD, 1))], -1)
  d = fns["reset_d"](jnp.asarray(cube, jnp.float32))
  at = lambda z: np.concatenate([xy, np.full((BD, 1), z)], -1)
  plan = ([(at(0.12), 0.0)] * 5 + [(at(CUBE_HALF), 0.0)] * 3 + [(at(CUBE_HALF), 1.0)] * 2
          + [(at(CUBE_HALF + 0.10), 1.0)] * 3)
  d = _rollout(fns, d, [p for p, _ in plan], [np.full(BD, g) for _, g in plan])
  cube_pos = np.asarray(d.qpos[:, 9:12])
  tcp, _ = fns["fk_d"](d)
  tcp = np.asarray(tcp)
  # Lifted 10 cm with the hand (a little slip allowed) and still between the fingers.
  assert np.all(cube_pos[:, 2] > CUBE_HALF + 0.08), cube_pos[:, 2]
  assert np.all(np.linalg.norm(cube_pos - tcp, axis=-1) < 0.015)
  fingers = np.asarray(d.qpos[:, 7:9])
  assert np.all(np.abs(fingers - CUBE_HALF) < 0.005), fingers  # pads pressed on the cube faces
  # Opening drops it back onto the table.
  drop = [(at(CUBE_HALF + 0.10), 0.0)] * 3
  d = _rollout(fns, d, [p for p, _ in drop], [np.full(BD, g) for _, g in drop])
  cube_pos = np.asarray(d.qpos[:, 9:12])
  assert np.all(cube_pos[:, 2] < CUBE_HALF + 0.01), cube_pos[:, 2]


def test_random_rollout_finite_no_self_contact(rob, fns):
  rng = np.random.default_rng(2)
  d = fns["reset_d"](jnp.tile(PARK, (BD, 1)))
  n = 6
  targets = rng.uniform([0.2, -0.5, -0.05], [0.8, 0.5, 0.6], size=(n, BD, 3))
  grips = rng.uniform(0, 1, size=(n, BD))
  yaw = jnp.asarray(rng.uniform(-1.5, 1.5, size=(BD,)), jnp.float32)
  for t in range(n):
    d = fns["step"](d, jnp.asarray(targets[t], jnp.float32), jnp.asarray(grips[t], jnp.float32),
                    yaw)
    assert int(jnp.sum(fns["self_contacts"](d))) == 0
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
