"""Batched evaluation of a trained policy: every episode in one compiled program.

    python -m dpjax.eval --checkpoint=runs/pusht --env=pusht --episodes=500

Physics, observation history, policy (DDIM or DDPM; receding horizon, or ACT's temporal
ensembling with --temporal_ensemble=M) and metrics run inside one `lax.scan` (dpjax.rollout);
the host sees only the final per-episode metrics. Writes
`eval.json` (summary + per-episode results + timings), `rollouts.png` (an image strip of a few
episodes) and, with --videos=N, `videos/episode_000.mp4`... (the first N episodes, one frame per
control step, rendered from the states the evaluation kept) to --out (default: CHECKPOINT/eval).
The summary's `latency_ms` is the median wall time of one action chunk at batch 1 after
compilation (dpjax.latency): the per-replan cost on a robot.
"""
from __future__ import annotations

import json
import os
import time

from absl import app, flags

FLAGS = flags.FLAGS
VIDEO_SIZE = 256  # px, the default frame side of videos of evaluated episodes (--video_size)


def define_flags():
  """The CLI flags; defined only when run as a program, so importing this module is free."""
  flags.DEFINE_string("checkpoint", None, "run workdir (best/ used if present) or checkpoint dir")
  flags.DEFINE_string("env", "", "env to evaluate in (default: the training dataset's env)")
  flags.DEFINE_integer("episodes", 500, "episodes, all run in one batch", lower_bound=1)
  flags.DEFINE_integer("steps", 0, "control steps per episode (0 = the env's cap)", lower_bound=0)
  flags.DEFINE_integer("seed", 100_000, "seed of the evaluation reset states and noise")
  flags.DEFINE_enum("sampler", "", ["", "ddim", "ddpm", "euler", "midpoint"],
                    "sampler (default: checkpoint's): ddim, ddpm (diffusion), euler, midpoint "
                    "(flow)")
  flags.DEFINE_integer("num_inference_steps", 0, "denoising (flow: ODE) steps "
                       "(0 = checkpoint's)",
                       lower_bound=0)
  flags.DEFINE_enum("timestep_spacing", "", ["", "leading", "trailing", "linspace"],
                    "inference timestep spacing (default: checkpoint's); trailing starts at T-1")
  flags.DEFINE_integer("n_action", 0, "executed actions per replan (0 = checkpoint's)",
                       lower_bound=0)
  flags.DEFINE_float("temporal_ensemble", None, "ACT's temporal ensembling with this "
                     "coefficient m (ACT uses 0.01): plan a chunk every control step "
                     "and execute the exp(-m i)-weighted mean of all plans of the step (i = 0 "
                     "the oldest); replaces --n_action's receding horizon (default: off)")
  flags.DEFINE_bool("no_ema", False, "use the raw parameters instead of the EMA ones")
  flags.DEFINE_string("out", "", "output directory (default: CHECKPOINT/eval)")
  flags.DEFINE_integer("strip_episodes", 4, "episodes shown in rollouts.png (0 = none)",
                       lower_bound=0)
  flags.DEFINE_integer("videos", 0, "episodes written as mp4 videos to OUT/videos, one frame "
                       "per control step (needs PyAV: pip install 'dpjax[video]')", lower_bound=0)
  flags.DEFINE_integer("video_size", VIDEO_SIZE, "video frame width and height in px (even)",
                       lower_bound=16)
  flags.DEFINE_string("video_camera", "", "a model camera to ray-cast the videos from (arm, "
                      "hand: 'front', 'top'); default: the env's top-down render()")
  flags.DEFINE_integer("latency_iters", 5, "timed batch-1 chunk calls behind latency_ms",
                       lower_bound=1)


def image_env_config(image_keys, size: int) -> dict:
  """Env config overrides that give the image observations `image_keys` at `size` px: Push-T's
  and the arm's raster 'image' (image_obs) and the arm's ray-cast 'image_<camera>' (cameras)."""
  config = dict(render_size=int(size))
  if "image" in image_keys:
    config["image_obs"] = True
  cameras = tuple(k[len("image_"):] for k in image_keys if k.startswith("image_"))
  if cameras:
    config["cameras"] = cameras
  return config


