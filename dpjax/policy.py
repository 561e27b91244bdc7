"""Policies: the one interface shared by learned policies and experts.

Every policy is used the same way by `dpjax.rollout` (so collection and evaluation are one program):

    pstate = policy.init(env_state)                          # env_state batched over episodes
    pstate, action = policy.act(params, pstate, env_state, rng)

Learned policies read only `env_state.obs`; experts may read the privileged state too. The policy
state holds the observation history and the not-yet-executed part of the last action chunk, so
receding-horizon replanning (every `n_action` steps) happens inside the rollout's scan; with
temporal ensembling (`with_temporal_ensemble`) a chunk is planned every step instead, and the
state holds the running weighted sums of the overlapping plans.

Image-conditioned policies (an image key such as 'image' among `obs_keys`) encode each of the
last n_obs frames with one shared `ImageEncoder` (random crop when training, centre crop
otherwise); per observation step the condition is [image features..., normalised low-dim obs].
The encoder's parameters sit next to the denoiser's, params = {'net': ..., 'encoder': ...}, so
EMA, checkpoints and sharding treat them like any other parameter.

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

from dpjax import config as config_lib, diffusion
from dpjax.data.normalize import Normalizer


@dataclasses.dataclass(frozen=True)
class ChunkConfig:
  """How observations and actions are windowed (the reference's To / Ta / horizon)."""
  obs_keys: tuple[str, ...] = ("keypoints",)  # env observation keys, concatenated in this order
  n_obs: int = 2           # observation steps conditioning each prediction (reference: 2)
  n_action: int = 8        # actions executed per prediction before replanning (reference: 8)
  horizon: int = 16        # actions predicted per chunk (reference: 16)

  def __post_init__(self):
    config_lib.check_chunking(self.n_obs, self.n_action, self.horizon)


def is_image_key(key: str) -> bool:
  """Observation keys holding uint8 [H, W, 3] frames (Push-T's 'image'; 'image_<camera>')."""
  return key == "image" or key.startswith("image_")


def image_keys(keys: Sequence[str]) -> tuple[str, ...]:
  return tuple(k for k in keys if is_image_key(k))


def lowdim_keys(keys: Sequence[str]) -> tuple[str, ...]:
  return tuple(k for k in keys if not is_image_key(k))


def feature_key(key: str) -> str:
  """Batch entry holding cached encoder features of image key `key` (frozen encoder)."""
  return f"features/{key}"


def obs_vector(obs: dict[str, jax.Array], keys: Sequence[str]) -> jax.Array:
  """Concatenate the chosen observation entries along the last axis (the policy's input)."""
  missing = [k for k in keys if k not in obs]
  if missing:
    raise ValueError(f"observation keys {missing} not found; available: {sorted(obs)}")
  return jnp.concatenate([jnp.asarray(obs[k], jnp.float32) for k in keys], axis=-1)


@flax.struct.dataclass
class PolicyState:
  obs_history: jax.Array   # [B, n_obs, D] raw low-dim observations, oldest first
  actions: jax.Array       # [B, n_action, Da] raw actions of the current chunk
  t: jax.Array             # int32 scalar: control steps since reset (same for the whole batch)
  images: Any = None       # image key -> uint8 [B, n_obs, H, W, 3] history (image policies)
  ensemble: Any = None     # EnsembleState with temporal ensembling, else None


@flax.struct.dataclass
class EnsembleState:
  """Temporal ensembling's running sums over the next K = horizon - n_obs + 1 steps."""
  total: jax.Array         # [B, K, Da] weighted sum of the raw actions predicted for each step
  weight: jax.Array        # [K] sum of those weights
  count: jax.Array         # [K] predictions made so far of each step


class ChunkPolicy:
  """Base for policies that predict a normalised action chunk from an observation history.

  Subclasses implement `loss(params, batch, key)` and `predict_chunk(params, cond, key)`; this
  class provides the receding-horizon `init`/`act` used in rollouts.
  """

  kind = "chunk"

  def __init__(self, net, normalizer: Normalizer, chunk: ChunkConfig, action_dim: int,
               encoder=None, image_size: int = 0):
    self.net = net
    self.normalizer = normalizer
    self.chunk = chunk
    self.action_dim = action_dim
    self.encoder = encoder        # ImageEncoder shared by all image keys, or None
    self.image_size = int(image_size)  # side of the (uncropped) frames the encoder is fed
    self.image_keys = image_keys(chunk.obs_keys)
    # ACT's temporal ensembling coefficient m (None: off, receding horizon); with_temporal_ensemble
    self.temporal_ensemble = None
    self.lowdim_keys = lowdim_keys(chunk.obs_keys)
    if self.image_keys and encoder is None:
      raise ValueError(f"image keys {self.image_keys} need an image encoder")

  # --- conditioning -------------------------------------------------------------------------
  def condition(self, obs_norm: jax.Array, params=None, images=None, train=False,
                key=None) -> jax.Array:
    """[B, n_obs, D] normalised observations -> [B, n_obs * D'] global condition.

    Image policies also take `params` and `images`: image key -> uint8 [B, n_obs, H, W, 3]
    frames, or float [B, n_obs, F] features already encoded (the frozen encoder's cache).
    `train` picks the random crop (from `key`) over the centre crop.
    """
    parts = []
    for k in self.image_keys:
      x = images[k]
      if x.ndim == 5:
        rngs = {"crop": key} if train else None
        x = self.encoder.apply({"params": params["encoder"]}, x, train=train, rngs=rngs)
      parts.append(x.astype(jnp.float32))
    obs = jnp.concatenate(parts + [obs_norm], axis=-1) if parts else obs_norm
    return obs.reshape(obs.shape[0], -1)

  def batch_condition(self, params, batch, train=False, key=None) -> jax.Array:
    """The condition of a training batch (images or cached features next to 'obs')."""
    if not self.image_keys:
      return self.condition(batch["obs"])
    images = {k: batch[feature_key(k)] if feature_key(k) in batch else batch[k]
              for k in self.image_keys}
    return self.condition(batch["obs"], params, images, train=train, key=key)

  def net_params(self, params):
    return params["net"] if self.encoder is not None else params

  def apply_net(self, params, x, t, cond, train=False, key=None):
    rngs = {"dropout": key} if (train and key is not None) else None
    return self.net.apply({"params": self.net_params(params)}, x, t, cond, train=train, rngs=rngs)

  def obs_feature_dim(self, obs_dim: int) -> int:
    """Condition width per observation step, for `obs_dim` low-dim entries."""
    feats = self.encoder.feature_dim * len(self.image_keys) if self.encoder is not None else 0
    return obs_dim + feats

  def init_params(self, key, obs_dim: int):
    # lazy_init traces the forward pass on shapes only and runs just the initialisers: the same
    # values as `net.init` on zero inputs (bit for bit), without the forward computation. Outside
    # jit (an untrained baseline) that took 13 s instead of 25 s on 2 CPU cores, 0.5 s once the
    # draws are compiled; under jit it emits the same program (the forward pass is dead code).
    x = jax.ShapeDtypeStruct((1, self.chunk.horizon, self.action_dim), jnp.float32)
    cond = jax.ShapeDtypeStruct((1, self.chunk.n_obs * self.obs_feature_dim(obs_dim)),
                                jnp.float32)
    t = jax.ShapeDtypeStruct((1,), jnp.int32)
    if self.encoder is None:
      return self.net.lazy_init({"params": key}, x, t, cond)["params"]
    key_net, key_enc = jax.random.split(key)
    image = jax.ShapeDtypeStruct((1, self.image_size, self.image_size, 3), jnp.uint8)
    return {"net": self.net.lazy_init({"params": key_net}, x, t, cond)["params"],
            "encoder": self.encoder.lazy_init({"params": key_enc}, image)["params"]}

  def encode_images(self, params, images: jax.Array) -> jax.Array:
    """uint8 [N, H, W, 3] -> [N, F] evaluation-mode (centre-crop) features."""
    return self.encoder.apply({"params": params["encoder"]}, images, train=False)

  def _split_crop_key(self, key):
    """(key, crop key): only image policies split one off, so low-dim runs replay as before."""
    if not self.image_keys:
      return key, None
    return tuple(jax.random.split(key))

  def _noised_regression_loss(self, params, batch, key, corrupt):
    """MSE of the network's output at a corrupted action chunk: the loss of diffusion and flow
    matching, which differ only in `corrupt(x0, noise, key_t) -> (x_t, network timestep,
    target)`. One key order for both: crop (image policies), then noise, timestep, dropout."""
    key, key_crop = self._split_crop_key(key)
    key_noise, key_t, key_drop = jax.random.split(key, 3)
    x0 = batch["action"]
    noise = jax.random.normal(key_noise, x0.shape, x0.dtype)
    x_t, t, target = corrupt(x0, noise, key_t)
    cond = self.batch_condition(params, batch, train=True, key=key_crop)
    pred = self.apply_net(params, x_t, t, cond, train=True, key=key_drop)
    return jnp.mean(jnp.square(pred.astype(jnp.float32) - target))

  # --- acting -------------------------------------------------------------------------------
  def actions_from_obs(self, params, obs_history: jax.Array, key, images=None,
                       n: int | None = None) -> jax.Array:
    """Raw observation history [B, n_obs, D] (+ image histories) -> the next `n` raw actions
    (default n_action: those to execute)."""
    obs_norm = self.normalizer.normalize("obs", obs_history)
    if self.image_keys and images is None:
      raise ValueError(f"this policy is conditioned on images {self.image_keys}; pass images")
    chunk = self.predict_chunk(params, self.condition(obs_norm, params, images), key)
    start = self.chunk.n_obs - 1  # the reference executes from the current observation step on
    chunk = chunk[:, start:start + (self.chunk.n_action if n is None else n)]
    return self.normalizer.unnormalize("action", chunk)

  @property
  def future_length(self) -> int:
    """Actions a chunk holds from the current observation step on: horizon - n_obs + 1."""
    return self.chunk.horizon - self.chunk.n_obs + 1

  def _frames(self, env_state) -> dict[str, jax.Array] | None:
    if not self.image_keys:
      return None
    missing = [k for k in self.image_keys if k not in env_state.obs]
    if missing:
      raise ValueError(f"the policy needs image observations {missing} but the env gives only "
                       f"{sorted(env_state.obs)} (Push-T: make it with image_obs=True)")
    return {k: env_state.obs[k] for k in self.image_keys}

  def init(self, env_state) -> PolicyState:
    obs = obs_vector(env_state.obs, self.lowdim_keys)
    batch = obs.shape[0]
    frames = self._frames(env_state)
    images = None if frames is None else jax.tree.map(
        lambda f: jnp.repeat(f[:, None], self.chunk.n_obs, axis=1), frames)
    ensemble = None
    if self.temporal_ensemble is not None:
      k = self.future_length
      ensemble = EnsembleState(total=jnp.zeros((batch, k, self.action_dim), jnp.float32),
                               weight=jnp.zeros((k,), jnp.float32),
                               count=jnp.zeros((k,), jnp.float32))
    return PolicyState(
        obs_history=jnp.repeat(obs[:, None], self.chunk.n_obs, axis=1),
        actions=jnp.zeros((batch, self.chunk.n_action, self.action_dim), jnp.float32),
        t=jnp.zeros((), jnp.int32), images=images, ensemble=ensemble)

  def act(self, params, pstate: PolicyState, env_state, key):
    n_obs = self.chunk.n_obs

    def push(old, new):
      # At t == 0 the history is the first observation repeated (the reference's padding).
      return jnp.where(pstate.t == 0, jnp.repeat(new[:, None], n_obs, axis=1),
                       jnp.concatenate([old[:, 1:], new[:, None]], axis=1))

    history = push(pstate.obs_history, obs_vector(env_state.obs, self.lowdim_keys))
    frames = self._frames(env_state)
    images = None if frames is None else jax.tree.map(push, pstate.images, frames)
    if self.temporal_ensemble is not None:
      ensemble, action = self._ensemble_step(
          pstate.ensemble, self.actions_from_obs(params, history, key, images,
                                                 self.future_length))
      return pstate.replace(obs_history=history, t=pstate.t + 1, images=images,
                            ensemble=ensemble), action
    slot = pstate.t % self.chunk.n_action
    actions = jax.lax.cond(slot == 0, lambda: self.actions_from_obs(params, history, key, images),
                           lambda: pstate.actions)
    action = actions[:, slot]
    return PolicyState(obs_history=history, actions=actions, t=pstate.t + 1,
                       images=images), action

  def _ensemble_step(self, ens: "EnsembleState", chunk: jax.Array):
    """ACT's temporal ensembling, kept as running sums: the chunk planned now ([B, K, Da], for
    steps t .. t+K-1) joins every earlier chunk's prediction of those steps with weight
    exp(-m * i), i = how many predictions of that step came before it (so the oldest has weight
    1: m > 0 favours older plans, m < 0 newer ones, m = 0 averages); the action executed is the
    weighted mean for step t, and the sums shift one step on. The weights depend only on the
    step, the same for every episode of the batch."""
    m = jnp.float32(self.temporal_ensemble)
    w = jnp.exp(-m * ens.count)
    total = ens.total + w[None, :, None] * chunk
    weight = ens.weight + w
    action = total[:, 0] / weight[0]
    def shift(x, axis):  # on to step t + 1: drop step t, an empty slot for step t + K
      x = jnp.moveaxis(x, axis, 0)
      return jnp.moveaxis(jnp.concatenate([x[1:], jnp.zeros_like(x[:1])]), 0, axis)
    return EnsembleState(total=shift(total, 1), weight=shift(weight, 0),
                         count=shift(ens.count + 1.0, 0)), action


class DiffusionPolicy(ChunkPolicy):
  """Diffusion Policy (Chi et al. 2023): a denoiser over action chunks, conditioned on observations."""

  kind = "diffusion"
  SAMPLERS = diffusion.METHODS              # what `with_sampler` and `dpjax.sweep` accept
  TIMESTEP_SPACINGS = diffusion.TIMESTEP_SPACINGS

  def __init__(self, net, normalizer, chunk, action_dim, schedule: diffusion.NoiseSchedule,
               num_inference_steps: int = 10, sampler: str = "ddim", eta: float = 0.0,
               encoder=None, image_size: int = 0, timestep_spacing: str = "leading"):
    super().__init__(net, normalizer, chunk, action_dim, encoder, image_size)
    self.schedule = schedule
    self.num_inference_steps = int(num_inference_steps)
    self.sampler = sampler
    self.eta = float(eta)
    self.timestep_spacing = timestep_spacing
    if self.sampler not in self.SAMPLERS:
      raise ValueError(f"unknown sampler {sampler!r} for a diffusion policy; use one of "
                       f"{', '.join(self.SAMPLERS)}")
    if not 1 <= self.num_inference_steps <= schedule.num_train_timesteps:
      raise ValueError(f"num_inference_steps={num_inference_steps} must be in "
                       f"[1, num_train_timesteps={schedule.num_train_timesteps}]")
    diffusion.check_timestep_spacing(timestep_spacing)

  @property
  def max_inference_steps(self) -> int:
    return self.schedule.num_train_timesteps

  def with_sampler(self, sampler: str, num_inference_steps: int, eta: float = 0.0,
                   timestep_spacing: str | None = None):
    """The same trained policy with another sampler (evaluation-time sweeps need no retraining);
    `timestep_spacing` None keeps this policy's."""
    spacing = self.timestep_spacing if timestep_spacing is None else timestep_spacing
    return DiffusionPolicy(self.net, self.normalizer, self.chunk, self.action_dim, self.schedule,
                           num_inference_steps, sampler, eta, self.encoder, self.image_size,
                           timestep_spacing=spacing)

  def loss(self, params, batch, key):
    """Denoising loss on one batch of normalised windows {'obs': [B,n_obs,D], 'action': [B,H,Da]}."""
    def corrupt(x0, noise, key_t):
      t = jax.random.randint(key_t, (x0.shape[0],), 0, self.schedule.num_train_timesteps)
      return (diffusion.add_noise(self.schedule, x0, noise, t), t,
              diffusion.training_target(self.schedule, x0, noise, t))

    return self._noised_regression_loss(params, batch, key, corrupt)

  def predict_chunk(self, params, cond, key):
    shape = (cond.shape[0], self.chunk.horizon, self.action_dim)

    def denoise(x_t, t):
      return self.apply_net(params, x_t, t, cond).astype(jnp.float32)

    return diffusion.sample(denoise, self.schedule, key, shape,
                            num_inference_steps=self.num_inference_steps, method=self.sampler,
                            eta=self.eta, timestep_spacing=self.timestep_spacing)


class FlowPolicy(ChunkPolicy):
  """Flow matching over action chunks (the pi0 objective, `dpjax.diffusion.flow`): the same
  denoiser regresses the velocity noise - x0 at x_t = (1 - t) x0 + t noise, and acting integrates
  it from noise in `num_inference_steps` Euler (or midpoint) steps. The network, conditioning and
  chunking are the diffusion policy's; only the objective and the sampler differ, so the two
  compare 1:1."""

  kind = "flow"
  SAMPLERS = diffusion.flow.METHODS
  TIMESTEP_SPACINGS = ("uniform",)          # steps of 1/n from t = 1
  max_inference_steps = None                # continuous time: any number of steps
  eta = 0.0                                 # deterministic given the initial noise
  timestep_spacing = "uniform"

  def __init__(self, net, normalizer, chunk, action_dim, num_inference_steps: int = 10,
               sampler: str = "euler", time_dist: str = "uniform", clip_sample: bool = True,
               encoder=None, image_size: int = 0):
    super().__init__(net, normalizer, chunk, action_dim, encoder, image_size)
    self.num_inference_steps = int(num_inference_steps)
    self.sampler = sampler
    self.time_dist = time_dist
    self.clip_sample = bool(clip_sample)
    if sampler not in self.SAMPLERS:
      raise ValueError(f"unknown sampler {sampler!r} for a flow policy; use one of "
                       f"{', '.join(self.SAMPLERS)}")
    if self.num_inference_steps < 1:
      raise ValueError(f"num_inference_steps={num_inference_steps} must be >= 1")
    diffusion.flow.check_time_dist(time_dist)

  def with_sampler(self, sampler: str, num_inference_steps: int, eta: float = 0.0,
                   timestep_spacing: str | None = None):
    """The same trained policy with another sampler or number of steps (`eta` 0 and a 'uniform'
    spacing are accepted for the diffusion policy's signature; nothing else is)."""
    if eta:
      raise ValueError(f"eta={eta}: a flow policy's samplers are deterministic")
    if timestep_spacing not in (None, *self.TIMESTEP_SPACINGS):
      raise ValueError(f"timestep spacing {timestep_spacing!r}: a flow policy steps uniformly")
    return FlowPolicy(self.net, self.normalizer, self.chunk, self.action_dim, num_inference_steps,
                      sampler, self.time_dist, self.clip_sample, self.encoder, self.image_size)

  def loss(self, params, batch, key):
    """Velocity MSE on one batch of normalised windows {'obs': [B,n_obs,D], 'action': [B,H,Da]}."""
    def corrupt(x0, noise, key_t):
      t = diffusion.flow.sample_time(key_t, x0.shape[0], self.time_dist)
      return (diffusion.flow.interpolate(x0, noise, t), diffusion.flow.network_time(t),
              diffusion.flow.velocity_target(x0, noise))

    return self._noised_regression_loss(params, batch, key, corrupt)

  def predict_chunk(self, params, cond, key):
    shape = (cond.shape[0], self.chunk.horizon, self.action_dim)

    def velocity(x_t, t):
      return self.apply_net(params, x_t, diffusion.flow.network_time(t), cond).astype(jnp.float32)

    return diffusion.flow.sample(velocity, key, shape, num_inference_steps=self.num_inference_steps,
                                 method=self.sampler, clip=1.0 if self.clip_sample else None)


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
    key, key_crop = self._split_crop_key(key)
    cond = self.batch_condition(params, batch, train=True, key=key_crop)
    pred = self._regress(params, cond, train=True, key=key)
    return jnp.mean(jnp.square(pred - batch["action"]))

  def predict_chunk(self, params, cond, key):
    del key
    return self._regress(params, cond)


# --- construction and loading ------------------------------------------------------------------
def make_policy(cfg, normalizer: Normalizer, obs_dim: int, action_dim: int) -> ChunkPolicy:
  """The policy a TrainConfig describes (network factory + schedule + chunking)."""
  from dpjax import nets  # local: nets pull in flax modules only when a policy is built
  chunk = ChunkConfig(obs_keys=tuple(cfg.obs_keys), n_obs=cfg.n_obs, n_action=cfg.n_action,
                      horizon=cfg.horizon)
  config_lib.check_sampling(cfg)
  encoder, image_size = make_encoder(cfg)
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
                           global_cond_dim=cfg.n_obs * (normalizer_dim(normalizer, "obs") + (
                               encoder.feature_dim * len(image_keys(cfg.obs_keys))
                               if encoder is not None else 0)),
                           horizon=cfg.horizon, **net_kw)
  del obs_dim  # the nets infer the condition width at init
  if cfg.policy == "bc":
    return BCPolicy(net, normalizer, chunk, action_dim, encoder, image_size)
  if cfg.policy == "flow":
    return FlowPolicy(net, normalizer, chunk, action_dim, cfg.num_inference_steps,
                      cfg.sampler or FlowPolicy.SAMPLERS[0], cfg.flow_time_dist, cfg.clip_sample,
                      encoder, image_size)
  if cfg.policy != "diffusion":
    raise ValueError(f"unknown policy {cfg.policy!r}; use one of "
                     f"{', '.join(config_lib.CHOICES['policy'])}")
  schedule = diffusion.make_schedule(cfg.beta_schedule, cfg.num_train_timesteps,
                                     prediction_type=cfg.prediction_type,
                                     clip_sample=cfg.clip_sample)
  return DiffusionPolicy(net, normalizer, chunk, action_dim, schedule,
                         num_inference_steps=cfg.num_inference_steps,
                         sampler=cfg.sampler or DiffusionPolicy.SAMPLERS[0], eta=cfg.eta,
                         encoder=encoder, image_size=image_size,
                         timestep_spacing=cfg.timestep_spacing)


