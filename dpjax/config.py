"""The training configuration: one flat dataclass, one absl flag per field.

Flat on purpose: a flagfile, an ablation grid axis and a checkpoint's stored config all name the
same keys (`--horizon=16`, `horizon=8,16`, `config['horizon']`).
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

from absl import flags


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  # --- run -----------------------------------------------------------------------------------
  workdir: str = ""                 # run directory: checkpoints, metrics.jsonl, config.json
  dataset: str = ""                 # dpjax.collect output, a LeRobot dataset, a zarr buffer or
                                    # a robomimic .hdf5 file
  dataset_keys: str = ""            # rename a LeRobot/zarr/robomimic dataset's keys:
                                    # SRC=DPJAX_KEY,... (observation.environment_state=obs/keypoints)
  dataset_filter: str = ""          # robomimic filter key: train on the demos of mask/<name>
  seed: int = 0                     # fixes init, data order, noise, evaluation episodes
  seeds: tuple[int, ...] = ()       # train these seeds as one vmapped program into
                                    # WORKDIR/seed_<s> (dpjax/seeds.py); () = just --seed
  lrs: tuple[float, ...] = ()       # and/or these peak learning rates, into WORKDIR/lr_<lr>
                                    # (with --seeds: lr_<lr>_seed_<s>); () = just --lr
  # --- policy --------------------------------------------------------------------------------
  policy: str = "diffusion"         # "diffusion" | "flow" (flow matching, pi0's objective,
                                    # ODE sampling) | "bc" (MSE regression; all one trunk)
  obs_keys: tuple = ("keypoints",)  # observation entries concatenated as the condition
  n_obs: int = 2                    # observation steps per prediction (reference To = 2)
  n_action: int = 8                 # executed actions per prediction (reference Ta = 8)
  horizon: int = 16                 # predicted actions per chunk (reference 16)
  obs_norm: str = "limits"          # "limits" (min-max to [-1,1]) | "gaussian"
  # --- image observations (an obs key 'image' / 'image_<camera>', e.g. --obs_keys=image,agent_pos)
  render_size: int = 96             # side of the frames rendered from dataset/env states
  crop_size: int = 84               # random crop when training, centre crop otherwise (0 = none)
  encoder_widths: tuple = (64, 128, 256, 512)  # ResNet-18/GN stage widths (torchvision's)
  encoder_feature_dim: int = 64     # encoder output features per frame (reference 64)
  encoder_num_kp: int = 32          # spatial-softmax keypoints (reference 32)
  encoder_lr_scale: float = 1.0     # encoder learning rate = lr * this (one encoder, all cameras)
  pretrained_encoder: str = ""      # torchvision resnet18 state_dict .npz to start the trunk from
  freeze_encoder: bool = False      # fixed encoder: train on its centre-crop features, cached
                                    # once per dataset frame (no crop augmentation then)
  # --- network -------------------------------------------------------------------------------
  net: str = "unet1d"               # "unet1d" | "transformer"
  down_dims: tuple = (256, 512, 1024)  # U-Net channels per level (reference)
  kernel_size: int = 5              # U-Net conv kernel (reference 5)
  n_groups: int = 8                 # GroupNorm groups (reference 8)
  step_embed_dim: int = 256         # diffusion step embedding width (reference 256)
  cond_predict_scale: bool = True   # FiLM scale + bias (True) or bias only
  n_layer: int = 8                  # transformer layers
  n_head: int = 4                   # transformer heads
  n_emb: int = 256                  # transformer width
  causal_attn: bool = True          # transformer causal self-attention over action tokens
  p_drop_emb: float = 0.0           # transformer embedding dropout
  p_drop_attn: float = 0.3          # transformer attention dropout
  dtype: str = "float32"            # compute dtype: "float32" | "bfloat16" (params stay fp32)
  conv_impl: str = ""               # U-Net conv lowering ("" = the measured default; see nets)
  # --- diffusion -----------------------------------------------------------------------------
  beta_schedule: str = "squaredcos_cap_v2"  # "linear" | "scaled_linear" | "squaredcos_cap_v2"
  num_train_timesteps: int = 100    # DDPM training steps (reference 100)
  prediction_type: str = "epsilon"  # "epsilon" | "sample" | "v_prediction"
  clip_sample: bool = True          # clip predicted x0 to [-1, 1] while sampling
  sampler: str = ""                 # inference sampler: "ddim" | "ddpm" (diffusion), "euler" |
                                    # "midpoint" (flow; 2 calls a step); "" = the policy's first
                                    # (ddim, euler)
  num_inference_steps: int = 10     # denoising (flow: ODE) steps at inference (reference
                                    # DDIM 10)
  flow_time_dist: str = "uniform"   # flow training times t in [0, 1]: "uniform" | "beta" (pi0's
                                    # 0.001 + 0.999 Beta(1.5, 1), more weight near the noise)
  eta: float = 0.0                  # DDIM eta (0 = deterministic)
  timestep_spacing: str = "leading"  # inference timestep spacing: "leading" (reference) |
                                     # "trailing" (starts at T-1; better at 1-4 steps) | "linspace"
  # --- optimisation --------------------------------------------------------------------------
  batch_size: int = 256             # global batch (split over devices)
  num_steps: int = 10_000           # optimisation steps
  lr: float = 1e-4                  # peak AdamW learning rate
  b1: float = 0.95                  # AdamW beta1
  b2: float = 0.999                 # AdamW beta2
  weight_decay: float = 1e-6        # AdamW decoupled weight decay
  warmup_steps: int = 500           # linear warm-up steps
  lr_schedule: str = "cosine"       # "cosine" | "constant" after warm-up
  grad_clip_norm: float = 1.0       # global gradient-norm clip (0 disables)
  ema: str = "warmup"               # "warmup" (reference power schedule) | "fixed" | "off"
  ema_power: float = 0.75           # warm-up EMA power
  ema_max_decay: float = 0.9999     # warm-up EMA cap
  ema_decay: float = 0.995          # fixed EMA decay
  # --- data ----------------------------------------------------------------------------------
  val_ratio: float = 0.02           # fraction of episodes held out for validation
  max_train_episodes: int = 0       # use at most this many training episodes (0 = all)
  # --- logging, checkpoints, validation, evaluation ------------------------------------------
  log_every: int = 100              # console + metrics.jsonl every N steps
  ckpt_every: int = 1000            # checkpoint every N steps (and at the end)
  keep_ckpts: int = 3               # last N checkpoints kept for resuming
  time_limit: float = 0.0           # seconds of training, then checkpoint and stop; rerun resumes
                                    # (0 = none; SIGTERM, e.g. from a scheduler, and the
                                    # first Ctrl-C do the same)
  val_every: int = 1000             # validation (denoising loss, sampled-chunk MSE) every N steps
  val_batches: int = 4              # validation batches per validation
  eval_env: str = ""                # env for periodic batched evaluation ("" = none)
  eval_every: int = 0               # evaluate in the env every N steps (0 = only at the end)
  eval_episodes: int = 50           # episodes per evaluation
  eval_steps: int = 0               # control steps per evaluation episode (0 = env default)
  eval_videos: int = 0              # mp4s of the first N episodes of each evaluation, in
                                    # WORKDIR/videos/step_S (needs PyAV: pip install
                                    # 'dpjax[video]'; 0 = none)
  # --- profiling -----------------------------------------------------------------------------
  profile_steps: int = 0            # trace this many training steps into WORKDIR/profile
                                    # (XProf + Perfetto; summary: python -m dpjax.profiling
                                    # WORKDIR/profile; 0 = none)
  profile_start: int = 10           # steps this process trains before the trace starts (so
                                    # that compilation stays out of it)
  # --- devices -------------------------------------------------------------------------------
  num_devices: int = 0              # devices to train on (0 = all local/global devices)
  coordinator_address: str = ""     # multi-host: jax.distributed coordinator host:port
  num_processes: int = 1            # multi-host: number of processes
  process_id: int = 0               # multi-host: this process's index

  def to_dict(self) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
      raise ValueError(f"unknown config keys {unknown}")
    kw = {}
    for k, v in d.items():
      default = names[k].default
      kw[k] = tuple(_element_type(names[k])(x) for x in v) if isinstance(default, tuple) else v
    return cls(**kw)

  def replace(self, **kw) -> "TrainConfig":
    return dataclasses.replace(self, **kw)

  def check(self) -> "TrainConfig":
    """Raise ValueError naming the flag for a value no run can use; returns self.

    Covers the chunking, the optimiser and the training loop. The network and sampler check
    their own arguments where they are built (`dpjax.nets`, `dpjax.diffusion`), so those
    messages stay in one place; this runs before any data is read, so a bad flag costs nothing.
    """
    check_chunking(self.n_obs, self.n_action, self.horizon)
    check_sampling(self)
    for name, low in _INT_RANGES:
      v = getattr(self, name)
      if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"--{name}={v!r} must be an integer >= {low}")
    checks = [(f"--{name}={getattr(self, name)!r}", name, getattr(self, name))
              for name in _FLOAT_RANGES]
    checks += [(f"--lrs: {v!r}", "lr", v) for v in self.lrs]  # each rate as --lr's
    for flag, name, v in checks:
      ok, what = _FLOAT_RANGES[name]
      if isinstance(v, bool) or not isinstance(v, (int, float)) or not ok(v):
        raise ValueError(f"{flag} must be {what}")
    if self.eval_videos and not self.eval_env:
      raise ValueError(f"--eval_videos={self.eval_videos} records videos of the in-loop "
                       "evaluation: pass --eval_env too")
    return self


def check_chunking(n_obs: int, n_action: int, horizon: int) -> None:
  """The reference's To / Ta / horizon relation: the executed actions fit in the chunk."""
  for name, v in (("n_obs", n_obs), ("n_action", n_action), ("horizon", horizon)):
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
      raise ValueError(f"--{name}={v!r} must be an integer >= 1")
  if n_obs - 1 + n_action > horizon:
    raise ValueError(
        f"horizon {horizon} is too short: executing n_action={n_action} actions after "
        f"n_obs={n_obs} observation steps needs horizon >= n_obs - 1 + n_action = "
        f"{n_obs - 1 + n_action}")


