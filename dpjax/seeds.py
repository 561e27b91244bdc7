"""Several seeds and/or learning rates of one configuration trained as one vmapped program.

  python -m dpjax.train --flagfile=experiments/pusht_state.flags --down_dims=64,128 \
      --workdir=runs/seeds --seeds=0,1,2
  python -m dpjax.train --flagfile=experiments/pusht_state.flags --down_dims=64,128 \
      --workdir=runs/lrs --lrs=1e-4,3e-4,1e-3 --seeds=0,1     # 6 runs, one program
  python -m launch.grid launch experiments/grids/pusht_horizons.json --vmap_seeds   # in a grid

Small models leave an accelerator mostly idle, so K runs stacked along a leading axis and stepped
by `jax.vmap` of the ordinary train step take much less than K times one run's time (`python -m
dpjax.bench --what=seeds`: 4 seeds of a 64,128 U-Net in 1.17x one seed's step on an H100; on 2
CPU cores, already busy with one seed, nothing is gained). The peak learning rate is an argument
of the vmapped step (AdamW's state does not hold it), so learning rates stack like seeds.

Each run is exactly the run `--seed=s --lr=x --workdir=WORKDIR/<run>` would be: its own episode
split, normaliser, initialisation, data order, noise, validation batches and in-loop evaluation
episodes (--eval_env, run after run on the stacked EMA weights; best/ kept by its score, or by
validation loss without one), and its checkpoints and metrics.jsonl go to that workdir in the
usual format, so `dpjax.eval`, `dpjax.policy.load`, grids and reports read it as a single run,
and the single-run command can resume it. <run> is seed_<s> (--seeds), lr_<x> (--lrs) or
lr_<x>_seed_<s> (both). Window tables of different lengths are padded to one shape; each run
samples only its own rows.
"""
from __future__ import annotations

import json
import os
import re
import time

from dpjax import config as config_lib


def run_dir(workdir: str, seed: int | None = None, lr: float | None = None) -> str:
  """The workdir of one vmapped run under WORKDIR: lr_<lr>_seed_<s>, naming only the values that
  vary (None: not vmapped); the rate as repr writes it, so distinct rates get distinct names."""
  return os.path.join(workdir, "_".join(([f"lr_{float(lr)!r}"] if lr is not None else [])
                                        + ([f"seed_{int(seed)}"] if seed is not None else [])))


def seed_workdir(workdir: str, seed: int) -> str:
  return run_dir(workdir, seed=seed)


def run_configs(cfg: config_lib.TrainConfig) -> list[config_lib.TrainConfig]:
  """The single runs that `cfg`'s --seeds x --lrs stand for (learning rate major), each with
  its workdir; raises ValueError for a repeated seed or learning rate."""
  seeds = [int(s) for s in cfg.seeds] or [cfg.seed]
  lrs = [float(x) for x in cfg.lrs] or [cfg.lr]
  for name, values in (("seeds", seeds), ("lrs", lrs)):
    if len(set(values)) != len(values):
      raise ValueError(f"--{name} has duplicates: {values}")
  return [cfg.replace(seed=s, lr=lr, seeds=(), lrs=(),
                      workdir=run_dir(cfg.workdir, s if cfg.seeds else None,
                                      lr if cfg.lrs else None))
          for lr in lrs for s in seeds]


_RUN_DIR = re.compile(r"^(lr_[^_]+(_seed_-?\d+)?|seed_-?\d+)$")


def saved_step(workdir: str) -> int | None:
  """The newest finished checkpoint's step in a run directory, read from the listing (Orbax
  names a checkpoint by its bare step once it is complete), creating nothing."""
  try:
    steps = [int(n) for n in os.listdir(os.path.join(workdir, "checkpoints")) if n.isdigit()]
  except (FileNotFoundError, NotADirectoryError):
    return None
  return max(steps) if steps else None


def vmapped_runs_in(workdir: str) -> list[str]:
  """The run directories of a --seeds/--lrs set under `workdir` that hold checkpoints."""
  try:
    names = sorted(os.listdir(workdir))
  except (FileNotFoundError, NotADirectoryError):
    return []
  return [n for n in names if _RUN_DIR.match(n) and saved_step(os.path.join(workdir, n)) is not None]


def _runs(n: int) -> str:
  return f"{n} run" + ("s" if n != 1 else "")


def _label(cfg: config_lib.TrainConfig, run: config_lib.TrainConfig) -> str:
  return "/".join(([f"lr={run.lr!r}"] if cfg.lrs else [])
                  + ([f"seed={run.seed}"] if cfg.seeds else []))


