"""The environment interface every env in `envs/` implements.

An env is a plain Python object holding its (static) configuration and model; all its
methods are pure functions of their array arguments, for ONE episode (unbatched). They are
jittable and vmappable: callers batch them with `jax.vmap(env.step)(states, actions)` and run
whole episodes inside `lax.scan` (see dpjax.rollout).
"""
from __future__ import annotations

import abc
from typing import Any

import jax
from flax import struct


@struct.dataclass
class State:
  """One episode's state after a reset or a step.

  pipeline_state: whatever the physics needs to continue (env specific pytree).
  obs:            observations, key -> array (shapes in `Env.observation_shapes`).
  reward:         scalar float32 reward of the last transition (the reset state has one too).
  done:           scalar bool; True once the episode has ended (step cap or termination).
  metrics:        key -> scalar float32 diagnostics (e.g. 'coverage', 'success').
  info:           bookkeeping, e.g. 'step' (int32 control steps taken) and 'rng'.
  """
  pipeline_state: Any
  obs: dict[str, jax.Array]
  reward: jax.Array
  done: jax.Array
  metrics: dict[str, jax.Array]
  info: dict[str, Any]


class Env(abc.ABC):
  """Abstract single-episode environment (pure, jittable, vmappable functions)."""

  @abc.abstractmethod
  def reset(self, rng: jax.Array) -> State:
    """A fresh episode drawn from the env's initial-state distribution."""

  @abc.abstractmethod
  def step(self, state: State, action: jax.Array) -> State:
    """One control step. Actions outside [action_low, action_high] are clipped."""

  @abc.abstractmethod
  def reset_to_state(self, vec: jax.Array) -> State:
    """A fresh episode (step 0) starting from a state vector as returned by `state_vector`."""

  @abc.abstractmethod
  def state_vector(self, state: State) -> jax.Array:
    """A flat float32 vector that `reset_to_state` accepts and that reproduces the state."""

  @abc.abstractmethod
  def render(self, state: State) -> jax.Array:
    """An RGB image, uint8 [H, W, 3]."""

  @property
  @abc.abstractmethod
  def action_size(self) -> int:
    """Dimension of the action vector."""

  @property
  @abc.abstractmethod
  def action_low(self) -> jax.Array:
    """Lower bounds of the action, [action_size]."""

  @property
  @abc.abstractmethod
  def action_high(self) -> jax.Array:
    """Upper bounds of the action, [action_size]."""

  @property
  @abc.abstractmethod
  def observation_shapes(self) -> dict[str, tuple[int, ...]]:
    """Observation key -> shape (unbatched) of `State.obs[key]`."""

  @property
  @abc.abstractmethod
  def episode_length(self) -> int:
    """Control steps after which `done` becomes True."""

  @property
  @abc.abstractmethod
  def control_dt(self) -> float:
    """Seconds of simulated time per control step."""

  @property
  @abc.abstractmethod
  def score_metric(self) -> str:
    """Name of the `metrics` entry whose maximum over an episode is the episode's score."""


def initial_state(pipeline_state: Any, obs: dict[str, jax.Array], metrics: dict[str, jax.Array],
                  rng: jax.Array) -> State:
  """The State of a fresh episode (step 0, not done); `rng` is stored as raw uint32 key data so
  that it stays a plain array for jnp.where and vmap."""
  if jax.numpy.issubdtype(rng.dtype, jax.dtypes.prng_key):
    rng = jax.random.key_data(rng)
  return State(pipeline_state=pipeline_state, obs=obs, reward=metrics["reward"],
               done=jax.numpy.asarray(False), metrics=metrics,
               info={"step": jax.numpy.asarray(0, jax.numpy.int32), "rng": rng})
