"""Shared pieces of the arm tasks (envs/arm/block_push.py, envs/arm/pick_place.py).

* ``ArmTask``: the parts of `envs.base.Env` every arm task shares -- the MJX robot with the task's
  objects spliced in (``Robot(objects_xml=...)``, objects at qpos 9+), a start posture, the exact
  state vector, proprioception, and one Cartesian control step per `step`.
* State vectors are exact: ``[qpos (nq), qvel (nv), ctrl (nu)]`` of the MJX data, so
  ``state_vector(reset_to_state(v)) == v`` (``reset_to_state`` runs ``mjx.forward`` on it).
  ``ArmTask.make_state_vector`` builds one at rest from object poses (for hand-made states).
* Helpers: quaternion <-> yaw, the start posture solved on the host once (MuJoCo C DLS IK),
  a top-down raster (``raster``).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import base
from envs import camera as camera_lib
from envs.arm import robot as robot_lib


def yaw_quat(yaw):
  """MuJoCo quaternion (w, x, y, z) of a rotation by ``yaw`` about world z."""
  yaw = jnp.asarray(yaw, jnp.float32)
  return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)],
                   -1)


def quat_yaw(q):
  """Yaw about world z of a MuJoCo quaternion (w, x, y, z) [..., 4] (exact for z rotations)."""
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap_quarter(a):
  """Angle wrapped to [-pi/4, pi/4): the yaw of a cube up to its 90-degree symmetry."""
  return jnp.mod(a + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4


def solve_posture(robot: robot_lib.Robot, tcp_target, yaw: float = 0.0, iters: int = 200):
  """Arm joint angles [7] (float32) putting the TCP at ``tcp_target`` pointing down, by DLS on
  the host (MuJoCo C), from HOME; used once per env for the start posture."""
  m = robot.mj_model
  d = mujoco.MjData(m)
  q = robot_lib.HOME.astype(np.float64).copy()
  c, s = np.cos(yaw), np.sin(yaw)
  rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
  rot_t = rz @ robot.down_rot.astype(np.float64)
  jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
  for _ in range(iters):
    d.qpos[robot.arm_qadr] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    pos = d.site_xpos[robot.tcp_site]
    rot = d.site_xmat[robot.tcp_site].reshape(3, 3)
    e = np.concatenate([np.asarray(tcp_target) - pos,
                        0.5 * np.sum(np.cross(rot.T, rot_t.T), axis=0)])
    mujoco.mj_jacSite(m, d, jacp, jacr, robot.tcp_site)
    j = np.concatenate([jacp[:, robot.arm_dof], jacr[:, robot.arm_dof]])
    dq = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), e)
    null = np.eye(7) - np.linalg.pinv(j) @ j
    q = np.clip(q + dq + null @ (0.1 * (robot_lib.HOME - q)), robot_lib.ARM_LOWER,
                robot_lib.ARM_UPPER)
  return q.astype(np.float32)


@dataclasses.dataclass(frozen=True)
class ImageConfig:
  """The image settings every arm task's config has (its fields come first in the task config)."""
  # Compute obs['image'] every step, and the side (px) of it, of `render` and of the cameras.
  image_obs: bool = False
  render_size: int = 96
  # Model cameras ('top', 'front') ray-cast every step into obs['image_<name>'] (envs/camera.py).
  cameras: tuple = ()


