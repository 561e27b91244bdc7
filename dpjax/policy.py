"""Policies: the one interface shared by learned policies and experts.

Every policy is used the same way by `dpjax.rollout` (so collection and evaluation are one program):

    pstate = policy.init(env_state)                          # env_state batched over episodes
    pstate, action = policy.act(params, pstate, env_state, rng)

Learned policies read only `env_state.obs`; experts may read the privileged state too. The policy
state holds the observation history and the not-yet-executed part of the last action chunk, so
receding-horizon replanning (every `n_action` steps) happens inside the rollout's scan.

A learned policy also owns its training objective (`loss`) and its chunk predictor
(`predict_chunk`), so the trainer and the evaluator cannot disagree on how actions are made.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from dpjax import diffusion
from dpjax.data.normalize import Normalizer


@dataclasses.dataclass(frozen=True)
class ChunkConfig:
  """How observations and actions are windowed (the reference's To / Ta / horizon)."""
  obs_keys: tuple[str, ...] = ("keypoints",)  # env observation keys, concatenated in this order
  n_obs: int = 2           # observation steps conditioning each prediction (reference: 2)
  n_action: int = 8        # actions executed per prediction before replanning (reference: 8)
  horizon: int = 16        # actions predicted per chunk (reference: 16)

  def __post_init__(self):
    if self.n_obs < 1 or self.n_action < 1:
      raise ValueError(f"n_obs ({self.n_obs}) and n_action ({self.n_action}) must be >= 1")
    if self.n_obs - 1 + self.n_action > self.horizon:
      raise ValueError(
          f"horizon {self.horizon} is too short: executing n_action={self.n_action} actions after "
          f"n_obs={self.n_obs} observation steps needs horizon >= n_obs - 1 + n_action = "
          f"{self.n_obs - 1 + self.n_action}")


def obs_vector(obs: dict[str, jax.Array], keys: Sequence[str]) -> jax.Array:
  """Concatenate the chosen observation entries along the last axis (the policy's input)."""
  missing = [k for k in keys if k not in obs]
  if missing:
    raise ValueError(f"observation keys {missing} not found; available: {sorted(obs)}")
  return jnp.concatenate([jnp.asarray(obs[k], jnp.float32) for k in keys], axis=-1)


@flax.struct.dataclass
class PolicyState:
  obs_history: jax.Array   # [B, n_obs, D] raw observations, oldest first
  actions: jax.Array       # [B, n_action, Da] raw actions of the current chunk
  t: jax.Array             # int32 scalar: control steps since reset (same for the whole batch)


class ChunkPolicy:
  """Base for policies that predict a normalised action chunk from an observation history.

  Subclasses implement `loss(params, batch, key)` and `predict_chunk(params, cond, key)`; this
  class provides the receding-horizon `init`/`act` used in rollouts.
  """

  kind = "chunk"

  def __init__(self, net, normalizer: Normalizer, chunk: ChunkConfig, action_dim: int):
    self.net = net
    self.normalizer = normalizer
    self.chunk = chunk
    self.action_dim = action_dim

  # --- conditioning -------------------------------------------------------------------------
  def condition(self, obs_norm: jax.Array) -> jax.Array:
    """[B, n_obs, D] normalised observations -> [B, n_obs * D] global condition."""
    return obs_norm.reshape(obs_norm.shape[0], -1)

  def apply_net(self, params, x, t, cond, train=False, key=None):
    rngs = {"dropout": key} if (train and key is not None) else None
    return self.net.apply({"params": params}, x, t, cond, train=train, rngs=rngs)

  def init_params(self, key, obs_dim: int):
    x = jnp.zeros((1, self.chunk.horizon, self.action_dim), jnp.float32)
    cond = jnp.zeros((1, self.chunk.n_obs * obs_dim), jnp.float32)
    return self.net.init({"params": key}, x, jnp.zeros((1,), jnp.int32), cond)["params"]

  # --- acting -------------------------------------------------------------------------------
  def actions_from_obs(self, params, obs_history: jax.Array, key) -> jax.Array:
    """Raw observation history [B, n_obs, D] -> raw actions to execute [B, n_action, Da]."""
    obs_norm = self.normalizer.normalize("obs", obs_history)
    chunk = self.predict_chunk(params, self.condition(obs_norm), key)
    start = self.chunk.n_obs - 1  # the reference executes from the current observation step on
    chunk = chunk[:, start:start + self.chunk.n_action]
    return self.normalizer.unnormalize("action", chunk)

  def init(self, env_state) -> PolicyState:
    obs = obs_vector(env_state.obs, self.chunk.obs_keys)
    batch = obs.shape[0]
    return PolicyState(
        obs_history=jnp.repeat(obs[:, None], self.chunk.n_obs, axis=1),
        actions=jnp.zeros((batch, self.chunk.n_action, self.action_dim), jnp.float32),
        t=jnp.zeros((), jnp.int32))

  def act(self, params, pstate: PolicyState, env_state, key):
    obs = obs_vector(env_state.obs, self.chunk.obs_keys)
    # At t == 0 the history is the first observation repeated (the reference's padding).
    history = jnp.where(pstate.t == 0, jnp.repeat(obs[:, None], self.chunk.n_obs, axis=1),
                        jnp.concatenate([pstate.obs_history[:, 1:], obs[:, None]], axis=1))
    slot = pstate.t % self.chunk.n_action
    actions = jax.lax.cond(slot == 0, lambda: self.actions_from_obs(params, history, key),
                           lambda: pstate.actions)
    action = actions[:, slot]
    return PolicyState(obs_history=history, actions=actions, t=pstate.t + 1), action


class DiffusionPolicy(ChunkPolicy):
  """Diffusion Policy (Chi et al. 2023): a denoiser over action chunks, conditioned on observations."""

  kind = "diffusion"

  def __init__(self, net, normalizer, chunk, action_dim, schedule: diffusion.NoiseSchedule,
               num_inference_steps: int = 10, sampler: str = "ddim", eta: float = 0.0):
    super().__init__(net, normalizer, chunk, action_dim)
    self.schedule = schedule
    self.num_inference_steps = int(num_inference_steps)
    self.sampler = sampler
    self.eta = float(eta)
    if self.sampler not in ("ddim", "ddpm"):
      raise ValueError(f"unknown sampler {sampler!r}; use 'ddim' or 'ddpm'")
    if not 1 <= self.num_inference_steps <= schedule.num_train_timesteps:
      raise ValueError(f"num_inference_steps={num_inference_steps} must be in "
                       f"[1, num_train_timesteps={schedule.num_train_timesteps}]")

  def with_sampler(self, sampler: str, num_inference_steps: int, eta: float = 0.0):
    """The same trained policy with another sampler (evaluation-time sweeps need no retraining)."""
    return DiffusionPolicy(self.net, self.normalizer, self.chunk, self.action_dim, self.schedule,
                           num_inference_steps, sampler, eta)

  def loss(self, params, batch, key):
    """Denoising loss on one batch of normalised windows {'obs': [B,n_obs,D], 'action': [B,H,Da]}."""
    key_noise, key_t, key_drop = jax.random.split(key, 3)
    x0 = batch["action"]
    noise = jax.random.normal(key_noise, x0.shape, x0.dtype)
    t = jax.random.randint(key_t, (x0.shape[0],), 0, self.schedule.num_train_timesteps)
    x_t = diffusion.add_noise(self.schedule, x0, noise, t)
    pred = self.apply_net(params, x_t, t, self.condition(batch["obs"]), train=True, key=key_drop)
    target = diffusion.training_target(self.schedule, x0, noise, t)
    return jnp.mean(jnp.square(pred.astype(jnp.float32) - target))

  def predict_chunk(self, params, cond, key):
    shape = (cond.shape[0], self.chunk.horizon, self.action_dim)

    def denoise(x_t, t):
      return self.apply_net(params, x_t, t, cond).astype(jnp.float32)

    return diffusion.sample(denoise, self.schedule, key, shape,
                            num_inference_steps=self.num_inference_steps, method=self.sampler,
                            eta=self.eta)


class BCPolicy(ChunkPolicy):
  """Behaviour-cloning baseline: the same trunk regresses the action chunk with MSE.

  The denoiser is called with a zero "noisy" input and timestep 0, so the network, the
  observation conditioning and the chunking are exactly those of the diffusion policy.
  """

  kind = "bc"

  def _regress(self, params, cond, train=False, key=None):
    x = jnp.zeros((cond.shape[0], self.chunk.horizon, self.action_dim), jnp.float32)
    t = jnp.zeros((cond.shape[0],), jnp.int32)
    return self.apply_net(params, x, t, cond, train=train, key=key).astype(jnp.float32)

  def loss(self, params, batch, key):
    pred = self._regress(params, self.condition(batch["obs"]), train=True, key=key)
    return jnp.mean(jnp.square(pred - batch["action"]))

  def predict_chunk(self, params, cond, key):
    del key
    return self._regress(params, cond)


# --- construction and loading ------------------------------------------------------------------
def make_policy(cfg, normalizer: Normalizer, obs_dim: int, action_dim: int) -> ChunkPolicy:
  """The policy a TrainConfig describes (network factory + schedule + chunking)."""
  from dpjax import nets  # local: nets pull in flax modules only when a policy is built
  del obs_dim  # the nets infer the condition width at init
  chunk = ChunkConfig(obs_keys=tuple(cfg.obs_keys), n_obs=cfg.n_obs, n_action=cfg.n_action,
                      horizon=cfg.horizon)
  dtype = jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32
  if cfg.net == "unet1d":
    net_kw = dict(down_dims=tuple(cfg.down_dims), kernel_size=cfg.kernel_size,
                  n_groups=cfg.n_groups, diffusion_step_embed_dim=cfg.step_embed_dim,
                  cond_predict_scale=cfg.cond_predict_scale, dtype=dtype)
    if cfg.conv_impl:
      net_kw["conv_impl"] = cfg.conv_impl
  else:
    net_kw = dict(n_layer=cfg.n_layer, n_head=cfg.n_head, n_emb=cfg.n_emb,
                  causal_attn=cfg.causal_attn, p_drop_emb=cfg.p_drop_emb,
                  p_drop_attn=cfg.p_drop_attn, n_cond_tokens=cfg.n_obs, dtype=dtype)
  net = nets.make_denoiser(cfg.net, action_dim=action_dim,
                           global_cond_dim=cfg.n_obs * normalizer_dim(normalizer, "obs"),
                           horizon=cfg.horizon, **net_kw)
  if cfg.policy == "bc":
    return BCPolicy(net, normalizer, chunk, action_dim)
  if cfg.policy != "diffusion":
    raise ValueError(f"unknown policy {cfg.policy!r}; use 'diffusion' or 'bc'")
  schedule = diffusion.make_schedule(cfg.beta_schedule, cfg.num_train_timesteps,
                                     prediction_type=cfg.prediction_type,
                                     clip_sample=cfg.clip_sample)
  return DiffusionPolicy(net, normalizer, chunk, action_dim, schedule,
                         num_inference_steps=cfg.num_inference_steps, sampler=cfg.sampler,
                         eta=cfg.eta)


def normalizer_dim(normalizer: Normalizer, key: str) -> int:
  return int(np.asarray(normalizer.params[key]["scale"]).shape[-1])


def load(checkpoint_dir: str, use_ema: bool = True, step: int | None = None, **overrides):
  """Load a trained policy from a run workdir (best/ if present) or a checkpoint directory.

  Returns (policy, params, meta). `overrides` may change inference-only settings, e.g.
  sampler='ddpm', num_inference_steps=100.
  """
  from dpjax import checkpoint, config as config_lib, state as state_lib
  step, meta = checkpoint.read_meta(checkpoint_dir, step)
  cfg = config_lib.TrainConfig.from_dict(meta["config"])
  bad = sorted(set(overrides) - config_lib.RUNTIME_KEYS)
  if bad:
    raise ValueError(f"cannot override {bad} when loading a checkpoint (they shape the model)")
  cfg = cfg.replace(**overrides)
  normalizer = Normalizer.from_dict(meta["normalizer"])
  policy = make_policy(cfg, normalizer, meta["obs_dim"], meta["action_dim"])
  abstract = jax.eval_shape(lambda: state_lib.init_state(policy, cfg, jax.random.PRNGKey(0),
                                                         meta["obs_dim"]))
  _, st = checkpoint.restore_state(checkpoint_dir, abstract, step)
  return policy, (st.ema_params if use_ema else st.params), meta


def with_n_action(policy: ChunkPolicy, n_action: int) -> ChunkPolicy:
  """The same trained policy executing another number of actions per replan."""
  import copy
  new = copy.copy(policy)
  new.chunk = dataclasses.replace(policy.chunk, n_action=int(n_action))
  return new