def _stack_padded(tables):
  """Window tables of different lengths as one [runs, max rows, ...] array; the padding repeats
  a run's first row and is never sampled (make_batch's n_windows)."""
  import numpy as np
  pad = max(len(t) for t in tables)
  return np.stack([np.concatenate([t, np.repeat(t[:1], pad - len(t), 0)])
                   for t in tables]).astype(np.int32)


def unsupported(cfg: config_lib.TrainConfig) -> str | None:
  """Why `cfg` cannot be trained as vmapped runs, or None (checked before any data is read)."""
  from dpjax import policy as policy_lib
  if policy_lib.image_keys(cfg.obs_keys):
    return ("--seeds/--lrs do not handle image observations yet; train one --seed and --lr at "
            "a time")
  return None


def train_seeds(cfg: config_lib.TrainConfig, log=print, stop_at: int | None = None) -> list[dict]:
  """Train every run of `cfg.seeds` x `cfg.lrs` (`run_configs`); returns each run's final
  metrics (as `train.train`), in that order."""
  from dpjax.train import _remove_empty_dirs
  new = [d for d in [cfg.workdir] + ([r.workdir for r in run_configs(cfg)] if cfg.workdir else [])
         if d and not os.path.exists(d)]
  try:
    return _train_seeds(cfg, log, stop_at)
  except BaseException:
    for d in reversed(new):  # refused before writing anything: no empty run directories
      _remove_empty_dirs(d)
    raise


