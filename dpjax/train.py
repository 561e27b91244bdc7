"""Train a diffusion policy (or the BC baseline) on a dataset of demonstrations.

    python -m dpjax.train --flagfile=experiments/pusht_state.flags --workdir=runs/pusht_state

A restarted run with the same --workdir resumes from its latest checkpoint and reaches the same
result as an uninterrupted one: the step is folded into the RNG inside the jitted step, so data
order, noise and timesteps depend only on (seed, step). SIGTERM, --time_limit and the first
Ctrl-C checkpoint and stop; a second Ctrl-C quits at once.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import re
import time
from typing import Any

from absl import app, flags

from dpjax import config as config_lib

config_lib.define_flags()
FLAGS = flags.FLAGS


def _distributed_ready() -> bool:
  # Must not touch the backend: jax.distributed.initialize() has to come before any device query.
  import jax
  check = getattr(jax.distributed, "is_initialized", None)
  return bool(check()) if check is not None else False


def stopped_message(step: int, reason: str) -> str:
  """The line a stopped run ends with; launch.grid reads the reason back (STOPPED_REASON)."""
  return f"stopped at step {step} ({reason}); checkpoint saved, rerun the same command to resume"


STOPPED_REASON = re.compile(r"stopped at step \d+ \((.+)\); checkpoint saved")


class _StopRequest:
  """Asks the loop to checkpoint and stop: on SIGTERM (schedulers, `timeout`), on the first
  Ctrl-C (SIGINT; a second one interrupts at once, as usual), or at a deadline."""

  def __init__(self, deadline: float | None):
    import signal
    import threading
    self.deadline, self.reason, self._previous = deadline, None, {}
    if threading.current_thread() is threading.main_thread():
      self._previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, self._on_signal)
      # A process that ignores SIGINT (started in the background, a pytest-xdist worker) keeps
      # ignoring it: Ctrl-C in its terminal is meant for something else.
      if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        self._previous[signal.SIGINT] = signal.signal(signal.SIGINT, self._on_signal)

  def _on_signal(self, signum, frame):
    import signal
    if self.reason is None:
      self.reason = signal.Signals(signum).name
    if signum == signal.SIGINT:  # the next Ctrl-C gets the previous handler (KeyboardInterrupt)
      previous = self._previous.get(signal.SIGINT)
      signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
      # os.write, not print: a handler that prints while the loop prints raises a reentrant call
      os.write(2, b"\nCtrl-C: checkpointing at the end of this step, then stopping (the same "
                  b"command resumes); Ctrl-C again to quit now without it\n")

  def requested(self) -> bool:
    if self.reason is None and self.deadline is not None and time.time() >= self.deadline:
      self.reason = "--time_limit reached"
    return self.reason is not None

  def restore(self):
    import signal
    for s, handler in self._previous.items():
      if handler is not None:
        signal.signal(s, handler)
    self._previous = {}


class TrainingError(RuntimeError):
  """A run that cannot go on (diverged loss, unusable data); the message says why."""


def check_pretrained_encoder(cfg: config_lib.TrainConfig) -> None:
  """--pretrained_encoder names a file that exists (checked before any work)."""
  if cfg.pretrained_encoder and not os.path.isfile(cfg.pretrained_encoder):
    raise FileNotFoundError(f"--pretrained_encoder={cfg.pretrained_encoder}: no such file (save "
                            f"torchvision's resnet18 state_dict with np.savez; nothing is "
                            f"downloaded)")


def check_resumed_data(meta: dict, td: "TrainingData", cfg) -> None:
  """A resumed run must see the data it trained on: the same observation and action sizes, and
  (checkpoints that record it) the same frames, wherever the dataset now lives."""
  have_dims = {"obs_dim": td.obs_all.shape[-1], "action_dim": td.act_all.shape[-1]}
  for what, key in (("observation", "obs_dim"), ("action", "action_dim")):
    want = meta.get(key)
    if want is not None and int(want) != int(have_dims[key]):
      raise ValueError(f"--workdir={cfg.workdir} was trained on {int(want)}-D {what}s per step, "
                       f"but --dataset={cfg.dataset} gives {int(have_dims[key])}-D ones (another "
                       f"dataset or --obs_keys); use a new --workdir")
  want, have = meta.get("data_fingerprint"), td.fingerprint
  if want is not None and want != have:
    raise ValueError(
        f"--dataset={cfg.dataset} is not the data {cfg.workdir} was trained on "
        f"({have['n_episodes']} episodes, {have['n_frames']} frames against "
        f"{want['n_episodes']} and {want['n_frames']}"
        f"{'; the same sizes, other values' if have['sha1'] != want['sha1'] and have['n_frames'] == want['n_frames'] else ''}"
        f"): resuming would not reproduce the run. Pass the dataset it was trained on "
        f"({meta.get('dataset', 'path not recorded')}), or a new --workdir")


def train(cfg: config_lib.TrainConfig, log=print, stop_at: int | None = None) -> dict[str, Any]:
  """Run (or resume) one training run; returns the final metrics. See the module docstring.

  `stop_at` ends the run early after that step (as a preemption would, but after a checkpoint):
  tests use it to check that resuming reproduces an uninterrupted run.
  """
  new_workdir = bool(cfg.workdir) and not os.path.exists(cfg.workdir)
  try:
    return _train(cfg, log, stop_at)
  except BaseException:
    if new_workdir:  # refused before writing anything (a NaN dataset, a bad net shape): no empty
      _remove_empty_dirs(cfg.workdir)  # run directory is left behind
    raise


def _remove_empty_dirs(path: str) -> None:
  """Remove `path` and its subdirectories if none holds a file (rmdir refuses a non-empty one, so
  nothing written is ever removed)."""
  for root, _, _ in os.walk(path, topdown=False):
    with contextlib.suppress(OSError):
      os.rmdir(root)


def _train(cfg: config_lib.TrainConfig, log, stop_at: int | None) -> dict[str, Any]:
  import jax
  import jax.numpy as jnp
  import numpy as np
  from jax.sharding import NamedSharding, PartitionSpec as P

  from dpjax import checkpoint, optim, policy as policy_lib, runinfo, state as state_lib
  from dpjax import step as step_lib
  from dpjax.data.normalize import Normalizer

  # ============================================================================ setup
  cfg.check()
  if not cfg.workdir:
    raise ValueError("--workdir is required (the run directory for checkpoints and metrics)")
  if not cfg.dataset:
    raise ValueError("--dataset is required (a directory written by `python -m dpjax.collect`)")
  check_pretrained_encoder(cfg)
  if cfg.coordinator_address and cfg.num_processes > 1 and not _distributed_ready():
    if "jax_cpu_collectives_implementation" in jax.config.values:
      jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU-only hosts, tests
    jax.distributed.initialize(cfg.coordinator_address, cfg.num_processes, cfg.process_id)
  is_main = jax.process_index() == 0
  from dpjax import cli, seeds as seeds_lib
  cli.ensure_dir(cfg.workdir, "--workdir")
  others = seeds_lib.vmapped_runs_in(cfg.workdir)
  if others and seeds_lib.saved_step(cfg.workdir) is None:
    raise ValueError(f"--workdir={cfg.workdir} holds the runs of a --seeds/--lrs set "
                     f"({', '.join(others)}), not a single run: pass the same --seeds/--lrs to "
                     f"resume them together, or one run's own directory (--workdir="
                     f"{os.path.join(cfg.workdir, others[0])}) to resume it alone")
  devices = jax.devices()
  if cfg.num_devices:
    if cfg.num_devices > len(devices):
      raise ValueError(f"--num_devices={cfg.num_devices} but only {len(devices)} devices exist")
    devices = devices[:cfg.num_devices]
  mesh = jax.sharding.Mesh(np.asarray(devices), ("data",))
  replicated = NamedSharding(mesh, P())
  batch_sharding = NamedSharding(mesh, P("data"))
  if cfg.batch_size % len(devices):
    raise ValueError(f"--batch_size={cfg.batch_size} must be divisible by the {len(devices)} devices")

  def put_replicated(tree):
    return jax.tree.map(lambda x: jax.make_array_from_callback(
        np.shape(x), replicated, lambda idx, x=np.asarray(x): x[idx]), tree)

  # ============================================================================ data
  td = load_training_data(cfg, log)
  store, obs_all, act_all = td.store, td.obs_all, td.act_all
  train_eps, val_eps, train_windows, val_windows = (td.train_eps, td.val_eps, td.train_windows,
                                                    td.val_windows)

  ckpt = checkpoint.Checkpointer(cfg.workdir, keep=cfg.keep_ckpts)
  resume_step = ckpt.latest_step()
  if resume_step is not None:
    _, meta = checkpoint.read_meta(os.path.join(cfg.workdir, "checkpoints"), resume_step)
    config_lib.check_compatible(meta["config"], cfg, cfg.workdir)
    check_resumed_data(meta, td, cfg)
    normalizer = Normalizer.from_dict(meta["normalizer"])  # exactly the statistics it trained with
  else:
    normalizer = td.fit_normalizer(cfg)
  obs_dim, action_dim = obs_all.shape[-1], act_all.shape[-1]
  # The whole (normalised) dataset lives on the device; windows are gathered inside the step.
  # Images are rendered once at load (load_training_data): every frame is drawn once instead of
  # batch * n_obs frames per step.
  data = put_replicated({"obs": np.asarray(normalizer.normalize("obs", obs_all)),
                         "action": np.asarray(normalizer.normalize("action", act_all))})
  windows = put_replicated(np.asarray(train_windows, np.int32))

  # ============================================================================ model
  policy = policy_lib.make_policy(cfg, normalizer, obs_dim, action_dim)
  opt_cfg, ema_cfg = state_lib.optim_configs(cfg)
  tx = optim.make_optimizer(opt_cfg)
  lr_fn = optim.lr_schedule(opt_cfg)
  init_fn = lambda: state_lib.init_state(policy, cfg, jax.random.PRNGKey(cfg.seed), obs_dim)
  abstract = jax.eval_shape(init_fn)
  n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(abstract.params))
  abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=replicated),
                          abstract)
  if resume_step is not None:
    _, state = checkpoint.restore_state(os.path.join(cfg.workdir, "checkpoints"), abstract,
                                        resume_step)
    log(f"resumed from {cfg.workdir} at step {int(state.step)}")
  else:
    state = jax.jit(init_fn, out_shardings=replicated)()
    if cfg.pretrained_encoder:
      state = _with_pretrained_encoder(state, cfg.pretrained_encoder, put_replicated)
  if td.images:
    if cfg.freeze_encoder:
      # A fixed encoder maps each frame to one feature vector (centre crop: no augmentation), so
      # the trunk runs once per dataset frame instead of batch * n_obs times per step.
      t0 = time.time()
      feats = {policy_lib.feature_key(k): encode_frames(policy, state.params, v)
               for k, v in td.images.items()}
      log(f"frozen encoder: cached features of {len(obs_all)} frames in {time.time() - t0:.1f}s")
      data = dict(data, **put_replicated(feats))
    else:
      data = dict(data, **put_replicated(td.images))
  meta = dict(config=cfg.to_dict(), normalizer=normalizer.to_dict(), obs_dim=int(obs_dim),
              action_dim=int(action_dim), n_params=n_params, dataset=os.path.abspath(cfg.dataset),
              dataset_meta={k: v for k, v in store.meta.items() if k != "per_episode"},
              n_train_episodes=int(len(train_eps)), n_val_episodes=int(len(val_eps)),
              data_fingerprint=td.fingerprint, runinfo=runinfo.runinfo())
  # ============================================================================ step
  train_step = step_lib.make_train_step(policy, tx, ema_cfg, lr_fn, cfg.batch_size, cfg.n_obs,
                                        cfg.horizon, batch_sharding)
  train_step = jax.jit(train_step, donate_argnums=0, out_shardings=(replicated, replicated))
  all_finite = jax.jit(lambda tree: jnp.all(jnp.stack(
      [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)])))

  # ============================================================================ validation
  val_data_windows = put_replicated(np.asarray(val_windows, np.int32)) if len(val_windows) else None

  val_batch_metrics = jax.jit(step_lib.make_val_metrics(policy, cfg.batch_size, cfg.n_obs,
                                                       cfg.horizon, batch_sharding))

  val_keys = [step_lib.val_key(cfg.seed, i) for i in range(cfg.val_batches)]  # fixed batches

  def validate(state):
    if val_data_windows is None:
      return {}
    out = [val_batch_metrics(state.ema_params, data, val_data_windows, k) for k in val_keys]
    loss, mse = np.mean(jax.device_get(out), axis=0)
    return {"val_loss": float(loss), "val_action_mse": float(mse)}

  evaluator = make_evaluator(cfg, policy)

  def run_eval(state, step):
    if evaluator is None:
      return {}
    return eval_record(evaluator.run(state.ema_params,
                                     video_dir=eval_videos(cfg, step) if is_main else None))

  # ============================================================================ loop
  if is_main:  # only now: a run refused while being set up leaves no files behind
    with open(os.path.join(cfg.workdir, "config.json"), "w") as f:
      json.dump(cfg.to_dict(), f, indent=1, sort_keys=True)
  writer = _MetricsWriter(cfg.workdir, enabled=is_main)
  start = int(state.step)
  if start >= cfg.num_steps:
    log(f"run in {cfg.workdir} already finished ({start} >= {cfg.num_steps} steps)")
  else:
    log(f"training {policy.kind}/{cfg.net} ({n_params:,} params) on {len(train_eps)} episodes "
        f"({len(train_windows)} windows), {len(devices)} device(s) [{devices[0].platform}], "
        f"batch {cfg.batch_size}, steps {start}->{cfg.num_steps}")
  pending, last_good, t_log, s_log = [], resume_step, time.time(), start
  deadline = time.time() + cfg.time_limit if cfg.time_limit > 0 else None
  stop = _StopRequest(deadline)
  best = None
  final_metrics: dict[str, Any] = {}
  profiler = make_profiler(cfg, start, log, enabled=is_main)
  try:
    for step in range(start, cfg.num_steps):
      profiler.before(step, state)
      with profiler.annotate(step):
        state, m = train_step(state, data, windows)
      profiler.after(step + 1, state)
      pending.append(m)
      done = step + 1
      at_log = done % cfg.log_every == 0 or done == cfg.num_steps
      preempted = (stop_at is not None and done >= stop_at) or stop.requested()
      at_val = cfg.val_every and (done % cfg.val_every == 0 or done == cfg.num_steps)
      at_eval = at_eval_step(cfg, done)
      # Every evaluated step is also checkpointed, so the best checkpoint is the best evaluated one.
      at_ckpt = done % cfg.ckpt_every == 0 or done == cfg.num_steps or preempted or at_eval
      if not (at_log or at_ckpt or at_val or at_eval):
        continue
      # Losses are read back only here, so the device never waits on the host between steps.
      losses = np.asarray(jax.device_get([p["loss"] for p in pending]), np.float64)
      if not np.all(np.isfinite(losses)):
        bad = step + 1 - len(losses) + int(np.argmax(~np.isfinite(losses)))
        where = (f"the last good checkpoint is step {last_good} in {cfg.workdir}/checkpoints"
                 if last_good is not None else "no checkpoint was written")
        raise TrainingError(f"loss became {losses[~np.isfinite(losses)][0]} at step {bad}; "
                            f"stopping ({where}). Lower --lr, check the dataset, or use --dtype=float32")
      last = jax.device_get(pending[-1])
      record = {"step": done, "loss": float(np.mean(losses)), "grad_norm": float(last["grad_norm"]),
                "lr": float(last["lr"])}
      now = time.time()
      rate = (done - s_log) / max(now - t_log, 1e-9)
      record["steps_per_s"] = rate
      pending, t_log, s_log = [], now, done
      if at_val:
        record.update(validate(state))
      if at_eval:
        record.update(run_eval(state, done))
      writer.write(record)
      if at_log or at_val or at_eval:
        eta = (cfg.num_steps - done) / max(rate, 1e-9)
        extra = " ".join(f"{k}={v:.4g}" for k, v in record.items()
                         if k.startswith(("val_", "eval_mean_score", "eval_success")))
        log(f"step {done}/{cfg.num_steps} loss {record['loss']:.4f} {rate:.2f} steps/s "
            f"ETA {_fmt_time(eta)} {extra}".rstrip())
      if at_ckpt:
        if not bool(all_finite(state.params)):
          raise TrainingError(f"parameters became non-finite by step {done}; stopping (the last "
                              f"good checkpoint is step {last_good} in {cfg.workdir}/checkpoints)")
        metric = best_metric(cfg, record)
        ckpt.save(done, state, dict(meta, step=done, metrics=record), best_metric=metric)
        last_good = done
        if metric is not None and (best is None or metric > best):
          best = metric
      final_metrics = record
      if preempted:
        if done < cfg.num_steps and stop.reason:
          log(stopped_message(done, stop.reason))
          final_metrics["stopped"] = stop.reason
        break
  finally:
    profiler.close()
    stop.restore()
  ckpt.close()
  writer.close()
  if not final_metrics:
    final_metrics = {"step": start}
  final_metrics["n_params"] = n_params
  return final_metrics


@dataclasses.dataclass
class TrainingData:
  """A run's dataset on the host: flat arrays, its episode split and window tables."""
  store: Any
  obs_all: Any              # float32 [N, obs_dim]: the obs keys concatenated
  act_all: Any              # float32 [N, action_dim]
  train_eps: Any
  val_eps: Any
  train_windows: Any        # int32 [W, 3]: (episode_start, episode_end, window_start)
  val_windows: Any
  images: Any = None        # image obs key -> uint8 [N, R, R, 3] (image policies), else {}

  @functools.cached_property
  def fingerprint(self) -> dict:
    """What identifies the data a run trains on, wherever it lives: its sizes and a digest of
    its episode boundaries, low-dim observations and actions (images are rendered from those
    or stored beside them)."""
    import hashlib
    import numpy as np
    h = hashlib.sha1()
    for a in (self.store.episode_ends, self.obs_all, self.act_all):
      h.update(np.ascontiguousarray(a).tobytes())
    return {"n_episodes": int(self.store.n_episodes), "n_frames": int(len(self.act_all)),
            "sha1": h.hexdigest()}

  def fit_normalizer(self, cfg):
    """Statistics of the training episodes only, as the reference computes them."""
    from dpjax.data.normalize import Normalizer
    rows = _frames_of(self.store.episode_ends, self.train_eps)
    return Normalizer.fit({"obs": self.obs_all[rows], "action": self.act_all[rows]},
                          {"obs": cfg.obs_norm, "action": "limits"})


