"""Flow matching: the straight-path (rectified-flow) objective and its ODE samplers.

The alternative to DDPM that flow-based policies (pi0, Black et al. 2024; Lipman et al. 2023,
"Flow Matching for Generative Modeling"; Liu et al. 2023, "Flow Straight and Fast") train with,
in openpi's convention so that t grows towards noise as a diffusion timestep does:

* ``x_t = (1 - t) x0 + t eps`` for continuous t in [0, 1]: t = 0 is the data, t = 1 pure noise.
* The network regresses the velocity ``u = eps - x0`` (d x_t / d t along the path) with MSE.
* Sampling integrates ``dx/dt = v(x, t)`` from t = 1 (x = noise) to t = 0 in n steps of size
  h = 1/n at t = 1, 1 - h, ..., h: 'euler' ``x <- x - h v(x, t)`` (one denoiser call per step,
  first order; pi0's sampler), or 'midpoint' ``x <- x - h v(x - h/2 v(x, t), t - h/2)`` (two
  calls per step, second order: n midpoint steps cost as much as 2n Euler steps).

The learned field at the optimum is E[eps - x0 | x_t], so one Euler step from t = 1 lands on the
conditional mean E[x0] (what regression would give) and more steps follow the probability flow
towards samples of the data distribution.

Timesteps reach the network as ``t * TIME_SCALE``: the denoisers' sinusoidal embedding was laid
out for the reference's integer timesteps 0..99, and t in [0, 1] unscaled would use only its
slowest frequencies.
"""

from __future__ import annotations

from typing import Callable, Sequence, Union

import jax
import jax.numpy as jnp

from dpjax.diffusion.samplers import initial_noise
from dpjax.diffusion.schedules import _is_int, broadcast_to_x

TIME_DISTS = ("uniform", "beta")
METHODS = ("euler", "midpoint")
# The range of the reference's diffusion timesteps (num_train_timesteps = 100).
TIME_SCALE = 100.0
# pi0 / openpi: t ~ Beta(1.5, 1) mapped to [0.001, 1]; the density grows as sqrt(t), so training
# sees the noisier end more often, and t never reaches 0, where the velocity target is the data
# itself minus nothing the network could infer.
_BETA_A, _BETA_B, _BETA_MIN = 1.5, 1.0, 0.001

VelocityFn = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]


def check_time_dist(dist) -> None:
    """ValueError naming the choices unless ``dist`` is one of ``TIME_DISTS``."""
    if dist not in TIME_DISTS:
        raise ValueError(f"unknown flow time distribution {dist!r}; expected one of {TIME_DISTS}")


def sample_time(key: jax.Array, batch: int, dist: str = "uniform") -> jnp.ndarray:
    """float32 [batch] training times in [0, 1].

    uniform: U[0, 1) (Lipman et al., Liu et al.).
    beta:    0.001 + 0.999 * Beta(1.5, 1) (pi0), mean 0.6004.
    """
    check_time_dist(dist)
    if dist == "uniform":
        return jax.random.uniform(key, (batch,), jnp.float32)
    b = jax.random.beta(key, _BETA_A, _BETA_B, (batch,), jnp.float32)
    return _BETA_MIN + (1.0 - _BETA_MIN) * b


def interpolate(x0: jnp.ndarray, noise: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
    """x_t = (1 - t) x0 + t noise, t [B] broadcast over x0's trailing axes."""
    if jnp.shape(noise) != jnp.shape(x0):
        raise ValueError(f"noise shape {jnp.shape(noise)} != x0 shape {jnp.shape(x0)}")
    t = broadcast_to_x(jnp.asarray(t, x0.dtype), x0)
    return (1.0 - t) * x0 + t * noise


def velocity_target(x0: jnp.ndarray, noise: jnp.ndarray) -> jnp.ndarray:
    """The regression target d x_t / d t = noise - x0."""
    return noise - x0


def network_time(t: jnp.ndarray) -> jnp.ndarray:
    """The timestep the denoiser sees for flow time t: float32 t * TIME_SCALE."""
    return jnp.asarray(t, jnp.float32) * TIME_SCALE


def sample(
    velocity_fn: VelocityFn,
    rng: jax.Array,
    x_T: Union[Sequence[int], jnp.ndarray],
    *,
    num_inference_steps: int,
    method: str = "euler",
    clip: float | None = None,
) -> jnp.ndarray:
    """Integrates dx/dt = v(x, t) from t = 1 to t = 0 in ``num_inference_steps`` steps.

    Pure and traceable like ``dpjax.diffusion.sample``: one ``lax.scan``; the step count and
    method are Python values.

    Args:
      velocity_fn: ``(x [B, ...], t float32 [B] in (0, 1]) -> v`` (the flow time itself; the
        caller scales it for its network with ``network_time``).
      rng: a PRNG key; x_T = normal(rng, shape) when a shape is given (the only randomness).
      x_T: a shape tuple (B, ...) or the initial noise array itself.
      num_inference_steps: n >= 1 steps of size 1/n.
      method: 'euler' (one call of velocity_fn per step) or 'midpoint' (two).
      clip: clip the final sample to [-clip, clip] (None: no clipping).

    Returns:
      The sample at t = 0, same shape as x_T.
    """
    if method not in METHODS:
        raise ValueError(f"unknown flow sampler {method!r}; expected one of {METHODS}")
    if not _is_int(num_inference_steps) or num_inference_steps < 1:
        raise ValueError(
            f"num_inference_steps must be a Python int >= 1, got {num_inference_steps!r}")
    x = initial_noise(rng, x_T)
    n = num_inference_steps
    batch = x.shape[0]
    # t_i = 1 - i / n, computed from integers so that the last step starts exactly at 1 / n.
    times = (n - jnp.arange(n, dtype=jnp.float32)) / n
    dt = 1.0 / n

    def v(x, t):
        return velocity_fn(x, jnp.full((batch,), t, jnp.float32))

    def body(x, t):
        if method == "midpoint":
            return (x - dt * v(x - 0.5 * dt * v(x, t), t - 0.5 * dt)).astype(x.dtype), None
        return (x - dt * v(x, t)).astype(x.dtype), None

    x, _ = jax.lax.scan(body, x, times)
    if clip is not None:
        x = jnp.clip(x, -clip, clip)
    return x
