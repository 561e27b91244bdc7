"""A scripted Push-T expert: closed-loop push planning on the privileged block pose.

Registered as the 'pusht' env's default expert ('scripted'); it implements the policy interface
of `dpjax.rollout` (``init(env_state) -> pstate``, ``act(None, pstate, env_state, rng) ->
(pstate, action)``, both batched over episodes) and is pure JAX, so it runs inside the batched
rollout.

How it pushes. The block is quasi-static and its contacts are frictionless, so a push of depth
``s`` along the inward normal ``n`` of a face point ``c`` moves the block by exactly
``s / (1 + k^2 / I) * (n, k / I)`` (translation, rotation), with ``k = (c - cog) x n`` the lever
arm and ``I`` the block's moment of inertia about its centre of gravity (mass 1). Every control
step the expert re-plans from the current pose (closed loop):

1. Error ``e = (goal_cog - cog, rho * angle_error)`` (``rho`` px per radian weighs rotation).
2. Among ~40 candidate push points on the T's outline (faces reachable by the agent disk), pick
   the one whose motion direction is best aligned with ``e`` (cosine), minus a travel cost to
   its pre-contact point, plus a bonus for the candidate already in use
   (hysteresis: a push goes on until another one is clearly better).
3. If the agent sits on the push line behind the contact, push: target the contact point plus
   the error-minimising depth (clipped). Otherwise move to the pre-contact point, straight if
   the segment keeps clear of the block, else around the block on a circle of safe radius.
4. The target moves like a teleoperator's hand: low-passed, at most ``max_step`` px per control
   step, and its per-step motion changes by at most ``max_accel`` px (so it starts from rest at
   the agent's position and never jumps).
Once coverage exceeds ``hold_coverage`` the expert backs off and holds still.

Multimodality. Each episode draws, from the rng of its first ``act``, two binary strategies:
``spin`` (+1 counter-clockwise / -1 clockwise): angle errors are wrapped into a window shifted
by ``spin * spin_shift``, so a block rotated by more than ``pi - spin_shift`` from the goal is
turned the short way or the long way round depending on the episode; and ``side`` (+1 / -1): when
the agent has to go around the block, it goes counter-clockwise / clockwise unless that is more
than ``pi + side_slack`` of arc. Both are stored in ``pstate`` ('spin', 'side') for recording.
The draw happens on the first ``act`` (not in ``init``) because ``init`` gets no rng and
``reset_to_state`` episodes share one env rng; rollouts with different rngs thus take different
strategies from the same reset state. ``episode_strategies`` reads both choices back off
recorded state frames (behaviour, not labels), e.g. to measure their shares.

Measured (JAX CPU, default config): 1024 of 1024 random resets solved (coverage > 0.95) within
300 steps, first success after 144 steps on average (p90 199); see tests/envs/test_pusht_expert.py.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.experts import register_expert
from envs.pusht import geometry

_R = geometry.AGENT_RADIUS


def _candidates():
  """Push points on the T's outline (local frame) and their inward (push) normals.

  Points on the underside of the bar and the sides of the stem keep 20 px between the agent's
  centre and the perpendicular face, so the disk touches only the intended face.
  """
  pts, nrm = [], []

  def add(points, normal):
    for p in points:
      pts.append(p)
      nrm.append(normal)

  add([(x, 0.0) for x in (-57, -44, -30, -15, 0, 15, 30, 44, 57)], (0.0, 1.0))  # bar top
  add([(60.0, y) for y in (4, 15, 26)], (-1.0, 0.0))                             # bar right end
  add([(-60.0, y) for y in (4, 15, 26)], (1.0, 0.0))                             # bar left end
  add([(x, 30.0) for x in (35, 46, 57)], (0.0, -1.0))                            # under bar, right
  add([(x, 30.0) for x in (-35, -46, -57)], (0.0, -1.0))                         # under bar, left
  add([(15.0, y) for y in (50, 64, 78, 92, 106, 117)], (-1.0, 0.0))              # stem right
  add([(-15.0, y) for y in (50, 64, 78, 92, 106, 117)], (1.0, 0.0))              # stem left
  add([(x, 120.0) for x in (-12, -6, 0, 6, 12)], (0.0, -1.0))                    # stem bottom
  return np.asarray(pts, np.float32), np.asarray(nrm, np.float32)


CAND_POINTS, CAND_NORMALS = _candidates()
N_CAND = CAND_POINTS.shape[0]


@dataclasses.dataclass(frozen=True)
class PushTExpertConfig:
  # Largest change of the commanded target per control step (px) and low-pass factor.
  max_step: float = 15.0
  smooth: float = 0.8
  # Largest change of the target's per-step motion (px per step, per step).
  max_accel: float = 6.0
  # Weight of the angle error in px per radian (the block's radius of gyration is 55 px).
  rho: float = 70.0
  # Pre-contact gap between the agent disk and the face (px).
  gap: float = 6.0
  # Candidate choice (scores are cosines between the error and a push's motion): travel cost
  # per px to the pre-contact point, and bonus of the candidate in use.
  travel_cost: float = 0.002
  stick_bonus: float = 0.1
  # Push depth: gain on the error-minimising depth and its cap (px beyond contact).
  push_gain: float = 1.0
  push_max: float = 25.0
  # Alignment tolerance (px) on the push line before pushing.
  align_tol: float = 5.0
  # Orbit radius around the centre of gravity when the block is in the way, and clearance.
  orbit_radius: float = 95.0
  clearance: float = 3.0
  # Targets keep this far inside the board (so the final clip to the board rarely acts).
  board_pad: float = 8.0
  # Strategy windows (radians): see the module docstring.
  spin_shift: float = float(np.pi / 4)
  side_slack: float = float(np.pi / 3)
  # Coverage above which the expert backs off and holds.
  hold_coverage: float = 0.96
  # Probability of spin = +1 and of side = +1.
  p_spin: float = 0.5
  p_side: float = 0.5


def _rot(a):
  c, s = jnp.cos(a), jnp.sin(a)
  return jnp.array([[c, -s], [s, c]])


def _cross(a, b):
  return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _block_sdf(pose, pts):
  """Signed distance (px) from world points [..., 2] to the T (negative inside)."""
  loc = geometry.world_to_local(pose, pts)
  boxes = jnp.asarray(geometry.BLOCK_BOXES, jnp.float32)
  c = (boxes[:, :2] + boxes[:, 2:]) / 2
  h = (boxes[:, 2:] - boxes[:, :2]) / 2
  q = jnp.abs(loc[..., None, :] - c) - h                        # [..., 2 boxes, 2]
  out = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1)
  ins = jnp.minimum(jnp.max(q, axis=-1), 0.0)
  return jnp.min(out + ins, axis=-1)


def _clip_norm(v, max_norm):
  n = jnp.linalg.norm(v)
  return v * jnp.minimum(1.0, max_norm / jnp.maximum(n, 1e-6))


def _wrap(a, center=0.0):
  """Angle wrapped to (center - pi, center + pi]."""
  return center - jnp.mod(center - a + jnp.pi, 2 * jnp.pi) + jnp.pi


class PushTExpert:
  """The scripted Push-T expert (see the module docstring)."""

  name = "scripted"

  def __init__(self, env, **config):
    self.env = env
    self.config = PushTExpertConfig(**config)

  def init(self, env_state):
    pos = env_state.pipeline_state.agent_pos
    b = pos.shape[0]
    zi = jnp.zeros((b,), jnp.int32)
    # t: steps taken; target, vel: last commanded target and its last motion; cand: candidate
    # in use (-1: none); orbit: direction while going around the block (0: not); spin, side:
    # the episode's strategies (placeholders until the first act draws them).
    return dict(t=zi, target=pos.astype(jnp.float32), vel=jnp.zeros_like(pos), cand=zi - 1,
                orbit=zi, spin=zi + 1, side=zi + 1)

  def act(self, params, pstate, env_state, rng):
    del params
    phys = env_state.pipeline_state
    b = phys.agent_pos.shape[0]
    keys = jax.random.split(rng, b)
    pstate, action = jax.vmap(self._act_one)(pstate, phys.agent_pos, phys.block_pose,
                                             env_state.metrics["coverage"], keys)
    return pstate, action

  def episode_labels(self, pstate):
    """Per-episode strategy labels that dpjax.collect stores in the dataset's meta."""
    return {"spin": pstate["spin"], "side": pstate["side"]}

  # ---- one episode -----------------------------------------------------------------------
  def _act_one(self, ps, agent, pose, coverage, key):
    c = self.config
    f32 = jnp.float32
    # Strategies, drawn once on the first step.
    k_spin, k_side = jax.random.split(key)
    first = ps["t"] == 0
    spin = jnp.where(first, jnp.where(jax.random.bernoulli(k_spin, c.p_spin), 1, -1), ps["spin"])
    side = jnp.where(first, jnp.where(jax.random.bernoulli(k_side, c.p_side), 1, -1), ps["side"])

    goal = jnp.asarray(geometry.GOAL_POSE, f32)
    cog = geometry.cog_world(pose)
    goal_cog = geometry.cog_world(goal)
    e_ang = _wrap(goal[2] - pose[2], spin * c.spin_shift)
    err = jnp.concatenate([goal_cog - cog, (c.rho * e_ang)[None]])

    # Candidates in the world.
    rot = _rot(pose[2])
    cw = jnp.asarray(CAND_POINTS) @ rot.T + pose[:2]               # [K, 2]
    nw = jnp.asarray(CAND_NORMALS) @ rot.T                          # inward push direction
    lever = _cross(cw - cog, nw)                                    # [K]
    inertia = geometry.BLOCK_INERTIA
    den = 1.0 + lever ** 2 / inertia
    g = jnp.concatenate([nw, (c.rho * lever / inertia)[:, None]], -1) / den[:, None]
    gnorm = jnp.linalg.norm(g, axis=-1)
    gain = g @ err                                                  # [K]
    proj = gain / (gnorm * jnp.maximum(jnp.linalg.norm(err), 1e-6))
    pre = cw - nw * (_R + c.gap)
    feasible = jnp.all((pre >= c.board_pad) & (pre <= geometry.WORKSPACE - c.board_pad), axis=-1)
    travel = jnp.linalg.norm(pre - agent, axis=-1)
    score = proj - c.travel_cost * travel
    score = score + jnp.where(jnp.arange(N_CAND) == ps["cand"], c.stick_bonus, 0.0)
    score = jnp.where(feasible & (gain > 0), score, -jnp.inf)
    cand = jnp.argmax(score)
    cpt, n = cw[cand], nw[cand]
    tang = jnp.array([-n[1], n[0]])

    # Push when on the push line behind the contact.
    rel = agent - cpt
    along = -rel @ n                      # distance behind the face along the push direction
    lat = rel @ tang
    aligned = (jnp.abs(lat) < c.align_tol) & (along > _R - 6.0) & (along < _R + c.gap + 4.0)
    depth = jnp.clip(c.push_gain * gain[cand] / jnp.maximum(gnorm[cand] ** 2, 1e-6),
                     0.0, c.push_max)
    push_target = cpt + n * (depth - _R)

    # Otherwise travel to the pre-contact point: straight if the way is clear, else orbit.
    p_pre = pre[cand]
    ts = jnp.linspace(0.0, 0.85, 12)[:, None]
    seg = agent + ts * (p_pre - agent)
    sdf_seg = _block_sdf(pose, seg)
    sdf_agent = sdf_seg[0]
    clear = jnp.min(sdf_seg[1:]) >= jnp.minimum(sdf_agent, _R + c.clearance) - 1.0
    rel_a = agent - cog
    phi_a = jnp.arctan2(rel_a[1], rel_a[0])
    rel_p = p_pre - cog
    phi_p = jnp.arctan2(rel_p[1], rel_p[0])
    gap_ccw = jnp.mod(phi_p - phi_a, 2 * jnp.pi)
    gap_cw = 2 * jnp.pi - gap_ccw
    pref_gap = jnp.where(side > 0, gap_ccw, gap_cw)
    new_dir = jnp.where(pref_gap < jnp.pi + c.side_slack, side, -side)
    odir = jnp.where(clear, 0, jnp.where(ps["orbit"] != 0, ps["orbit"], new_dir))
    step_ang = 2.0 * c.max_step / c.orbit_radius
    dgap = jnp.where(odir > 0, gap_ccw, gap_cw)
    phi_n = phi_a + odir * jnp.minimum(step_ang, dgap)
    orbit_target = cog + c.orbit_radius * jnp.array([jnp.cos(phi_n), jnp.sin(phi_n)])
    nav_target = jnp.where(clear, p_pre, orbit_target)

    desired = jnp.where(aligned, push_target, nav_target)
    # Done: back off from the block and hold.
    hold = coverage > c.hold_coverage
    away = rel_a / jnp.maximum(jnp.linalg.norm(rel_a), 1e-6)
    hold_target = jnp.where(sdf_agent < _R + 10.0, agent + 10.0 * away, ps["target"])
    desired = jnp.where(hold, hold_target, desired)
    desired = jnp.clip(desired, c.board_pad, geometry.WORKSPACE - c.board_pad)

    # Teleoperator-like target motion: low-pass and rate limit.
    vel = _clip_norm(c.smooth * (desired - ps["target"]), c.max_step)
    vel = _clip_norm(ps["vel"] + _clip_norm(vel - ps["vel"], c.max_accel), c.max_step)
    target = jnp.clip(ps["target"] + vel, 0.0, geometry.WORKSPACE)
    vel = target - ps["target"]

    new = dict(t=ps["t"] + 1, target=target, vel=vel, cand=cand.astype(jnp.int32),
               orbit=odir.astype(jnp.int32), spin=spin.astype(jnp.int32),
               side=side.astype(jnp.int32))
    return new, target