# Settings of the diffusion process that a flow policy has no use for, with their defaults.
_DIFFUSION_ONLY = (("beta_schedule", "squaredcos_cap_v2"), ("num_train_timesteps", 100),
                   ("prediction_type", "epsilon"), ("eta", 0.0), ("timestep_spacing", "leading"))
# The policies' SAMPLERS (dpjax.policy), named here so that reading a config needs no jax.
_SAMPLERS = {"diffusion": ("ddim", "ddpm"), "flow": ("euler", "midpoint")}


def check_sampling(cfg) -> None:
  """The sampler fits the policy, and a flow policy is not given diffusion settings it would
  ignore. `policy.make_policy` checks this too, so a checkpoint loaded with an inference override
  (`dpjax.eval --timestep_spacing=...`) is held to it as well."""
  samplers = _SAMPLERS.get(cfg.policy)
  if samplers and cfg.sampler and cfg.sampler not in samplers:
    raise ValueError(f"--sampler={cfg.sampler} does not sample a {cfg.policy} policy; use "
                     f"{' or '.join(samplers)}")
  if cfg.policy != "flow":
    return
  for name, default in _DIFFUSION_ONLY:
    if getattr(cfg, name) != default:
      raise ValueError(f"--{name}={getattr(cfg, name)} is a diffusion setting that --policy=flow "
                       f"would ignore (flow matching has no noise schedule; it takes "
                       f"--num_inference_steps steps of --sampler=euler|midpoint and "
                       f"--flow_time_dist)")


