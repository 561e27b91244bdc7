"""Evaluation-time sweeps of one trained checkpoint: sampler x inference steps x action horizon
x timestep spacing.

    python -m dpjax.sweep --checkpoint=runs/pusht --env=pusht --episodes=500 \\
        --num_inference_steps=1,2,4,8,16,100 --samplers=ddim,ddpm --n_action=8 \\
        [--timestep_spacings=leading,trailing] [--out=DIR]

None of these settings shapes the network, so every point reuses the trained parameters; no
retraining. Each point is one batched evaluation of all episodes (dpjax.eval.Evaluator) with the
same --seed, hence the same reset states and noise keys: points are paired, and differences
between them are the setting's, not the episodes'. Each point also records its inference latency:
one action chunk at batch 1, the median over a few calls after compilation (dpjax.latency).

Writes OUT/sweep.json (default OUT: CHECKPOINT/sweep)
    {"checkpoint", "step", "env", "episodes", "seed", "steps" (control steps per episode),
     "eta", "num_train_timesteps", "use_ema", "device",
     "points": [{"sampler", "num_inference_steps", "n_action", "timestep_spacing",
                 "summary": {...}, "latency_ms", "compile_s", "latency_compile_s"}]}
rewritten atomically after EACH point, so an interrupted sweep keeps what it measured, and a
rerun with the same OUT skips the points already there (it refuses a file written for another
checkpoint or checkpoint step, env, episode count, seed, episode length or device; points of a
sweep.json written before timestep spacings were swept have no "timestep_spacing" and count as
'leading', which they ran with). Ends with a Markdown table.

Timestep spacings (dpjax.diffusion.inference_timesteps, diffusers' `timestep_spacing` with
steps_offset 0; T = the checkpoint's num_train_timesteps, n = the inference steps):
  leading   (the reference's, the default) step ratio T // n, timesteps (n-1)*(T//n), ..., 0: the
            chain starts at (n-1)*(T//n) (T - T//n when n divides T), not T - 1 unless n == T,
            and n = 1 is a single denoiser call at t = 0 on pure noise.
  trailing  round(arange(T, 0, -T/n)) - 1: starts at T - 1 (the pure-noise end) and ends at
            T/n - 1 (rounded), from which the last step goes to clean; n = 1 is one call at
            t = T - 1 (Lin et al. 2024: the spacing for few-step sampling).
  linspace  round(linspace(0, T - 1, n)) reversed: from T - 1 down to 0 (n = 1 is [0]).
Every step goes from its timestep to the next one of the sequence (to clean after the last).
Samplers (dpjax.diffusion.sample):
  ddim  deterministic for eta = 0 (the checkpoint's eta is kept); any 1 <= n <= T.
  ddpm  with n < T this is strided ancestral DDPM as diffusers' DDPMScheduler does it: each step
        jumps t -> the next timestep with the posterior q(x_prev | x_t, x0) of that jump
        (fixed_small variance), not Ho et al.'s one-step chain. It is supported, not refused: the
        denoiser is queried only at trained timesteps, but the injected noise is the coarse
        chain's, and few-step DDPM is expected to degrade well before DDIM does. n == T is Ho et
        al.'s sampler (for every spacing). n == 1 equals DDIM-1: exactly with 'leading' and
        'linspace' (no noise is added at t = 0), to ~1e-10 with 'trailing' (the step from T - 1
        to clean has zero variance, clamped at 1e-20).
  euler flow-matching checkpoints (--policy=flow): n Euler steps of 1/n from t = 1, any n >= 1;
        their only spacing is 'uniform' (the header's num_train_timesteps is null).
  midpoint  the same with the second-order midpoint rule: two denoiser calls per step.
Refused (error, exit 1): n outside [1, T], unknown samplers or timestep spacings (a diffusion
sampler on a flow checkpoint and the other way round), n_action that the policy's chunk cannot
execute (n_action > horizon - n_obs + 1), and BC checkpoints.
"""
from __future__ import annotations

import json
import os
import tempfile

from absl import app, flags

FLAGS = flags.FLAGS


def define_flags():
  """The CLI flags; defined only when run as a program, so importing this module is free."""
  flags.DEFINE_string("checkpoint", None, "run workdir (best/ used if present) or checkpoint dir")
  flags.DEFINE_string("env", "", "env to evaluate in (default: the training dataset's env)")
  flags.DEFINE_integer("episodes", 500, "episodes per point, all run in one batch")
  flags.DEFINE_integer("steps", 0, "control steps per episode (0 = the env's cap)", lower_bound=0)
  flags.DEFINE_integer("seed", 100_000, "seed of the reset states and noise, shared by all points")
  flags.DEFINE_list("num_inference_steps", [], "denoising steps to sweep (default: checkpoint's)")
  flags.DEFINE_list("samplers", [], "samplers to sweep: ddim, ddpm (diffusion), euler, "
                    "midpoint (flow) (default: checkpoint's)")
  flags.DEFINE_list("n_action", [], "executed actions per replan to sweep (default: checkpoint's)")
  flags.DEFINE_list("timestep_spacings", [], "inference timestep spacings to sweep: leading, "
                    "trailing, linspace (default: checkpoint's)")
  flags.DEFINE_bool("no_ema", False, "use the raw parameters instead of the EMA ones")
  flags.DEFINE_integer("latency_iters", 5, "timed batch-1 chunk calls per point", lower_bound=1)
  flags.DEFINE_string("out", "", "output directory (default: CHECKPOINT/sweep)")


