"""Scripted relocate expert for the hand: approach, pre-shape, close, lift, carry.

Implements the policy interface of `dpjax.rollout` (``init(env_state)``,
``act(None, pstate, env_state, rng)``, batched over episodes), pure JAX.

Phases; each ends when the *observed* state says it is done, not at a fixed control step:
1. approach: the grasp point (a fixed point under the palm, ``GRASP_OFFSET`` in the palm frame)
   goes ``hover`` above the ball's initial position, hand open (thumb turned out), the wrist
   turning to the episode's yaw; done when the wrist joints are within ``reach_tol`` (and
   ``yaw_tol``) of that pose;
2. descend: the grasp point goes to the ball's initial centre; done when reached (``reach_tol``);
3. close: the fingers move to ``GRASP_POSE`` over ``close_steps`` control steps, then hold for
   ``settle_steps``. The palm target stays where the ball *was*: following the ball as the
   fingers nudge it would make the hand chase it across the table;
4. lift: the wrist rises at ``lift_speed`` to ``lift_height``;
5. carry: each step the palm is commanded to ``target + (palm - ball)``, i.e. wherever puts the
   ball on the target if the grasp stays rigid, at most ``carry_speed`` per axis per step.
The wrist commands are rate-limited (``approach_speed``), so actions are smooth.

Why state-triggered phases: an expert that waits for fixed control steps (the first version
hovered ~15 steps above the ball and ~15 at it) produces long stretches where the observation
stands still while the next action depends on the hidden clock. A policy conditioned on the last
few observations cannot tell those frames apart; trained on 200 such demos, both a diffusion
policy and BC hovered and never grasped (0 of 500, BENCHMARKS.md). Triggering on the observed
state keeps the demonstrations (nearly) a function of what the policy sees; the only hidden
counter left is the finger ramp, whose progress the finger joints show.

``GRASP_POSE`` was solved once on the host (damped least squares on the fingertip sites) so that
the fingertips aim just past the ball's centre from the front and the thumb from behind and
below: commanded into the ball, the position servos squeeze it.

Multimodality: each episode draws its approach yaw from three modes (-90, 0, +90 degrees, i.e.
fingers pointing along -y, +x or +y) plus uniform jitter of +-0.3 rad, on its first ``act``;
``episode_labels`` returns the mode for the dataset's meta.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.experts import register_expert
from envs.hand import relocate, reorient

GRASP_OFFSET = np.array([0.09, 0.015, -0.045], np.float32)
GRASP_POSE = np.array([-0.349, -0.013, 1.343, 1.15, 0.0, 0.009, 1.382, 1.167,
                       0.349, -0.013, 1.343, 1.15, 1.396, 1.163, 0.507, 1.371], np.float32)
YAW_MODES = np.array([-np.pi / 2, 0.0, np.pi / 2], np.float32)
APPROACH, DESCEND, CLOSE, LIFT, CARRY = range(5)


@dataclasses.dataclass(frozen=True)
class RelocateExpertConfig:
  reach_tol: float = 0.01     # m: wrist joints this close to the phase's goal end approach/descent
  yaw_tol: float = 0.05       # rad: wrist yaw this close to the episode's yaw ends the approach
  close_steps: int = 12       # control steps to go from open to GRASP_POSE
  settle_steps: int = 6       # control steps holding GRASP_POSE before the lift
  hover: float = 0.1          # m above the ball during the approach
  approach_speed: float = 0.02  # m per control step (0.4 m/s), per axis
  lift_speed: float = 0.01    # m per control step
  lift_height: float = 0.3    # palm height at the end of the lift
  carry_speed: float = 0.006  # m per control step, per axis
  yaw_jitter: float = 0.3     # rad, uniform around the drawn yaw mode


def _rz(yaw):
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  z, o = jnp.zeros_like(yaw), jnp.ones_like(yaw)
  return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


class RelocateExpert:
  """The scripted relocate expert (module docstring)."""

  name = "scripted"

  def __init__(self, env, **config):
    self.env = env
    self.config = RelocateExpertConfig(**config)

  def init(self, env_state):
    d = env_state.pipeline_state["data"]
    b = d.qpos.shape[0]
    # t: control steps taken; phase: APPROACH..CARRY; k: steps in the current phase;
    # ball0: the ball's position at the first act; cmd: last action;
    # yaw/mode: the episode's approach (drawn on the first act).
    zeros = jnp.zeros((b,), jnp.int32)
    return dict(t=zeros, phase=zeros, k=zeros, ball0=d.qpos[:, 22:25], cmd=d.ctrl,
                yaw=jnp.zeros((b,), jnp.float32), mode=zeros)

  def act(self, params, pstate, env_state, rng):
    del params
    ps = env_state.pipeline_state
    d = ps["data"]
    keys = jax.random.split(rng, d.qpos.shape[0])
    palm = d.xpos[:, self.env.palm_id]
    return jax.vmap(self._act_one)(pstate, d.qpos[:, :relocate.N_HAND], d.qpos[:, 22:25], palm,
                                   ps["target"], keys)

  def episode_labels(self, pstate):
    return {"approach": pstate["mode"]}

  def _act_one(self, ps, joints, ball, palm, target, key):
    c = self.config
    first = ps["t"] == 0
    k_mode, k_jit = jax.random.split(key)
    mode = jnp.where(first, jax.random.randint(k_mode, (), 0, 3), ps["mode"])
    yaw = jnp.where(first, jnp.asarray(YAW_MODES)[mode]
                    + jax.random.uniform(k_jit, (), jnp.float32, -c.yaw_jitter, c.yaw_jitter),
                    ps["yaw"])
    ball0 = jnp.where(first, ball, ps["ball0"])
    cmd = ps["cmd"]
    offset = _rz(yaw) @ jnp.asarray(GRASP_OFFSET)
    above = ball0 + jnp.array([0.0, 0.0, c.hover]) - offset
    at_ball = ball0 - offset

    # Phase transitions, from the observed wrist joints (then this step acts in the new phase).
    phase, k = ps["phase"], ps["k"]
    reached = lambda goal: jnp.all(jnp.abs(joints[:3] - goal) < c.reach_tol)
    advance = jnp.select(
        [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == LIFT],
        [reached(above) & (jnp.abs(joints[5] - yaw) < c.yaw_tol), reached(at_ball),
         k >= c.close_steps + c.settle_steps, cmd[2] >= c.lift_height - 1e-6], False)
    phase = jnp.where(advance, phase + 1, phase)
    k = jnp.where(advance, 0, k)

    # Wrist position target per phase.
    grasp_goal = jnp.where(phase == APPROACH, above, at_ball)
    to_grasp = cmd[:3] + jnp.clip(grasp_goal - cmd[:3], -c.approach_speed, c.approach_speed)
    lift = cmd[:3].at[2].set(jnp.minimum(cmd[2] + c.lift_speed, c.lift_height))
    carry = palm + jnp.clip(target + (palm - ball) - palm, -c.carry_speed, c.carry_speed)
    pos = jnp.where(phase <= CLOSE, to_grasp, jnp.where(phase == LIFT, lift, carry))

    # Fingers: open until the close phase, then ramp to the grasp pose (and keep it).
    frac = jnp.where(phase < CLOSE, 0.0,
                     jnp.where(phase == CLOSE, jnp.clip((k + 1) / c.close_steps, 0.0, 1.0), 1.0))
    open_ = jnp.asarray(relocate.FINGERS_OPEN)
    fingers = open_ + (jnp.asarray(GRASP_POSE) - open_) * frac

    action = jnp.concatenate([pos, jnp.zeros(2), yaw[None], fingers])
    action = jnp.clip(action, self.env.action_low, self.env.action_high)
    ps = dict(t=ps["t"] + 1, phase=phase, k=k + 1, ball0=ball0, cmd=action, yaw=yaw, mode=mode)
    return ps, action


register_expert("hand_relocate", "scripted", RelocateExpert, default=True)


@dataclasses.dataclass(frozen=True)
class ReorientMPCConfig:
  n_samples: int = 64         # candidate plans per control step (the nominal plan is one of them)
  horizon: int = 8            # control steps each candidate is simulated (0.4 s at 20 Hz)
  sigma: float = 0.2          # rad: std of a candidate's offset from the nominal plan
  sigma_step: float = 0.05    # rad: std of the per-step part of that offset
  w_rot: float = 1.0          # cost weight of the squared orientation error (rad^2)
  w_pos: float = 200.0        # cost weight of the cube's squared distance from the palm centre
  w_drop: float = 100.0       # cost of a dropped cube, per simulated step


class ReorientMPC:
  """Predictive-sampling MPC (as in MuJoCo MPC) for ``hand_reorient``, batched over episodes.

  Each control step, every episode perturbs its nominal plan (``horizon`` finger-target vectors)
  into ``n_samples`` candidates (offsets constant over the horizon plus a small per-step part),
  simulates all of them in MJX from its current state with the env's own ``step``, and keeps the
  cheapest: the first action is executed and the plan shifted by one step. The cost sums, over
  the horizon, the squared orientation error, the cube's squared distance from the palm centre
  (keep it in the hand) and a drop penalty. All candidates of all episodes are one vmapped
  program, so on an accelerator the search is a single batched rollout per control step.
  """

  name = "mpc"

  def __init__(self, env, **config):
    self.env = env
    self.config = ReorientMPCConfig(**config)

  def init(self, env_state):
    ctrl = env_state.pipeline_state["data"].ctrl[:, 6:]
    return dict(plan=jnp.repeat(ctrl[:, None], self.config.horizon, axis=1))

  def act(self, params, pstate, env_state, rng):
    del params
    keys = jax.random.split(rng, pstate["plan"].shape[0])
    plan, action = jax.vmap(self._act_one)(pstate["plan"], env_state, keys)
    return dict(plan=plan), action

  def _cost(self, state, plan):
    c, env = self.config, self.env
    centre = jnp.array([reorient.CUBE_START_X, 0.0])

    def body(s, a):
      s = env.step(s, a)
      d = s.pipeline_state["data"]
      cost = (c.w_rot * jnp.square(s.metrics["orientation_error"])
              + c.w_pos * jnp.sum(jnp.square(d.qpos[22:24] - centre))
              + c.w_drop * s.metrics["dropped"])
      return s, cost

    _, costs = jax.lax.scan(body, state, plan)
    return jnp.sum(costs)

  def _act_one(self, plan, state, key):
    c = self.config
    k_off, k_step = jax.random.split(key)
    off = c.sigma * jax.random.normal(k_off, (c.n_samples, 1, plan.shape[-1]))
    off = off + c.sigma_step * jax.random.normal(k_step, (c.n_samples,) + plan.shape)
    off = off.at[0].set(0.0)  # the nominal plan competes too
    cands = jnp.clip(plan[None] + off, self.env.action_low, self.env.action_high)
    costs = jax.vmap(self._cost, in_axes=(None, 0))(state, cands)
    best = cands[jnp.argmin(costs)]
    return jnp.concatenate([best[1:], best[-1:]]), best[0]


register_expert("hand_reorient", "mpc", ReorientMPC, default=True)
