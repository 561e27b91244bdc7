"""Push-T (Chi et al., Diffusion Policy) in JAX + MuJoCo MJX.

Faithful to the reference PushTEnv (diffusion_policy / gym-pusht, pymunk), in its pixel units:
a 512 x 512 board with walls, a kinematic agent disk (radius 15) that tracks the commanded
target with a PD law at 100 Hz (10 substeps per 10 Hz control step), and a frictionless,
quasi-static T block (see envs/pusht/physics.py for the physics and why it is built this way).

Observations (``State.obs``):
  'state'      [5]  agent x, y, block x, y (``body.position``, the T's local origin), block
                    angle wrapped to [0, 2 pi) -- the reference's state observation.
  'keypoints'  [20] the 9 block keypoints (x, y) flattened, then agent x, y -- the reference's
                    low-dim keypoint observation (obs_dim 20).
  'agent_pos'  [2]  agent x, y (what the reference pairs with its image observation).
  'image'      [R, R, 3] uint8, only with ``image_obs=True`` (R = ``render_size``).
Action: the agent's target (x, y) in [0, 512]^2 (clipped to it).
Metrics: 'coverage' (exact area(block ∩ goal) / area(goal)), 'reward' = clip(coverage / 0.95,
0, 1), 'success' = coverage > 0.95. The score of an episode is the maximum reward over its
steps (``score_metric = 'reward'``), as in diffusion_policy's evaluation.

Termination: gym-pusht sets ``terminated = coverage > 0.95``; diffusion_policy's evaluation
runs all steps and scores the maximum reward, which early termination would not change but
which ends recorded demonstrations at success. ``terminate_on_success`` (default False) picks
the former; ``done`` is always True from step ``episode_length`` on.

State vectors (``state_vector`` / ``reset_to_state``) are the reference's ``[agent_x, agent_y,
block_x, block_y, block_angle]`` with block_x/y the block's ``body.position``; the angle is
wrapped to [0, 2 pi) like the observation. ``reset_to_state`` puts the block exactly at that
pose, so ``state_vector(reset_to_state(v)) == v``. The reference instead sets the position and
then the angle, and pymunk rotates about the centre of gravity, so its block ends up elsewhere
(``geometry.pose_from_legacy_set``); ``legacy_reset_to_state=True`` reproduces that, for
starting from the reference datasets' recorded initial states the way its evaluation does.
Random resets draw (x, y, angle) like the reference and apply that same legacy set by default
(``legacy_reset``), so the initial block distribution is the reference's: the centre of
gravity uniform in [100, 400] x [145, 445]. The reference also runs one physics step after
setting a state (it only matters when the agent starts overlapping the block); here the
first ``step`` resolves such an overlap instead.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import base
from envs.pusht import geometry, physics, render as render_lib

_TWO_PI = 2.0 * np.pi


@dataclasses.dataclass(frozen=True)
class PushTConfig:
  """Push-T configuration (defaults = the reference task)."""
  # Control steps per episode; `done` becomes True at this step (diffusion_policy: 300).
  episode_length: int = 300
  # End the episode as soon as coverage > success_threshold (gym-pusht's `terminated`).
  terminate_on_success: bool = False
  # Coverage above which the task counts as solved and reward saturates at 1 (reference 0.95).
  success_threshold: float = 0.95
  # Compute obs['image'] every step (off: state/keypoint policies would pay for nothing).
  image_obs: bool = False
  # Side in pixels of obs['image'] and of `render` (reference observation size 96).
  render_size: int = 96
  # Physics substep in seconds (reference: 0.01, i.e. 100 Hz).
  sim_dt: float = 0.01
  # Physics substeps per control step (reference: 100 Hz / 10 Hz = 10).
  substeps: int = 10
  # PD gains of the agent: acc = kp (target - pos) + kv (0 - vel) (reference: 100, 20).
  kp: float = 100.0
  kv: float = 20.0
  # Random resets apply the reference's legacy set-position-then-angle block placement.
  legacy_reset: bool = True
  # Random resets draw integer positions like the reference (randint); else uniform floats.
  integer_reset: bool = False
  # reset_to_state applies the legacy placement too (for the reference datasets' states).
  legacy_reset_to_state: bool = False
  # MJX Newton solver iterations and line-search iterations per substep (2/2: as accurate as
  # 4/4 against the reference, 1.5x faster; 1/1 drifts by pixels within 5 s).
  solver_iterations: int = 2
  ls_iterations: int = 2
  # Contact solref (time constant s, damping ratio): 2 * sim_dt is the stiffest allowed.
  contact_timeconst: float = 0.02
  contact_dampratio: float = 1.0
  # Contact solimp (d0, dmax, width in model units of 128 px): near-hard contacts (fits the
  # reference best among those tried; a 0.03 s time constant lags it by ~2 px).
  contact_solimp: tuple = (0.95, 0.99, 0.001)
  # Block-wall contact solimp: as hard as MuJoCo allows, so walls win against the agent.
  wall_solimp: tuple = (0.9999, 0.9999, 0.001)


class PushTEnv(base.Env):
  """Push-T; see the module docstring. Pure single-episode functions; vmap them."""

  def __init__(self, config: PushTConfig | None = None):
    self.config = config or PushTConfig()
    c = self.config
    self.physics = physics.Physics(c.sim_dt, c.substeps, c.kp, c.kv, c.solver_iterations,
                                   c.ls_iterations, c.contact_timeconst, c.contact_dampratio,
                                   tuple(c.contact_solimp), tuple(c.wall_solimp))

  @staticmethod
  def default_config() -> PushTConfig:
    return PushTConfig()

  # ---- interface properties -------------------------------------------------------------
  @property
  def action_size(self) -> int:
    return 2

  @property
  def action_low(self) -> jax.Array:
    return jnp.zeros(2, jnp.float32)

  @property
  def action_high(self) -> jax.Array:
    return jnp.full(2, geometry.WORKSPACE, jnp.float32)

  @property
  def observation_shapes(self) -> dict[str, tuple[int, ...]]:
    shapes = {"state": (5,), "keypoints": (20,), "agent_pos": (2,)}
    if self.config.image_obs:
      shapes["image"] = (self.config.render_size, self.config.render_size, 3)
    return shapes

  @property
  def episode_length(self) -> int:
    return int(self.config.episode_length)

  @property
  def control_dt(self) -> float:
    return float(self.config.sim_dt * self.config.substeps)

  @property
  def score_metric(self) -> str:
    return "reward"

  # ---- episode functions -----------------------------------------------------------------
  def reset(self, rng: jax.Array) -> base.State:
    rng, k_agent, k_block, k_angle = jax.random.split(rng, 4)
    if self.config.integer_reset:
      agent = jax.random.randint(k_agent, (2,), 50, 450).astype(jnp.float32)
      block = jax.random.randint(k_block, (2,), 100, 400).astype(jnp.float32)
    else:
      agent = jax.random.uniform(k_agent, (2,), jnp.float32, 50.0, 450.0)
      block = jax.random.uniform(k_block, (2,), jnp.float32, 100.0, 400.0)
    angle = jax.random.uniform(k_angle, (), jnp.float32, -jnp.pi, jnp.pi)
    if self.config.legacy_reset:
      pose = geometry.pose_from_legacy_set(block, angle)
    else:
      pose = jnp.concatenate([block, angle[None]])
    return self._initial_state(agent, pose, rng)

  def reset_to_state(self, vec: jax.Array) -> base.State:
    vec = jnp.asarray(vec, jnp.float32)
    if self.config.legacy_reset_to_state:
      pose = geometry.pose_from_legacy_set(vec[2:4], vec[4])
    else:
      pose = vec[2:5]
    return self._initial_state(vec[:2], pose, jax.random.PRNGKey(0))

  def state_vector(self, state: base.State) -> jax.Array:
    p = state.pipeline_state
    return jnp.concatenate([p.agent_pos, p.block_pose[:2], _wrap(p.block_pose[2:])])

  def step(self, state: base.State, action: jax.Array) -> base.State:
    action = jnp.clip(jnp.asarray(action, jnp.float32), self.action_low, self.action_high)
    phys = self.physics.step(state.pipeline_state, action)
    step = state.info["step"] + 1
    metrics = self._metrics(phys)
    done = step >= self.config.episode_length
    if self.config.terminate_on_success:
      done = done | (metrics["success"] > 0)
    info = dict(state.info, step=step)
    return base.State(pipeline_state=phys, obs=self._obs(phys), reward=metrics["reward"],
                      done=done, metrics=metrics, info=info)

  def render(self, state: base.State) -> jax.Array:
    p = state.pipeline_state
    return render_lib.render(p.agent_pos, p.block_pose, size=self.config.render_size)

  # ---- helpers ---------------------------------------------------------------------------
  def _initial_state(self, agent_pos, block_pose, rng) -> base.State:
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
      rng = jax.random.key_data(rng)  # raw uint32 keys: plain arrays for jnp.where & co.
    phys = physics.PhysState(agent_pos=jnp.asarray(agent_pos, jnp.float32),
                             agent_vel=jnp.zeros(2, jnp.float32),
                             block_pose=_wrap_pose(jnp.asarray(block_pose, jnp.float32)))
    metrics = self._metrics(phys)
    return base.State(pipeline_state=phys, obs=self._obs(phys), reward=metrics["reward"],
                      done=jnp.asarray(False), metrics=metrics,
                      info={"step": jnp.asarray(0, jnp.int32), "rng": rng})

  def _metrics(self, phys: physics.PhysState) -> dict[str, jax.Array]:
    cov = geometry.coverage(phys.block_pose)
    thr = self.config.success_threshold
    return {"coverage": cov, "reward": jnp.clip(cov / thr, 0.0, 1.0),
            "success": (cov > thr).astype(jnp.float32)}

  def _obs(self, phys: physics.PhysState) -> dict[str, jax.Array]:
    kp = geometry.block_keypoints(phys.block_pose).reshape(-1)
    obs = {
        "state": jnp.concatenate([phys.agent_pos, phys.block_pose[:2],
                                  _wrap(phys.block_pose[2:])]),
        "keypoints": jnp.concatenate([kp, phys.agent_pos]),
        "agent_pos": phys.agent_pos,
    }
    if self.config.image_obs:
      obs["image"] = render_lib.render(phys.agent_pos, phys.block_pose,
                                       size=self.config.render_size)
    return obs


def _wrap(angle):
  """Angle(s) wrapped to [0, 2 pi) (the reference's ``angle % (2 pi)``)."""
  w = jnp.mod(angle, _TWO_PI)
  return jnp.where(w >= _TWO_PI, 0.0, w)  # float rounding can give exactly 2 pi


def _wrap_pose(pose):
  return jnp.concatenate([pose[:2], _wrap(pose[2:])])