# (field, least value) of the integer loop settings; 0 means "off" where the field says so.
_INT_RANGES = (
    ("batch_size", 1), ("num_steps", 1), ("log_every", 1), ("ckpt_every", 1), ("keep_ckpts", 1),
    ("val_batches", 1), ("eval_episodes", 1), ("warmup_steps", 0), ("val_every", 0),
    ("eval_every", 0), ("eval_steps", 0), ("eval_videos", 0), ("max_train_episodes", 0),
    ("num_devices", 0),
    ("profile_steps", 0), ("profile_start", 1),
)
_INF = float("inf")
_FLOAT_RANGES = {  # field: (test, what the message asks for); NaN fails every test
    "lr": (lambda v: 0 < v < _INF, "a finite number > 0"),
    "b1": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "b2": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "weight_decay": (lambda v: 0 <= v < _INF, "a finite number >= 0"),
    "grad_clip_norm": (lambda v: 0 <= v < _INF, "a finite number >= 0 (0 disables clipping)"),
    "ema_power": (lambda v: 0 < v < _INF, "a finite number > 0"),
    "ema_max_decay": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "ema_decay": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    "val_ratio": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "encoder_lr_scale": (lambda v: 0 <= v < _INF, "a finite number >= 0 (0 freezes the encoder)"),
    "eta": (lambda v: 0 <= v <= 1, "in [0, 1] (0 = deterministic DDIM)"),
    "time_limit": (lambda v: 0 <= v < _INF, "a finite number >= 0 (0 = none)"),
}


# Flags that a run may change without invalidating a checkpoint (they do not shape the state).
RUNTIME_KEYS = frozenset({
    "workdir", "seeds", "lrs", "dataset", "dataset_keys", "dataset_filter", "pretrained_encoder", "num_steps", "log_every", "ckpt_every", "keep_ckpts", "time_limit",
    "val_every",
    "val_batches", "eval_env", "eval_every", "eval_episodes", "eval_steps", "eval_videos",
    "sampler",
    "profile_steps", "profile_start",
    "num_inference_steps", "eta", "timestep_spacing", "conv_impl", "dtype", "num_devices", "coordinator_address", "num_processes", "process_id",
})

