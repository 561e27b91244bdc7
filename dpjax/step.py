"""The jitted training step, shared by `dpjax.train` and `dpjax.bench`.

Batches are gathered from the on-device dataset inside the step, so the accelerator never waits
for the host; the step is folded into the RNG here, so a resumed run replays exactly.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax

from dpjax import data as data_lib, optim


def _global_norm(tree):
  norm = getattr(getattr(optax, "tree", None), "norm", None)  # optax >= 0.2.5; older: global_norm
  return norm(tree) if norm is not None else optax.global_norm(tree)


def make_batch(data, windows, key, batch_size: int, n_obs: int, horizon: int, sharding=None,
               n_windows=None):
  """Sample `batch_size` windows; action keeps the whole horizon, every other key (obs, images,
  cached image features) only the first n_obs frames.

  `n_windows` (default: all rows of `windows`) samples only the first rows, so runs whose window
  tables differ in length can be padded to one shape and vmapped (dpjax.seeds).
  """
  rows = data_lib.sample_rows(key, windows.shape[0] if n_windows is None else n_windows,
                              batch_size)
  idx = data_lib.window_frame_indices(windows, rows, horizon)
  # Observation entries are gathered for n_obs frames only: images would cost horizon / n_obs
  # times the memory traffic otherwise.
  batch = {k: jnp.asarray(v)[idx if k == "action" else idx[:, :n_obs]] for k, v in data.items()}
  if sharding is not None:
    batch = jax.lax.with_sharding_constraint(batch, sharding)
  return batch


def make_train_step(policy, tx, ema_cfg: optim.EMAConfig, lr_fn, batch_size: int, n_obs: int,
                    horizon: int, batch_sharding=None):
  """(state, data, windows) -> (state, metrics): sample, loss, AdamW update, EMA update."""

  def train_step(state, data, windows, n_windows=None):
    key = jax.random.fold_in(state.rng, state.step)
    key_batch, key_loss = jax.random.split(key)
    batch = make_batch(data, windows, key_batch, batch_size, n_obs, horizon, batch_sharding,
                       n_windows)
    loss, grads = jax.value_and_grad(policy.loss)(state.params, batch, key_loss)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    ema = optim.ema_update(state.ema_params, params, optim.ema_decay(ema_cfg, state.step))
    metrics = {"loss": loss, "grad_norm": _global_norm(grads), "lr": lr_fn(state.step)}
    return state.replace(step=state.step + 1, params=params, ema_params=ema,
                         opt_state=opt_state), metrics

  return train_step


def make_vmappable_train_step(policy, opt_cfg: optim.OptimConfig, ema_cfg: optim.EMAConfig,
                              batch_size: int, n_obs: int, horizon: int):
  """(state, lr, data, windows, n_windows) -> (state, metrics): the step of a run whose peak
  learning rate is an argument, so `jax.vmap` steps runs of several seeds and learning rates as
  one program (dpjax.seeds). AdamW's state does not hold the rate, so every run's state has one
  shape."""
  def train_step(state, lr, data, windows, n_windows):
    opt = dataclasses.replace(opt_cfg, lr=lr)
    step = make_train_step(policy, optim.make_optimizer(opt), ema_cfg, optim.lr_schedule(opt),
                           batch_size, n_obs, horizon)
    return step(state, data, windows, n_windows)

  return train_step


def make_val_metrics(policy, batch_size: int, n_obs: int, horizon: int, batch_sharding=None):
  """(params, data, windows, key[, n_windows]) -> (denoising loss, action MSE of a sampled chunk)
  on one batch of held-out windows: the validation of `dpjax.train` and of `dpjax.seeds`."""

  def val_metrics(params, data, windows, key, n_windows=None):
    key_batch, key_loss, key_sample = jax.random.split(key, 3)
    batch = make_batch(data, windows, key_batch, batch_size, n_obs, horizon, batch_sharding,
                       n_windows)
    loss = policy.loss(params, batch, key_loss)
    pred = policy.predict_chunk(params, policy.batch_condition(params, batch), key_sample)
    return loss, jnp.mean(jnp.square(pred - batch["action"]))

  return val_metrics


def val_key(seed: int, i: int):
  """The key of validation batch i: the same batches at every validation, for comparable losses."""
  return jax.random.fold_in(jax.random.PRNGKey(seed + 1), i)
