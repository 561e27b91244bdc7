"""Noise schedules and the forward (noising) process of DDPM-style diffusion.

Conventions follow the diffusers ``DDPMScheduler`` / ``DDIMScheduler`` used by
the reference Diffusion Policy code, so that a policy trained here reads the
same targets and timesteps as one trained there:

* ``alphas_cumprod[t]`` is abar_t, t in [0, T); timestep 0 is the least noisy.
* ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps``.
* ``v = sqrt(abar_t) eps - sqrt(1 - abar_t) x0`` (Salimans & Ho 2022).
"""

from __future__ import annotations

import math
from typing import Tuple

import flax.struct
import jax.numpy as jnp
import numpy as np

SCHEDULE_NAMES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")

# Cap of the cosine schedule: without it the last beta is 1 and abar_T == 0,
# which makes epsilon -> x0 reconstruction divide by zero.
_COSINE_MAX_BETA = 0.999
_COSINE_OFFSET = 0.008


@flax.struct.dataclass
class NoiseSchedule:
    """Discrete diffusion schedule (a pytree: arrays are leaves, config static).

    Attributes:
      betas: float32 [T], per-step noise variances beta_t.
      alphas: float32 [T], 1 - beta_t.
      alphas_cumprod: float32 [T], abar_t = prod_{s<=t} alpha_s.
      log_alphas_cumprod: float32 [T], log abar_t (computed in float64).
        Differences such as 1 - abar_t and 1 - abar_t / abar_p are taken as
        -expm1(log ...), which keeps full float32 relative precision near
        t = 0 where float32 abar_t ~ 1 would lose ~3 digits to cancellation.
      num_train_timesteps: T.
      prediction_type: what the denoiser predicts: 'epsilon', 'sample' (x0)
        or 'v_prediction'.
      clip_sample: whether samplers clip the predicted x0.
      clip_sample_range: clip predicted x0 to [-range, range].
      beta_schedule: name the schedule was built from (informational).
    """

    betas: jnp.ndarray
    alphas: jnp.ndarray
    alphas_cumprod: jnp.ndarray
    log_alphas_cumprod: jnp.ndarray
    num_train_timesteps: int = flax.struct.field(pytree_node=False, default=100)
    prediction_type: str = flax.struct.field(pytree_node=False, default="epsilon")
    clip_sample: bool = flax.struct.field(pytree_node=False, default=True)
    clip_sample_range: float = flax.struct.field(pytree_node=False, default=1.0)
    beta_schedule: str = flax.struct.field(
        pytree_node=False, default="squaredcos_cap_v2"
    )


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _cosine_alpha_bar(s: np.ndarray) -> np.ndarray:
    """Nichol & Dhariwal (2021) abar(s) for continuous s in [0, 1]."""
    return np.cos((s + _COSINE_OFFSET) / (1.0 + _COSINE_OFFSET) * math.pi / 2) ** 2


def make_betas(
    name: str,
    num_train_timesteps: int,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
) -> np.ndarray:
    """Returns the float64 numpy betas [T] of a named schedule.

    Computed in float64 on the host (the schedule is a constant of the model),
    then cast once by ``make_schedule``; this keeps abar_t accurate near
    t = T where the cumulative product is tiny.

    Raises:
      ValueError: unknown name, non-positive/non-integer count, or betas
        outside (0, 1).
    """
    if not _is_int(num_train_timesteps) or num_train_timesteps < 1:
        raise ValueError(
            f"num_train_timesteps must be a positive int, got {num_train_timesteps!r}"
        )
    T = int(num_train_timesteps)
    if name in ("linear", "scaled_linear"):
        if not (0.0 < beta_start <= beta_end < 1.0):
            raise ValueError(
                "need 0 < beta_start <= beta_end < 1, got "
                f"beta_start={beta_start!r}, beta_end={beta_end!r}"
            )
        if name == "linear":
            return np.linspace(beta_start, beta_end, T, dtype=np.float64)
        # "scaled_linear" (latent-diffusion): linear in sqrt(beta).
        return (
            np.linspace(math.sqrt(beta_start), math.sqrt(beta_end), T, dtype=np.float64)
            ** 2
        )
    if name == "squaredcos_cap_v2":
        s = np.arange(T + 1, dtype=np.float64) / T
        abar = _cosine_alpha_bar(s)
        return np.minimum(1.0 - abar[1:] / abar[:-1], _COSINE_MAX_BETA)
    raise ValueError(f"unknown beta schedule {name!r}; expected one of {SCHEDULE_NAMES}")