def make_encoder(cfg):
  """(ImageEncoder, image side) for a config with image obs keys, else (None, 0)."""
  keys = image_keys(cfg.obs_keys)
  if not keys:
    return None, 0
  from dpjax.nets import vision
  if not lowdim_keys(cfg.obs_keys):
    raise ValueError(f"--obs_keys={','.join(cfg.obs_keys)}: image policies also need a low-dim "
                     f"key (e.g. agent_pos)")
  if cfg.crop_size < 0 or cfg.crop_size > cfg.render_size:
    raise ValueError(f"--crop_size={cfg.crop_size} does not fit --render_size={cfg.render_size} "
                     f"images (0 disables cropping)")
  if len(cfg.encoder_widths) != 4 or any(w % vision.GN_CHANNELS_PER_GROUP
                                         for w in cfg.encoder_widths):
    raise ValueError(f"--encoder_widths={cfg.encoder_widths}: need 4 stage widths, multiples of "
                     f"{vision.GN_CHANNELS_PER_GROUP} (GroupNorm groups of 16 channels)")
  if cfg.pretrained_encoder and tuple(cfg.encoder_widths) != vision.STAGE_WIDTHS:
    raise ValueError(f"--pretrained_encoder loads torchvision's ResNet-18: needs "
                     f"--encoder_widths={','.join(map(str, vision.STAGE_WIDTHS))}")
  encoder = vision.ImageEncoder(feature_dim=cfg.encoder_feature_dim, num_kp=cfg.encoder_num_kp,
                                crop_size=cfg.crop_size or None,
                                widths=tuple(cfg.encoder_widths))
  return encoder, int(cfg.render_size)


