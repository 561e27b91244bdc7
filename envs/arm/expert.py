"""Scripted, batched experts of the arm tasks (pure JAX phase machines on the privileged state).

Both implement the policy interface of `dpjax.rollout` (``init(env_state) -> pstate``,
``act(None, pstate, env_state, rng) -> (pstate, action)``, batched over episodes) with
``jnp.where`` phase machines: no Python control flow on traced values, so they run inside the
batched rollout. Their per-episode choices are drawn from the rng of the first ``act`` (``init``
gets no rng, and ``reset_to_state`` episodes share one env rng), kept in ``pstate`` and reported
by ``episode_labels`` (stored by dpjax.collect in the dataset meta).

BlockPushExpert ('scripted', arm_block_push). Each episode draws ``first`` (which block is pushed
first: 0 = block_a, 1 = block_b) and ``zone_first`` (the zone it goes to; the other block goes
to the other zone), uniformly: 4 modes ``mode = 2 * first + zone_first``. For the current block
(at p, goal zone centre g, push direction d = (g - p) / |g - p|) it runs three phases:
  0 travel: lift to ``travel_height``, fly to the pre-push point p - d * pre_dist (straight at
    push height instead when already behind the block, close to its push line),
  1 descend onto the pre-push point,
  2 push: target the point ``push_ahead`` (less near the goal) beyond the contact point
    p - d * contact_dist on the line through the block's centre, re-planned every step; if the
    pusher falls off the line (lateral error > ``lat_tol`` or too far behind/ahead) it goes back
    to 0.
When the block is within ``done_tol`` of its zone centre the next block starts (phase 0); after
both it lifts and holds. Targets move at most ``max_step`` m per control step.

PickPlaceExpert ('scripted', arm_pick_place). Each episode draws ``face`` (0/1): the gripper
closes on the cube's x faces or its y faces (grasp yaws 90 degrees apart, ``grasp_yaw``), and
``side`` (+1/-1): the side from which the hand comes down onto the cube (a ``side_offset``
offset at hover height, across the finger axis so the open pads pass beside the cube, that
closes during the descent). Phases: 0 hover beside-above the cube (yaw aligned, open),
1 descend, 2 close (``n_close`` steps), 3 lift, 4 carry to above the pad, 5 lower,
6 open (``n_open`` steps), 7 retreat up and hold. If the cube is lost during 3-5 it starts over.

Measured success (envs/arm/bench_experts.py has the numbers and how): 512/512 random resets
(2 seeds) for each expert in the MuJoCo C twin (envs/arm/native.py), 2/2 each through the MJX env on CPU.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.experts import register_expert


def _clip_norm(v, m):
  n = jnp.linalg.norm(v)
  return v * jnp.minimum(1.0, m / jnp.maximum(n, 1e-9))


def _batched_tcp(env, env_state):
  return env_state.pipeline_state.site_xpos[:, env.robot.tcp_site]


# ---- block push --------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BlockPushExpertConfig:
  # Pre-push standoff and contact distance (TCP to block centre, m, along the push direction).
  pre_dist: float = 0.06
  contact_dist: float = 0.034
  # Push: target this far (m) beyond the contact point, shrinking to the remaining distance.
  push_ahead: float = 0.02
  # Realignment tolerances (m): lateral error off the push line, and the behind-distance window.
  lat_tol: float = 0.015
  behind_max: float = 0.075
  # Descend when the TCP is within this (m, horizontal) of the pre-push point.
  align_tol: float = 0.008
  # Travel: height (m) of the lift-over, and the shortcut window (behind >= this, lateral < lat).
  travel_height: float = 0.1
  shortcut_behind: float = 0.045
  shortcut_lat: float = 0.05
  # A block counts as delivered within done_tol (m) of its zone centre.
  done_tol: float = 0.015
  # Largest target motion per control step (m).
  max_step: float = 0.03
  # Probability of first = 1 (block_b first) and of zone_first = 1.
  p_first: float = 0.5
  p_zone: float = 0.5


class BlockPushExpert:
  """Scripted two-block pusher; see the module docstring."""

  name = "scripted"

  def __init__(self, env, **config):
    self.env = env
    self.config = BlockPushExpertConfig(**config)

  def init(self, env_state):
    tcp = _batched_tcp(self.env, env_state)
    zi = jnp.zeros(tcp.shape[:1], jnp.int32)
    # t: steps taken; first, zone_first: the episode's mode; stage: 0/1 = block in work, 2 done;
    # phase: 0 travel / 1 descend / 2 push; target: last commanded TCP target.
    return dict(t=zi, first=zi, zone_first=zi, stage=zi, phase=zi, target=tcp)

  def episode_labels(self, pstate):
    return {"first": pstate["first"], "zone_first": pstate["zone_first"],
            "mode": 2 * pstate["first"] + pstate["zone_first"]}

  def act(self, params, pstate, env_state, rng):
    del params
    data = env_state.pipeline_state
    keys = jax.random.split(rng, pstate["t"].shape[0])
    blocks = jax.vmap(self.env.block_poses)(data)[..., :2]     # [B, 2, 2]
    tcp = _batched_tcp(self.env, env_state)
    return jax.vmap(self._act_one)(pstate, blocks, tcp, keys)

  def _act_one(self, ps, blocks, tcp, key):
    c, env = self.config, self.env
    zones = jnp.asarray(env.zones)
    zh = env.config.push_height
    k1, k2 = jax.random.split(key)
    first0 = ps["t"] == 0
    first = jnp.where(first0, jax.random.bernoulli(k1, c.p_first).astype(jnp.int32), ps["first"])
    zfirst = jnp.where(first0, jax.random.bernoulli(k2, c.p_zone).astype(jnp.int32),
                       ps["zone_first"])

    def task(stage):
      b = jnp.where(stage == 0, first, 1 - first)
      z = jnp.where(stage == 0, zfirst, 1 - zfirst)
      return blocks[b], zones[z]

    # Advance the stage when the block in work is delivered.
    stage, phase = ps["stage"], ps["phase"]
    p, g = task(jnp.minimum(stage, 1))
    delivered = (jnp.linalg.norm(g - p) < c.done_tol) & (stage < 2)
    stage = jnp.where(delivered, stage + 1, stage)
    phase = jnp.where(delivered, 0, phase)
    p, g = task(jnp.minimum(stage, 1))

    e = g - p
    dist = jnp.linalg.norm(e)
    d = e / jnp.maximum(dist, 1e-6)
    perp = jnp.array([-d[1], d[0]])
    rel = tcp[:2] - p
    behind = -rel @ d
    lat = rel @ perp
    pre = p - d * c.pre_dist
    low = tcp[2] < zh + 0.015

    # Phase transitions.
    on_line = (jnp.abs(lat) < c.lat_tol) & (behind > c.contact_dist - 0.012) & (behind < c.behind_max)
    phase = jnp.where((phase == 2) & ~on_line, 0, phase)
    near_pre = jnp.linalg.norm(tcp[:2] - pre) < c.align_tol
    phase = jnp.where((phase == 0) & near_pre, 1, phase)
    phase = jnp.where((phase == 1) & low & near_pre, 2, phase)

    # Phase 0: fly to the pre-push point (over the blocks unless already behind this one).
    shortcut = (behind > c.shortcut_behind) & (jnp.abs(lat) < c.shortcut_lat) & low
    high = tcp[2] > c.travel_height - 0.02
    xy0 = jnp.where(shortcut | high | near_pre, pre, tcp[:2])
    z0 = jnp.where(shortcut, zh, jnp.where(jnp.linalg.norm(tcp[:2] - pre) < 0.02, zh,
                                           c.travel_height))
    t0 = jnp.concatenate([xy0, z0[None]])
    t1 = jnp.concatenate([pre, jnp.array([zh])])
    ahead = jnp.clip(dist, 0.0, c.push_ahead)
    t2 = jnp.concatenate([p - d * (c.contact_dist - ahead), jnp.array([zh])])
    desired = jnp.where(phase == 0, t0, jnp.where(phase == 1, t1, t2))
    # Done: lift and hold.
    done_t = jnp.concatenate([ps["target"][:2], jnp.array([c.travel_height])])
    desired = jnp.where(stage >= 2, done_t, desired)
    target = ps["target"] + _clip_norm(desired - ps["target"], c.max_step)
    new = dict(t=ps["t"] + 1, first=first, zone_first=zfirst, stage=stage,
               phase=phase.astype(jnp.int32), target=target)
    return new, target


# ---- pick and place ----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PickPlaceExpertConfig:
  # Heights (m) of the TCP: hover above the cube, carrying, and the place release offset above
  # the resting cube centre; grasp depth below the cube centre.
  hover_height: float = 0.10
  carry_height: float = 0.10
  place_offset: float = 0.006
  grasp_depth: float = 0.0
  # Lateral offset (m) of the approach at hover height, on the episode's side.
  side_offset: float = 0.04
  # Tolerances: horizontal (m), vertical (m), finger-axis alignment (sin of the angle).
  xy_tol: float = 0.008
  z_tol: float = 0.008
  yaw_tol: float = 0.05
  # Control steps to hold the gripper command when closing and when opening.
  n_close: int = 4
  n_open: int = 3
  # The cube counts as lost when farther (m) than this from the TCP while carried.
  lost_dist: float = 0.04
  # Largest target motion per control step (m).
  max_step: float = 0.03
  # Probability of face = 1 and of side = +1.
  p_face: float = 0.5
  p_side: float = 0.5


class PickPlaceExpert:
  """Scripted pick-and-place; see the module docstring."""

  name = "scripted"

  def __init__(self, env, **config):
    self.env = env
    self.config = PickPlaceExpertConfig(**config)
    a0 = np.asarray(env.robot.down_rot)[:, 1]          # finger (closing) axis at yaw 0
    self._axis0 = float(np.arctan2(a0[1], a0[0]))

  def init(self, env_state):
    tcp = _batched_tcp(self.env, env_state)
    zi = jnp.zeros(tcp.shape[:1], jnp.int32)
    # face, side: the episode's grasp face and approach side; phase: see the docstring; count:
    # steps in the current gripper phase; target, yaw: last commanded TCP position and yaw.
    return dict(t=zi, face=zi, side=zi + 1, phase=zi, count=zi, target=tcp,
                yaw=jnp.zeros(tcp.shape[:1], jnp.float32))

  def episode_labels(self, pstate):
    return {"face": pstate["face"], "side": pstate["side"]}

  def act(self, params, pstate, env_state, rng):
    del params
    data = env_state.pipeline_state
    keys = jax.random.split(rng, pstate["t"].shape[0])
    cube = jax.vmap(self.env.cube_pose)(data)
    pad = jax.vmap(self.env.pad_xy)(data)
    tcp = _batched_tcp(self.env, env_state)
    axis = data.site_xmat[:, self.env.robot.tcp_site].reshape(-1, 3, 3)[:, :, 1]
    return jax.vmap(self._act_one)(pstate, cube, pad, tcp, axis, keys)

  def grasp_yaw(self, cube_yaw, face):
    """Commanded yaw (in [-pi/2, pi/2)) closing the fingers on the cube's x (0) or y (1) faces."""
    y = cube_yaw + face * (jnp.pi / 2) - self._axis0
    return jnp.mod(y + jnp.pi / 2, jnp.pi) - jnp.pi / 2

  def _act_one(self, ps, cube, pad, tcp, axis, key):
    c, ec = self.config, self.env.config
    k1, k2 = jax.random.split(key)
    start = ps["t"] == 0
    face = jnp.where(start, jax.random.bernoulli(k1, c.p_face).astype(jnp.int32), ps["face"])
    side = jnp.where(start, jnp.where(jax.random.bernoulli(k2, c.p_side), 1, -1), ps["side"])
    phase, count = ps["phase"], ps["count"]
    half = ec.cube_half

    yaw = self.grasp_yaw(cube[3], face)
    want = yaw + self._axis0
    yaw_err = jnp.abs(axis[0] * jnp.sin(want) - axis[1] * jnp.cos(want))  # |sin(angle)|
    side_v0 = jnp.array([-jnp.sin(want), jnp.cos(want)]) * side * c.side_offset
    xy_err = jnp.linalg.norm(tcp[:2] - cube[:2] - side_v0)
    z_grasp = half - c.grasp_depth
    z_place = half + c.place_offset
    lost = jnp.linalg.norm(cube[:3] - tcp) > c.lost_dist

    # Transitions (one per step at most, in phase order).
    nxt = phase
    nxt = jnp.where((phase == 0) & (xy_err < c.xy_tol) & (yaw_err < c.yaw_tol)
                    & (tcp[2] > c.hover_height - 0.03), 1, nxt)
    nxt = jnp.where((phase == 1) & (tcp[2] < z_grasp + c.z_tol), 2, nxt)
    nxt = jnp.where((phase == 2) & (count >= c.n_close), 3, nxt)
    nxt = jnp.where((phase == 3) & (tcp[2] > c.carry_height - 0.02), 4, nxt)
    nxt = jnp.where((phase == 4) & (jnp.linalg.norm(tcp[:2] - pad) < c.xy_tol), 5, nxt)
    nxt = jnp.where((phase == 5) & (tcp[2] < z_place + c.z_tol), 6, nxt)
    nxt = jnp.where((phase == 6) & (count >= c.n_open), 7, nxt)
    nxt = jnp.where((phase >= 3) & (phase <= 5) & lost, 0, nxt)
    count = jnp.where(nxt == phase, count + 1, 0)
    phase = nxt

    # Freeze the grasp yaw from the grasp on (the cube turns with the hand).
    yaw = jnp.where(phase >= 2, ps["yaw"], yaw)
    # Phase 0 hovers offset to the episode's side, across the finger axis (the open pads pass
    # beside the cube); the descent (1) closes the offset, faster near the bottom.
    want = yaw + self._axis0
    side_v = jnp.array([-jnp.sin(want), jnp.cos(want)]) * side * c.side_offset
    frac = jnp.clip((tcp[2] - z_grasp) / (c.hover_height - z_grasp), 0.0, 1.0)
    tgt = jnp.select(
        [phase == 0, phase == 1, phase == 2, phase == 3, phase == 4, phase == 5, phase == 6],
        [jnp.concatenate([cube[:2] + side_v, jnp.array([c.hover_height])]),
         jnp.concatenate([cube[:2] + side_v * frac ** 2, jnp.array([z_grasp])]),
         ps["target"],
         jnp.concatenate([ps["target"][:2], jnp.array([c.carry_height])]),
         jnp.concatenate([pad, jnp.array([c.carry_height])]),
         jnp.concatenate([pad, jnp.array([z_place])]),
         ps["target"]],
        jnp.concatenate([ps["target"][:2], jnp.array([c.hover_height])]))
    target = ps["target"] + _clip_norm(tgt - ps["target"], c.max_step)
    grip = jnp.where((phase >= 2) & (phase <= 5), 1.0, 0.0)
    grip = jnp.where((phase == 2) & (count < 1), 0.5, grip)
    action = jnp.concatenate([target, yaw[None], grip[None]])
    new = dict(t=ps["t"] + 1, face=face, side=side.astype(jnp.int32), phase=phase.astype(jnp.int32),
               count=count.astype(jnp.int32), target=target, yaw=yaw)
    return new, action


register_expert("arm_block_push", "scripted", lambda env, **cfg: BlockPushExpert(env, **cfg),
                default=True)
register_expert("arm_pick_place", "scripted", lambda env, **cfg: PickPlaceExpert(env, **cfg),
                default=True)
