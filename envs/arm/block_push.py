"""arm_block_push: multimodal two-block pushing with the MJX Panda (after IBC / BET / Diffusion
Policy's "block pushing, multimodal" task).

Scene: the table, two free 4 cm cubes ('block_a' red, 'block_b' blue, 100 g, friction 1 on the
table) and two circular target zones painted on the table at fixed positions left and right of
the robot's centre line (``zone_centers``, radius ``zone_radius``). The gripper is kept closed:
the two closed pads form a ~2.4 x 2 cm pusher at the TCP.

Action [3]: the Cartesian TCP target (x, y, z) in metres, world frame (robot base at the origin,
x forward, z up), clipped to ``[action_low, action_high]``; z in ``[push_height, max_height]``,
so the pads never go below ``push_height - 0.018`` m (they hover ~7 mm over the table at the
default) and the pusher can lift over a block to reposition. Yaw is fixed (the home yaw) and the
gripper closed. Each `step` runs the robot's damped-least-squares IK toward the target and 20
physics substeps (10 Hz control, `Robot.control_step`).

Reset: the blocks start near the middle of the table, roughly one behind the other along x:
their midpoint uniform in ``mid_low..mid_high``, separation ``sep_range`` at an angle
``sep_angle`` (uniform, radians) about the x axis, which block is the nearer one random, yaws
uniform. The zones lie at y = +-0.2: every (block -> zone) assignment is feasible without the
blocks' push paths crossing, so an expert can choose any order and assignment (the multimodality).

Observations (``State.obs``):
  'state'      [17] arm joint positions (7), TCP position (3), pad opening (1, m), block_a x, y,
                    yaw, block_b x, y, yaw. Yaws are wrapped to [-pi/4, pi/4) (cube symmetry).
  'agent_pos'  [4]  TCP x, y, z and pad opening.
  'blocks'     [6]  block_a x, y, yaw, block_b x, y, yaw.
  'image'      [R, R, 3] uint8 top-down raster (only with ``image_obs``).
  'image_<cam>' [R, R, 3] uint8 ray-cast view of model camera <cam> ('top', 'front'), for each
                    name in ``cameras``.
Zones are fixed, so they are not observed.

Metrics: a block is *in* a zone when its centre is within ``zone_radius`` of the zone centre
(horizontally) and it rests on the table (centre below ``1.5 * block_half``).
  'p1'      at least one block is in a zone.
  'p2'      both blocks are in zones, different ones (either assignment).
  'reward'  (p1 + p2) / 2 in {0, 0.5, 1}: the fraction of the task done; the score metric (its
            episode max is 1 exactly when p2 was reached).
  'success' = p2.
Episode length: 200 control steps (20 s at 10 Hz). The scripted expert (envs/arm/expert.py)
solves both blocks after 80 steps on average, 113 at most (512 resets, MuJoCo C twin; 68 and 72
in 2 MJX episodes): two ~0.2 m pushes with lift-over repositionings. 200 is ~1.8x the slowest
expert episode and 2.5x the mean, room for slower learned policies (the reference allows 350
steps at its own push speed) without making the costly MJX rollouts longer than needed.

State vectors: the exact MJX state ``[qpos, qvel, ctrl]`` (see envs/arm/common.py);
``make_state_vector(object_qpos)`` builds one at rest for hand-made states, with
``common.cube_qpos`` giving a block's qpos from (x, y, yaw).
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
class BlockPushConfig(common.ImageConfig):
  """arm_block_push configuration."""
  # Control steps per episode (10 Hz); `done` becomes True at this step.
  episode_length: int = 200
  # End the episode as soon as 'success' (p2) holds.
  terminate_on_success: bool = False
  # Half edge (m) and mass (kg) of each block, and its sliding friction coefficient.
  block_half: float = 0.02
  block_mass: float = 0.1
  block_friction: float = 1.0
  # Target zone centres (x, y) in metres, zone 0 then zone 1, and their radius (m).
  zone_centers: tuple = ((0.5, 0.2), (0.5, -0.2))
  zone_radius: float = 0.05
  # Reset: the blocks' midpoint is uniform in [mid_low, mid_high] (x, y; m); their centres are
  # sep (uniform in sep_range, m) apart along a direction at an angle uniform in
  # [-sep_angle, sep_angle] (rad) from the x axis.
  mid_low: tuple = (0.46, -0.03)
  mid_high: tuple = (0.54, 0.03)
  sep_range: tuple = (0.14, 0.18)
  sep_angle: float = float(np.pi / 6)
  # TCP height range of the action (m): push_height is the lowest (the pushing height).
  push_height: float = 0.025
  max_height: float = 0.25
  # Horizontal action bounds (m): x in [x_low, x_high], y in [-y_abs, y_abs].
  x_low: float = 0.25
  x_high: float = 0.75
  y_abs: float = 0.35
  # TCP position of the start posture (m): above the table centre, clear of the blocks.
  start_tcp: tuple = (0.45, 0.0, 0.12)


class BlockPushEnv(common.ArmTask):
  """arm_block_push; see the module docstring. Pure single-episode functions; vmap them."""

  def __init__(self, config: BlockPushConfig | None = None,
               robot_config: robot_lib.RobotConfig = robot_lib.RobotConfig()):
    self.config = c = config or BlockPushConfig()
    objs = "".join(
        robot_lib.cube_xml(name, half=c.block_half, mass=c.block_mass, friction=c.block_friction,
                           pos=(0.5, y, None), rgba=rgba)
        for name, y, rgba in (("block_a", 0.05, "0.85 0.2 0.2 1"),
                              ("block_b", -0.05, "0.2 0.3 0.85 1")))
    objs += "".join(
        f'<site name="zone{i}" type="cylinder" pos="{x} {y} 0.0005" size="{c.zone_radius} 0.0005"'
        f' rgba="0.3 0.8 0.3 0.5"/>' for i, (x, y) in enumerate(c.zone_centers))
    self.robot = robot_lib.Robot(robot_config, objects_xml=objs)
    self.q_start = common.solve_posture(self.robot, c.start_tcp)
    self._finish_init()
    self.zones = np.asarray(c.zone_centers, np.float32)

  @staticmethod
  def default_config() -> BlockPushConfig:
    return BlockPushConfig()

  # ---- interface properties -------------------------------------------------------------
  @property
  def action_size(self) -> int:
    return 3

  @property
  def action_low(self) -> jax.Array:
    c = self.config
    return jnp.array([c.x_low, -c.y_abs, c.push_height], jnp.float32)

  @property
  def action_high(self) -> jax.Array:
    c = self.config
    return jnp.array([c.x_high, c.y_abs, c.max_height], jnp.float32)

  @property
  def observation_shapes(self) -> dict[str, tuple[int, ...]]:
    shapes = {"state": (17,), "agent_pos": (4,), "blocks": (6,)}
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
    return self._initial_state(self._reset_data(self._sample_objects(k), 1.0), rng)

  def reset_vector(self, rng: jax.Array) -> jax.Array:
    """``state_vector(reset(rng))`` without running MJX (same draws)."""
    _, k = jax.random.split(rng)
    return self._rest_vector(self._sample_objects(k), 1.0)

  def _sample_objects(self, rng):
    c = self.config
    k_mid, k_sep, k_ang, k_swap, k_yaw = jax.random.split(rng, 5)
    mid = jax.random.uniform(k_mid, (2,), jnp.float32, jnp.asarray(c.mid_low),
                             jnp.asarray(c.mid_high))
    sep = jax.random.uniform(k_sep, (), jnp.float32, c.sep_range[0], c.sep_range[1])
    ang = jax.random.uniform(k_ang, (), jnp.float32, -c.sep_angle, c.sep_angle)
    ang = ang + jnp.where(jax.random.bernoulli(k_swap), jnp.pi, 0.0)  # which block is nearer
    off = 0.5 * sep * jnp.array([jnp.cos(ang), jnp.sin(ang)])
    yaw = jax.random.uniform(k_yaw, (2,), jnp.float32, -jnp.pi, jnp.pi)
    return jnp.concatenate([common.cube_qpos(mid + off, yaw[0], c.block_half),
                            common.cube_qpos(mid - off, yaw[1], c.block_half)])

  def step(self, state: base.State, action: jax.Array) -> base.State:
    a = jnp.clip(jnp.asarray(action, jnp.float32), self.action_low, self.action_high)
    data = self.robot.control_step(state.pipeline_state, a, 1.0, 0.0)
    return self._advance(state, data)

  def render(self, state: base.State) -> jax.Array:
    return self._render(state.pipeline_state)

  # ---- task quantities (also used by the expert) --------------------------------------------
  def block_poses(self, data):
    """[2, 3]: (x, y, yaw) of block_a and block_b (yaw unwrapped, from the quaternion)."""
    q = data.qpos[9:].reshape(2, 7)
    return jnp.concatenate([q[:, :2], common.quat_yaw(q[:, 3:7])[:, None]], -1)

  def in_zones(self, data):
    """[2 blocks, 2 zones] bool: block i is in zone j (see the module docstring)."""
    q = data.qpos[9:].reshape(2, 7)
    d2 = jnp.sum(jnp.square(q[:, None, :2] - jnp.asarray(self.zones)[None]), -1)
    on_table = q[:, 2] < 1.5 * self.config.block_half
    return (d2 <= self.config.zone_radius ** 2) & on_table[:, None]

  def _metrics(self, data, step=None):
    z = self.in_zones(data)
    p1 = jnp.any(z)
    p2 = (z[0, 0] & z[1, 1]) | (z[0, 1] & z[1, 0])
    p1f, p2f = p1.astype(jnp.float32), p2.astype(jnp.float32)
    out = {"p1": p1f, "p2": p2f, "reward": 0.5 * (p1f + p2f), "success": p2f}
    if step is not None:
      # entry_<block><zone>: 1 - step / (L + 1) while the block is in the zone, else 0. The
      # rollout keeps each metric's episode max, so these say which block entered which zone
      # first (a larger max = an earlier entry): the mode of a policy's rollout, `rollout_modes`.
      early = 1.0 - step.astype(jnp.float32) / (self.config.episode_length + 1.0)
      for i, b in enumerate("ab"):
        for j in range(2):
          out[f"entry_{b}{j}"] = jnp.where(z[i, j], early, 0.0)
    return out

  MODE_NAMES = ("a->zone0 first", "a->zone1 first", "b->zone0 first", "b->zone1 first")

  def rollout_modes(self, result) -> dict:
    """The mode of each rollout from the episode maxima of the ``entry_*`` metrics, numbered as
    the expert's ``episode_labels`` (``mode = 2 * first + zone_first``; first: 0 = block_a): the
    block that entered a zone first and that zone; -1 where no block entered a zone. Returns
    ``{'mode': [N] int, 'mode_shares': {name: share of all episodes}, 'mode_shares_p2': {...}
    among the episodes that reached p2}``."""
    e = np.stack([[np.asarray(result[f"max_entry_{b}{j}"], np.float64) for j in range(2)]
                  for b in "ab"], 0)                        # [block, zone, N]
    e = np.maximum(e, 0.0)                                  # -inf: never stepped
    best_zone = e.argmax(1)                                 # [block, N]
    entry = e.max(1)                                        # [block, N], 0 = never entered
    first = np.where(entry[1] > entry[0], 1, 0)
    zone = np.where(first == 1, best_zone[1], best_zone[0])
    mode = np.where(entry.max(0) > 0, 2 * first + zone, -1)
    p2 = np.asarray(result["max_p2"]) > 0

    def shares(mask):
      n = max(int(mask.sum()), 1)
      return {name: float(np.sum(mask & (mode == k)) / n) for k, name in enumerate(self.MODE_NAMES)}
    return {"mode": mode.tolist(), "mode_shares": shares(np.ones_like(p2)),
            "mode_shares_p2": shares(p2)}

  def _obs(self, data):
    q, tcp, width = self._proprio(data)
    bp = self.block_poses(data)
    blocks = jnp.concatenate([bp[:, :2], common.wrap_quarter(bp[:, 2:])], -1).reshape(-1)
    obs = {"state": jnp.concatenate([q, tcp, width, blocks]),
           "agent_pos": jnp.concatenate([tcp, width]), "blocks": blocks}
    if self.config.image_obs:
      obs["image"] = self._render(data)
    obs.update(self._camera_obs(data))
    return obs

  def _render(self, data):
    """Top-down raster: table, zones (green), block_a (red), block_b (blue), the pusher (dark
    disk, lighter when lifted). 0.7 m across, centred at (0.5, 0)."""
    c = self.config
    pts = common.pixel_grid(c.render_size, (0.5, 0.0), 0.7)
    img = jnp.broadcast_to(jnp.asarray([200.0, 175.0, 140.0]), pts.shape[:2] + (3,))
    for z in self.zones:
      img = common.paint(img, common.in_disk(pts, jnp.asarray(z), c.zone_radius), (120, 200, 120))
    bp = self.block_poses(data)
    for i, rgb in ((0, (215, 50, 50)), (1, (50, 75, 215))):
      img = common.paint(img, common.in_box(pts, bp[i, :2], bp[i, 2], c.block_half), rgb)
    tcp = self.tcp_pos(data)
    shade = jnp.clip((tcp[2] - c.push_height) / 0.1, 0.0, 1.0) * 120.0
    img = jnp.where(common.in_disk(pts, tcp[:2], 0.012)[..., None], 40.0 + shade, img)
    return jnp.clip(img, 0, 255).astype(jnp.uint8)
