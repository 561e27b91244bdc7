"""Reverse-process samplers: DDPM ancestral sampling and DDIM.

Single steps mirror diffusers' ``DDPMScheduler.step`` (variance_type
'fixed_small') and ``DDIMScheduler.step`` (set_alpha_to_one=True,
steps_offset=0, use_clipped_model_output=False).  The inference timesteps
follow diffusers' ``timestep_spacing`` (``TIMESTEP_SPACINGS``):

  leading   (the default, the reference's) arange(n) * (T // n), reversed:
            ends at 0 and starts at (n - 1) * (T // n), so one step is a
            single denoiser call at t = 0 on pure noise.
  trailing  round(arange(T, 0, -T / n)) - 1: starts at T - 1, the pure-noise
            end (Lin et al. 2024, "Common Diffusion Noise Schedules and Sample
            Steps are Flawed"); the better choice for 1-4 steps.
  linspace  round(linspace(0, T - 1, n)), reversed: from T - 1 to 0 (n = 1
            gives [0], like 'leading').

``sample`` runs the whole reverse chain as one ``lax.scan`` so it compiles to
a single loop under ``jax.jit``.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence, Tuple, Union

import jax
import jax.numpy as jnp
import numpy as np

from dpjax.diffusion.schedules import (
    NoiseSchedule,
    _check_t,
    _is_int,
    alpha_cumprod_at,
    broadcast_to_x,
    log_alpha_cumprod_at,
    predict_x0_and_eps,
)

METHODS = ("ddim", "ddpm")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")

# diffusers clamps the posterior variance so log/sqrt stay finite at t = 0.
_MIN_VARIANCE = 1e-20

DenoiseFn = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]


def _check_counts(num_train_timesteps, num_inference_steps) -> None:
    if not _is_int(num_train_timesteps) or num_train_timesteps < 1:
        raise ValueError(
            f"num_train_timesteps must be a positive int, got {num_train_timesteps!r}"
        )
    if not _is_int(num_inference_steps):
        raise ValueError(
            f"num_inference_steps must be a Python int (it is static), got {num_inference_steps!r}"
        )
    if not 1 <= num_inference_steps <= num_train_timesteps:
        raise ValueError(
            f"num_inference_steps must be in [1, num_train_timesteps={num_train_timesteps}], "
            f"got {num_inference_steps}"
        )


def check_timestep_spacing(spacing) -> None:
    """ValueError naming the choices unless ``spacing`` is one of ``TIMESTEP_SPACINGS``."""
    if spacing not in TIMESTEP_SPACINGS:
        raise ValueError(
            f"unknown timestep_spacing {spacing!r}; expected one of {TIMESTEP_SPACINGS}"
        )


def inference_timesteps(
    num_train_timesteps: int, num_inference_steps: int, spacing: str = "leading"
) -> np.ndarray:
    """Descending int32 timesteps with diffusers' ``timestep_spacing``.

    With T = num_train_timesteps, n = num_inference_steps (diffusers'
    ``set_timesteps`` with steps_offset = 0):
      leading:  (arange(n) * (T // n))[::-1]; the last timestep is always 0.
      trailing: round(arange(T, 0, -T / n)) - 1; the first is always T - 1.
                np.round rounds halves to even (T = 100, n = 8: 87.5 -> 88,
                62.5 -> 62).  For some (T, n) the float arange yields an
                (n+1)-th value that rounds to -1 (T = 100, n = 29); diffusers
                would keep it, here the first n are kept.
      linspace: round(linspace(0, T - 1, n))[::-1]; from T - 1 to 0.

    Raises:
      ValueError: unless 1 <= num_inference_steps <= num_train_timesteps, or
        for an unknown spacing.
    """
    _check_counts(num_train_timesteps, num_inference_steps)
    check_timestep_spacing(spacing)
    T, n = num_train_timesteps, num_inference_steps
    if spacing == "leading":
        ts = (np.arange(n, dtype=np.int64) * (T // n))[::-1]
    elif spacing == "trailing":
        ts = (np.round(np.arange(T, 0, -T / n)).astype(np.int64) - 1)[:n]
    else:
        ts = np.linspace(0, T - 1, n).round()[::-1].astype(np.int64)
    if len(ts) != n or ts.min() < 0 or ts.max() > T - 1 or np.any(np.diff(ts) >= 0):
        raise ValueError(  # not expected for 1 <= n <= T; guards the formulas above
            f"{spacing!r} spacing gave timesteps {ts.tolist()} for T={T}, n={n}: need {n} "
            f"strictly descending values in [0, {T - 1}]"
        )
    return ts.astype(np.int32)


def timestep_pairs(
    num_train_timesteps: int, num_inference_steps: int, spacing: str = "leading"
) -> Tuple[np.ndarray, np.ndarray]:
    """(t, prev_t) int32 arrays for each inference step.

    prev_t is where the step goes: the next timestep of the sequence, and -1
    (negative means 'clean', abar = 1) after the last one.  For 'leading' it
    is computed as t - T // n, identical in effect (the last step's prev_t is
    -T // n, also 'clean').

    diffusers' DDPMScheduler uses the next timestep like this, while its
    DDIMScheduler.step uses t - T // n for every spacing; the two agree
    whenever the spacing is uniform: always for 'leading', and for
    'trailing' when T % n == 0 (e.g. the default T = 100 with n in 1, 2, 4, 5,
    10, 20, 25, 50, 100).  Elsewhere diffusers' DDIM steps to timesteps the
    sequence does not visit; here both samplers follow the sequence.
    """
    ts = inference_timesteps(num_train_timesteps, num_inference_steps, spacing)
    if spacing == "leading":
        prev = ts - np.int32(num_train_timesteps // num_inference_steps)
    else:
        prev = np.append(ts[1:], -1)
    return ts, prev.astype(np.int32)


def _step_terms(schedule: NoiseSchedule, t, prev_t, x):
    """abar_t, abar_p, 1 - abar_t, 1 - abar_p, abar_t/abar_p, 1 - abar_t/abar_p,
    each shaped to broadcast against x.

    The "1 - ..." terms go through log abar and expm1: with float32 abar
    near 1 (small t), 1 - abar_t / abar_p would otherwise keep only ~3-4
    significant digits of the step's beta.
    """
    la_t = log_alpha_cumprod_at(schedule, t)
    la_p = log_alpha_cumprod_at(schedule, prev_t)
    terms = (
        schedule.alphas_cumprod[t],
        alpha_cumprod_at(schedule, prev_t),
        -jnp.expm1(la_t),
        -jnp.expm1(la_p),
        jnp.exp(la_t - la_p),
        -jnp.expm1(la_t - la_p),
    )
    return tuple(broadcast_to_x(v, x) for v in terms)


def _maybe_clip(schedule: NoiseSchedule, x0: jnp.ndarray) -> jnp.ndarray:
    if schedule.clip_sample:
        r = schedule.clip_sample_range
        return jnp.clip(x0, -r, r)
    return x0


def ddpm_step(
    schedule: NoiseSchedule,
    model_output: jnp.ndarray,
    t: jnp.ndarray,
    prev_t: jnp.ndarray,
    x_t: jnp.ndarray,
    noise: Optional[jnp.ndarray],
) -> jnp.ndarray:
    """One DDPM ancestral step x_t -> x_{prev_t} (fixed_small variance).

    With abar_t, abar_p (abar_p = 1 if prev_t < 0), a = abar_t / abar_p and
    b = 1 - a, the posterior q(x_p | x_t, x0) has
      mean = sqrt(abar_p) b / (1 - abar_t) * x0 + sqrt(a) (1 - abar_p) / (1 - abar_t) * x_t
      var  = (1 - abar_p) / (1 - abar_t) * b   (clamped at 1e-20)
    where x0 is the (optionally clipped) prediction.  No noise is added where
    t == 0.

    Args:
      model_output: denoiser output at (x_t, t), same shape as x_t.
      t, prev_t: int timesteps, scalars or [B].
      x_t: current sample [B, ...].
      noise: standard normal, same shape as x_t (None: no noise, i.e. the
        posterior mean).
    """
    _check_t(prev_t, x_t, "prev_t")
    x0, _ = predict_x0_and_eps(schedule, model_output, x_t, t)
    x0 = _maybe_clip(schedule, x0)
    a_t, a_p, beta_prod_t, beta_prod_p, current_alpha, current_beta = _step_terms(
        schedule, t, prev_t, x_t
    )
    x0_coeff = jnp.sqrt(a_p) * current_beta / beta_prod_t
    xt_coeff = jnp.sqrt(current_alpha) * beta_prod_p / beta_prod_t
    mean = x0_coeff * x0 + xt_coeff * x_t
    if noise is None:
        return mean
    if jnp.shape(noise) != jnp.shape(x_t):
        raise ValueError(f"noise shape {jnp.shape(noise)} != x_t shape {jnp.shape(x_t)}")
    var = jnp.maximum(beta_prod_p / beta_prod_t * current_beta, _MIN_VARIANCE)
    has_noise = broadcast_to_x(jnp.asarray(t) > 0, x_t)
    return mean + jnp.where(has_noise, jnp.sqrt(var) * noise, 0.0).astype(mean.dtype)


def ddim_step(
    schedule: NoiseSchedule,
    model_output: jnp.ndarray,
    t: jnp.ndarray,
    prev_t: jnp.ndarray,
    x_t: jnp.ndarray,
    eta: Union[float, jnp.ndarray] = 0.0,
    noise: Optional[jnp.ndarray] = None,
    *,
    use_clipped_model_output: bool = False,
) -> jnp.ndarray:
    """One DDIM step x_t -> x_{prev_t} (Song et al. 2021, eq. 12).

      sigma = eta * sqrt((1 - abar_p) / (1 - abar_t)) * sqrt(1 - abar_t / abar_p)
      x_p   = sqrt(abar_p) x0 + sqrt(1 - abar_p - sigma^2) eps + sigma * noise
    with abar_p = 1 if prev_t < 0.  x0 is clipped per the schedule; as in
    diffusers, eps is NOT re-derived from the clipped x0 unless
    ``use_clipped_model_output``.

    Args:
      model_output: denoiser output at (x_t, t), same shape as x_t.
      t, prev_t: int timesteps, scalars or [B].
      x_t: current sample [B, ...].
      eta: stochasticity in [0, 1]; 0 is the deterministic DDIM.
      noise: standard normal like x_t; may be None only when eta == 0.
    """
    _check_t(prev_t, x_t, "prev_t")
    x0, eps = predict_x0_and_eps(schedule, model_output, x_t, t)
    x0 = _maybe_clip(schedule, x0)
    a_t, a_p, beta_prod_t, beta_prod_p, _, current_beta = _step_terms(
        schedule, t, prev_t, x_t
    )
    if use_clipped_model_output:
        eps = (x_t - jnp.sqrt(a_t) * x0) / jnp.sqrt(beta_prod_t)
    variance = beta_prod_p / beta_prod_t * current_beta
    std = eta * jnp.sqrt(variance)
    # Exactly 0 in real arithmetic when a_p == 1 and eta <= 1; clamp the
    # float32 rounding so sqrt never sees a negative.
    direction = jnp.sqrt(jnp.maximum(beta_prod_p - std**2, 0.0)) * eps
    prev = jnp.sqrt(a_p) * x0 + direction
    if noise is None:
        if isinstance(eta, (int, float)) and eta == 0:
            return prev
        raise ValueError("ddim_step needs noise when eta may be non-zero")
    if jnp.shape(noise) != jnp.shape(x_t):
        raise ValueError(f"noise shape {jnp.shape(noise)} != x_t shape {jnp.shape(x_t)}")
    return prev + (std * noise).astype(prev.dtype)


def _initial_shape(x_T) -> Optional[Tuple[int, ...]]:
    """Returns the shape if x_T is a shape (tuple/list of ints), else None."""
    if isinstance(x_T, (tuple, list)) and all(_is_int(d) for d in x_T):
        return tuple(int(d) for d in x_T)
    return None


def initial_noise(key: jax.Array, x_T: Union[Sequence[int], jnp.ndarray]) -> jnp.ndarray:
    """The chain's start: float32 N(0, I) drawn from ``key`` when ``x_T`` is a shape (B, ...),
    else ``x_T`` itself (floating point, with a leading batch axis)."""
    shape = _initial_shape(x_T)
    if shape is not None:
        x = jax.random.normal(key, shape, jnp.float32)
    else:
        x = jnp.asarray(x_T)
        if not jnp.issubdtype(x.dtype, jnp.floating):
            raise ValueError(f"initial noise must be floating point, got {x.dtype}")
    if x.ndim < 1:
        raise ValueError(f"x_T needs a leading batch dimension, got shape {x.shape}")
    return x


def sample(
    denoise_fn: DenoiseFn,
    schedule: NoiseSchedule,
    rng: jax.Array,
    x_T: Union[Sequence[int], jnp.ndarray],
    *,
    num_inference_steps: int,
    method: str = "ddim",
    eta: Union[float, jnp.ndarray] = 0.0,
    timestep_spacing: str = "leading",
) -> jnp.ndarray:
    """Runs the reverse diffusion chain from x_T to x_0 as one ``lax.scan``.

    Pure and traceable: wrap it (or the function calling it) in ``jax.jit``;
    ``num_inference_steps``, ``method`` and ``timestep_spacing`` must be
    Python values.  Works under ``jax.vmap`` and inside other scans;
    ``denoise_fn`` may close over traced params.

    Randomness: ``init_key, loop_key = split(rng)``; x_T = normal(init_key,
    shape) when a shape is given; step i uses ``split(loop_key, n)[i]``.

    Args:
      denoise_fn: ``(x_t [B, ...], t int32 [B]) -> model_output`` in the
        schedule's prediction_type.
      schedule: the training ``NoiseSchedule``.
      rng: a PRNG key.
      x_T: a shape tuple (B, ...) to draw float32 N(0, I) from, or the
        initial noise array itself.
      num_inference_steps: 1 <= n <= T.
      method: 'ddim' or 'ddpm'.  n == T with 'ddpm' is Ho et al.'s sampler
        (every spacing gives T - 1, ..., 0 then).
      eta: DDIM stochasticity (ignored by 'ddpm').
      timestep_spacing: 'leading', 'trailing' or 'linspace' (see
        ``inference_timesteps`` and ``timestep_pairs``).

    Returns:
      The final sample x_0, same shape as x_T.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    ts, prevs = timestep_pairs(
        schedule.num_train_timesteps, num_inference_steps, timestep_spacing
    )
    init_key, loop_key = jax.random.split(rng)
    x = initial_noise(init_key, x_T)
    batch = x.shape[0]
    step_keys = jax.random.split(loop_key, num_inference_steps)
    # Deterministic DDIM draws no noise at all.
    need_noise = method == "ddpm" or not (isinstance(eta, (int, float)) and eta == 0)

    def body(x, inputs):
        t, prev_t, key = inputs
        out = denoise_fn(x, jnp.full((batch,), t, jnp.int32))
        noise = jax.random.normal(key, x.shape, x.dtype) if need_noise else None
        if method == "ddpm":
            new = ddpm_step(schedule, out, t, prev_t, x, noise)
        else:
            new = ddim_step(schedule, out, t, prev_t, x, eta, noise)
        # scan needs a fixed carry dtype even if the denoiser promotes.
        return new.astype(x.dtype), None

    x, _ = jax.lax.scan(body, x, (jnp.asarray(ts), jnp.asarray(prevs), step_keys))
    return x
