"""A MuJoCo C (CPU) twin of the arm tasks' `step`, for fast host-side checks of the experts.

MJX on this repo's shared 2-core CPU costs seconds per arm control step (it is meant for
accelerators), so expert success over dozens of episodes cannot be measured through the MJX
env here. ``NativeRunner`` runs the same model (``env.robot.mj_model``), the same controller
(``Robot.ik`` re-implemented in numpy: DLS iterations from the commanded posture, error clips,
null-space pull, joint clamps; then ``n_substeps`` ``mj_step``) and the same reset states
(``env.reset`` / ``reset_to_state`` vectors), and feeds the experts and the env's own metric
functions a light pytree with the fields they read (``qpos``, ``qvel``, ``ctrl``, ``site_xpos``,
``site_xmat``, ``mocap_pos``). The physics is MuJoCo's C implementation of the same equations and
solver options as MJX (contacts can differ slightly: MJX's colliders are its own), so its numbers
are a proxy for the MJX env's; ``tests/envs/test_arm_tasks.py`` checks that the two agree over a
few steps.

    runner = NativeRunner(env)
    res = runner.rollout(expert, state_vectors, rng, n_steps)   # numpy results
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs import base
from envs.arm import robot as robot_lib


@struct.dataclass
class LiteData:
  """The mjx.Data fields the arm experts and metrics read (batched or not)."""
  qpos: jax.Array
  qvel: jax.Array
  ctrl: jax.Array
  site_xpos: jax.Array
  site_xmat: jax.Array
  mocap_pos: jax.Array


class NativeRunner:
  """Batched host loop: MuJoCo C physics + numpy IK, JAX expert and metrics (see module doc)."""

  def __init__(self, env):
    self.env = env
    self.robot = env.robot
    self.m = env.robot.mj_model
    self.nq, self.nv, self.nu = self.m.nq, self.m.nv, self.m.nu
    self._dk = mujoco.MjData(self.m)   # scratch data for IK kinematics
    self._metrics = jax.jit(jax.vmap(env._metrics))

  # ---- state <-> MjData ------------------------------------------------------------------
  def load(self, vec) -> mujoco.MjData:
    vec = np.asarray(vec, np.float64)
    d = mujoco.MjData(self.m)
    nq, nv, nu = self.nq, self.nv, self.nu
    d.qpos[:] = vec[:nq]
    d.qvel[:] = vec[nq:nq + nv]
    d.ctrl[:] = vec[nq + nv:nq + nv + nu]
    if len(vec) > nq + nv + nu and self.m.nmocap:  # pick-place: pad x, y
      d.mocap_pos[0, :2] = vec[nq + nv + nu:nq + nv + nu + 2]
    mujoco.mj_forward(self.m, d)
    return d

  def lite(self, ds) -> LiteData:
    f = lambda get: jnp.asarray(np.stack([get(d) for d in ds]), jnp.float32)
    return LiteData(qpos=f(lambda d: d.qpos), qvel=f(lambda d: d.qvel), ctrl=f(lambda d: d.ctrl),
                    site_xpos=f(lambda d: d.site_xpos), site_xmat=f(lambda d: d.site_xmat),
                    mocap_pos=f(lambda d: d.mocap_pos if self.m.nmocap else np.zeros((0, 3))))

  # ---- controller ------------------------------------------------------------------------
  def ik(self, d, target, yaw):
    """numpy twin of ``Robot.ik`` (from the commanded posture ``d.ctrl[:7]``)."""
    rob, cfg, m, dk = self.robot, self.robot.config, self.m, self._dk
    q = d.ctrl[:7].astype(np.float64).copy()
    c, s = np.cos(yaw), np.sin(yaw)
    rot_t = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ rob.down_rot.astype(np.float64)
    w = np.array([1, 1, 1, cfg.rot_weight, cfg.rot_weight, cfg.rot_weight])
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    dk.qpos[:] = d.qpos
    for _ in range(cfg.ik_iters):
      dk.qpos[rob.arm_qadr] = q
      mujoco.mj_kinematics(m, dk)
      mujoco.mj_comPos(m, dk)
      pos = dk.site_xpos[rob.tcp_site]
      rot = dk.site_xmat[rob.tcp_site].reshape(3, 3)
      e_pos = _clip_norm(np.asarray(target, np.float64) - pos, cfg.max_pos_step)
      e_rot = _clip_norm(0.5 * np.sum(np.cross(rot.T, rot_t.T), axis=0), cfg.max_rot_step)
      mujoco.mj_jacSite(m, dk, jacp, jacr, rob.tcp_site)
      jw = np.concatenate([jacp[:, rob.arm_dof], jacr[:, rob.arm_dof]]) * w[:, None]
      err = np.concatenate([e_pos, e_rot]) * w
      j_pinv = jw.T @ np.linalg.inv(jw @ jw.T + cfg.ik_damping ** 2 * np.eye(6))
      dq = j_pinv @ err + (np.eye(7) - j_pinv @ jw) @ (cfg.nullspace_gain * (robot_lib.HOME - q))
      q = np.clip(q + dq, robot_lib.ARM_LOWER, robot_lib.ARM_UPPER)
    return q

  def control_step(self, d, target, grip, yaw):
    q = self.ik(d, target, yaw)
    d.ctrl[:7] = np.clip(q, robot_lib.ARM_LOWER, robot_lib.ARM_UPPER)
    d.ctrl[7] = robot_lib.FINGER_OPEN * (1.0 - np.clip(grip, 0.0, 1.0))
    for _ in range(self.robot.n_substeps):
      mujoco.mj_step(self.m, d)

  def apply(self, d, action):
    """One env step's physics for an (unclipped) env action."""
    env = self.env
    a = np.clip(np.asarray(action, np.float64), np.asarray(env.action_low),
                np.asarray(env.action_high))
    if env.action_size == 3:      # block push: xyz, gripper closed, home yaw
      self.control_step(d, a, 1.0, 0.0)
    else:                         # pick-place: xyz, yaw, gripper
      self.control_step(d, a[:3], a[4], a[3])

  # ---- rollout ---------------------------------------------------------------------------
  def rollout(self, expert, state_vectors, rng, n_steps: int | None = None,
              record_every: int = 0):
    """Runs the expert from each state vector; returns numpy arrays: 'success' [N] (held at any
    step), 'first_success' [N] (step, -1 never), 'max_<metric>' [N], 'labels' (the expert's
    episode labels), 'final' (LiteData, numpy), 'seconds' and, with record_every, 'frames'
    (list of (t, obs 'state' [N, D]))."""
    n_steps = int(n_steps or self.env.episode_length)
    ds = [self.load(v) for v in np.asarray(state_vectors)]
    n = len(ds)
    lite = self.lite(ds)
    env_state = self._state(lite)
    pstate = expert.init(env_state)
    act = jax.jit(expert.act)
    obs_fn = jax.jit(jax.vmap(self.env._obs))
    maxima, first, frames = None, np.full(n, -1), []
    t0 = time.time()
    for t in range(n_steps):
      pstate, action = act(None, pstate, env_state, jax.random.fold_in(rng, t))
      action = np.asarray(action)
      for i, d in enumerate(ds):
        self.apply(d, action[i])
      lite = self.lite(ds)
      env_state = self._state(lite)
      met = jax.device_get(env_state.metrics)
      maxima = met if maxima is None else {k: np.maximum(maxima[k], v) for k, v in met.items()}
      first = np.where((first < 0) & (met["success"] > 0), t + 1, first)
      if record_every and t % record_every == 0:
        frames.append((t, np.asarray(obs_fn(lite)["state"])))
    out = dict(success=first > 0, first_success=first,
               **{f"max_{k}": v for k, v in maxima.items()},
               labels=jax.device_get(expert.episode_labels(pstate)) if hasattr(
                   expert, "episode_labels") else {},
               final=jax.device_get(lite), seconds=time.time() - t0)
    if record_every:
      out["frames"] = frames
    return out

  def _state(self, lite):
    met = self._metrics(lite)
    n = lite.qpos.shape[0]
    return base.State(pipeline_state=lite, obs={}, reward=met["reward"],
                      done=jnp.zeros((n,), bool), metrics=met,
                      info={"step": jnp.zeros((n,), jnp.int32)})


def _clip_norm(v, m):
  nv = np.linalg.norm(v)
  return v * min(1.0, m / max(nv, 1e-9))