def make_schedule(
    name: str = "squaredcos_cap_v2",
    num_train_timesteps: int = 100,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    prediction_type: str = "epsilon",
    clip_sample: bool = True,
    clip_sample_range: float = 1.0,
) -> NoiseSchedule:
    """Builds a ``NoiseSchedule``.

    Args:
      name: 'linear', 'scaled_linear' or 'squaredcos_cap_v2'.
      num_train_timesteps: T >= 1.
      beta_start, beta_end: endpoints for the linear-type schedules (ignored
        by the cosine schedule).
      prediction_type: 'epsilon', 'sample' or 'v_prediction'.
      clip_sample: clip predicted x0 in the samplers.
      clip_sample_range: positive clip bound.

    Raises:
      ValueError: on any invalid argument.
    """
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(
            f"unknown prediction_type {prediction_type!r}; expected one of {PREDICTION_TYPES}"
        )
    if not (clip_sample_range > 0):
        raise ValueError(f"clip_sample_range must be > 0, got {clip_sample_range!r}")
    betas = make_betas(name, num_train_timesteps, beta_start, beta_end)
    alphas = 1.0 - betas
    alphas_cumprod = np.cumprod(alphas)
    return NoiseSchedule(
        betas=jnp.asarray(betas, jnp.float32),
        alphas=jnp.asarray(alphas, jnp.float32),
        alphas_cumprod=jnp.asarray(alphas_cumprod, jnp.float32),
        log_alphas_cumprod=jnp.asarray(np.cumsum(np.log1p(-betas)), jnp.float32),
        num_train_timesteps=int(num_train_timesteps),
        prediction_type=prediction_type,
        clip_sample=bool(clip_sample),
        clip_sample_range=float(clip_sample_range),
        beta_schedule=name,
    )


def _check_t(t: jnp.ndarray, x: jnp.ndarray, what: str = "t") -> None:
    """Shape/dtype checks at trace time (values cannot be checked under jit)."""
    if not jnp.issubdtype(jnp.asarray(t).dtype, jnp.integer):
        raise ValueError(f"{what} must be an integer array, got dtype {jnp.asarray(t).dtype}")
    t_shape = jnp.shape(t)
    if len(t_shape) > 1:
        raise ValueError(f"{what} must be a scalar or 1-D [B], got shape {t_shape}")
    if len(t_shape) == 1:
        if jnp.ndim(x) < 1 or t_shape[0] != jnp.shape(x)[0]:
            raise ValueError(
                f"{what} has shape {t_shape} but x has shape {jnp.shape(x)}; "
                "a 1-D t must match x's leading (batch) dimension"
            )


def broadcast_to_x(v: jnp.ndarray, x: jnp.ndarray) -> jnp.ndarray:
    """Reshapes per-example values [B] (or a scalar) to broadcast against x."""
    v = jnp.asarray(v)
    return v.reshape(v.shape + (1,) * (jnp.ndim(x) - v.ndim))


def _gather_or(arr: jnp.ndarray, t: jnp.ndarray, fill: float) -> jnp.ndarray:
    t = jnp.asarray(t)
    # Clamp before gathering: JAX would wrap a negative index to the end.
    v = arr[jnp.maximum(t, 0)]
    return jnp.where(t >= 0, v, jnp.full_like(v, fill))


def alpha_cumprod_at(schedule: NoiseSchedule, t: jnp.ndarray) -> jnp.ndarray:
    """abar_t gathered at integer t; abar = 1 for t < 0 (diffusers' convention
    for the step before t = 0: set_alpha_to_one / DDPM's ``one``)."""
    return _gather_or(schedule.alphas_cumprod, t, 1.0)