def load_training_data(cfg: config_lib.TrainConfig, log=print) -> TrainingData:
  """Read the dataset, split it by episode (seeded by --seed) and build the window tables."""
  import numpy as np
  from dpjax import data as data_lib
  from dpjax import policy as policy_lib
  store = data_lib.open_dataset(cfg.dataset, key_map=cfg.dataset_keys or None,
                                 filter_key=cfg.dataset_filter or None)
  policy_lib.make_encoder(cfg)  # a bad image config fails before any rendering
  obs_all = np.concatenate([_key(store, f"obs/{k}").astype(np.float32)
                            for k in policy_lib.lowdim_keys(cfg.obs_keys)], -1)
  images = {k: dataset_images(store, k, cfg.render_size, log)
            for k in policy_lib.image_keys(cfg.obs_keys)}
  act_all = _key(store, "action").astype(np.float32)
  train_eps, val_eps = data_lib.split_episodes(store.n_episodes, cfg.val_ratio, cfg.seed,
                                               cfg.max_train_episodes or None)
  pad_before, pad_after = cfg.n_obs - 1, cfg.n_action - 1
  train_windows, n_short = data_lib.make_windows(store.episode_ends, cfg.horizon, pad_before,
                                                 pad_after, train_eps)
  if n_short:
    log(f"note: {n_short} of {len(train_eps)} training episodes are shorter than one window "
        f"(horizon {cfg.horizon}, padding {pad_before}+{pad_after}) and yield no samples")
  if len(train_windows) == 0:
    raise TrainingError(f"no training windows: all {len(train_eps)} training episodes are too "
                        f"short for horizon {cfg.horizon}")
  val_windows, _ = (data_lib.make_windows(store.episode_ends, cfg.horizon, pad_before, pad_after,
                                          val_eps) if len(val_eps) else (np.zeros((0, 3), np.int32), 0))
  return TrainingData(store, obs_all, act_all, train_eps, val_eps, train_windows, val_windows,
                      images)


