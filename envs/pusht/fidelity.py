"""Fidelity of the MJX Push-T against the reference pymunk simulator (gym-pusht).

Replays identical scripted action sequences from identical states in both simulators and
reports how far the block poses drift apart after 10 and 50 control steps (1 s and 5 s).

    # both in one interpreter (gym_pusht + jax importable):
    python -m envs.pusht.fidelity --episodes=50
    # reference in another venv (this file runs there as a plain script, numpy + gym_pusht only):
    python -m envs.pusht.fidelity --episodes=50 --ref_python=/work/refvenv/bin/python

The reference side sets the state exactly (angle first, then position, so ``body.position``
is the given origin; no legacy shift and no settling step), then calls ``PushTEnv.step``.
This file must stay importable without jax (the reference venv has none).

Measured (50 episodes, seed 0, gym-pusht 0.1.8 / pymunk 6.11, default config): the block's
centre of gravity moved a median 30 px (1 s) and 125 px (5 s) in the reference; the MJX block
was within median 0.05 px / p90 0.17 px of it after 1 s and median 0.12 px / p90 0.49 px after
5 s (angles: median 0.03 / 0.10 deg, p90 0.10 / 0.53 deg). 3 of 50 episodes diverge (> 5 px):
each is a block squeezed between the agent and a wall, where pymunk's solver makes the block
jump by pixels per substep and the outcome (which way the block turns) bifurcates.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

_COG = np.array([0.0, 45.0])


def scripted_episodes(n_episodes: int, n_steps: int = 50, seed: int = 0):
  """Initial states [N, 5] and actions [N, T, 2] of pushes that engage the block.

  The block gets a random pose (origin in [150, 360]^2, so some pushes reach a wall); the
  agent starts 100 px from the block's centre of gravity
  along a random direction d and its target moves through the centre of gravity to 100 px
  past it (speed 60-140 px/s), then towards a random point of the board.
  """
  rng = np.random.default_rng(seed)
  states, actions = [], []
  for _ in range(n_episodes):
    angle = rng.uniform(-np.pi, np.pi)
    origin = rng.uniform(150, 360, size=2)
    c, s = np.cos(angle), np.sin(angle)
    cog = origin + np.array([[c, -s], [s, c]]) @ _COG
    phi = rng.uniform(-np.pi, np.pi)
    d = np.array([np.cos(phi), np.sin(phi)])
    start = cog + 100.0 * d
    end = cog - 100.0 * d
    speed = rng.uniform(60, 140)
    n_push = max(2, int(np.ceil(200.0 / speed * 10)))
    goal2 = rng.uniform(80, 430, size=2)
    t = np.arange(1, n_steps + 1)
    push = start + np.minimum(t / n_push, 1.0)[:, None] * (end - start)
    after = np.clip((t - n_push) / max(n_steps - n_push, 1), 0.0, 1.0)[:, None]
    acts = np.where((t <= n_push)[:, None], push, end + after * (goal2 - end))
    states.append(np.concatenate([start, origin, [angle]]))
    actions.append(np.clip(acts, 0.0, 512.0))
  return np.asarray(states, np.float64), np.asarray(actions, np.float64)


def reference_rollout(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
  """Block poses [N, T, 3] (x, y, unwrapped angle) after each control step, in pymunk."""
  import warnings
  warnings.filterwarnings("ignore")
  from gym_pusht.envs.pusht import PushTEnv
  env = PushTEnv(obs_type="state")
  out = np.zeros(actions.shape[:2] + (3,))
  for i, (st, acts) in enumerate(zip(states, actions)):
    env.reset(seed=0)
    env.agent.position = (float(st[0]), float(st[1]))
    env.agent.velocity = (0.0, 0.0)
    env.block.angle = float(st[4])
    env.block.position = (float(st[2]), float(st[3]))
    env.block.velocity = (0.0, 0.0)
    env.block.angular_velocity = 0.0
    env.space.reindex_shapes_for_body(env.block)
    for t, a in enumerate(acts):
      env.step(np.asarray(a, np.float64))
      out[i, t] = (*env.block.position, env.block.angle)
  return out


def ours_rollout(states: np.ndarray, actions: np.ndarray, **config) -> np.ndarray:
  """Block poses [N, T, 3] from the MJX env (batched, one compiled program)."""
  import jax
  import jax.numpy as jnp
  import envs
  env = envs.make("pusht", **config)

  @jax.jit
  def run(states, actions):
    s0 = jax.vmap(env.reset_to_state)(states)

    def body(s, a):
      s = jax.vmap(env.step)(s, a)
      return s, s.pipeline_state.block_pose

    _, poses = jax.lax.scan(body, s0, jnp.swapaxes(actions, 0, 1))
    return jnp.swapaxes(poses, 0, 1)

  return np.asarray(run(jnp.asarray(states, jnp.float32), jnp.asarray(actions, jnp.float32)))


def _cog(poses):
  c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
  return poses[..., :2] + np.stack([-s * _COG[1], c * _COG[1]], -1)


def compare(ref: np.ndarray, ours: np.ndarray, states: np.ndarray, at=(10, 50)) -> dict:
  """Block centre-of-gravity distance (px) and angle difference (deg) at the given steps."""
  start = np.repeat(states[:, None, 2:5], ref.shape[1], axis=1)
  moved = np.linalg.norm(_cog(ref) - _cog(start), axis=-1)
  dpos = np.linalg.norm(_cog(ref) - _cog(ours), axis=-1)
  dang = np.degrees(np.abs(np.angle(np.exp(1j * (ref[..., 2] - ours[..., 2])))))
  rep = {}
  for t in at:
    if t > ref.shape[1]:
      continue
    k = t - 1
    rep[f"step{t}"] = dict(
        ref_cog_moved_px_median=float(np.median(moved[:, k])),
        cog_err_px_median=float(np.median(dpos[:, k])),
        cog_err_px_p90=float(np.percentile(dpos[:, k], 90)),
        cog_err_px_max=float(np.max(dpos[:, k])),
        frac_cog_err_over_5px=float(np.mean(dpos[:, k] > 5.0)),
        angle_err_deg_median=float(np.median(dang[:, k])),
        angle_err_deg_p90=float(np.percentile(dang[:, k], 90)),
        angle_err_deg_max=float(np.max(dang[:, k])),
    )
  return rep


def run(n_episodes: int = 50, n_steps: int = 50, seed: int = 0, ref_python: str = "",
        **config) -> dict:
  """Full comparison; the reference runs in `ref_python` (a subprocess) when given."""
  states, actions = scripted_episodes(n_episodes, n_steps, seed)
  if ref_python:
    with tempfile.TemporaryDirectory() as tmp:
      src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npy")
      np.savez(src, states=states, actions=actions)
      subprocess.run([ref_python, os.path.abspath(__file__), "--_reference", src, dst],
                     check=True, cwd=tmp)
      ref = np.load(dst)
  else:
    ref = reference_rollout(states, actions)
  ours = ours_rollout(states, actions, **config)
  return compare(ref, ours, states)


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--episodes", type=int, default=50)
  p.add_argument("--steps", type=int, default=50)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--ref_python", default="", help="python of a venv with gym_pusht installed")
  p.add_argument("--_reference", nargs=2, help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args._reference:
    data = np.load(args._reference[0])
    np.save(args._reference[1], reference_rollout(data["states"], data["actions"]))
    return
  print(json.dumps(run(args.episodes, args.steps, args.seed, args.ref_python), indent=1))


if __name__ == "__main__":
  if "--_reference" not in sys.argv:
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
  main()
