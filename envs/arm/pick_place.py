"""arm_pick_place: pick a cube up and place it on a target pad, with the MJX Panda.

Scene: the table, one free 4.5 cm cube ('cube', 100 g) and a flat 10 x 10 cm target pad painted on
the table (a mocap body without collision; its position is part of the state).

Action [5]: TCP target x, y, z (m, world frame), TCP yaw about world z relative to the home yaw
(rad, in [-pi/2, pi/2]; the gripper is symmetric under a half turn, so this covers every grasp
orientation), gripper command in [0, 1] (0 open 8 cm, 1 closed). Clipped to
``[action_low, action_high]``. Each `step` runs the robot's DLS IK toward the target pose and 20
physics substeps (10 Hz control, `Robot.control_step`).

Reset: the cube at a uniform (x, y) in ``cube_low..cube_high`` with a uniform yaw; the pad at a
uniform (x, y) in ``pad_low..pad_high`` at least ``min_separation`` from the cube (the first of 16
candidate draws that is far enough; a fallback mirrors the cube through the region's centre).

Observations (``State.obs``):
  'state'      [17] arm joint positions (7), TCP position (3), pad opening between the fingers
                    (1, m), cube x, y, z, yaw (wrapped to [-pi/4, pi/4): cube symmetry), pad x, y.
  'agent_pos'  [4]  TCP x, y, z and finger opening.
  'cube'       [4]  cube x, y, z, yaw.
  'pad'        [2]  pad centre x, y.
  'image'      [R, R, 3] uint8 top-down raster (only with ``image_obs``).
  'image_<cam>' [R, R, 3] uint8 ray-cast view of model camera <cam> ('top', 'front'), for each
                    name in ``cameras``.

Metrics:
  'on_pad'   the cube's centre is within the pad's extent (|dx|, |dy| <= pad_half) and it rests
             near the table (centre below cube_half + rest_tol).
  'success'  on_pad, the cube's speed below ``max_speed`` and the gripper open (pad opening above
             ``open_width``): placed and released.
  'grasped'  the cube is between the pads (within 2 cm of the TCP) and lifted 2 cm off the table.
  'reward'   = success (the score metric: its episode max is 1 exactly when success was reached).
Episode length: 100 control steps (10 s at 10 Hz); the scripted expert succeeds after 32 steps
on average, 80 at most (512 resets, MuJoCo C twin envs/arm/native.py; 32 and 35 in 2 MJX
episodes), so 100 leaves ~3x the mean for slower learned policies.

State vectors: ``[qpos, qvel, ctrl, pad x, y]`` (exact; see envs/arm/common.py);
``make_state_vector(object_qpos, pad_xy=...)`` builds one at rest.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import base
from envs.arm import common
from envs.arm import robot as robot_lib


@dataclasses.dataclass(frozen=True)
class PickPlaceConfig(common.ImageConfig):
  """arm_pick_place configuration."""
  # Control steps per episode (10 Hz); `done` becomes True at this step.
  episode_length: int = 100
  # End the episode as soon as 'success' holds.
  terminate_on_success: bool = False
  # Half edge (m), mass (kg) and friction of the cube (robot.cube_xml's defaults).
  cube_half: float = 0.0225
  cube_mass: float = 0.1
  cube_friction: float = 1.0
  # Half edge (m) of the square target pad.
  pad_half: float = 0.05
  # Reset regions (x, y; m) of the cube and of the pad centre, and their least distance (m).
  cube_low: tuple = (0.4, -0.15)
  cube_high: tuple = (0.6, 0.15)
  pad_low: tuple = (0.38, -0.22)
  pad_high: tuple = (0.62, 0.22)
  min_separation: float = 0.15
  # Success: the cube's centre below cube_half + rest_tol (m), speed below max_speed (m/s), pad
  # opening above open_width (m).
  rest_tol: float = 0.006
  max_speed: float = 0.05
  open_width: float = 0.06
  # TCP height range of the action (m) and horizontal bounds: x in [x_low, x_high], |y| <= y_abs.
  min_height: float = 0.005
  max_height: float = 0.3
  x_low: float = 0.25
  x_high: float = 0.75
  y_abs: float = 0.35
  # TCP position of the start posture (m), gripper open.
  start_tcp: tuple = (0.45, 0.0, 0.15)


class PickPlaceEnv(common.ArmTask):
  """arm_pick_place; see the module docstring. Pure single-episode functions; vmap them."""

  def __init__(self, config: PickPlaceConfig | None = None,
               robot_config: robot_lib.RobotConfig = robot_lib.RobotConfig()):
    self.config = c = config or PickPlaceConfig()
    objs = robot_lib.cube_xml("cube", half=c.cube_half, mass=c.cube_mass,
                              friction=c.cube_friction, pos=(0.5, 0.0, None))
    objs += (f'<body name="pad" mocap="true" pos="0.5 0.2 0.0005"><geom name="pad" type="box" '
             f'size="{c.pad_half} {c.pad_half} 0.0005" contype="0" conaffinity="0" group="0" '
             f'rgba="0.3 0.8 0.3 0.6"/></body>')
    self.robot = robot_lib.Robot(robot_config, objects_xml=objs)
    self.q_start = common.solve_posture(self.robot, c.start_tcp)
    self._finish_init()

  @staticmethod
  def default_config() -> PickPlaceConfig:
    return PickPlaceConfig()

  # ---- interface properties -------------------------------------------------------------
  @property
  def action_size(self) -> int:
    return 5

  @property
  def action_low(self) -> jax.Array:
    c = self.config
    return jnp.array([c.x_low, -c.y_abs, c.min_height, -np.pi / 2, 0.0], jnp.float32)

  @property
  def action_high(self) -> jax.Array:
    c = self.config
    return jnp.array([c.x_high, c.y_abs, c.max_height, np.pi / 2, 1.0], jnp.float32)

  @property
  def observation_shapes(self) -> dict[str, tuple[int, ...]]:
    shapes = {"state": (17,), "agent_pos": (4,), "cube": (4,), "pad": (2,)}
    if self.config.image_obs:
      shapes["image"] = (self.config.render_size, self.config.render_size, 3)
    shapes.update(self._camera_shapes())
    return shapes

  @property
  def score_metric(self) -> str:
    return "reward"

  # ---- episode functions -----------------------------------------------------------------
  def reset(self, rng: jax.Array) -> base.State:
    rng, k = jax.random.split(rng)
    obj, pad = self._sample_objects(k)
    data = self._reset_data(obj, 0.0)
    return self._initial_state(self._with_pad(data, pad), rng)

  def reset_vector(self, rng: jax.Array) -> jax.Array:
    """``state_vector(reset(rng))`` without running MJX (same draws)."""
    _, k = jax.random.split(rng)
    obj, pad = self._sample_objects(k)
    return jnp.concatenate([self._rest_vector(obj, 0.0), pad])

  def _sample_objects(self, rng):
    c = self.config
    k_cube, k_yaw, k_pad = jax.random.split(rng, 3)
    lo, hi = jnp.asarray(c.cube_low, jnp.float32), jnp.asarray(c.cube_high, jnp.float32)
    cube = jax.random.uniform(k_cube, (2,), jnp.float32, lo, hi)
    yaw = jax.random.uniform(k_yaw, (), jnp.float32, -jnp.pi, jnp.pi)
    plo, phi = jnp.asarray(c.pad_low, jnp.float32), jnp.asarray(c.pad_high, jnp.float32)
    cands = jax.random.uniform(k_pad, (16, 2), jnp.float32, plo, phi)
    ok = jnp.linalg.norm(cands - cube, axis=-1) >= c.min_separation
    fallback = jnp.clip(plo + phi - cube, plo, phi)  # mirrored through the region's centre
    pad = jnp.where(jnp.any(ok), cands[jnp.argmax(ok)], fallback)
    return common.cube_qpos(cube, yaw, c.cube_half), pad

  def step(self, state: base.State, action: jax.Array) -> base.State:
    a = jnp.clip(jnp.asarray(action, jnp.float32), self.action_low, self.action_high)
    data = self.robot.control_step(state.pipeline_state, a[:3], a[4], a[3])
    return self._advance(state, data)

  def state_vector(self, state: base.State) -> jax.Array:
    d = state.pipeline_state
    return jnp.concatenate([d.qpos, d.qvel, d.ctrl, d.mocap_pos[0, :2]]).astype(jnp.float32)

  def reset_to_state(self, vec: jax.Array) -> base.State:
    vec = jnp.asarray(vec, jnp.float32)
    s = super().reset_to_state(vec[:-2])
    data = self._with_pad(s.pipeline_state, vec[-2:])
    return self._initial_state(data, jax.random.PRNGKey(0))

  def make_state_vector(self, object_qpos, q=None, grip: float = 0.0, pad_xy=(0.5, 0.2)):
    v = super().make_state_vector(object_qpos, q, grip)
    return np.concatenate([v, np.asarray(pad_xy, np.float32)]).astype(np.float32)

  def render(self, state: base.State) -> jax.Array:
    return self._render(state.pipeline_state)

  # ---- task quantities -------------------------------------------------------------------
  def _with_pad(self, data, pad_xy):
    mp = data.mocap_pos.at[0, :2].set(jnp.asarray(pad_xy, jnp.float32))
    return data.replace(mocap_pos=mp)

  def pad_xy(self, data):
    return data.mocap_pos[0, :2]

  def cube_pose(self, data):
    """(x, y, z, yaw) of the cube, yaw unwrapped (from the quaternion)."""
    q = data.qpos[9:16]
    return jnp.concatenate([q[:3], common.quat_yaw(q[3:7])[None]])

  def _metrics(self, data, step=None):
    del step
    c = self.config
    cube = data.qpos[9:12]
    speed = jnp.linalg.norm(data.qvel[9:12])
    _, tcp, width = self._proprio(data)
    on_pad = (jnp.all(jnp.abs(cube[:2] - self.pad_xy(data)) <= c.pad_half)
              & (cube[2] < c.cube_half + c.rest_tol))
    success = on_pad & (speed < c.max_speed) & (width[0] > c.open_width)
    grasped = (jnp.linalg.norm(cube - tcp) < 0.02) & (cube[2] > c.cube_half + 0.02)
    f = lambda b: b.astype(jnp.float32)
    return {"on_pad": f(on_pad), "grasped": f(grasped), "success": f(success),
            "reward": f(success)}

  def _obs(self, data):
    q, tcp, width = self._proprio(data)
    cp = self.cube_pose(data)
    cube = jnp.concatenate([cp[:3], common.wrap_quarter(cp[3:])])
    pad = self.pad_xy(data)
    obs = {"state": jnp.concatenate([q, tcp, width, cube, pad]),
           "agent_pos": jnp.concatenate([tcp, width]), "cube": cube, "pad": pad}
    if self.config.image_obs:
      obs["image"] = self._render(data)
    obs.update(self._camera_obs(data))
    return obs

  def _render(self, data):
    """Top-down raster: table, pad (green), cube (red, lighter when lifted), TCP (dark disk,
    lighter when high; a bar across it shows the finger axis). 0.7 m across, centred (0.5, 0)."""
    c = self.config
    pts = common.pixel_grid(c.render_size, (0.5, 0.0), 0.7)
    img = jnp.broadcast_to(jnp.asarray([200.0, 175.0, 140.0]), pts.shape[:2] + (3,))
    img = common.paint(img, common.in_box(pts, self.pad_xy(data), 0.0, c.pad_half),
                       (120, 200, 120))
    cp = self.cube_pose(data)
    lift = jnp.clip((cp[2] - c.cube_half) / 0.1, 0.0, 1.0) * 80.0
    img = jnp.where(common.in_box(pts, cp[:2], cp[3], c.cube_half)[..., None],
                    jnp.asarray([215.0, 50.0, 50.0]) + lift, img)
    tcp = self.tcp_pos(data)
    shade = jnp.clip(tcp[2] / 0.15, 0.0, 1.0) * 120.0
    img = jnp.where(common.in_disk(pts, tcp[:2], 0.012)[..., None], 40.0 + shade, img)
    return jnp.clip(img, 0, 255).astype(jnp.uint8)