def dataset_images(store, key: str, size: int, log=print, chunk: int = 512):
  """uint8 [N, size, size, 3] frames of image key `key`: stored ones, else rendered from states.

  Rendering uses the env's own rasteriser on `reset_to_state(state)`, so the frames are exactly
  what the evaluator's env shows the policy (Push-T: obs['image'] with image_obs=True).
  """
  import time as _t
  import jax
  import numpy as np
  import envs
  stored = store.data.get(f"obs/{key}")
  if stored is not None:
    if stored.shape[1:] != (size, size, 3) or stored.dtype != np.uint8:
      raise ValueError(f"dataset key obs/{key} is {stored.dtype} {stored.shape[1:]}; "
                       f"--render_size={size} needs uint8 ({size}, {size}, 3)")
    return stored
  env_name = store.meta.get("env", "")
  camera = key[len("image_"):] if key.startswith("image_") else None
  if key != "image" and camera is None:
    raise ValueError(f"dataset has no obs/{key}; only 'image' and 'image_<camera>' keys can be "
                     f"rendered from states")
  if "state" not in store.data or env_name not in envs.registered():
    raise ValueError(f"--obs_keys has {key!r} but the dataset has no obs/{key} frames, and its "
                     f"env ({env_name or 'not recorded'}) and 'state' key (present: "
                     f"{'state' in store.data}) cannot render them: image policies need a "
                     f"dataset of an env with images (e.g. pusht, from dpjax.collect)")
  try:
    env = envs.make(env_name, render_size=size)
  except ValueError as e:
    raise ValueError(f"env {env_name!r} cannot render {size} px images for --obs_keys={key}: "
                     f"{e}") from e
  if camera is None:
    render = jax.jit(jax.vmap(lambda v: env.render(env.reset_to_state(v))))
  elif hasattr(env, "render_camera"):
    if camera not in getattr(env, "camera_names", (camera,)):
      raise ValueError(f"--obs_keys={key}: env {env_name!r} has no camera {camera!r}; cameras: "
                       f"{list(env.camera_names)}")
    render = jax.jit(jax.vmap(lambda v: env.render_camera(env.reset_to_state(v), camera)[0]))
  else:
    raise ValueError(f"--obs_keys={key}: env {env_name!r} has no cameras (only 'image')")
  states = np.asarray(store.data["state"], np.float32)
  t0 = _t.time()
  out = np.empty((len(states), size, size, 3), np.uint8)
  for i in range(0, len(states), chunk):
    part = states[i:i + chunk]
    # Fixed-shape chunks: one compilation whatever the dataset length.
    padded = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)])
    out[i:i + len(part)] = np.asarray(render(padded))[:len(part)]
  log(f"rendered {len(states)} {size} px frames of {key!r} in {_t.time() - t0:.1f}s")
  return out


