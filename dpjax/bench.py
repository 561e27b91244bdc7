"""Benchmarks of the production code paths; each prints a Markdown table.

    python -m dpjax.bench --what=train,ddim            # reference U-Net: train step, DDIM-10 chunk
    python -m dpjax.bench --what=env --env=pusht --batches=1024,8192
    python -m dpjax.bench --what=eval --env=pusht --episodes=500
    python -m dpjax.bench --what=seeds --seeds=4 --down_dims=64,128 --batch=64   # vmapped seeds
    python -m dpjax.bench --what=loop --loop_dataset=data/pusht_200 --iters=20  # loop vs bare step

`train` times the exact jitted step of `dpjax.train` (window gather + loss + AdamW + EMA) on the
reference Push-T state configuration (2-D actions, 40-D condition, down dims 256/512/1024) with a
synthetic on-device dataset; `ddim` times `DiffusionPolicy.predict_chunk` (one lax.scan of 10
denoiser calls); `env` times jit(vmap(step)) scanned over control steps; `eval` times the full
batched evaluation (physics + policy + metrics). Times are medians over --iters after warm-up;
compile times are reported separately. `loop` traces the same steps inside `dpjax.train`'s loop
(on a real dataset, as a run trains) and dispatched back to back alone, and splits each step's
period into device busy and idle time (`dpjax.profiling`); the traces stay in --profile_dir.
Record results in BENCHMARKS.md with the card.
"""
from __future__ import annotations

import json
import statistics
import time

from absl import app, flags

_WHAT = flags.DEFINE_list("what", ["train", "ddim"], "train, ddim, data, env, eval, seeds, loop")
_SEEDS = flags.DEFINE_list("seeds", ["4"], "seeds: numbers of vmapped seeds to time")
_BATCH = flags.DEFINE_integer("batch", 256, "training batch")
_DTYPES = flags.DEFINE_list("dtypes", ["float32"], "compute dtypes to time (float32, bfloat16)")
_ITERS = flags.DEFINE_integer("iters", 10, "timed repetitions")
_DDIM_BATCHES = flags.DEFINE_list("ddim_batches", ["1"], "batch sizes for the DDIM chunk")
_ENV = flags.DEFINE_string("env", "pusht", "env for env/eval benchmarks")
_ENV_BATCHES = flags.DEFINE_list("batches", ["1024", "8192"], "env batch sizes")
_ENV_STEPS = flags.DEFINE_integer("env_steps", 100, "control steps per env-benchmark call")
_EPISODES = flags.DEFINE_integer("episodes", 500, "episodes for the eval benchmark")
_DOWN = flags.DEFINE_list("down_dims", ["256", "512", "1024"], "U-Net down dims")
_CONV = flags.DEFINE_list("conv_impls", [""], "U-Net conv lowerings to time (\"\" = default)")
_JSON = flags.DEFINE_string("json", "", "also write the rows as JSON here")
_DATASET = flags.DEFINE_string("loop_dataset", "data/pusht_200", "loop: the dataset the run trains on")
_PROFILE_DIR = flags.DEFINE_string("profile_dir", "bench_profiles",
                                   "loop: where the run's workdir and both traces are written")


def _median_time(fn, iters):
  times = []
  for _ in range(iters):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return statistics.median(times), times


def reference_config(dtype="float32", down_dims=(256, 512, 1024), batch=256, conv_impl=""):
  from dpjax.config import TrainConfig
  return TrainConfig(obs_keys=("keypoints",), n_obs=2, n_action=8, horizon=16,
                     down_dims=tuple(down_dims), dtype=dtype, batch_size=batch, num_steps=10_000,
                     conv_impl=conv_impl)


def _policy(cfg, obs_dim=20, action_dim=2):
  import numpy as np
  from dpjax import policy as policy_lib
  from dpjax.data.normalize import Normalizer
  rng = np.random.default_rng(0)
  norm = Normalizer.fit({"obs": rng.uniform(0, 512, (100, obs_dim)),
                         "action": rng.uniform(0, 512, (100, action_dim))},
                        {"obs": "limits", "action": "limits"})
  return policy_lib.make_policy(cfg, norm, obs_dim, action_dim)