class SweepError(ValueError):
  """A sweep that cannot run as asked (bad settings, or an OUT written for another sweep)."""


# The reference's DDIM spacing and flow matching's only one: not worth a column or a log word
# (in this module's logs and tables and in dpjax.report's).
DEFAULT_SPACINGS = frozenset({"leading", "uniform"})


def point_key(p: dict) -> tuple:
  """(sampler, steps, n_action, timestep_spacing); points written before spacings were swept
  have no "timestep_spacing" and ran with 'leading'."""
  return (p["sampler"], int(p["num_inference_steps"]), int(p["n_action"]),
          p.get("timestep_spacing", "leading"))


def plan(policy, steps, samplers, n_actions, spacings=()) -> list[tuple[str, int, int, str]]:
  """The (sampler, steps, n_action, timestep_spacing) points, every one checked before any
  evaluation runs. Empty lists mean the checkpoint's own value."""
  from dpjax import policy as policy_lib
  if not hasattr(policy, "with_sampler"):
    raise SweepError(f"the checkpoint holds a {policy.kind!r} policy: it has no sampler or "
                     f"inference steps to sweep (use python -m dpjax.eval --n_action=...)")
  total = policy.max_inference_steps  # None: any number (flow matching's continuous time)
  steps = [int(s) for s in (steps or [policy.num_inference_steps])]
  samplers = list(samplers or [policy.sampler])
  n_actions = [int(n) for n in (n_actions or [policy.chunk.n_action])]
  spacings = list(spacings or [policy.timestep_spacing])
  for s in steps:
    if total is not None and not 1 <= s <= total:
      raise SweepError(f"num_inference_steps={s} is not in [1, num_train_timesteps={total}] "
                       f"of this checkpoint")
    if total is None and s < 1:
      raise SweepError(f"num_inference_steps={s} must be >= 1")
  for m in samplers:
    if m not in policy.SAMPLERS:
      raise SweepError(f"unknown sampler {m!r} for a {policy.kind} policy; use one of "
                       f"{list(policy.SAMPLERS)}")
  for sp in spacings:
    if sp not in policy.TIMESTEP_SPACINGS:
      raise SweepError(f"unknown timestep spacing {sp!r} for a {policy.kind} policy; use one of "
                       f"{list(policy.TIMESTEP_SPACINGS)}")
  c = policy.chunk
  for n in n_actions:
    try:
      policy_lib.with_n_action(policy, n)
    except ValueError as e:
      raise SweepError(f"n_action={n} does not fit this checkpoint (n_obs={c.n_obs}, "
                       f"horizon={c.horizon}: n_action must be in [1, "
                       f"{c.horizon - c.n_obs + 1}]): {e}") from e
  points = [(m, s, n, sp) for sp in spacings for m in samplers for n in n_actions for s in steps]
  if len(set(points)) != len(points):
    raise SweepError("repeated values in the sweep lists")
  return points


def write_json_atomic(path: str, obj) -> None:
  """Write JSON so that readers (and a crash) see either the old file or the new one, never half."""
  d = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(dir=d, prefix=".sweep.", suffix=".tmp")
  try:
    with os.fdopen(fd, "w") as f:
      json.dump(obj, f, indent=1)
      f.flush()
      os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.remove(tmp)
    raise


def _resume(path: str, header: dict) -> list[dict]:
  """Points already measured in `path` for the same sweep header ([] if there is no file)."""
  if not os.path.exists(path):
    return []
  try:
    with open(path) as f:
      old = json.load(f)
  except (OSError, ValueError) as e:
    raise SweepError(f"{path} exists but cannot be read ({e}); remove it or use another --out")
  diffs = [f"{k}: file {old.get(k)!r} vs now {v!r}" for k, v in header.items()
           if old.get(k) != v]
  if diffs:
    raise SweepError(f"{path} was written for another sweep:\n  " + "\n  ".join(diffs)
                     + "\nuse another --out")
  return list(old.get("points", []))