def _train_seeds(cfg, log, stop_at):
  import jax
  import jax.numpy as jnp
  import numpy as np

  from dpjax import checkpoint, optim, policy as policy_lib, runinfo, state as state_lib
  from dpjax import step as step_lib
  from dpjax.data.normalize import Normalizer
  from dpjax.train import (TrainingError, _MetricsWriter, _StopRequest, at_eval_step,
                           best_metric, check_resumed_data, eval_record, eval_seed, eval_videos,
                           load_training_data, make_evaluator, make_profiler,
                           stopped_message)

  # ============================================================================ setup
  cfg.check()
  runs = run_configs(cfg)
  if not cfg.workdir or not cfg.dataset:
    raise ValueError("--workdir and --dataset are required")
  labels = [_label(cfg, r) for r in runs]
  # Checked before anything is created: a refused command leaves the workdir as it was.
  single = saved_step(cfg.workdir)
  if single is not None:
    raise ValueError(f"--workdir={cfg.workdir} holds a single run (checkpoints at step "
                     f"{single}); the runs of --seeds/--lrs each get a "
                     f"sub-directory of their own, so give them another --workdir")
  resume = [saved_step(r.workdir) for r in runs]
  if len(set(resume)) != 1:
    new = [l for l, s in zip(labels, resume) if s is None]
    old = {l: s for l, s in zip(labels, resume) if s is not None}
    if new and len(set(old.values())) == 1:
      raise ValueError(f"{cfg.workdir} has runs at step {next(iter(old.values()))} ({', '.join(old)}) "
                       f"but none yet for {', '.join(new)}; one program trains runs from one "
                       f"step, so train the new ones under another --workdir")
    raise ValueError(f"the run workdirs under {cfg.workdir} are at different steps "
                     f"{dict(zip(labels, resume))}; resume them one by one with "
                     f"--seed/--lr/--workdir=<the run's directory>")
  resume_step = resume[0]
  for r in runs:
    os.makedirs(r.workdir, exist_ok=True)
  ckpts = [checkpoint.Checkpointer(r.workdir, keep=cfg.keep_ckpts) for r in runs]

  # ============================================================================ data
  # Runs of one seed share its split and data (read once); each keeps its own normaliser.
  by_seed = {}
  for r in runs:
    if r.seed not in by_seed:
      by_seed[r.seed] = load_training_data(r, log)
  datas = [by_seed[r.seed] for r in runs]
  normalizers = []
  for r, d in zip(runs, datas):
    if resume_step is None:
      normalizers.append(d.fit_normalizer(r))
    else:
      _, meta = checkpoint.read_meta(os.path.join(r.workdir, "checkpoints"), resume_step)
      config_lib.check_compatible(meta["config"], r, r.workdir)
      check_resumed_data(meta, d, r)
      normalizers.append(Normalizer.from_dict(meta["normalizer"]))
  obs_dim, action_dim = datas[0].obs_all.shape[-1], datas[0].act_all.shape[-1]
  n_windows = np.array([len(d.train_windows) for d in datas], np.int32)
  windows = _stack_padded([d.train_windows for d in datas])
  data = {"obs": np.stack([n.normalize("obs", d.obs_all) for n, d in zip(normalizers, datas)]),
          "action": np.stack([n.normalize("action", d.act_all)
                              for n, d in zip(normalizers, datas)])}
  data, windows, n_windows = jax.device_put((data, windows, n_windows))
  n_val = np.array([len(d.val_windows) for d in datas], np.int32)
  if cfg.val_every and 0 < n_val.min():
    val_windows = jax.device_put(_stack_padded([d.val_windows for d in datas]))
    n_val = jax.device_put(n_val)
  else:  # no held-out windows (--val_ratio=0), as a single run: no validation, no best/
    val_windows = None

  # ============================================================================ model
  # The loss sees normalised data only, so one policy (the first run's normaliser) serves all.
  policy = policy_lib.make_policy(cfg, normalizers[0], obs_dim, action_dim)
  opt_cfg, ema_cfg = state_lib.optim_configs(cfg)
  lr_fns = [optim.lr_schedule(state_lib.optim_configs(r)[0]) for r in runs]
  lrs = jnp.asarray([r.lr for r in runs], jnp.float32)
  keys = jnp.stack([jax.random.PRNGKey(r.seed) for r in runs])
  init_all = jax.vmap(lambda k: state_lib.init_state(policy, cfg, k, obs_dim))
  abstract_one = jax.eval_shape(lambda: state_lib.init_state(policy, cfg, keys[0], obs_dim))
  n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(abstract_one.params))
  if resume_step is None:
    state = jax.jit(init_all)(keys)
  else:
    parts = [checkpoint.restore_state(os.path.join(r.workdir, "checkpoints"), abstract_one,
                                      resume_step)[1] for r in runs]
    state = jax.tree.map(lambda *xs: jnp.stack(xs), *parts)
    log(f"resumed {_runs(len(runs))} from {cfg.workdir} at step {resume_step}")
  trained_with = dict(trained_with_seeds=list(by_seed), runinfo=runinfo.runinfo(),
                      **({"trained_with_lrs": [float(x) for x in cfg.lrs]} if cfg.lrs else {}))
  metas = [dict(config=r.to_dict(), normalizer=n.to_dict(), obs_dim=int(obs_dim),
                action_dim=int(action_dim), n_params=n_params,
                dataset=os.path.abspath(cfg.dataset),
                dataset_meta={k: v for k, v in d.store.meta.items() if k != "per_episode"},
                n_train_episodes=int(len(d.train_eps)), n_val_episodes=int(len(d.val_eps)),
                data_fingerprint=d.fingerprint, **trained_with)
           for r, n, d in zip(runs, normalizers, datas)]
  # ============================================================================ step
  one_step = step_lib.make_vmappable_train_step(policy, opt_cfg, ema_cfg, cfg.batch_size,
                                                cfg.n_obs, cfg.horizon)
  train_step = jax.jit(jax.vmap(one_step), donate_argnums=0)

  # ============================================================================ validation
  val_metrics = jax.jit(jax.vmap(step_lib.make_val_metrics(policy, cfg.batch_size, cfg.n_obs,
                                                           cfg.horizon)))

  # Each run's validation batches are its single run's; the keys are fixed, made once.
  val_keys = [jnp.stack([step_lib.val_key(r.seed, i) for r in runs])
              for i in range(cfg.val_batches)]

  def validate(state) -> list[dict]:
    if val_windows is None:
      return [{} for _ in runs]
    out = [val_metrics(state.ema_params, data, val_windows, k, n_val) for k in val_keys]
    loss, mse = np.mean(np.asarray(jax.device_get(out), np.float64), axis=0)  # [2, runs]
    return [{"val_loss": float(l), "val_action_mse": float(e)} for l, e in zip(loss, mse)]

  # ============================================================================ evaluation
  # Each run is evaluated as its single run would be: its own policy (normaliser) and episodes
  # (seed). Runs with one normaliser (one seed's rates, or every run when --val_ratio=0) share
  # one compiled evaluation.
  evaluators, by_normalizer = [None] * len(runs), {}
  if cfg.eval_env:
    for i, (r, n) in enumerate(zip(runs, normalizers)):
      key = json.dumps(n.to_dict(), sort_keys=True)
      if key not in by_normalizer:
        by_normalizer[key] = make_evaluator(r, policy_lib.make_policy(r, n, obs_dim, action_dim))
      evaluators[i] = by_normalizer[key]

  def evaluate(state, step) -> list[dict]:
    return [eval_record(ev.run(jax.tree.map(lambda x: x[i], state.ema_params),
                               seed=eval_seed(r.seed), video_dir=eval_videos(r, step)))
            for i, (ev, r) in enumerate(zip(evaluators, runs))]

  # ============================================================================ loop
  for r in runs:  # only now: a set refused while being set up leaves no files behind
    with open(os.path.join(r.workdir, "config.json"), "w") as f:
      json.dump(r.to_dict(), f, indent=1, sort_keys=True)
  start = int(np.asarray(state.step)[0])
  log(f"training {_runs(len(runs))} ({', '.join(labels)}) of {policy.kind}/{cfg.net} "
      f"({n_params:,} params each) in one program, steps {start}->{cfg.num_steps}")
  stop = _StopRequest(time.time() + cfg.time_limit if cfg.time_limit > 0 else None)
  pending, finals = [], [dict(step=start) for _ in runs]
  writers = [_MetricsWriter(r.workdir) for r in runs]  # each run's metrics.jsonl, as one run's
  t_log, s_log = time.time(), start
  profiler = make_profiler(cfg, start, log)
  try:
    for step in range(start, cfg.num_steps):
      profiler.before(step, state)
      with profiler.annotate(step):
        state, m = train_step(state, lrs, data, windows, n_windows)
      profiler.after(step + 1, state)
      pending.append(m["loss"])
      done = step + 1
      preempted = (stop_at is not None and done >= stop_at) or stop.requested()
      at_log = done % cfg.log_every == 0 or done == cfg.num_steps
      at_val = cfg.val_every and (done % cfg.val_every == 0 or done == cfg.num_steps)
      at_eval = at_eval_step(cfg, done)
      # Every evaluated step is also checkpointed, so the best checkpoint is the best evaluated one.
      at_ckpt = done % cfg.ckpt_every == 0 or done == cfg.num_steps or preempted or at_eval
      if not (at_log or at_ckpt or at_val or at_eval):
        continue
      losses = np.asarray(jax.device_get(pending), np.float64)   # [steps, runs]
      pending = []
      bad = ~np.all(np.isfinite(losses), axis=0)
      if bad.any():
        raise TrainingError(f"loss became non-finite by step {done} for "
                            f"{[l for l, b in zip(labels, bad) if b]}; lower --lr or check data")
      now = time.time()
      rate = (done - s_log) / max(now - t_log, 1e-9)  # steps of all runs together per second
      t_log, s_log = now, done
      finals = [dict(step=done, loss=float(losses[:, i].mean()), lr=float(lr_fn(done - 1)))
                for i, lr_fn in enumerate(lr_fns)]
      if at_val:
        for f, v in zip(finals, validate(state)):
          f.update(v)
      if at_eval:
        for f, e in zip(finals, evaluate(state, done)):
          f.update(e)
      for w, f in zip(writers, finals):
        w.write(dict(f, steps_per_s=rate))
      if at_log or at_eval:
        log(f"step {done}/{cfg.num_steps} loss "
            + " ".join(f"{l}:{f['loss']:.4f}" for l, f in zip(labels, finals)))
      if at_eval:
        log(f"step {done}/{cfg.num_steps} eval_mean_score "
            + " ".join(f"{l}:{f['eval_mean_score']:.4g}" for l, f in zip(labels, finals)))
      if at_ckpt:
        host = jax.device_get(state)
        for i, (c, meta) in enumerate(zip(ckpts, metas)):
          one = jax.tree.map(lambda x: x[i], host)
          c.save(done, one, dict(meta, step=done, metrics=finals[i]),
                 best_metric=best_metric(cfg, finals[i]))  # as the single run keeps best/
      if preempted:
        if done < cfg.num_steps and stop.reason:
          log(stopped_message(done, stop.reason))
          for f in finals:
            f["stopped"] = stop.reason
        break
  finally:
    profiler.close()
    stop.restore()
    for c in ckpts:
      c.close()
    for w in writers:
      w.close()
  for f in finals:
    f["n_params"] = n_params
  with open(os.path.join(cfg.workdir, "seeds.json"), "w") as f:
    json.dump({"seeds": [int(s) for s in cfg.seeds] or [cfg.seed],
               "lrs": [float(x) for x in cfg.lrs] or [cfg.lr],
               "runs": [{"seed": r.seed, "lr": r.lr, "workdir": r.workdir} for r in runs],
               "workdirs": [r.workdir for r in runs], "final": finals}, f, indent=1)
  return finals
