"""Optimiser and EMA: AdamW with linear warm-up + cosine decay, and the reference EMA schedule.

One implementation of each, used by every trainer (diffusion and BC, one seed or many).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax


@dataclasses.dataclass(frozen=True)
class OptimConfig:
  lr: float = 1e-4                 # peak learning rate after warm-up (reference: 1e-4)
  b1: float = 0.95                 # Adam beta1 (reference: 0.95)
  b2: float = 0.999                # Adam beta2
  eps: float = 1e-8                # Adam epsilon
  weight_decay: float = 1e-6       # decoupled weight decay (reference: 1e-6)
  warmup_steps: int = 500          # linear warm-up from 0 (reference: 500)
  total_steps: int = 10_000        # cosine decays to 0 at this step
  schedule: str = "cosine"         # "cosine" | "constant" (after warm-up)
  grad_clip_norm: float = 1.0      # global-norm clip; 0 disables (the reference does not clip)
  # ((top-level params key, lr multiplier), ...): e.g. (('encoder', 0.1),) trains an image
  # encoder at a tenth of the rate; a multiplier of 0 freezes that subtree (no weight decay).
  group_lr_scales: tuple = ()


def lr_schedule(cfg: OptimConfig) -> optax.Schedule:
  """Linear warm-up from 0 to `lr`, then cosine to 0 (diffusers' get_cosine_schedule_with_warmup)."""
  if cfg.schedule not in ("cosine", "constant"):
    raise ValueError(f"unknown lr schedule {cfg.schedule!r}; use 'cosine' or 'constant'")
  warmup = max(int(cfg.warmup_steps), 0)
  total = max(int(cfg.total_steps), warmup + 1)

  def schedule(step):
    step = jnp.asarray(step, jnp.float32)
    warm = step / max(warmup, 1)
    if cfg.schedule == "constant":
      after = jnp.ones_like(step)
    else:
      progress = jnp.clip((step - warmup) / (total - warmup), 0.0, 1.0)
      after = 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
    return cfg.lr * jnp.where(step < warmup, warm, after)

  return schedule


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
  """AdamW on the schedule above, with optional global-norm clipping before it."""
  adamw = _adamw(cfg, 1.0)
  if cfg.group_lr_scales:
    scales = dict(cfg.group_lr_scales)
    txs = {k: optax.set_to_zero() if v == 0 else _adamw(cfg, v) for k, v in scales.items()}
    txs["_rest"] = adamw
    adamw = optax.multi_transform(
        txs, lambda params: {k: (k if k in scales else "_rest") for k in params})
  if cfg.grad_clip_norm and cfg.grad_clip_norm > 0:
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip_norm), adamw)
  return adamw


def _adamw(cfg: OptimConfig, scale: float) -> optax.GradientTransformation:
  schedule = lr_schedule(cfg)
  lr = schedule if scale == 1.0 else (lambda step: scale * schedule(step))
  return optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)


@dataclasses.dataclass(frozen=True)
class EMAConfig:
  mode: str = "warmup"      # "warmup": reference schedule; "fixed": constant `decay`; "off": ema = params
  power: float = 0.75       # warm-up power (reference: 0.75)
  max_decay: float = 0.9999  # clamp of the warm-up schedule (reference: 0.9999)
  decay: float = 0.995      # used when mode == "fixed"


def ema_decay(cfg: EMAConfig, step: jax.Array) -> jax.Array:
  """EMA decay used for the update made after optimisation step `step` (0-based).

  The reference (diffusion_policy's EMAModel with inv_gamma 1, update_after_step 0) uses
  decay = 1 - (1 + s)^-power with s = step - 1, and 0 for s <= 0, clamped to [0, max_decay];
  a decay of 0 copies the parameters, so the EMA starts at the trained weights, not at init.
  """
  if cfg.mode == "off":
    return jnp.zeros((), jnp.float32)
  if cfg.mode == "fixed":
    return jnp.asarray(cfg.decay, jnp.float32)
  if cfg.mode != "warmup":
    raise ValueError(f"unknown EMA mode {cfg.mode!r}; use 'warmup', 'fixed' or 'off'")
  s = jnp.asarray(step, jnp.float32) - 1.0
  value = 1.0 - (1.0 + jnp.maximum(s, 0.0)) ** (-cfg.power)
  return jnp.where(s <= 0, 0.0, jnp.clip(value, 0.0, cfg.max_decay))


def ema_update(ema_params, params, decay):
  """ema <- decay * ema + (1 - decay) * params, leaf by leaf."""
  def one(e, p):
    p = p.astype(e.dtype)
    # The convex combination of equal values can round off by an ulp: frozen leaves (a frozen
    # image encoder) must stay bit-identical.
    return jnp.where(e == p, e, decay * e + (1.0 - decay) * p)
  return jax.tree.map(one, ema_params, params)