def _train_setup(cfg, batch):
  """The reference step (gather + loss + AdamW + EMA) on a Push-T-sized random dataset."""
  import jax.numpy as jnp
  import numpy as np
  from dpjax import data as data_lib, optim, state as state_lib, step as step_lib
  policy = _policy(cfg)
  opt_cfg, ema_cfg = state_lib.optim_configs(cfg)
  step = step_lib.make_train_step(policy, optim.make_optimizer(opt_cfg), ema_cfg,
                                  optim.lr_schedule(opt_cfg), batch, cfg.n_obs, cfg.horizon)
  rng = np.random.default_rng(0)
  n = 25_000  # about the size of the reference Push-T dataset (206 episodes)
  data = {"obs": jnp.asarray(rng.uniform(-1, 1, (n, 20)), jnp.float32),
          "action": jnp.asarray(rng.uniform(-1, 1, (n, 2)), jnp.float32)}
  windows, _ = data_lib.make_windows(np.arange(125, n + 1, 125), 16, 1, 7)
  init = lambda key: state_lib.init_state(policy, cfg, key, 20)
  return step, init, data, jnp.asarray(windows)


def _time_steps(compiled, state, args, iters, return_state=False):
  """Median seconds per step, after two warm-up steps; the state is donated and carried."""
  import jax
  holder = [state]

  def once():
    holder[0], m = compiled(holder[0], *args)
    jax.block_until_ready(m["loss"])

  once()
  once()
  med = _median_time(once, iters)[0]
  return (med, holder[0]) if return_state else med


def _time_pipelined(compiled, state, args, iters):
  """Mean seconds per step of `iters` steps dispatched back to back, synchronised once at the
  end, as dpjax.train's loop runs them: against the synchronised median it shows the cost of
  dispatch, or the overlap it buys."""
  import jax
  t0 = time.perf_counter()
  for _ in range(iters):
    state, m = compiled(state, *args)
  jax.block_until_ready((state, m["loss"]))
  return (time.perf_counter() - t0) / iters


def bench_train(dtype, iters, batch, down_dims, conv_impl=""):
  import jax
  cfg = reference_config(dtype, down_dims, batch, conv_impl)
  step, init, data, windows = _train_setup(cfg, batch)
  state = jax.jit(init)(jax.random.PRNGKey(0))
  n_params = sum(x.size for x in jax.tree.leaves(state.params))
  t0 = time.perf_counter()
  compiled = jax.jit(step, donate_argnums=0).lower(state, data, windows).compile()
  compile_s = time.perf_counter() - t0
  med, state = _time_steps(compiled, state, (data, windows), iters, return_state=True)
  loop = _time_pipelined(compiled, state, (data, windows), iters)
  return dict(bench="train_step", dtype=dtype, conv=conv_impl or "default", batch=batch, n_params=int(n_params),
              ms_per_step=med * 1e3, samples_per_s=batch / med, pipelined_ms=loop * 1e3,
              compile_s=compile_s, device=jax.devices()[0].device_kind)


def bench_seeds(n_seeds, iters, batch, down_dims):
  """K runs stepped by one vmapped program (dpjax.seeds: K seeds, or K learning rates, one
  program either way) against K single-run steps."""
  import jax
  import jax.numpy as jnp
  from dpjax import state as state_lib, step as step_lib
  cfg = reference_config("float32", down_dims, batch)
  step, init, data, windows = _train_setup(cfg, batch)
  single = jax.jit(step, donate_argnums=0)
  one_s = _time_steps(single, jax.jit(init)(jax.random.PRNGKey(0)), (data, windows), iters)
  keys = jnp.stack([jax.random.PRNGKey(s) for s in range(n_seeds)])
  stacked = jax.jit(jax.vmap(init))(keys)
  stack = lambda x: jnp.broadcast_to(x, (n_seeds,) + x.shape)
  opt_cfg, ema_cfg = state_lib.optim_configs(cfg)
  lrs = opt_cfg.lr * 2.0 ** jnp.arange(n_seeds, dtype=jnp.float32)  # each run its own rate
  args = (lrs, jax.tree.map(stack, data), stack(windows), jnp.full((n_seeds,), windows.shape[0]))
  vmapped = jax.jit(jax.vmap(step_lib.make_vmappable_train_step(
      _policy(cfg), opt_cfg, ema_cfg, batch, cfg.n_obs, cfg.horizon)), donate_argnums=0)
  k_s = _time_steps(vmapped, stacked, args, iters)
  return dict(bench="seeds_vmapped", seeds=n_seeds, batch=batch,
              down_dims=",".join(map(str, down_dims)), one_seed_ms=one_s * 1e3,
              sequential_ms=n_seeds * one_s * 1e3, vmapped_ms=k_s * 1e3,
              speedup=n_seeds * one_s / k_s, device=jax.devices()[0].device_kind)


