"""Dexterous relocate (after Adroit's relocate): pick a ball up from the table with the 16-DOF
hand of ``hand.xml`` and bring it to a random target in the air.

One env instance holds the MJX model; every method is a pure function of one episode's arrays
(vmapped by callers), as `envs.base.Env` requires.

* Action (22): absolute position targets for the wrist (x, y, z in m; roll, pitch, yaw in rad)
  and the 16 finger joints (index, middle, ring, thumb; four each), clipped to the actuators'
  control ranges (the joint limits of the Allegro hand).
* Control at 20 Hz: ``n_substeps`` (10) MuJoCo steps of 5 ms per control step.
* Success: the ball has stayed within ``success_radius`` (5 cm) of the target for
  ``hold_steps`` consecutive control steps. ``score`` is the episode's maximum of ``success``.
* State vector (exact): ``[qpos (29), qvel (28), ctrl (22), target (3), hold counter (1)]``.
"""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs import base
from envs.hand import common

XML_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "hand.xml")
N_HAND = 22            # wrist 6 + fingers 16: qpos/qvel/ctrl indices 0..21
BALL_QPOS = slice(22, 29)
BALL_QVEL = slice(22, 28)
FINGERS_OPEN = np.array([0.0] * 12 + [0.263, 0.0, 0.0, 0.0], np.float32)
PALM_START = np.array([0.0, 0.0, 0.3], np.float32)


def ball_xml(radius: float, mass: float) -> str:
  return (f'<body name="ball" pos="0 0 {radius}"><freejoint name="ball_free"/>'
          f'<geom name="ball" type="sphere" size="{radius}" mass="{mass}" contype="1" '
          f'conaffinity="3" condim="3" friction="1.2 0.01 0.001" solref="0.01 1" '
          f'solimp="0.95 0.99 0.001" rgba="0.2 0.6 0.9 1"/></body>'
          f'<site name="target" pos="0 0 0.2" size="{radius}" rgba="0 1 0 0.3"/>')


def load_model(objects_xml: str) -> mujoco.MjModel:
  with open(XML_PATH) as f:
    xml = f.read()
  return mujoco.MjModel.from_xml_string(xml.replace("<!-- OBJECTS -->", objects_xml))


@dataclasses.dataclass(frozen=True)
class RelocateConfig:
  episode_length: int = 200        # control steps (10 s at 20 Hz): the expert needs 65-125
  n_substeps: int = 10             # 5 ms MuJoCo steps per control step (20 Hz control)
  ball_radius: float = 0.035       # m, Adroit relocate's ball size
  ball_mass: float = 0.1           # kg
  ball_range: float = 0.1          # ball starts uniform in [-r, r]^2 on the table
  target_xy_range: float = 0.12    # target x, y uniform in [-r, r]
  target_z: tuple = (0.15, 0.25)   # target height range (m above the table)
  success_radius: float = 0.05     # m: "within 5 cm of the target"
  hold_steps: int = 10             # consecutive control steps within the radius (0.5 s)
  render_size: int = 96            # side in pixels of render() (top-down raster) and render_camera()