def make_env(env, policy):
  """The env (name or instance) a policy is evaluated in, checked against what it observes.

  An image policy gets the env's image observation at the size it was trained on (Push-T:
  image_obs=True, render_size), so frames are rendered inside the batched rollout's scan.
  """
  import envs
  keys = getattr(policy, "image_keys", ())
  if isinstance(env, str):
    name = env
    if keys:
      try:
        env = envs.make(name, **image_env_config(keys, policy.image_size))
      except ValueError as e:
        raise ValueError(f"the policy is conditioned on images {list(keys)} but env {name!r} "
                         f"has no such image observation (image_obs/cameras/render_size): {e}") from e
    else:
      env = envs.make(name)
  want = (policy.image_size, policy.image_size, 3)
  shapes = env.observation_shapes
  bad = [k for k in keys if tuple(shapes.get(k, ())) != want]
  if bad:
    raise ValueError(f"the policy needs {want} image observations {bad}; the env gives "
                     f"{ {k: shapes.get(k) for k in bad} } (observations: {sorted(shapes)})")
  _check_lowdim(env, policy, shapes)
  return env


def _check_lowdim(env, policy, shapes):
  """A checkpoint evaluated in another task fails here, naming what differs, instead of inside
  the traced rollout."""
  import numpy as np
  from dpjax import policy as policy_lib
  keys = policy_lib.lowdim_keys(policy.chunk.obs_keys)
  missing = [k for k in keys if k not in shapes]
  if missing:
    raise ValueError(f"the policy is conditioned on {missing}, which env {type(env).__name__} does "
                     f"not observe (it has {sorted(shapes)}): was it trained on another task?")
  width = sum(int(np.prod(shapes[k])) for k in keys)
  want = policy_lib.normalizer_dim(policy.normalizer, "obs") if keys else 0
  if width != want:
    raise ValueError(f"the policy takes {want} low-dim observation values per step, the env "
                     f"gives {width} for {list(keys)}")
  if env.action_size != policy.action_dim:
    raise ValueError(f"the policy outputs {policy.action_dim}-D actions, env "
                     f"{type(env).__name__} takes {env.action_size}-D ones")


def on_one_device(params):
  """`params` on one device as SingleDeviceSharding arrays (the device of their first leaf).

  The same parameters come to an evaluation placed three ways: restored by dpjax.policy.load
  (one device), from a train state (replicated over the data mesh) and sliced out of a vmapped
  set (uncommitted). Each placement lowers the identical rollout to a program with other
  sharding annotations, so another compile and another compilation-cache key (the test suite's
  in-loop evaluations compiled twice, 9 s each on 2 CPU cores). A rollout of replicated
  parameters gains nothing from more devices, so every evaluation takes them from one. Arrays
  spread over several processes are left as they are."""
  import jax
  leaves = jax.tree.leaves(params)
  if not leaves or not all(getattr(x, "is_fully_addressable", True) for x in leaves):
    return params
  first = leaves[0]
  device = (min(first.devices(), key=lambda d: d.id) if isinstance(first, jax.Array)
            else jax.local_devices()[0])
  return jax.device_put(params, jax.sharding.SingleDeviceSharding(device))


