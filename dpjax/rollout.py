"""The one batched rollout: every episode, physics + policy + metrics, inside one `lax.scan`.

`dpjax.collect` (an expert policy, `record=True`) and `dpjax.eval` (a learned policy) are thin
CLIs over `rollout`. No host round trip happens per step: the whole episode batch is one compiled
program, so hundreds of episodes run at once on the accelerator.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def _freeze(done, old, new):
  """Keep finished episodes where they ended (per-episode select over any pytree)."""
  def sel(a, b):
    mask = done.reshape(done.shape + (1,) * (a.ndim - done.ndim))
    return jnp.where(mask, a, b)
  return jax.tree.map(sel, old, new)


def reset_batch(env, rng, n_episodes: int, init_states=None):
  """Batched reset: random (from `rng`) or from explicit [N, ...] reset-state vectors."""
  if init_states is not None:
    return jax.vmap(env.reset_to_state)(jnp.asarray(init_states, jnp.float32))
  return jax.vmap(env.reset)(jax.random.split(rng, n_episodes))


def rollout(env, policy, params, rng, n_episodes: int, n_steps: int | None = None,
            record: bool = False, init_states=None, keep_states: int = 0) -> dict[str, Any]:
  """Run `n_episodes` episodes of at most `n_steps` control steps (default: env.episode_length).

  Returns per-episode metrics (arrays of shape [n_episodes]):
    score       max over the episode of env.score_metric (Push-T: reward = clip(coverage/0.95))
    success     whether metrics['success'] held at any step
    length      control steps until done (or n_steps)
    smoothness  mean squared difference of consecutive actions while alive
    jerk        mean squared third difference of actions while alive
    max_<name>  episode max of every other env metric (Push-T: max_coverage, max_success)
  and, with record=True, 'trajectory': {'obs': {key: [T, N, ...]}, 'action': [T, N, Da],
  'alive': [T, N], 'success': [T, N] (the action of frame t reached success),
  'state': [T, N, ...] (env.state_vector of each frame, where the env has it)}
  where frame t holds the observation the policy saw and the action it took at step t.
  keep_states=k > 0 (without record) adds 'kept_states' [T, k, ...]: the state vectors of the
  first k episodes' frames, and 'kept_final' [k, ...]: their states after the last step (held
  from the step that ended the episode), e.g. to render a strip or videos of evaluated episodes
  without a second, recording rollout program.
  Call it under `jax.jit` (static: env, policy, n_episodes, n_steps, record, keep_states).
  """
  n_steps = int(n_steps or env.episode_length)
  key_reset, key_policy = jax.random.split(rng)
  states = reset_batch(env, key_reset, n_episodes, init_states)
  pstate = policy.init(states)
  act_dim = env.action_size
  zeros = jnp.zeros((n_episodes, act_dim), jnp.float32)
  score_key = env.score_metric

  carry0 = dict(
      env=states, policy=pstate,
      done=jnp.zeros((n_episodes,), bool),
      score=jnp.full((n_episodes,), -jnp.inf, jnp.float32),
      # Episode maxima of every scalar metric the env reports (e.g. Push-T's max coverage).
      maxima=jax.tree.map(lambda m: jnp.full((n_episodes,), -jnp.inf, jnp.float32),
                          states.metrics),
      success=jnp.zeros((n_episodes,), bool),
      length=jnp.zeros((n_episodes,), jnp.int32),
      prev=jnp.stack([zeros, zeros, zeros]),  # a[t-1], a[t-2], a[t-3]
      sq_diff=jnp.zeros((n_episodes,), jnp.float32), n_diff=jnp.zeros((n_episodes,), jnp.float32),
      sq_jerk=jnp.zeros((n_episodes,), jnp.float32), n_jerk=jnp.zeros((n_episodes,), jnp.float32),
  )

  def body(c, t):
    alive = ~c["done"]
    pstate, action = policy.act(params, c["policy"], c["env"], jax.random.fold_in(key_policy, t))
    action = action.astype(jnp.float32)
    stepped = jax.vmap(env.step)(c["env"], action)
    new_env = _freeze(c["done"], c["env"], stepped)
    a1, a2, a3 = c["prev"]
    has1, has3 = alive & (t >= 1), alive & (t >= 3)
    diff = jnp.sum(jnp.square(action - a1), -1)
    jerk = jnp.sum(jnp.square(action - 3 * a1 + 3 * a2 - a3), -1)
    score = jnp.where(alive, jnp.maximum(c["score"], stepped.metrics[score_key]), c["score"])
    out = dict(
        env=new_env, policy=pstate,
        done=c["done"] | stepped.done,
        score=score,
        maxima=jax.tree.map(lambda old, m: jnp.where(alive, jnp.maximum(old, m), old),
                            c["maxima"], stepped.metrics),
        success=c["success"] | (alive & (stepped.metrics["success"] > 0)),
        length=c["length"] + alive.astype(jnp.int32),
        prev=jnp.stack([action, a1, a2]),
        sq_diff=c["sq_diff"] + jnp.where(has1, diff, 0.0), n_diff=c["n_diff"] + has1,
        sq_jerk=c["sq_jerk"] + jnp.where(has3, jerk, 0.0), n_jerk=c["n_jerk"] + has3,
    )
    frame = None
    if record:
      frame = dict(obs=c["env"].obs, action=action, alive=alive,
                   success=alive & (stepped.metrics["success"] > 0))
      if hasattr(env, "state_vector"):
        frame["state"] = jax.vmap(env.state_vector)(c["env"])
    elif keep_states:
      first = jax.tree.map(lambda x: x[:keep_states], c["env"])
      frame = dict(kept_states=jax.vmap(env.state_vector)(first))
    return out, frame

  final, frames = jax.lax.scan(body, carry0, jnp.arange(n_steps))
  result = dict(
      score=final["score"], success=final["success"], length=final["length"],
      smoothness=final["sq_diff"] / jnp.maximum(final["n_diff"], 1.0),
      jerk=final["sq_jerk"] / jnp.maximum(final["n_jerk"], 1.0),
      **{f"max_{k}": v for k, v in final["maxima"].items() if k != score_key},
  )
  if record:
    result["trajectory"] = frames
    result["final_policy_state"] = final["policy"]
  elif keep_states:
    result["kept_states"] = frames["kept_states"]
    result["kept_final"] = jax.vmap(env.state_vector)(
        jax.tree.map(lambda x: x[:keep_states], final["env"]))
  return result


def summarize(result: dict[str, Any]) -> dict[str, float]:
  """Mean episode metrics as plain floats (the numbers every result table reports)."""
  return {
      "mean_score": float(jnp.mean(result["score"])),
      "success_rate": float(jnp.mean(result["success"].astype(jnp.float32))),
      "mean_length": float(jnp.mean(result["length"].astype(jnp.float32))),
      "smoothness": float(jnp.mean(result["smoothness"])),
      "jerk": float(jnp.mean(result["jerk"])),
      "n_episodes": int(result["score"].shape[0]),
      **{f"mean_{k}": float(jnp.mean(v)) for k, v in result.items()
         if k.startswith("max_") and k != "max_success"},
  }