def bench_loop(iters, batch, down_dims, dataset, out_dir):
  """One profiled window of `iters` steps of the reference step, three ways: inside
  dpjax.train's loop (a real run, its own process: its sharded step, logging and stop checks, a
  real dataset), dispatched back to back alone (the `train` row's program), and alone again
  keeping every step's metrics. Rows: the window's period and how the device spent it
  (dpjax.profiling.summarize)."""
  import os
  import shutil
  import subprocess
  import sys
  import jax
  from dpjax import profiling
  if not os.path.exists(dataset):
    raise ValueError(f"--loop_dataset={dataset} does not exist (make one with python -m dpjax.collect "
                     f"--env=pusht --episodes=200 --out={dataset})")
  warm = 10
  workdir = os.path.join(out_dir, "loop_run")
  shutil.rmtree(workdir, ignore_errors=True)  # a fresh run, not a resumed one
  cfg = reference_config("float32", down_dims, batch).replace(
      dataset=dataset, workdir=workdir, num_steps=warm + iters, log_every=warm + iters,
      ckpt_every=warm + iters, val_every=0, eval_env="", profile_start=warm, profile_steps=iters)
  # The run is its own process, as a user starts it (and dpjax.train's flags stay out of this one's).
  flags_of = lambda keys: [f"--{k}=" + (",".join(map(str, v)) if isinstance(v, tuple) else str(v))
                           for k, v in ((k, getattr(cfg, k)) for k in keys)]
  cmd = [sys.executable, "-m", "dpjax.train"] + flags_of(
      ("dataset", "workdir", "obs_keys", "n_obs", "n_action", "horizon", "down_dims", "dtype",
       "batch_size", "num_steps", "log_every", "ckpt_every", "val_every", "profile_start",
       "profile_steps")) + ["--eval_env="]
  r = subprocess.run(cmd, capture_output=True, text=True)
  if r.returncode != 0:
    raise RuntimeError(f"the profiled run failed ({' '.join(cmd)}):\n{r.stderr[-3000:]}")
  rows = [dict(bench="train_loop", program="dpjax.train loop",
               **_profile_row(profiling.load_events(os.path.join(workdir, "profile"))))]
  step, init, data, windows = _train_setup(cfg, batch)
  compiled = jax.jit(step, donate_argnums=0).lower(
      jax.eval_shape(init, jax.random.PRNGKey(0)), data, windows).compile()
  state = jax.jit(init)(jax.random.PRNGKey(0))
  # The third program is the bare step keeping every step's metrics on the device, as the loop
  # does until its next log step: on the H100 the loop updated all of the step's CUDA-graph
  # command buffers at every step and the bare step 4 of 50 (BENCHMARKS.md, twenty-eighth
  # session); this row says whether the kept metrics are why.
  for name, program, keep in (("bare_step", "bare step, back to back", False),
                              ("bare_step_kept_metrics", "bare step, metrics kept", True)):
    bare_dir = os.path.join(out_dir, name)
    shutil.rmtree(bare_dir, ignore_errors=True)
    prof = profiling.StepProfiler(warm, iters, bare_dir, log=lambda *_: None)
    kept = []
    for i in range(warm + iters):
      prof.before(i, state)
      with prof.annotate(i):
        state, m = compiled(state, data, windows)
      prof.after(i + 1, state)
      if keep:
        kept.append(m)
    prof.close()
    jax.block_until_ready(kept)
    rows.append(dict(bench="train_loop", program=program,
                     **_profile_row(profiling.load_events(bare_dir))))
  for r in rows:
    r.update(batch=batch, device=jax.devices()[0].device_kind)
  return rows