def sweep(checkpoint: str, env, episodes: int, steps, samplers, n_actions, seed: int,
          out: str, log=print, *, episode_steps: int | None = None, use_ema: bool = True,
          latency_iters: int = 5, timestep_spacings=()) -> dict:
  """Run (or resume) a sweep; returns the sweep.json content. See the module docstring.

  `env` is a registered env name ('' = the training dataset's env); `steps`, `samplers`,
  `n_actions` and `timestep_spacings` are lists (empty = the checkpoint's own value);
  `episode_steps` caps each episode's control steps (None = the env's cap).
  """
  import jax
  from dpjax import checkpoint as ckpt_lib, latency, policy as policy_lib, rollout as rollout_lib
  from dpjax.eval import Evaluator, make_env
  policy, params, meta = policy_lib.load(checkpoint, use_ema=use_ema)
  points = plan(policy, steps, samplers, n_actions, timestep_spacings)
  env_name = env or meta.get("dataset_meta", {}).get("env") or meta["config"].get("eval_env")
  if not env_name:
    raise SweepError("cannot tell which env to use: pass --env")
  env_obj = make_env(env_name, policy)   # with the image observations an image policy needs
  n_steps = int(episode_steps or env_obj.episode_length)
  os.makedirs(out, exist_ok=True)
  path = os.path.join(out, "sweep.json")
  step, _ = ckpt_lib.read_meta(checkpoint)  # a checkpoint trained further is another sweep
  # Points are comparable only under one header; latencies only on one kind of device.
  header = dict(checkpoint=ckpt_lib.resolve_dir(checkpoint), step=int(step), env=env_name,
                episodes=int(episodes), seed=int(seed), steps=n_steps, eta=policy.eta,
                num_train_timesteps=policy.max_inference_steps, use_ema=bool(use_ema),
                device=str(jax.devices()[0].device_kind))
  done = _resume(path, header)
  have = {point_key(p) for p in done}
  result = dict(header, points=done)
  for sampler, k, n, spacing in points:
    # The spacing is named only where it is not the sampler's default (log lines read as before).
    name = f"{sampler} steps={k} n_action={n}" + (
        f" spacing={spacing}" if spacing not in DEFAULT_SPACINGS else "")
    if (sampler, k, n, spacing) in have:
      log(f"skip {name}: already in {path}")
      continue
    pol = policy_lib.with_n_action(policy.with_sampler(sampler, k, policy.eta, spacing), n)
    ev = Evaluator(env_obj, pol, episodes, n_steps, seed)
    res, elapsed = ev.run_full(params)
    summary = rollout_lib.summarize(res)
    summary.update(sampler=sampler, num_inference_steps=k, n_action=n,
                   timestep_spacing=spacing, run_s=elapsed, compile_s=ev.compile_s)
    lat = latency.chunk_latency(pol, params, latency_iters, seed)
    point = dict(sampler=sampler, num_inference_steps=k, n_action=n, timestep_spacing=spacing,
                 summary=summary, latency_ms=lat["latency_ms"], compile_s=ev.compile_s,
                 latency_compile_s=lat["latency_compile_s"])
    result["points"].append(point)
    write_json_atomic(path, result)
    log(f"eval {name}: success {summary['success_rate']:.3f}, score "
        f"{summary['mean_score']:.3f}, {lat['latency_ms']:.2f} ms/chunk "
        f"(compile {ev.compile_s:.1f} s, run {elapsed:.1f} s)")
  return result


def format_table(points: list[dict]) -> str:
  """A Markdown table, one row per point (a spacing column where any point is not 'leading')."""
  spacings = {point_key(p)[3] for p in points}
  cols = [("sampler", "sampler"), ("num_inference_steps", "steps"), ("n_action", "n_action")]
  if spacings - DEFAULT_SPACINGS:
    cols.append(("timestep_spacing", "spacing"))
  cols += [("success_rate", "success"), ("mean_max_coverage", "mean max coverage"),
           ("mean_score", "mean max score"), ("smoothness", "smoothness"),
           ("latency_ms", "chunk ms"), ("run_s", "eval s"), ("compile_s", "compile s")]
  rows = [dict(p["summary"], **{k: p[k] for k in ("sampler", "num_inference_steps", "n_action",
                                                  "latency_ms")},
               timestep_spacing=point_key(p)[3]) for p in points]
  from dpjax import tables
  return tables.markdown(rows, cols, drop_empty=True)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from dpjax.config import quiet_libraries
  quiet_libraries()
  from dpjax import cli
  result, out = cli.exit_on_user_error(_main)
  print(format_table(result["points"]))
  print(f"wrote {out}/sweep.json")


def _main():
  from dpjax import checkpoint, cli
  if not FLAGS.checkpoint:
    raise SweepError("--checkpoint is required")
  if FLAGS.episodes < 1:
    raise SweepError(f"--episodes must be >= 1, got {FLAGS.episodes}")
  wanted = (cli.ints(FLAGS.num_inference_steps, "--num_inference_steps"), FLAGS.samplers,
            cli.ints(FLAGS.n_action, "--n_action"))
  out = FLAGS.out or os.path.join(checkpoint.resolve_dir(FLAGS.checkpoint), "..", "sweep")
  out = cli.ensure_dir(os.path.abspath(out), "--out")
  result = sweep(FLAGS.checkpoint, FLAGS.env, FLAGS.episodes, *wanted, FLAGS.seed, out,
                 episode_steps=FLAGS.steps or None, use_ema=not FLAGS.no_ema,
                 latency_iters=FLAGS.latency_iters, timestep_spacings=FLAGS.timestep_spacings)
  return result, out


if __name__ == "__main__":
  define_flags()
  from dpjax import cli as _cli
  _cli.run(main)
