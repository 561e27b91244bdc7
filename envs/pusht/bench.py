"""Physics-only Push-T throughput: env steps/s of a jitted vmap + lax.scan of `step`.

    JAX_PLATFORMS=cpu python -m envs.pusht.bench --batch=1024 --steps=10
    python -m envs.pusht.bench --batch=8192 --steps=50      # on an accelerator

Random actions uniform over the board; the timing excludes compilation (reported apart).
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp


def bench_physics(batch: int = 1024, n_steps: int = 10, iters: int = 3, **config) -> dict:
  import envs
  env = envs.make("pusht", **config)
  lo, hi = env.action_low, env.action_high

  @jax.jit
  def run(key):
    s = jax.vmap(env.reset)(jax.random.split(key, batch))

    def body(s, k):
      a = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
      return jax.vmap(env.step)(s, a), None

    s, _ = jax.lax.scan(body, s, jax.random.split(jax.random.fold_in(key, 1), n_steps))
    return s.pipeline_state.block_pose

  t0 = time.perf_counter()
  compiled = run.lower(jax.random.PRNGKey(0)).compile()
  compile_s = time.perf_counter() - t0
  out = jax.block_until_ready(compiled(jax.random.PRNGKey(0)))
  times = []
  for i in range(iters):
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(jax.random.PRNGKey(i + 1)))
    times.append(time.perf_counter() - t0)
  best = min(times)
  return dict(batch=batch, n_steps=n_steps, env_steps_per_s=batch * n_steps / best,
              seconds=best, compile_s=compile_s, finite=bool(jnp.all(jnp.isfinite(out))),
              device=jax.devices()[0].device_kind)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--batch", type=int, default=1024)
  p.add_argument("--steps", type=int, default=10)
  p.add_argument("--iters", type=int, default=3)
  a = p.parse_args(argv)
  print(json.dumps(bench_physics(a.batch, a.steps, a.iters)))


if __name__ == "__main__":
  main()