def episode_strategies(states, min_rotation: float = np.pi / 18, min_sweep: float = np.pi / 6):
  """Strategy labels read off recorded episodes' behaviour (host-side numpy).

  Args:
    states: [T, N, 5] state vectors per frame (``rollout(..., record=True)['trajectory']
      ['state']``, or a dataset's 'state' frames with a batch axis).
  Returns a dict of [N] int arrays in {-1, 0, +1}:
    rotation: sign of the block's net rotation over the episode (+1 counter-clockwise, i.e.
      increasing angle), 0 if it turned less than ``min_rotation``.
    around: sign of the angle the agent swept around the block's centre of gravity before the
      block first moved (+1 counter-clockwise), 0 if less than ``min_sweep``.
  """
  st = np.asarray(states, np.float64)
  ang = np.unwrap(st[:, :, 4], axis=0)
  net = ang[-1] - ang[0]
  rotation = np.where(np.abs(net) < min_rotation, 0, np.sign(net)).astype(np.int32)
  moved = np.any(np.abs(np.diff(st[:, :, 2:5], axis=0)) > 1e-3, axis=-1)   # [T-1, N]
  first = np.where(moved.any(0), moved.argmax(0), st.shape[0] - 1)
  c, sn = np.cos(st[0, :, 4]), np.sin(st[0, :, 4])
  cog = st[0, :, 2:4] + np.stack([c * geometry.BLOCK_COG[0] - sn * geometry.BLOCK_COG[1],
                                  sn * geometry.BLOCK_COG[0] + c * geometry.BLOCK_COG[1]], -1)
  rel = st[:, :, :2] - cog
  phi = np.unwrap(np.arctan2(rel[..., 1], rel[..., 0]), axis=0)
  sweep = phi[first, np.arange(st.shape[1])] - phi[0]
  around = np.where(np.abs(sweep) < min_sweep, 0, np.sign(sweep)).astype(np.int32)
  return dict(rotation=rotation, around=around)


register_expert("pusht", "scripted", lambda env, **cfg: PushTExpert(env, **cfg), default=True)