def encode_frames(policy, params, images, chunk: int = 256):
  """[N, F] evaluation-mode encoder features of uint8 [N, H, W, 3] frames (fixed-shape chunks)."""
  import jax
  import numpy as np
  encode = jax.jit(policy.encode_images)
  images = np.asarray(images)
  out = []
  for i in range(0, len(images), chunk):
    part = images[i:i + chunk]
    padded = np.concatenate([part, np.repeat(part[-1:], chunk - len(part), 0)])
    out.append(np.asarray(encode(params, padded))[:len(part)])
  return np.concatenate(out).astype(np.float32)


def _with_pretrained_encoder(state, path, put):
  """A fresh state whose encoder trunk (params and EMA) starts from torchvision weights."""
  from dpjax.nets import vision
  trunk = put(vision.load_torchvision_resnet18(path))

  def swap(params):
    enc = dict(params["encoder"], backbone=trunk)
    return dict(params, encoder=enc)

  return state.replace(params=swap(state.params), ema_params=swap(state.ema_params))


def _key(store, key):
  if key not in store.data:
    raise ValueError(f"dataset has no key {key!r}; it has {sorted(store.data)}")
  return store.data[key]


def _frames_of(episode_ends, episodes):
  import numpy as np
  starts = np.concatenate([[0], episode_ends[:-1]])
  return np.concatenate([np.arange(starts[e], episode_ends[e]) for e in episodes])