class Evaluator:
  """A compiled batched evaluation of one policy in one env; `run(params)` -> summary dict.
  With `videos=N` and `render_env` (from `video_env()`) it keeps the first N episodes' states,
  and `run(params, video_dir=...)` writes their videos there (by render_env.render, or from
  its model camera `video_camera`)."""

  def __init__(self, env, policy, n_episodes: int, n_steps: int | None = None, seed: int = 0,
               keep_states: int = 0, videos: int = 0, render_env=None, video_camera: str = ""):
    import jax
    from dpjax import rollout as rollout_lib, xla_cpu
    self.env = make_env(env, policy)
    self.policy = policy
    self.n_episodes = int(n_episodes)
    self.n_steps = int(n_steps or self.env.episode_length)
    self.rng = jax.random.PRNGKey(seed)
    self.videos = min(int(videos), self.n_episodes)
    if self.videos and render_env is None:
      raise ValueError("an Evaluator with videos needs the env that renders them (video_env())")
    self.render_env, self.video_camera = render_env, video_camera
    keep_states = max(int(keep_states), self.videos)
    self._fn = xla_cpu.jit(lambda params, rng: rollout_lib.rollout(
        self.env, policy, params, rng, self.n_episodes, self.n_steps,
        keep_states=min(int(keep_states), self.n_episodes)))
    self._compiled = None
    self.compile_s = None

  def compile(self, params):
    import time as _t
    t0 = _t.time()
    self._compiled = self._fn.lower(on_one_device(params), self.rng).compile()
    self.compile_s = _t.time() - t0
    return self._compiled

  def run_full(self, params, seed: int | None = None):
    """Per-episode results (numpy) plus the wall time of the compiled program; `seed` (default:
    the constructor's) picks the reset states and noise, so one compiled evaluation serves runs
    of several seeds (dpjax.seeds)."""
    import jax
    params = on_one_device(params)  # placed once, outside the timed run
    if self._compiled is None:
      self.compile(params)
    rng = self.rng if seed is None else jax.random.PRNGKey(seed)
    t0 = time.time()
    result = jax.block_until_ready(self._compiled(params, rng))
    elapsed = time.time() - t0
    return jax.device_get(result), elapsed

  def run(self, params, seed: int | None = None, video_dir: str | None = None) -> dict:
    """The summary of one evaluation; with `videos` and a `video_dir`, the videos too."""
    from dpjax import rollout as rollout_lib
    result, elapsed = self.run_full(params, seed)
    if self.videos and video_dir:
      self.write_videos(result, video_dir)
    summary = rollout_lib.summarize(result)
    summary["seconds"] = elapsed
    return summary

  def write_videos(self, result, video_dir: str) -> list[str]:
    """The videos of an evaluation's first `videos` episodes (`result`: run_full's) in
    `video_dir`, replacing those of an earlier evaluation there."""
    n = self.videos
    return write_videos(self.render_env, result["kept_states"][:, :n], result["kept_final"][:n],
                        result["length"][:n], video_dir, fps=1.0 / self.env.control_dt,
                        camera=self.video_camera)


_RENDERERS: dict = {}


