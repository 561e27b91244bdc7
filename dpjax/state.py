"""The train state: everything a resumed run needs, as one pytree."""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from dpjax import optim


@flax.struct.dataclass
class TrainState:
  step: jax.Array        # int32 scalar: optimisation steps done
  params: Any            # trained parameters (fp32)
  ema_params: Any        # exponential moving average of params (used for evaluation)
  opt_state: Any         # AdamW moments and counters
  rng: jax.Array         # base key; each step folds in `step`, so a resumed run replays exactly


def optim_configs(cfg) -> tuple[optim.OptimConfig, optim.EMAConfig]:
  opt = optim.OptimConfig(lr=cfg.lr, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay,
                          warmup_steps=cfg.warmup_steps, total_steps=cfg.num_steps,
                          schedule=cfg.lr_schedule, grad_clip_norm=cfg.grad_clip_norm,
                          group_lr_scales=_group_lr_scales(cfg))
  ema = optim.EMAConfig(mode=cfg.ema, power=cfg.ema_power, max_decay=cfg.ema_max_decay,
                        decay=cfg.ema_decay)
  return opt, ema


def _group_lr_scales(cfg) -> tuple:
  from dpjax import policy as policy_lib
  if not policy_lib.image_keys(cfg.obs_keys):
    return ()  # low-dim params are one flat tree: the plain optimiser, as before
  return (("encoder", 0.0 if cfg.freeze_encoder else float(cfg.encoder_lr_scale)),)


def init_state(policy, cfg, key: jax.Array, obs_dim: int) -> TrainState:
  """Fresh state; wrap in jax.eval_shape to get shapes without allocating."""
  key_init, key_train = jax.random.split(key)
  params = policy.init_params(key_init, obs_dim)
  tx = optim.make_optimizer(optim_configs(cfg)[0])
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    ema_params=jax.tree.map(jnp.copy, params), opt_state=tx.init(params),
                    rng=key_train)