def _profile_row(events):
  from dpjax import profiling
  s = profiling.summarize(events)
  return dict(steps=s["steps"], period_ms=s["period_ms"], busy_ms=s["busy_ms"],
              idle_ms=s["idle_ms"], short_gaps_ms=s["idle_short_gaps_ms"],
              stalls_ms=s["idle_stalls_ms"], ops_per_step=s["ops_per_step"],
              dispatch_ms=s["host_dispatch_ms"], top_op=s["top_ops"][0][0][:40])


def bench_ddim(dtype, iters, batch, down_dims, conv_impl=""):
  import jax
  cfg = reference_config(dtype, down_dims, conv_impl=conv_impl)
  policy = _policy(cfg)
  params = jax.jit(lambda: policy.init_params(jax.random.PRNGKey(0), 20))()
  cond = jax.random.normal(jax.random.PRNGKey(1), (batch, 40))
  fn = jax.jit(policy.predict_chunk)
  t0 = time.perf_counter()
  compiled = fn.lower(params, cond, jax.random.PRNGKey(2)).compile()
  compile_s = time.perf_counter() - t0
  keys = [jax.random.PRNGKey(i) for i in range(iters + 2)]
  counter = [0]

  def once():
    counter[0] += 1
    jax.block_until_ready(compiled(params, cond, keys[counter[0] % len(keys)]))

  once()
  med, _ = _median_time(once, iters)
  return dict(bench=f"ddim{policy.num_inference_steps}_chunk", dtype=dtype,
              conv=conv_impl or "default", batch=batch,
              ms_per_chunk=med * 1e3, compile_s=compile_s, device=jax.devices()[0].device_kind)


def bench_data(iters, batch):
  """Where batches come from: gathered on device inside the step, or gathered on the host (numpy)
  and transferred per step, as a PyTorch DataLoader would. Same windows, same sizes."""
  import jax
  import jax.numpy as jnp
  import numpy as np
  from dpjax import data as data_lib, step as step_lib
  rng = np.random.default_rng(0)
  n = 25_000
  host = {"obs": rng.uniform(-1, 1, (n, 20)).astype(np.float32),
          "action": rng.uniform(-1, 1, (n, 2)).astype(np.float32)}
  windows, _ = data_lib.make_windows(np.arange(125, n + 1, 125), 16, 1, 7)
  dev = jax.device_put(host)
  dev_windows = jnp.asarray(windows)
  gather = jax.jit(lambda d, w, k: step_lib.make_batch(d, w, k, batch, 2, 16))
  jax.block_until_ready(gather(dev, dev_windows, jax.random.PRNGKey(0)))
  keys = [jax.random.PRNGKey(i) for i in range(iters)]
  it = iter(range(10 ** 9))
  dev_s, _ = _median_time(lambda: jax.block_until_ready(
      gather(dev, dev_windows, keys[next(it) % iters])), iters)
  np_windows = np.asarray(windows)

  def host_batch():
    rows = rng.integers(0, len(np_windows), batch)
    lo, hi, start = np_windows[rows].T  # (episode_start, episode_end, window_start)
    idx = np.clip(start[:, None] + np.arange(16)[None], lo[:, None], hi[:, None] - 1)
    b = {"obs": host["obs"][idx[:, :2]], "action": host["action"][idx]}
    jax.block_until_ready(jax.device_put(b))

  host_batch()
  host_s, _ = _median_time(host_batch, iters)
  return dict(bench="batch_source", batch=batch, on_device_gather_ms=dev_s * 1e3,
              host_gather_and_transfer_ms=host_s * 1e3, device=jax.devices()[0].device_kind)


