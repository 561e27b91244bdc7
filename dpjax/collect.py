"""Collect expert demonstrations with the batched rollout and write a dataset.

    python -m dpjax.collect --env=pusht --episodes=200 --out=data/pusht_expert

Episodes run in batches of --batch in one compiled program each; every frame of an episode up to
its end (success or the step cap) is kept. The dataset's meta.json records the env and its config,
the expert and its config, the seed, and the success of every episode.
"""
from __future__ import annotations

import json
import os
import time

from absl import app, flags

FLAGS = flags.FLAGS


def define_flags():
  """The CLI flags; defined only when run as a program, so importing this module is free."""
  flags.DEFINE_string("env", "pusht", "registered env name")
  flags.DEFINE_string("expert", "", "expert name (default: the env's default expert)")
  flags.DEFINE_integer("episodes", 200, "episodes to keep", lower_bound=1)
  flags.DEFINE_integer("batch", 100, "episodes per compiled batch", lower_bound=1)
  flags.DEFINE_integer("seed", 0, "seed of the reset states and expert noise")
  flags.DEFINE_string("out", None, "output dataset directory")
  flags.DEFINE_integer("steps", 0, "control steps cap per episode (0 = env default)",
                       lower_bound=0)
  flags.DEFINE_bool("keep_failures", False,
                    "keep episodes the expert did not solve (default: drop them)")
  flags.DEFINE_bool("overwrite", False, "replace an existing dataset at --out")


def collect(env_name: str, n_episodes: int, seed: int = 0, expert_name: str = "",
            batch: int = 100, n_steps: int = 0, keep_failures: bool = False, log=print,
            expert_config: dict | None = None):
  """Run the env's expert batched and return an EpisodeStore of the kept episodes."""
  if n_episodes < 1 or batch < 1 or n_steps < 0:
    raise ValueError(f"need episodes >= 1, batch >= 1 and steps >= 0; got episodes={n_episodes}, "
                     f"batch={batch}, steps={n_steps}")
  import jax
  import numpy as np
  import envs
  from envs import experts
  from dpjax import data as data_lib, rollout as rollout_lib, xla_cpu

  env = envs.make(env_name)
  expert = experts.make_expert(env, env_name, expert_name, **(expert_config or {}))
  n_steps = int(n_steps or env.episode_length)
  run = xla_cpu.jit(lambda key: rollout_lib.rollout(env, expert, None, key, batch, n_steps, record=True))
  episodes, successes, scores, attempted = [], [], [], 0
  labels: dict[str, list] = {}  # per-episode strategy labels, where the expert reports them
  t0 = time.time()
  chunk = 0
  max_attempts = n_episodes * 5
  while len(episodes) < n_episodes and attempted < max_attempts:
    res = jax.device_get(run(jax.random.fold_in(jax.random.PRNGKey(seed), chunk)))
    chunk += 1
    traj = res["trajectory"]
    ep_labels = (expert.episode_labels(res["final_policy_state"])
                 if hasattr(expert, "episode_labels") else {})
    for ep in range(batch):
      attempted += 1
      ok = bool(res["success"][ep])
      successes.append(ok)
      scores.append(float(res["score"][ep]))
      if not (ok or keep_failures) or len(episodes) >= n_episodes:
        continue
      alive = np.asarray(traj["alive"][:, ep])
      # A demonstration ends where the task is first solved (as a teleoperator stops there).
      hit = np.flatnonzero(np.asarray(traj["success"][:, ep]))
      if len(hit):
        alive = alive & (np.arange(len(alive)) <= hit[0])
      frames = {f"obs/{k}": np.asarray(v[:, ep][alive]) for k, v in traj["obs"].items()
                if k != "image"}
      frames["action"] = np.asarray(traj["action"][:, ep][alive])
      if "state" in traj:
        frames["state"] = np.asarray(traj["state"][:, ep][alive])
      episodes.append(frames)
      for k, v in ep_labels.items():
        labels.setdefault(k, []).append(np.asarray(v[ep]).item())
    log(f"collected {len(episodes)}/{n_episodes} episodes ({attempted} attempted, expert success "
        f"{np.mean(successes):.1%}, {time.time() - t0:.1f}s)")
  if len(episodes) < n_episodes:
    raise RuntimeError(f"the expert solved only {len(episodes)} of {attempted} episodes; "
                       f"wanted {n_episodes} (use --keep_failures to keep unsolved ones)")
  kept_success = [True] * len(episodes) if not keep_failures else successes[:len(episodes)]
  meta = dict(env=env_name, env_config=_jsonable(getattr(env, "config", {})),
              expert=getattr(expert, "name", expert_name or "default"),
              expert_config=_jsonable(getattr(expert, "config", {})), seed=seed,
              fps=1.0 / env.control_dt, max_steps=n_steps, per_episode={"success": kept_success, **labels},
              attempted=attempted, expert_success_rate=float(np.mean(successes)),
              expert_mean_score=float(np.mean(scores)), collect_seconds=time.time() - t0)
  return data_lib.EpisodeStore.from_episodes(episodes, meta)


def _jsonable(obj):
  import dataclasses
  if dataclasses.is_dataclass(obj):
    obj = dataclasses.asdict(obj)
  return json.loads(json.dumps(obj, default=str))


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from dpjax.config import quiet_libraries
  quiet_libraries()
  if not FLAGS.out:
    raise app.UsageError("--out is required")
  from dpjax import cli
  cli.exit_on_user_error(_collect_from_flags, errors=(RuntimeError,))


def _collect_from_flags():
  if os.path.exists(FLAGS.out) and not FLAGS.overwrite:
    raise ValueError(f"{FLAGS.out} exists; pass --overwrite to replace it")
  store = collect(FLAGS.env, FLAGS.episodes, FLAGS.seed, FLAGS.expert,
                  min(FLAGS.batch, FLAGS.episodes), FLAGS.steps, FLAGS.keep_failures)
  store.save(FLAGS.out, overwrite=FLAGS.overwrite)
  print(f"wrote {store.n_episodes} episodes ({store.n_frames} frames) to {FLAGS.out}")


if __name__ == "__main__":
  define_flags()
  from dpjax import cli as _cli
  _cli.run(main)