def log_alpha_cumprod_at(schedule: NoiseSchedule, t: jnp.ndarray) -> jnp.ndarray:
    """log abar_t at integer t; 0 for t < 0 (see ``alpha_cumprod_at``)."""
    return _gather_or(schedule.log_alphas_cumprod, t, 0.0)


def one_minus_alpha_cumprod_at(schedule: NoiseSchedule, t: jnp.ndarray) -> jnp.ndarray:
    """1 - abar_t without cancellation (0 for t < 0)."""
    return -jnp.expm1(log_alpha_cumprod_at(schedule, t))


def _coefs(schedule: NoiseSchedule, t: jnp.ndarray, x: jnp.ndarray):
    """(sqrt(abar_t), sqrt(1 - abar_t)) shaped to broadcast against x."""
    a = broadcast_to_x(schedule.alphas_cumprod[t], x)
    b = broadcast_to_x(one_minus_alpha_cumprod_at(schedule, t), x)
    return jnp.sqrt(a), jnp.sqrt(b)


def add_noise(
    schedule: NoiseSchedule, x0: jnp.ndarray, noise: jnp.ndarray, t: jnp.ndarray
) -> jnp.ndarray:
    """Forward process sample x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise.

    Args:
      x0: clean data [B, ...].
      noise: standard normal noise, same shape as x0.
      t: int timesteps [B] (or a scalar), in [0, T).  Out-of-range values
        are clamped by the gather, not detected.
    """
    if jnp.shape(x0) != jnp.shape(noise):
        raise ValueError(f"x0 shape {jnp.shape(x0)} != noise shape {jnp.shape(noise)}")
    _check_t(t, x0)
    sa, sb = _coefs(schedule, t, x0)
    return sa * x0 + sb * noise


def training_target(
    schedule: NoiseSchedule, x0: jnp.ndarray, noise: jnp.ndarray, t: jnp.ndarray
) -> jnp.ndarray:
    """Regression target of the denoiser for ``schedule.prediction_type``:
    the noise (epsilon), x0 (sample) or v = sqrt(abar) eps - sqrt(1-abar) x0."""
    if jnp.shape(x0) != jnp.shape(noise):
        raise ValueError(f"x0 shape {jnp.shape(x0)} != noise shape {jnp.shape(noise)}")
    _check_t(t, x0)
    if schedule.prediction_type == "epsilon":
        return noise
    if schedule.prediction_type == "sample":
        return x0
    if schedule.prediction_type == "v_prediction":
        sa, sb = _coefs(schedule, t, x0)
        return sa * noise - sb * x0
    raise ValueError(f"unknown prediction_type {schedule.prediction_type!r}")


def predict_x0_and_eps(
    schedule: NoiseSchedule, model_output: jnp.ndarray, x_t: jnp.ndarray, t: jnp.ndarray
) -> Tuple[jnp.ndarray, jnp.ndarray]:
    """Converts a denoiser output into (predicted x0, predicted epsilon).

    No clipping is applied here; samplers clip x0 per ``schedule.clip_sample``.

    Args:
      model_output: denoiser output, same shape as x_t.
      x_t: noisy sample [B, ...].
      t: int timestep, scalar or [B], in [0, T).
    """
    if jnp.shape(model_output) != jnp.shape(x_t):
        raise ValueError(
            f"model_output shape {jnp.shape(model_output)} != x_t shape {jnp.shape(x_t)}"
        )
    _check_t(t, x_t)
    sa, sb = _coefs(schedule, t, x_t)
    ptype = schedule.prediction_type
    if ptype == "epsilon":
        eps = model_output
        x0 = (x_t - sb * eps) / sa
    elif ptype == "sample":
        x0 = model_output
        eps = (x_t - sa * x0) / sb
    elif ptype == "v_prediction":
        x0 = sa * x_t - sb * model_output
        eps = sa * model_output + sb * x_t
    else:
        raise ValueError(f"unknown prediction_type {ptype!r}")
    return x0, eps
