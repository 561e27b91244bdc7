"""In-hand reorientation (after OpenAI's block task and MuJoCo Playground's LEAP cube): turn a
cube lying in the upturned palm of the 16-DOF hand to a target orientation.

The hand of ``hand.xml`` is mounted palm up (the mount rotated by pi about x) and its wrist servos
hold the mount still, so the action is the 16 finger-joint targets only.

* Reset: the cube (``cube_half`` = 3 cm) rests on the palm at a random yaw; the target is the
  start orientation turned about the vertical by a random angle of magnitude in
  ``target_angle`` (either sign), so that every episode needs a real rotation.
* Success: the geodesic angle between the cube's and the target orientation is below
  ``success_angle`` (0.4 rad) and the cube is still on the hand. A cube that falls below the
  palm ends the episode (``dropped``).
* State vector (exact): ``[qpos (29), qvel (28), ctrl (22), target quaternion (4)]``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import base
from envs.hand import common, relocate

MOUNT_HEIGHT = 0.3
# Fingers curled up a little so that the palm and fingers form a shallow cup around the cube.
FINGERS_CUP = np.array([0.0, 0.3, 0.3, 0.2] * 3 + [1.0, 0.3, 0.2, 0.2], np.float32)
CUBE_QPOS = slice(22, 29)
# Where the cube starts (palm frame x, m): over the palm, clear of the finger roots and thumb at
# every yaw (no initial penetration; it rests still for 2 s under the cupped fingers).
CUBE_START_X = 0.03


def cube_xml(half: float, mass: float) -> str:
  return (f'<body name="cube" pos="{CUBE_START_X} 0 {MOUNT_HEIGHT + 0.0125 + half}">'
          f'<freejoint name="cube_free"/>'
          f'<geom name="cube" type="box" size="{half} {half} {half}" mass="{mass}" contype="1" '
          f'conaffinity="3" condim="3" friction="1.0 0.01 0.001" solref="0.01 1" '
          f'solimp="0.95 0.99 0.001" rgba="0.9 0.5 0.1 1"/></body>')


def quat_mul(a, b):
  aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
  bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
  return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                    aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_angle(a, b):
  """Geodesic angle (rad) between unit quaternions a and b (sign-invariant)."""
  dot = jnp.abs(jnp.sum(a * b, -1))
  return 2.0 * jnp.arccos(jnp.clip(dot, 0.0, 1.0))


def yaw_quat(yaw):
  return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)


@dataclasses.dataclass(frozen=True)
class ReorientConfig:
  episode_length: int = 200        # control steps (10 s at 20 Hz)
  n_substeps: int = 10             # 5 ms MuJoCo steps per control step (20 Hz control)
  cube_half: float = 0.03          # m: a 6 cm cube
  cube_mass: float = 0.1           # kg
  target_angle: tuple = (0.6, 1.6)  # |target yaw change| range (rad), sign random
  success_angle: float = 0.4       # rad: "orientation error below 0.4 rad"
  drop_height: float = 0.02        # m: a cube centre this far below the palm surface is dropped
  render_size: int = 96            # side in pixels of render() (top-down raster) and render_camera()


class HandReorientEnv(common.ModelCameras, base.Env):
  """The reorientation task (module docstring)."""

  terminates_early = True  # a dropped cube ends the episode

  def __init__(self, config: ReorientConfig | None = None):
    self.config = config or ReorientConfig()
    c = self.config
    with open(relocate.XML_PATH) as f:
      xml = f.read()
    mount = '<body name="mount" pos="0 0 0" gravcomp="1">'
    assert mount in xml
    xml = xml.replace(mount, f'<body name="mount" pos="0 0 {MOUNT_HEIGHT}" quat="0 1 0 0" '
                             f'gravcomp="1">')
    xml = xml.replace("<!-- OBJECTS -->", cube_xml(c.cube_half, c.cube_mass))
    self.mj_model = mujoco.MjModel.from_xml_string(xml)
    self.mjx_model = mjx.put_model(self.mj_model)
    self.palm_id = self.mj_model.body("palm").id
    self.tip_sites = np.array([self.mj_model.site(n).id for n in
                               ("ff_tip", "mf_tip", "rf_tip", "th_tip")])
    rng = self.mj_model.actuator_ctrlrange
    self._low = jnp.asarray(rng[6:, 0], jnp.float32)
    self._high = jnp.asarray(rng[6:, 1], jnp.float32)
    self.palm_surface = MOUNT_HEIGHT + 0.0125

  @staticmethod
  def default_config() -> ReorientConfig:
    return ReorientConfig()

  @property
  def action_size(self) -> int:
    return 16

  @property
  def action_low(self) -> jax.Array:
    return self._low

  @property
  def action_high(self) -> jax.Array:
    return self._high

  @property
  def observation_shapes(self) -> dict[str, tuple[int, ...]]:
    return {"joint_pos": (16,), "joint_vel": (16,), "object_pos": (3,), "object_quat": (4,),
            "target_quat": (4,), "state": (16 * 2 + 3 + 4 + 4 + 1,)}

  @property
  def episode_length(self) -> int:
    return self.config.episode_length

  @property
  def control_dt(self) -> float:
    return float(self.mj_model.opt.timestep) * self.config.n_substeps

  @property
  def score_metric(self) -> str:
    return "success"

  def start_vector(self, cube_yaw, target_quat) -> jax.Array:
    """A state vector at rest: fingers cupped, the cube on the palm at ``cube_yaw``."""
    m = self.mj_model
    qpos = jnp.asarray(m.qpos0, jnp.float32).at[6:22].set(jnp.asarray(FINGERS_CUP))
    qpos = qpos.at[22:25].set(jnp.array([CUBE_START_X, 0.0, self.palm_surface + self.config.cube_half]))
    qpos = qpos.at[25:29].set(yaw_quat(jnp.asarray(cube_yaw, jnp.float32)))
    return jnp.concatenate([qpos, jnp.zeros(m.nv, jnp.float32), qpos[:22],
                            jnp.asarray(target_quat, jnp.float32)])

  def reset(self, rng: jax.Array) -> base.State:
    c = self.config
    rng, k_yaw, k_ang, k_sign = jax.random.split(rng, 4)
    yaw = jax.random.uniform(k_yaw, (), jnp.float32, -jnp.pi, jnp.pi)
    delta = jax.random.uniform(k_ang, (), jnp.float32, *c.target_angle)
    delta = jnp.where(jax.random.bernoulli(k_sign), delta, -delta)
    return self._from_vector(self.start_vector(yaw, yaw_quat(yaw + delta)), rng)

  def reset_to_state(self, vec: jax.Array) -> base.State:
    return self._from_vector(jnp.asarray(vec, jnp.float32), jax.random.PRNGKey(0))

  def state_vector(self, state: base.State) -> jax.Array:
    d = state.pipeline_state["data"]
    return jnp.concatenate([d.qpos, d.qvel, d.ctrl, state.pipeline_state["target"]]).astype(jnp.float32)

  def step(self, state: base.State, action: jax.Array) -> base.State:
    action = jnp.clip(jnp.asarray(action, jnp.float32), self._low, self._high)
    d = state.pipeline_state["data"]
    d = d.replace(ctrl=d.ctrl.at[6:].set(action))
    d, _ = jax.lax.scan(lambda d, _: (mjx.step(self.mjx_model, d), None), d, None,
                        length=self.config.n_substeps)
    ps = {"data": d, "target": state.pipeline_state["target"]}
    step = state.info["step"] + 1
    metrics = self._metrics(ps)
    done = (step >= self.config.episode_length) | (metrics["dropped"] > 0)
    return base.State(pipeline_state=ps, obs=self._obs(ps), reward=metrics["reward"], done=done,
                      metrics=metrics, info=dict(state.info, step=step))

  def render(self, state: base.State) -> jax.Array:
    """Top-down raster (0.3 m square around the palm): fingertips and the cube's centre and
    first face axis (its yaw)."""
    d = state.pipeline_state["data"]
    n = self.config.render_size
    xs = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n * 0.3 - 0.15
    gx, gy = jnp.meshgrid(xs + CUBE_START_X, -xs)
    img = jnp.broadcast_to(jnp.asarray([40, 40, 60], jnp.uint8), (n, n, 3))

    disk = lambda img, c, r, color: common.disk(img, gx, gy, c, r, color)
    cube = d.qpos[22:25]
    img = disk(img, cube, self.config.cube_half, (230, 130, 30))
    axis = d.xmat[-1][:2, 0]  # the cube is the last body
    img = disk(img, cube[:2] + axis * self.config.cube_half * 0.7, 0.008, (255, 255, 255))
    for s in self.tip_sites:
      img = disk(img, d.site_xpos[s], 0.012, (200, 200, 200))
    return img

  def _from_vector(self, vec, rng) -> base.State:
    d, o = common.data_from_vector(self.mj_model, self.mjx_model, vec)
    ps = {"data": d, "target": vec[o:o + 4]}
    return base.initial_state(ps, self._obs(ps), self._metrics(ps), rng)

  def _metrics(self, ps):
    d = ps["data"]
    err = quat_angle(d.qpos[25:29], ps["target"])
    dropped = (d.qpos[24] < self.palm_surface - self.config.drop_height).astype(jnp.float32)
    success = ((err < self.config.success_angle) & (dropped == 0)).astype(jnp.float32)
    return {"orientation_error": err, "dropped": dropped, "success": success,
            "reward": jnp.clip(1.0 - err / jnp.pi, 0.0, 1.0) * (1.0 - dropped)}

  def _obs(self, ps):
    d = ps["data"]
    obs = {"joint_pos": d.qpos[6:22], "joint_vel": d.qvel[6:22], "object_pos": d.qpos[22:25],
           "object_quat": d.qpos[25:29], "target_quat": ps["target"]}
    err = quat_angle(obs["object_quat"], ps["target"])
    obs["state"] = jnp.concatenate([obs["joint_pos"], obs["joint_vel"], obs["object_pos"],
                                    obs["object_quat"], obs["target_quat"], err[None]])
    return {k: v.astype(jnp.float32) for k, v in obs.items()}