def render_states(env, vecs, chunk: int = 32, camera: str = ""):
  """uint8 [K, H, W, 3] frames of K state vectors [K, S] by env.render, or ray-cast from model
  camera `camera`, rendered `chunk` at a time by one compiled program (op-by-op vmap would
  compile each primitive on its own; one call over every frame of several videos would hold all
  their float intermediates at once)."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  vecs = np.asarray(vecs)
  n = vecs.shape[0]
  chunk = min(chunk, n)
  padded = np.concatenate([vecs, np.repeat(vecs[-1:], (-n) % chunk, 0)])
  key = (id(env), camera)
  if key not in _RENDERERS:  # one jitted renderer per env and camera: each in-loop evaluation's
    if camera:               # videos reuse the compiled program
      frame = lambda v: env.render_camera(env.reset_to_state(v), camera)[0]
    else:
      frame = lambda v: env.render(env.reset_to_state(v))
    if len(_RENDERERS) >= 8:  # a few at a time: a process that builds many envs keeps none alive
      _RENDERERS.pop(next(iter(_RENDERERS)))
    _RENDERERS[key] = (env, jax.jit(jax.vmap(frame)))   # the env kept alive: its id stays its own
  render = _RENDERERS[key][1]
  return np.concatenate([np.asarray(render(jnp.asarray(padded[i:i + chunk])))
                         for i in range(0, len(padded), chunk)])[:n]


def rollout_strip(env, states, lengths, n_frames: int = 8):
  """An image [episodes rows x n_frames] of evenly spaced frames of evaluated episodes, rendered
  from their state vectors: ``states`` [T, N, S] (a rollout's 'kept_states'), ``lengths`` [N]."""
  import numpy as np
  from dpjax import media
  states, lengths = np.asarray(states), np.asarray(lengths)
  n_episodes = states.shape[1]
  vecs = np.stack([states[np.linspace(0, max(int(lengths[ep]) - 1, 0), n_frames).astype(int), ep]
                   for ep in range(n_episodes)])                     # [N, F, S]
  imgs = render_states(env, vecs.reshape((-1,) + vecs.shape[2:]), chunk=len(vecs) * n_frames)
  return media.tile(imgs.reshape((n_episodes, n_frames) + imgs.shape[1:]))


def video_env(name: str, size: int, camera: str = "", flag: str = "--videos"):
  """Env `name` rendering at `size` px (from model camera `camera`, if given), for videos of
  evaluated episodes (its state vectors are those of any other config of the env), or an error
  saying why they cannot be written (`flag` asked for them): no PyAV, no renderer, no such
  camera, an odd size. Called before any evaluation runs, so a refusal costs nothing."""
  import dataclasses
  import envs
  from dpjax import media
  media.require_av(flag)
  if size % 2:
    raise ValueError(f"--video_size={size}: must be even (H.264 in yuv420p)")
  fields = {f.name for f in dataclasses.fields(envs.default_config(name))}
  if "render_size" not in fields:
    raise ValueError(f"{flag}: env {name!r} has no renderer (no render_size in its config)")
  env = envs.make(name, render_size=size)
  missing = [m for m in ("render", "state_vector", "reset_to_state") if not hasattr(env, m)]
  if missing:
    raise ValueError(f"{flag}: env {name!r} cannot render its evaluated states (no {missing})")
  if camera:
    names = getattr(env, "camera_names", ())
    if camera not in names:
      raise ValueError(f"--video_camera={camera}: env {name!r} has "
                       + (f"the cameras {list(names)}" if names else "no model cameras"))
  return env


def write_videos(env, states, finals, lengths, out_dir: str, fps: float,
                 camera: str = "") -> list[str]:
  """mp4 files of evaluated episodes, `out_dir`/episode_000.mp4...: episode i's frames are its
  `lengths[i]` states before each step (``states`` [T, N, S], a rollout's 'kept_states') and the
  state after its last step (``finals`` [N, S], 'kept_final'), by env.render or from model
  camera `camera`. Videos of an earlier evaluation in `out_dir` are replaced."""
  import glob
  import numpy as np
  from dpjax import media
  states, finals, lengths = np.asarray(states), np.asarray(finals), np.asarray(lengths)
  vecs = [np.concatenate([states[:int(lengths[i]), i], finals[i:i + 1]])
          for i in range(states.shape[1])]
  frames = render_states(env, np.concatenate(vecs), camera=camera)
  os.makedirs(out_dir, exist_ok=True)
  for old in glob.glob(os.path.join(out_dir, "episode_*.mp4")):
    os.remove(old)
  paths, start = [], 0
  for i, v in enumerate(vecs):
    paths.append(os.path.join(out_dir, f"episode_{i:03d}.mp4"))
    media.encode_video(paths[-1], frames[start:start + len(v)], fps)
    start += len(v)
  return paths


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from dpjax.config import quiet_libraries
  quiet_libraries()
  if not FLAGS.checkpoint:
    raise app.UsageError("--checkpoint is required")
  from dpjax import cli
  cli.exit_on_user_error(_main)


def _main():
  import jax
  import numpy as np
  from dpjax import checkpoint, cli, media, policy as policy_lib
  overrides = {}
  if FLAGS.sampler:
    overrides["sampler"] = FLAGS.sampler
  if FLAGS.num_inference_steps:
    overrides["num_inference_steps"] = FLAGS.num_inference_steps
  if FLAGS.timestep_spacing:
    overrides["timestep_spacing"] = FLAGS.timestep_spacing
  if FLAGS.temporal_ensemble is not None and FLAGS.n_action:
    raise ValueError(f"--n_action={FLAGS.n_action} with --temporal_ensemble: temporal "
                     "ensembling plans every control step and averages whole chunks, so no "
                     "n_action applies; pass one of the two")
  policy, params, meta = policy_lib.load(FLAGS.checkpoint, use_ema=not FLAGS.no_ema, **overrides)
  if FLAGS.n_action:
    policy = policy_lib.with_n_action(policy, FLAGS.n_action)
  policy = policy_lib.with_temporal_ensemble(policy, FLAGS.temporal_ensemble)
  env_name = FLAGS.env or meta.get("dataset_meta", {}).get("env") or meta["config"]["eval_env"]
  if not env_name:
    raise ValueError("cannot tell which env to use: pass --env")
  env = make_env(env_name, policy)
  out = FLAGS.out or os.path.join(checkpoint.resolve_dir(FLAGS.checkpoint), "..", "eval")
  out = cli.ensure_dir(os.path.abspath(out), "--out")
  # The strip and the videos show the first evaluated episodes: the evaluation keeps their state
  # vectors, so no second rollout program is compiled for them.
  strip = FLAGS.strip_episodes if hasattr(env, "render") and hasattr(env, "state_vector") else 0
  if FLAGS.video_camera and not FLAGS.videos:
    raise ValueError(f"--video_camera={FLAGS.video_camera} picks the camera of --videos: pass "
                     "--videos=N too")
  render_env = video_env(env_name, FLAGS.video_size, FLAGS.video_camera) if FLAGS.videos else None
  ev = Evaluator(env, policy, FLAGS.episodes, FLAGS.steps or None, FLAGS.seed, keep_states=strip,
                 videos=FLAGS.videos, render_env=render_env, video_camera=FLAGS.video_camera)
  result, elapsed = ev.run_full(params)
  from dpjax import latency, rollout as rollout_lib
  summary = rollout_lib.summarize(result)
  summary.update(latency.chunk_latency(policy, params, FLAGS.latency_iters))
  summary.update(env=env_name, checkpoint=os.path.abspath(FLAGS.checkpoint),
                 policy=policy.kind, sampler=getattr(policy, "sampler", None),
                 num_inference_steps=getattr(policy, "num_inference_steps", None),
                 timestep_spacing=getattr(policy, "timestep_spacing", None),
                 # ensembling executes one action per plan
                 n_action=1 if policy.temporal_ensemble is not None else policy.chunk.n_action,
                 temporal_ensemble=policy.temporal_ensemble, compile_s=ev.compile_s, run_s=elapsed,
                 device=str(jax.devices()[0].device_kind), seed=FLAGS.seed)
  per_episode = {k: np.asarray(v).tolist() for k, v in result.items()
                 if k not in ("trajectory", "kept_states", "kept_final")}
  if hasattr(env, "rollout_modes"):  # which solution each rollout took (multimodal tasks)
    modes = env.rollout_modes(result)
    per_episode["mode"] = modes.pop("mode")
    summary.update(modes)
  from dpjax import runinfo
  with open(os.path.join(out, "eval.json"), "w") as f:
    json.dump({"summary": summary, "episodes": per_episode, "runinfo": runinfo.runinfo()}, f)
  if strip:
    img = rollout_strip(env, result["kept_states"][:, :strip], result["length"][:strip])
    media.write_png(os.path.join(out, "rollouts.png"), img)
  print(format_table([summary]))
  for k in ("mode_shares", "mode_shares_p2"):
    if k in summary:
      print(f"{k}: " + ", ".join(f"{n} {v:.3f}" for n, v in summary[k].items()))
  print(f"wrote {out}/eval.json")
  if ev.videos:
    paths = ev.write_videos(result, os.path.join(out, "videos"))
    print(f"wrote {len(paths)} videos to {os.path.dirname(paths[0])}")


def format_table(rows: list[dict]) -> str:
  """A Markdown table of evaluation summaries (the report every result ends with)."""
  rows = [dict(r, ensemble=r["temporal_ensemble"]) if r.get("temporal_ensemble") is not None
          else r for r in rows]
  cols = [("policy", "policy"), ("ensemble", "ensemble m"), ("n_episodes", "episodes"), ("mean_score", "mean max score"), ("mean_max_coverage", "mean max coverage"),
          ("mean_max_p1", "p1"), ("mean_max_p2", "p2"),
          ("success_rate", "success"), ("mean_length", "mean length"),
          ("smoothness", "smoothness"), ("jerk", "jerk"), ("latency_ms", "chunk ms"),
          ("run_s", "eval s"),
          ("compile_s", "compile s")]
  from dpjax import tables
  return tables.markdown(rows, cols, drop_empty=True)


if __name__ == "__main__":
  define_flags()
  from dpjax import cli as _cli
  _cli.run(main)