def normalizer_dim(normalizer: Normalizer, key: str) -> int:
  return int(np.asarray(normalizer.params[key]["scale"]).shape[-1])


def load(checkpoint_dir: str, use_ema: bool = True, step: int | None = None, **overrides):
  """Load a trained policy from a run workdir (best/ if present) or a checkpoint directory.

  Returns (policy, params, meta). `overrides` may change inference-only settings, e.g.
  sampler='ddpm', num_inference_steps=100, timestep_spacing='trailing'. A checkpoint saved before
  a config field existed loads with that field's default (timestep_spacing: 'leading').
  """
  from dpjax import checkpoint, state as state_lib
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


def with_temporal_ensemble(policy: ChunkPolicy, coef: float | None) -> ChunkPolicy:
  """The same trained policy with ACT's temporal ensembling (Zhao et al. 2023, who use 0.01;
  LeRobot's `temporal_ensemble_coeff`): a chunk is planned at EVERY control step and the action
  executed is the exp(-coef * i)-weighted mean of all the chunks' predictions of that step
  (i = 0 the oldest), over each chunk's horizon - n_obs + 1 actions from its current step on.
  n_action plays no part. None turns it off (receding horizon)."""
  import copy
  import math
  if coef is not None and not math.isfinite(float(coef)):
    raise ValueError(f"temporal ensembling coefficient must be a finite number, got {coef}")
  # The newest of K plans weighs exp(-coef * (K - 1)): past float32's range for a very negative
  # coefficient, where the newest plan alone counts anyway (n_action=1 does that).
  if coef is not None and -float(coef) * (policy.future_length - 1) > 80.0:
    raise ValueError(f"temporal ensembling coefficient {coef} overflows float32 weights over "
                     f"{policy.future_length} plans; use a coefficient >= "
                     f"{-80.0 / max(policy.future_length - 1, 1):.3g} (or --n_action=1 for the "
                     f"newest plan alone)")
  new = copy.copy(policy)
  new.temporal_ensemble = None if coef is None else float(coef)
  return new