class ArmTask(base.Env):
  """Base of the arm tasks: subclasses set ``self.robot``, ``self.q_start`` and implement
  ``_object_qpos_reset``, ``_obs``, ``_metrics``, ``_ctrl_from_action``, ``render``."""

  robot: robot_lib.Robot
  q_start: np.ndarray

  def _finish_init(self):
    m = self.robot.mj_model
    self.nq, self.nv, self.nu = int(m.nq), int(m.nv), int(m.nu)
    self._cameras = {name: camera_lib.RayCamera(m, self.robot.model, name, self.config.render_size)
                     for name in self.config.cameras}

  # ---- ray-cast camera images (envs/camera.py) -------------------------------------------
  def _camera_shapes(self) -> dict[str, tuple[int, ...]]:
    s = self.config.render_size
    return {f"image_{name}": (s, s, 3) for name in self._cameras}

  def _camera_obs(self, data) -> dict[str, jax.Array]:
    return {f"image_{name}": cam.render(data)[0] for name, cam in self._cameras.items()}

  @property
  def camera_names(self) -> tuple[str, ...]:
    """The model's cameras (any of them can be rendered, or listed in ``cameras``)."""
    m = self.robot.mj_model
    return tuple(m.camera(i).name for i in range(m.ncam))

  def render_camera(self, state: base.State, name: str):
    """(uint8 [S, S, 3] colour, float32 [S, S] depth in m) of camera `name` ('top', 'front')
    ray-cast at ``render_size``; any model camera works, not only those in ``cameras``."""
    cam = self._cameras.get(name) or camera_lib.RayCamera(
        self.robot.mj_model, self.robot.model, name, self.config.render_size)
    return cam.render(state.pipeline_state)

  # ---- interface -------------------------------------------------------------------------
  @property
  def episode_length(self) -> int:
    return int(self.config.episode_length)

  @property
  def control_dt(self) -> float:
    return float(self.robot.n_substeps * self.robot.timestep)

  def state_vector(self, state: base.State) -> jax.Array:
    d = state.pipeline_state
    return jnp.concatenate([d.qpos, d.qvel, d.ctrl]).astype(jnp.float32)

  def reset_to_state(self, vec: jax.Array) -> base.State:
    vec = jnp.asarray(vec, jnp.float32)
    nq, nv, nu = self.nq, self.nv, self.nu
    d = self.robot._data0.replace(qpos=vec[:nq], qvel=vec[nq:nq + nv], ctrl=vec[nq + nv:nq + nv + nu])
    d = mjx.forward(self.robot.model, d)
    return self._initial_state(d, jax.random.PRNGKey(0))

  def make_state_vector(self, object_qpos, q=None, grip: float = 1.0) -> np.ndarray:
    """A state vector at rest: arm at ``q`` (default: the start posture) with servos holding it,
    gripper command ``grip``, objects at ``object_qpos`` (qpos[9:], e.g. from
    ``cube_qpos``). Host-side numpy, for hand-made states (tests, fixtures)."""
    q = self.q_start if q is None else np.asarray(q, np.float32)
    finger = robot_lib.FINGER_OPEN * (1.0 - float(np.clip(grip, 0, 1)))
    qpos = np.asarray(self.robot.mj_model.qpos0, np.float32).copy()
    qpos[self.robot.arm_qadr] = q
    qpos[self.robot.finger_qadr] = finger
    qpos[9:] = np.asarray(object_qpos, np.float32).reshape(-1)
    ctrl = np.concatenate([q, [finger]]).astype(np.float32)
    return np.concatenate([qpos, np.zeros(self.nv, np.float32), ctrl]).astype(np.float32)

  def _rest_vector(self, object_qpos, grip):
    """JAX twin of ``make_state_vector`` (start posture): the state vector of a reset, without
    running MJX (``reset_vector``; used by envs/arm/native.py)."""
    finger = robot_lib.FINGER_OPEN * (1.0 - jnp.clip(jnp.asarray(grip, jnp.float32), 0.0, 1.0))
    q = jnp.asarray(self.q_start)
    qpos = jnp.asarray(self.robot.mj_model.qpos0, jnp.float32)
    qpos = qpos.at[self.robot.arm_qadr].set(q).at[self.robot.finger_qadr].set(finger)
    qpos = qpos.at[9:].set(jnp.asarray(object_qpos, jnp.float32))
    return jnp.concatenate([qpos, jnp.zeros(self.nv, jnp.float32), q, finger[None]])

  # ---- shared helpers --------------------------------------------------------------------
  def _reset_data(self, object_qpos, grip):
    return self.robot.reset(q=self.q_start, grip=grip, object_qpos=object_qpos)

  def _initial_state(self, data, rng) -> base.State:
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
      rng = jax.random.key_data(rng)
    metrics = self._metrics(data, jnp.asarray(0, jnp.int32))
    return base.State(pipeline_state=data, obs=self._obs(data), reward=metrics["reward"],
                      done=jnp.asarray(False), metrics=metrics,
                      info={"step": jnp.asarray(0, jnp.int32), "rng": rng})

  def _advance(self, state: base.State, data) -> base.State:
    step = state.info["step"] + 1
    metrics = self._metrics(data, step)
    done = step >= self.config.episode_length
    if self.config.terminate_on_success:
      done = done | (metrics["success"] > 0)
    return base.State(pipeline_state=data, obs=self._obs(data), reward=metrics["reward"],
                      done=done, metrics=metrics, info=dict(state.info, step=step))

  def _proprio(self, data):
    """Joint positions [7], TCP position [3], gripper opening between the pads (m) [1]."""
    tcp = data.site_xpos[self.robot.tcp_site]
    width = jnp.sum(data.qpos[self.robot.finger_qadr])[None]
    return data.qpos[self.robot.arm_qadr], tcp, width

  def tcp_pos(self, data):
    return data.site_xpos[self.robot.tcp_site]


def cube_qpos(xy, yaw, half):
  """qpos [7] of a free cube resting on the table at ``xy`` with ``yaw`` (JAX or numpy)."""
  xy = jnp.asarray(xy, jnp.float32)
  return jnp.concatenate([xy, jnp.full((1,), half, jnp.float32), yaw_quat(yaw)])


# ---- top-down raster ---------------------------------------------------------------------
def pixel_grid(size: int, center, extent):
  """World (x, y) of each pixel centre of a top-down image [size, size, 2]: image up = +x (away
  from the robot), image right = -y (the robot's right), ``extent`` metres across."""
  u = (jnp.arange(size, dtype=jnp.float32) + 0.5) / size - 0.5
  rows, cols = jnp.meshgrid(u, u, indexing="ij")
  x = center[0] - rows * extent
  y = center[1] - cols * extent
  return jnp.stack([x, y], -1)


def in_box(pts, xy, yaw, half):
  """Mask of points [..., 2] inside a square of half-size ``half`` at ``xy`` rotated by ``yaw``."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  rel = pts - xy
  lx = c * rel[..., 0] + s * rel[..., 1]
  ly = -s * rel[..., 0] + c * rel[..., 1]
  return (jnp.abs(lx) <= half) & (jnp.abs(ly) <= half)


def in_disk(pts, xy, r):
  return jnp.sum(jnp.square(pts - xy), -1) <= r * r


def paint(img, mask, rgb):
  return jnp.where(mask[..., None], jnp.asarray(rgb, jnp.float32), img)
