"""The Panda-like arm of the arm environments: model loading, forward kinematics, differential IK.

Everything here is a pure function of an ``mjx.Data`` (jittable, vmappable); the ``Robot`` object
only holds the compiled model and static indices, closed over by the jitted functions.

Control scheme (why it looks like this):

* The policy acts in Cartesian space at ``control_dt`` (10 Hz default): a TCP target position,
  an optional yaw about world z (the gripper always points straight down, the orientation of
  the home posture), and a gripper command in [0, 1] (0 = open 0.08 m, 1 = closed).
* Each control step runs ``ik_iters`` damped-least-squares (DLS) iterations on the TCP site's
  6 x 7 Jacobian. The iterations start from the *commanded* joint posture (``data.ctrl[:7]``),
  not the measured one: IK is then purely kinematic and deterministic, it does not wind up when
  the arm lags its servos or is blocked by a contact (the servos then press like an impedance
  controller), and gravity sag is absent anyway because the arm bodies have gravcomp. Each
  iteration's Cartesian error is clipped (``max_pos_step``, ``max_rot_step``), which bounds the
  commanded TCP speed, and the resulting posture is clamped to the joint limits.
* A null-space term pulls the posture toward ``HOME`` so that the 7th DOF (elbow) does not drift
  over long rollouts and the arm stays far from its limits.
* The joint targets and the finger target go to position actuators; ``n_substeps`` MuJoCo steps
  (``control_dt / timestep``) follow in a ``lax.scan``.
"""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

XML_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "panda.xml")
OBJECTS_MARKER = "<!-- OBJECTS -->"

# The classic Panda "ready" posture: TCP ~0.31 m in front of the base, pointing down.
HOME = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4], np.float32)
ARM_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973], np.float32)
ARM_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973], np.float32)
FINGER_OPEN = 0.04  # per-finger slide at gripper command 0 (0.08 m between the pads)
ARM_BODIES = ("link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand",
              "left_finger", "right_finger")


def cube_xml(name: str = "cube", half: float = 0.0225, mass: float = 0.1,
             friction: float = 1.0, pos=(0.5, 0.0, None), rgba="0.8 0.2 0.2 1") -> str:
  """MJCF of a free box for ``objects_xml`` (4.5 cm, 100 g wooden-block-like by default)."""
  z = half if pos[2] is None else pos[2]
  return (f'<body name="{name}" pos="{pos[0]} {pos[1]} {z}"><freejoint name="{name}_free"/>'
          f'<geom name="{name}" type="box" size="{half} {half} {half}" mass="{mass}" '
          f'contype="1" conaffinity="7" condim="3" group="0" friction="{friction} 0.005 0.0001" '
          f'solref="0.01 1" solimp="0.95 0.99 0.001" rgba="{rgba}"/></body>')


def load_model(xml_string: str | None = None, objects_xml: str = "") -> mujoco.MjModel:
  """The arm + table model; ``objects_xml`` (task bodies) goes into the worldbody after the arm,
  so the arm's qpos/qvel/ctrl indices (0..8 / 0..8 / 0..7) are the same in every task."""
  if xml_string is None and not objects_xml:
    return mujoco.MjModel.from_xml_path(XML_PATH)
  if xml_string is None:
    with open(XML_PATH) as f:
      xml_string = f.read()
  return mujoco.MjModel.from_xml_string(xml_string.replace(OBJECTS_MARKER, objects_xml))


@dataclasses.dataclass(frozen=True)
class RobotConfig:
  """Controller settings (defaults: 10 Hz Cartesian control)."""
  control_dt: float = 0.1
  ik_iters: int = 2
  ik_damping: float = 0.05       # DLS lambda (m / rad): keeps steps bounded near singularities
  rot_weight: float = 0.5        # orientation error weight relative to position (m per rad)
  max_pos_step: float = 0.04     # Cartesian position error clip per IK iteration (m)
  max_rot_step: float = 0.3      # orientation error clip per IK iteration (rad)
  nullspace_gain: float = 0.2    # fraction of (HOME - q) per iteration, projected to the null space