CHOICES = {
    "policy": ("diffusion", "flow", "bc"), "net": ("unet1d", "transformer"),
    "obs_norm": ("limits", "gaussian"), "dtype": ("float32", "bfloat16"),
    "beta_schedule": ("linear", "scaled_linear", "squaredcos_cap_v2"),
    "prediction_type": ("epsilon", "sample", "v_prediction"),
    "sampler": ("", "ddim", "ddpm", "euler", "midpoint"), "flow_time_dist": ("uniform", "beta"),
    "timestep_spacing": ("leading", "trailing", "linspace"),
    "lr_schedule": ("cosine", "constant"), "ema": ("warmup", "fixed", "off"),
}


def _field_help() -> dict[str, str]:
  """Each field's trailing comment in this file is its flag's help text (one source of truth),
  with the comment-only lines below it that start in the same column (its continuation)."""
  import inspect
  import re
  src = inspect.getsource(TrainConfig)
  out = {}
  name, column = None, -1
  for line in src.splitlines():
    m = re.match(r"\s+(\w+): [^=]+=.*?(#\s*)(.*)$", line)
    if m:
      name, column = m.group(1), m.start(2)
      out[name] = m.group(3)
    elif name and line.find("#") == column and not line[:column].strip():
      out[name] += " " + line[column + 1:].strip()
    else:
      name = None
  return out


def define_flags(flag_values=flags.FLAGS):
  """One absl flag per TrainConfig field, with its default and documented meaning.

  Once per FlagValues: `python -m dpjax.train` loads train.py twice, as __main__ and as
  dpjax.train (which dpjax.seeds imports), and both define the flags."""
  if all(f.name in flag_values for f in dataclasses.fields(TrainConfig)):
    return
  helps = _field_help()
  for f in dataclasses.fields(TrainConfig):
    name, default, text = f.name, f.default, helps.get(f.name, f.name)
    if name in CHOICES:
      flags.DEFINE_enum(name, default, CHOICES[name], text, flag_values=flag_values)
    elif isinstance(default, bool):
      flags.DEFINE_bool(name, default, text, flag_values=flag_values)
    elif isinstance(default, int):
      flags.DEFINE_integer(name, default, text, flag_values=flag_values)
    elif isinstance(default, float):
      flags.DEFINE_float(name, default, text, flag_values=flag_values)
    elif isinstance(default, tuple):
      flags.DEFINE_list(name, [str(x) for x in default], text, flag_values=flag_values)
    else:
      flags.DEFINE_string(name, default, text, flag_values=flag_values)


def _element_type(f: dataclasses.Field) -> type:
  """Element type of a tuple field (its annotation, e.g. 'tuple[int, ...]', when it is empty)."""
  if f.default:
    return type(f.default[0])
  ann = str(f.type)
  return next((t for t in (int, float) if f"[{t.__name__}" in ann), str)


def config_from_flags(flag_values=flags.FLAGS) -> TrainConfig:
  kw = {}
  for f in dataclasses.fields(TrainConfig):
    v = flag_values[f.name].value
    if isinstance(f.default, tuple):
      cast = _element_type(f)
      try:
        v = tuple(cast(x) for x in v)
      except ValueError as e:
        raise ValueError(f"--{f.name}: cannot parse {v} as a list of {cast.__name__}") from e
    kw[f.name] = v
  return TrainConfig(**kw)


def check_compatible(stored: dict[str, Any], cfg: TrainConfig, where: str):
  """A resumed/loaded checkpoint must have been written by the same model configuration."""
  now = cfg.to_dict()
  diffs = [f"{k}: checkpoint {stored[k]!r} vs now {now[k]!r}" for k in sorted(now)
           if k not in RUNTIME_KEYS and k in stored and stored[k] != now[k]]
  if diffs:
    raise ValueError(f"checkpoint {where} was written with another configuration:\n  "
                     + "\n  ".join(diffs)
                     + "\nuse another --workdir, or the checkpoint's own settings")


def dumps(cfg: TrainConfig) -> str:
  return json.dumps(cfg.to_dict(), indent=1, sort_keys=True)


def quiet_libraries():
  """CLI console hygiene: Orbax and friends log every checkpoint step at INFO through absl."""
  from absl import logging
  logging.set_verbosity(logging.WARNING)
