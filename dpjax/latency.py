"""Inference latency of a policy: the wall time of one action chunk at batch 1.

This is the number a robot waits on every replan (once per `n_action` control steps), so
`dpjax.eval` reports it next to success and `dpjax.sweep` trades it off against success. The
batched evaluation time says nothing about it: 500 episodes in one program hide the per-call cost.
"""
from __future__ import annotations

import statistics
import time


def chunk_latency(policy, params, iters: int = 5, seed: int = 0) -> dict[str, float]:
  """{'latency_ms': median ms, 'latency_compile_s': s} of `policy.actions_from_obs` at batch 1.

  Times the whole replanning call (normalise the observation history, run the sampler, slice and
  unnormalise the executed actions), compiled once beforehand, with `block_until_ready` after
  each call; one untimed warm-up call follows compilation, then the median of `iters` timed calls
  with fresh noise keys. The observation history is the centre of the normaliser's range, so the
  input is in distribution whatever the task.
  """
  import jax
  import jax.numpy as jnp
  from dpjax import policy as policy_lib
  if iters < 1:
    raise ValueError(f"latency iters must be >= 1, got {iters}")
  obs_dim = policy_lib.normalizer_dim(policy.normalizer, "obs")
  history = policy.normalizer.unnormalize("obs", jnp.zeros((1, policy.chunk.n_obs, obs_dim)))
  size = getattr(policy, "image_size", 0)
  # Image policies: blank frames (the encoder's cost does not depend on their content).
  images = {k: jnp.zeros((1, policy.chunk.n_obs, size, size, 3), jnp.uint8)
            for k in getattr(policy, "image_keys", ())} or None
  keys = [jax.random.PRNGKey(seed + i) for i in range(iters + 1)]
  t0 = time.perf_counter()
  compiled = jax.jit(policy.actions_from_obs).lower(params, history, keys[0], images).compile()
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(compiled(params, history, keys[0], images))
  times = []
  for key in keys[1:]:
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(params, history, key, images))
    times.append(time.perf_counter() - t0)
  return {"latency_ms": statistics.median(times) * 1e3, "latency_compile_s": compile_s}