def _clip_norm(v, max_norm):
  n = jnp.linalg.norm(v)
  return v * jnp.minimum(1.0, max_norm / jnp.maximum(n, 1e-9))


def _rotz(yaw):
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  z, o = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


class Robot:
  """The compiled MJX arm model plus its kinematics and controller (see module docstring)."""

  def __init__(self, config: RobotConfig = RobotConfig(), xml_string: str | None = None,
               objects_xml: str = ""):
    self.config = config
    self.mj_model = load_model(xml_string, objects_xml)
    self.model = mjx.put_model(self.mj_model)
    m = self.mj_model
    self.timestep = float(m.opt.timestep)
    self.n_substeps = max(1, int(round(config.control_dt / self.timestep)))
    self.tcp_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    self.tcp_body = int(m.site_bodyid[self.tcp_site])
    joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}") for i in range(1, 8)]
    fingers = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
               for n in ("finger_left", "finger_right")]
    self.arm_qadr = np.array([m.jnt_qposadr[j] for j in joints])
    self.arm_dof = np.array([m.jnt_dofadr[j] for j in joints])
    self.finger_qadr = np.array([m.jnt_qposadr[j] for j in fingers])
    body_ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ARM_BODIES]
    # geom id -> belongs to the robot (for the arm-arm contact check).
    self.robot_geom_mask = np.isin(m.geom_bodyid, body_ids)
    self._data0 = mjx.make_data(self.model)
    # The fixed "down" TCP orientation = the TCP orientation at HOME (computed on the CPU).
    d = mujoco.MjData(m)
    d.qpos[self.arm_qadr] = HOME
    mujoco.mj_kinematics(m, d)
    self.down_rot = np.array(d.site_xmat[self.tcp_site].reshape(3, 3), np.float32)
    self.home_tcp = np.array(d.site_xpos[self.tcp_site], np.float32)

  # ---- state ---------------------------------------------------------------------------
  def reset(self, q=HOME, grip=0.0, object_qpos=None) -> mjx.Data:
    """Data at rest with the arm at ``q``, the gripper at ``grip`` and servos holding them.

    object_qpos: qpos of the bodies after the arm (``qpos[9:]``); default: as in the XML.
    """
    q = jnp.asarray(q, jnp.float32)
    finger = FINGER_OPEN * (1.0 - jnp.clip(jnp.asarray(grip, jnp.float32), 0.0, 1.0))
    qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
    qpos = qpos.at[self.arm_qadr].set(q).at[self.finger_qadr].set(finger)
    if object_qpos is not None:
      qpos = qpos.at[9:].set(jnp.asarray(object_qpos, jnp.float32))
    ctrl = jnp.concatenate([q, finger[None]])
    d = self._data0.replace(qpos=qpos, ctrl=ctrl)
    return mjx.forward(self.model, d)

  # ---- kinematics ----------------------------------------------------------------------
  def forward_kinematics(self, data: mjx.Data):
    """TCP position [3] and rotation matrix [3, 3] (columns = TCP axes in world) at data.qpos."""
    d = mjx.kinematics(self.model, data)
    return d.site_xpos[self.tcp_site], d.site_xmat[self.tcp_site].reshape(3, 3)

  def _tcp_and_jacobian(self, data: mjx.Data, q_arm):
    qpos = data.qpos.at[self.arm_qadr].set(q_arm)
    d = mjx.kinematics(self.model, data.replace(qpos=qpos))
    d = mjx.com_pos(self.model, d)
    pos = d.site_xpos[self.tcp_site]
    rot = d.site_xmat[self.tcp_site].reshape(3, 3)
    jacp, jacr = mjx.jac(self.model, d, pos, self.tcp_body)  # (nv, 3) each
    jac = jnp.concatenate([jacp[self.arm_dof].T, jacr[self.arm_dof].T], axis=0)  # (6, 7)
    return pos, rot, jac

  def target_rotation(self, yaw=0.0):
    """The TCP pointing straight down, rotated by ``yaw`` about world z from the HOME yaw."""
    return _rotz(jnp.asarray(yaw, jnp.float32)) @ jnp.asarray(self.down_rot)

  def ik(self, data: mjx.Data, ee_target, yaw=0.0, q_start=None):
    """Joint-position targets [7] moving the TCP toward ``ee_target`` (DLS + null space)."""
    cfg = self.config
    q = data.ctrl[:7] if q_start is None else jnp.asarray(q_start, jnp.float32)
    target = jnp.asarray(ee_target, jnp.float32)
    rot_t = self.target_rotation(yaw)
    w = jnp.array([1.0, 1.0, 1.0, cfg.rot_weight, cfg.rot_weight, cfg.rot_weight])
    home, lo, hi = jnp.asarray(HOME), jnp.asarray(ARM_LOWER), jnp.asarray(ARM_UPPER)
    eye6 = jnp.eye(6)

    def body(_, q):  # a fori_loop, not unrolled: MJX kinematics is slow to compile on CPU
      pos, rot, jac = self._tcp_and_jacobian(data, q)
      e_pos = _clip_norm(target - pos, cfg.max_pos_step)
      # Small-angle rotation taking rot to rot_t (world frame).
      e_rot = 0.5 * jnp.sum(jnp.cross(rot.T, rot_t.T), axis=0)
      e_rot = _clip_norm(e_rot, cfg.max_rot_step)
      jw = jac * w[:, None]
      err = jnp.concatenate([e_pos, e_rot]) * w
      a = jw @ jw.T + (cfg.ik_damping ** 2) * eye6
      j_pinv = jw.T @ jnp.linalg.solve(a, eye6)  # (7, 6) damped pseudo-inverse
      dq = j_pinv @ err
      null = jnp.eye(7) - j_pinv @ jw
      dq = dq + null @ (cfg.nullspace_gain * (home - q))
      return jnp.clip(q + dq, lo, hi)

    q = jax.lax.fori_loop(0, cfg.ik_iters, body, q)
    return q

  # ---- control -------------------------------------------------------------------------
  def grip_target(self, grip):
    """Per-finger slide target (m) for a gripper command in [0, 1] (0 open, 1 closed)."""
    return FINGER_OPEN * (1.0 - jnp.clip(jnp.asarray(grip, jnp.float32), 0.0, 1.0))

  def step_joints(self, data: mjx.Data, q_target, grip, n_substeps: int | None = None):
    """Hold joint targets ``q_target`` [7] and gripper ``grip`` for one control step."""
    q_target = jnp.clip(jnp.asarray(q_target, jnp.float32), ARM_LOWER, ARM_UPPER)
    ctrl = jnp.concatenate([q_target, self.grip_target(grip)[None]])
    d = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))
    n = self.n_substeps if n_substeps is None else int(n_substeps)

    def sub(d, _):
      return mjx.step(self.model, d), None

    d, _ = jax.lax.scan(sub, d, None, length=n)
    return d

  def control_step(self, data: mjx.Data, ee_target, grip, yaw=0.0,
                   n_substeps: int | None = None):
    """One Cartesian control step: IK toward ``ee_target`` [3] (yaw about z), then substeps."""
    return self.step_joints(data, self.ik(data, ee_target, yaw), grip, n_substeps)

  # ---- checks --------------------------------------------------------------------------
  def robot_self_contacts(self, data: mjx.Data):
    """Number of active contacts (dist < 0) whose two geoms both belong to the robot."""
    impl = getattr(data, "_impl", None)
    c = impl.contact if impl is not None and hasattr(impl, "contact") else data.contact
    mask = jnp.asarray(self.robot_geom_mask)
    both = mask[c.geom1] & mask[c.geom2]
    return jnp.sum(both & (c.dist < 0))


# Function-style aliases (``robot`` first), for code that prefers free functions.
def forward_kinematics(robot: Robot, data: mjx.Data):
  return robot.forward_kinematics(data)


def control_step(robot: Robot, data: mjx.Data, ee_target, grip, yaw=0.0,
                 n_substeps: int | None = None):
  return robot.control_step(data, ee_target, grip, yaw, n_substeps)