class HandRelocateEnv(common.ModelCameras, base.Env):
  """The relocate task (module docstring)."""

  def __init__(self, config: RelocateConfig | None = None):
    self.config = config or RelocateConfig()
    c = self.config
    self.mj_model = load_model(ball_xml(c.ball_radius, c.ball_mass))
    self.mjx_model = mjx.put_model(self.mj_model)
    self.palm_id = self.mj_model.body("palm").id
    self.tip_sites = np.array([self.mj_model.site(n).id for n in
                               ("ff_tip", "mf_tip", "rf_tip", "th_tip")])
    self._low = jnp.asarray(self.mj_model.actuator_ctrlrange[:, 0], jnp.float32)
    self._high = jnp.asarray(self.mj_model.actuator_ctrlrange[:, 1], jnp.float32)

  @staticmethod
  def default_config() -> RelocateConfig:
    return RelocateConfig()

  # ---- Env properties ---------------------------------------------------------------------
  @property
  def action_size(self) -> int:
    return N_HAND

  @property
  def action_low(self) -> jax.Array:
    return self._low

  @property
  def action_high(self) -> jax.Array:
    return self._high

  @property
  def observation_shapes(self) -> dict[str, tuple[int, ...]]:
    return {"joint_pos": (N_HAND,), "joint_vel": (N_HAND,), "palm_pos": (3,), "object_pos": (3,),
            "object_quat": (4,), "target_pos": (3,), "state": (N_HAND * 2 + 15,)}

  @property
  def episode_length(self) -> int:
    return self.config.episode_length

  @property
  def control_dt(self) -> float:
    return float(self.mj_model.opt.timestep) * self.config.n_substeps

  @property
  def score_metric(self) -> str:
    return "success"

  # ---- reset / step -----------------------------------------------------------------------
  def start_vector(self, ball_xy, target) -> jax.Array:
    """A state vector at rest: hand open at its start pose, ball on the table, a target."""
    c = self.config
    qpos = jnp.zeros(self.mj_model.nq, jnp.float32)
    qpos = qpos.at[0:3].set(jnp.asarray(PALM_START)).at[6:N_HAND].set(jnp.asarray(FINGERS_OPEN))
    ball = jnp.concatenate([jnp.asarray(ball_xy, jnp.float32), jnp.full((1,), c.ball_radius)])
    qpos = qpos.at[22:25].set(ball).at[25].set(1.0)
    ctrl = qpos[:N_HAND]
    return jnp.concatenate([qpos, jnp.zeros(self.mj_model.nv, jnp.float32), ctrl,
                            jnp.asarray(target, jnp.float32), jnp.zeros(1, jnp.float32)])

  def reset(self, rng: jax.Array) -> base.State:
    c = self.config
    rng, k_ball, k_txy, k_tz = jax.random.split(rng, 4)
    ball = jax.random.uniform(k_ball, (2,), jnp.float32, -c.ball_range, c.ball_range)
    txy = jax.random.uniform(k_txy, (2,), jnp.float32, -c.target_xy_range, c.target_xy_range)
    tz = jax.random.uniform(k_tz, (1,), jnp.float32, c.target_z[0], c.target_z[1])
    return self._from_vector(self.start_vector(ball, jnp.concatenate([txy, tz])), rng)

  def reset_to_state(self, vec: jax.Array) -> base.State:
    return self._from_vector(jnp.asarray(vec, jnp.float32), jax.random.PRNGKey(0))

  def state_vector(self, state: base.State) -> jax.Array:
    d, ps = state.pipeline_state["data"], state.pipeline_state
    return jnp.concatenate([d.qpos, d.qvel, d.ctrl, ps["target"],
                            ps["hold"].astype(jnp.float32)[None]]).astype(jnp.float32)

  def step(self, state: base.State, action: jax.Array) -> base.State:
    action = jnp.clip(jnp.asarray(action, jnp.float32), self._low, self._high)
    d = state.pipeline_state["data"].replace(ctrl=action)
    d, _ = jax.lax.scan(lambda d, _: (mjx.step(self.mjx_model, d), None), d, None,
                        length=self.config.n_substeps)
    target = state.pipeline_state["target"]
    near = jnp.linalg.norm(d.qpos[22:25] - target) < self.config.success_radius
    hold = jnp.where(near, state.pipeline_state["hold"] + 1, 0)
    ps = {"data": d, "target": target, "hold": hold}
    step = state.info["step"] + 1
    metrics = self._metrics(ps)
    return base.State(pipeline_state=ps, obs=self._obs(ps), reward=metrics["reward"],
                      done=step >= self.config.episode_length, metrics=metrics,
                      info=dict(state.info, step=step))

  def render(self, state: base.State) -> jax.Array:
    """Top-down raster of the table (0.5 m square): fingertips, palm centre, ball and target."""
    ps = state.pipeline_state
    d = ps["data"]
    n = self.config.render_size
    xs = (jnp.arange(n, dtype=jnp.float32) + 0.5) / n * 0.5 - 0.25
    gx, gy = jnp.meshgrid(xs, -xs)  # image rows run from +y (top) to -y
    img = jnp.broadcast_to(jnp.asarray([153, 128, 102], jnp.uint8), (n, n, 3))

    disk = lambda img, c, r, color: common.disk(img, gx, gy, c, r, color)
    img = disk(img, ps["target"], self.config.success_radius, (60, 200, 60))
    img = disk(img, d.qpos[22:24], self.config.ball_radius, (50, 150, 230))
    img = disk(img, d.xpos[self.palm_id], 0.02, (40, 40, 60))
    for s in self.tip_sites:
      img = disk(img, d.site_xpos[s], 0.012, (230, 230, 230))
    return img

  # ---- helpers ----------------------------------------------------------------------------
  def _from_vector(self, vec, rng) -> base.State:
    d, o = common.data_from_vector(self.mj_model, self.mjx_model, vec)
    ps = {"data": d, "target": vec[o:o + 3], "hold": vec[o + 3].astype(jnp.int32)}
    return base.initial_state(ps, self._obs(ps), self._metrics(ps), rng)

  def _metrics(self, ps) -> dict[str, jax.Array]:
    d = ps["data"]
    dist = jnp.linalg.norm(d.qpos[22:25] - ps["target"])
    lifted = (d.qpos[24] > self.config.ball_radius + 0.02).astype(jnp.float32)
    return {"distance": dist, "lifted": lifted,
            "success": (ps["hold"] >= self.config.hold_steps).astype(jnp.float32),
            # shaped progress in [0, 1]: 1 within the success radius
            "reward": jnp.clip(1.0 - (dist - self.config.success_radius) / 0.3, 0.0, 1.0)}

  def _obs(self, ps) -> dict[str, jax.Array]:
    d = ps["data"]
    palm = d.xpos[self.palm_id]
    obj = d.qpos[22:25]
    obs = {"joint_pos": d.qpos[:N_HAND], "joint_vel": d.qvel[:N_HAND], "palm_pos": palm,
           "object_pos": obj, "object_quat": d.qpos[25:29], "target_pos": ps["target"]}
    obs["state"] = jnp.concatenate([obs["joint_pos"], obs["joint_vel"], palm, obj, ps["target"],
                                    ps["target"] - obj, obj - palm])
    return {k: v.astype(jnp.float32) for k, v in obs.items()}