def bench_env(env_name, batch, n_steps, iters):
  import jax
  import jax.numpy as jnp
  import envs
  from dpjax import xla_cpu
  env = envs.make(env_name)

  def run(key):
    state = jax.vmap(env.reset)(jax.random.split(key, batch))
    lo, hi = jnp.asarray(env.action_low), jnp.asarray(env.action_high)

    def body(s, k):
      a = jax.random.uniform(k, (batch, env.action_size), minval=lo, maxval=hi)
      return jax.vmap(env.step)(s, a), None

    state, _ = jax.lax.scan(body, state, jax.random.split(jax.random.fold_in(key, 1), n_steps))
    return state.reward

  fn = xla_cpu.jit(run)
  t0 = time.perf_counter()
  compiled = fn.lower(jax.random.PRNGKey(0)).compile()
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(compiled(jax.random.PRNGKey(0)))
  med, _ = _median_time(lambda: jax.block_until_ready(compiled(jax.random.PRNGKey(1))), iters)
  return dict(bench=f"{env_name}_physics", batch=batch, env_steps_per_s=batch * n_steps / med,
              compile_s=compile_s, device=jax.devices()[0].device_kind)


def bench_eval(env_name, episodes, dtype, iters, down_dims):
  import jax
  from dpjax import eval as eval_lib
  import envs
  env = envs.make(env_name)
  cfg = reference_config(dtype, down_dims)
  obs_dim = sum(env.observation_shapes[k][-1] for k in cfg.obs_keys)
  policy = _policy(cfg, obs_dim, env.action_size)
  params = jax.jit(lambda: policy.init_params(jax.random.PRNGKey(0), obs_dim))()
  ev = eval_lib.Evaluator(env, policy, episodes, seed=0)
  ev.compile(params)
  ev.run(params)
  med, _ = _median_time(lambda: ev.run(params), iters)
  return dict(bench=f"{env_name}_eval_ddim{policy.num_inference_steps}", dtype=dtype,
              episodes=episodes, steps=ev.n_steps, seconds=med, compile_s=ev.compile_s,
              device=jax.devices()[0].device_kind)


def table(rows):
  from dpjax import tables
  return tables.markdown(rows, fmt=".4g")


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from dpjax.config import quiet_libraries
  quiet_libraries()
  from dpjax import cli
  cli.exit_on_user_error(_run)


def _run():
  from dpjax import cli
  down = tuple(cli.ints(_DOWN.value, "--down_dims"))
  ddim_batches = cli.ints(_DDIM_BATCHES.value, "--ddim_batches")
  env_batches = cli.ints(_ENV_BATCHES.value, "--batches")
  seed_counts = cli.ints(_SEEDS.value, "--seeds")
  rows = []
  jobs = []  # one thunk per table row
  for what in _WHAT.value:
    if what == "train":
      jobs += [lambda d=d, c=c: bench_train(d, _ITERS.value, _BATCH.value, down, c)
               for d in _DTYPES.value for c in _CONV.value]
    elif what == "ddim":
      jobs += [lambda d=d, b=b, c=c: bench_ddim(d, _ITERS.value, b, down, c)
               for d in _DTYPES.value for b in ddim_batches for c in _CONV.value]
    elif what == "data":
      jobs.append(lambda: bench_data(max(_ITERS.value, 20), _BATCH.value))
    elif what == "env":
      jobs += [lambda b=b: bench_env(_ENV.value, b, _ENV_STEPS.value, _ITERS.value)
               for b in env_batches]
    elif what == "eval":
      jobs += [lambda d=d: bench_eval(_ENV.value, _EPISODES.value, d, _ITERS.value, down)
               for d in _DTYPES.value]
    elif what == "seeds":
      jobs += [lambda k=k: bench_seeds(k, _ITERS.value, _BATCH.value, down)
               for k in seed_counts]
    elif what == "loop":
      jobs.append(lambda: bench_loop(_ITERS.value, _BATCH.value, down, _DATASET.value,
                                     _PROFILE_DIR.value))
    else:
      raise ValueError(f"--what: unknown benchmark {what!r}; use train, ddim, data, env, eval, "
                       f"seeds, loop")
  for job in jobs:
    new = job()
    new = new if isinstance(new, list) else [new]  # a job may measure several rows
    rows += new
    print(table(new), flush=True)
    if _JSON.value:  # rewritten after every row, so a run cut short keeps what it measured
      with open(_JSON.value, "w") as f:
        json.dump(rows, f, indent=1)
  print()
  print(table(rows))


if __name__ == "__main__":
  from dpjax import cli as _cli
  _cli.run(main)