def _fmt_time(seconds: float) -> str:
  if not math.isfinite(seconds):
    return "?"
  seconds = int(seconds)
  return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else \
      f"{seconds // 60}m{seconds % 60:02d}s"


class _MetricsWriter:
  """metrics.jsonl always; TensorBoard event files when the tensorboard package is installed."""

  def __init__(self, workdir, enabled=True):
    self.enabled = enabled
    self.f = open(os.path.join(workdir, "metrics.jsonl"), "a") if enabled else None
    self.tb = None
    if enabled:
      try:
        from tensorboard.summary.writer.event_file_writer import EventFileWriter
        from tensorboard.compat.proto import event_pb2, summary_pb2
        self.tb = (EventFileWriter(os.path.join(workdir, "tb")), event_pb2, summary_pb2)
      except Exception:  # tensorboard is optional
        self.tb = None

  def write(self, record):
    if not self.enabled:
      return
    self.f.write(json.dumps(record) + "\n")
    self.f.flush()
    if self.tb:
      writer, event_pb2, summary_pb2 = self.tb
      values = [summary_pb2.Summary.Value(tag=k, simple_value=float(v))
                for k, v in record.items() if k != "step" and isinstance(v, (int, float))]
      writer.add_event(event_pb2.Event(step=record["step"], wall_time=time.time(),
                                       summary=summary_pb2.Summary(value=values)))

  def close(self):
    if self.f:
      self.f.close()
    if self.tb:
      self.tb[0].close()


