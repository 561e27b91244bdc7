"""Scripted-expert success and mode shares on the arm tasks, through dpjax.rollout.

Run: ``python -m envs.arm.bench_experts [--episodes=N] [--envs=arm_block_push,arm_pick_place]
[--steps=0] [--seed=0] [--native] [--out=file.json]``. Prints, per env, the success rate over N
random resets, the episode-max metrics, the first-success step (mean / p90 / max), the expert's
per-episode labels (shares, and success per label), the compile time and the rollout wall time
(env-steps/s). ``--native`` runs the MuJoCo C twin (envs/arm/native.py) instead of the MJX env:
the way to measure on a CPU, where MJX costs seconds per arm control step.

Measured (2026-12-14; CPU = this repo's 2 shared cores, loaded by other jobs):
  MuJoCo C twin, 256 random resets per seed, full episodes (``--native --episodes=256``):
    arm_block_push  seed 0: 256/256 solved, first success after 79.8 steps on average (max 113),
                    modes (2 * first + zone_first) 67 / 59 / 61 / 69, 103 s wall;
                    seed 1: 256/256, 79.5 (max 112), modes 70 / 73 / 69 / 44, 89 s.
    arm_pick_place  seed 0: 256/256 solved, first success after 32.3 steps (max 80), face
                    126 / 130, side 128 / 128, 93 s wall;
                    seed 1: 256/256, 31.7 (max 57), face 143 / 113, side 139 / 117, 62 s.
  MJX env on the CPU (dpjax.rollout, batch 2, seed 0): arm_block_push 2/2 solved (steps 68, 72;
    compile 30 s, 0.75 env-steps/s), arm_pick_place 2/2 (steps 32, 35; compile 72 s,
    0.77 env-steps/s). GPU figures: not measured yet.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np


def measure(name: str, episodes: int, steps: int = 0, seed: int = 0, **env_overrides):
  import envs
  from envs import experts
  from dpjax import rollout as rollout_lib
  env = envs.make(name, **env_overrides)
  expert = experts.make_expert(env, name)
  n = int(steps or env.episode_length)
  run = jax.jit(lambda k: rollout_lib.rollout(env, expert, None, k, episodes, n, record=True))
  key = jax.random.PRNGKey(seed)
  t0 = time.time()
  compiled = run.lower(key).compile()
  compile_s = time.time() - t0
  t0 = time.time()
  res = jax.device_get(compiled(key))
  wall = time.time() - t0
  succ = np.asarray(res["success"])
  hit = np.asarray(res["trajectory"]["success"])          # [T, N]
  first = np.where(hit.any(0), hit.argmax(0) + 1, -1)
  fs = first[first > 0]
  labels = expert.episode_labels(res["final_policy_state"])
  shares = {}
  for k, v in labels.items():
    v = np.asarray(v)
    shares[k] = {str(int(u)): int(np.sum(v == u)) for u in np.unique(v)}
    shares[k + "_success"] = {str(int(u)): float(np.mean(succ[v == u])) for u in np.unique(v)}
  out = dict(env=name, episodes=episodes, steps=n, seed=seed, device=str(jax.devices()[0]),
             success_rate=float(succ.mean()),
             maxima={k: float(np.mean(v)) for k, v in res.items() if k.startswith("max_")},
             mean_score=float(np.mean(res["score"])),
             first_success_mean=float(fs.mean()) if len(fs) else None,
             first_success_p90=float(np.percentile(fs, 90)) if len(fs) else None,
             first_success_max=int(fs.max()) if len(fs) else None,
             failed_episodes=[int(i) for i in np.flatnonzero(~succ)],
             labels=shares, compile_s=compile_s, rollout_s=wall,
             env_steps_per_s=episodes * n / wall)
  return out


def measure_native(name: str, episodes: int, steps: int = 0, seed: int = 0):
  import envs
  from envs import experts
  from envs.arm import native
  env = envs.make(name)
  expert = experts.make_expert(env, name)
  vecs = np.asarray(jax.jit(jax.vmap(env.reset_vector))(
      jax.random.split(jax.random.PRNGKey(seed), episodes)))
  res = native.NativeRunner(env).rollout(expert, vecs, jax.random.PRNGKey(seed + 1000),
                                         steps or None)
  succ, fs = res["success"], res["first_success"][res["success"]]
  shares = {}
  for k, v in res["labels"].items():
    v = np.asarray(v)
    shares[k] = {str(int(u)): int(np.sum(v == u)) for u in np.unique(v)}
    shares[k + "_success"] = {str(int(u)): float(np.mean(succ[v == u])) for u in np.unique(v)}
  return dict(env=name, backend="mujoco-c twin", episodes=episodes, seed=seed,
              success_rate=float(succ.mean()),
              first_success_mean=float(fs.mean()) if len(fs) else None,
              first_success_max=int(fs.max()) if len(fs) else None,
              failed_episodes=[int(i) for i in np.flatnonzero(~succ)], labels=shares,
              seconds=res["seconds"])


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--episodes", type=int, default=64)
  ap.add_argument("--envs", default="arm_block_push,arm_pick_place")
  ap.add_argument("--steps", type=int, default=0)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--native", action="store_true", help="MuJoCo C twin instead of MJX")
  ap.add_argument("--out", default="")
  a = ap.parse_args()
  results = []
  for name in a.envs.split(","):
    r = (measure_native if a.native else measure)(name, a.episodes, a.steps, a.seed)
    print(json.dumps(r), flush=True)
    results.append(r)
  if a.out:
    with open(a.out, "w") as f:
      json.dump(results, f, indent=1)


if __name__ == "__main__":
  main()