def make_evaluator(cfg: config_lib.TrainConfig, policy):
  """The in-loop evaluation of a run (--eval_env, at --eval_every and at the end), or None.
  With --eval_videos it keeps the states of its first episodes for their videos (eval_videos);
  PyAV and the env's renderer are checked here, before training starts."""
  if not cfg.eval_env:
    return None
  from dpjax import eval as eval_lib
  render_env = eval_lib.video_env(cfg.eval_env, eval_lib.VIDEO_SIZE, flag="--eval_videos") \
      if cfg.eval_videos else None
  return eval_lib.Evaluator(eval_lib.make_env(cfg.eval_env, policy), policy,
                            n_episodes=cfg.eval_episodes, n_steps=cfg.eval_steps or None,
                            seed=eval_seed(cfg.seed), videos=cfg.eval_videos,
                            render_env=render_env)


def eval_videos(cfg: config_lib.TrainConfig, step: int) -> str | None:
  """Where the in-loop evaluation at `step` writes its videos (--eval_videos), else None."""
  return os.path.join(cfg.workdir, "videos", f"step_{step}") if cfg.eval_videos else None


def make_profiler(cfg: config_lib.TrainConfig, start: int, log=print, enabled: bool = True):
  """The --profile_steps trace of a run's loop (into WORKDIR/profile): it starts after this
  process has trained --profile_start steps, so the step's compilation stays out of it, and is
  cut at --num_steps."""
  from dpjax import profiling
  first = start + cfg.profile_start
  n = min(cfg.profile_steps, max(cfg.num_steps - first, 0))
  if cfg.profile_steps and n == 0:
    log(f"note: --profile_steps: nothing traced (this run trains steps {start}->{cfg.num_steps}; "
        f"the trace would start {cfg.profile_start} steps in)")
  return profiling.StepProfiler(first, n, os.path.join(cfg.workdir, "profile"), log,
                                enabled=enabled)


def eval_seed(seed: int) -> int:
  """The seed of a run's in-loop evaluation episodes (not its training seed's own stream)."""
  return seed + 12345


def at_eval_step(cfg: config_lib.TrainConfig, done: int) -> bool:
  return bool(cfg.eval_env) and ((cfg.eval_every and done % cfg.eval_every == 0)
                                 or done == cfg.num_steps)


def eval_record(summary: dict) -> dict:
  return {f"eval_{k}": v for k, v in summary.items()}


def best_metric(cfg: config_lib.TrainConfig, record: dict) -> float | None:
  """What best/ keeps the highest of: the env evaluation's score when there is one, else the
  negated held-out denoising loss; None at a step that has neither."""
  if cfg.eval_env:
    return record.get("eval_mean_score")
  return -record["val_loss"] if "val_loss" in record else None


def _train_from_flags() -> dict:
  cfg = config_lib.config_from_flags()
  if cfg.seeds or cfg.lrs:
    from dpjax import seeds
    why = seeds.unsupported(cfg)
    if why:
      raise ValueError(why)
    return seeds.train_seeds(cfg)
  return train(cfg)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from dpjax.config import quiet_libraries
  quiet_libraries()
  from dpjax import cli
  metrics = cli.exit_on_user_error(_train_from_flags, errors=(TrainingError,))
  print(json.dumps(metrics))


if __name__ == "__main__":
  # Run dpjax.train's main, not this __main__ copy's: dpjax.seeds raises dpjax.train's
  # TrainingError, which must be the class main turns into a clean error.
  from dpjax import train as _module
  from dpjax import cli as _cli
  _cli.run(_module.main)
