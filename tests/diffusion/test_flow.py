"""Flow matching (dpjax.diffusion.flow) against closed forms for Gaussian data.

For x0 ~ N(m, s^2) (per coordinate) and the path x_t = (1 - t) x0 + t eps, x_t is Gaussian with
mean (1 - t) m and variance S_t = (1 - t)^2 s^2 + t^2, and the loss's minimiser is
  v*(x, t) = E[eps - x0 | x_t = x] = ((t - (1 - t) s^2) / S_t) (x - (1 - t) m) - m.
Its probability flow carries x_1 = z to x_t = (1 - t) m + sqrt(S_t) z, so the exact ODE solution
from noise z is m + s z: the sampler must converge to it at first order, and its single step
from t = 1 must land on the mean m.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.diffusion import flow

M = np.array([0.7, -1.3, 0.2])
S = np.array([0.5, 1.5, 0.05])


def v_star(x, t, m=M, s=S):
  t = t.reshape(t.shape + (1,) * (x.ndim - t.ndim))
  var = (1 - t) ** 2 * s ** 2 + t ** 2
  return (t - (1 - t) * s ** 2) / var * (x - (1 - t) * m) - m


def test_closed_form_field_is_the_paths_velocity_in_float64():
  """The reference above, checked on its own: along x_t = (1 - t) m + sqrt(S_t) z, v* equals
  d x_t / d t (central differences, float64)."""
  z = np.random.default_rng(0).standard_normal((5, 3))
  path = lambda t: (1 - t) * M + np.sqrt((1 - t) ** 2 * S ** 2 + t ** 2) * z
  for t in (0.05, 0.3, 0.5, 0.9, 0.99):
    h = 1e-6
    dxdt = (path(t + h) - path(t - h)) / (2 * h)
    np.testing.assert_allclose(v_star(path(t), np.full(5, t)), dxdt, rtol=1e-6, atol=1e-7)


def test_euler_converges_to_the_exact_flow_at_first_order():
  z = jax.random.normal(jax.random.PRNGKey(0), (512, 3), jnp.float32)
  exact = M + S * np.asarray(z, np.float64)
  errors = {}
  for n in (25, 50, 100, 200):
    x = flow.sample(lambda x, t: v_star(x, t), None, z, num_inference_steps=n)
    errors[n] = float(np.abs(np.asarray(x, np.float64) - exact).max())
  assert errors[200] < 0.03, errors  # the stiff end: s = 0.05 makes v* steep near t = 0
  for a, b in ((25, 50), (50, 100), (100, 200)):  # halving the step halves the error
    assert 1.7 < errors[a] / errors[b] < 2.3, errors


def test_midpoint_converges_at_second_order():
  z = jax.random.normal(jax.random.PRNGKey(0), (512, 3), jnp.float32)
  exact = M[:2] + S[:2] * np.asarray(z, np.float64)[:, :2]  # the non-stiff coordinates
  errors = {}
  for n in (4, 8, 16):
    x = flow.sample(lambda x, t: v_star(x, t), None, z, num_inference_steps=n, method="midpoint")
    errors[n] = float(np.abs(np.asarray(x, np.float64)[:, :2] - exact).max())
  # Halving the step cuts the error at least 4-fold (second order; on this field, where v* is
  # affine in x, it measures ~8-fold)
  for a, b in ((4, 8), (8, 16)):
    assert errors[a] / errors[b] > 3.3, errors
  euler = flow.sample(lambda x, t: v_star(x, t), None, z, num_inference_steps=16)
  assert errors[8] < float(np.abs(np.asarray(euler, np.float64)[:, :2] - exact).max()) / 4


def test_one_euler_step_from_noise_is_the_data_mean():
  """At t = 1, x_1 = eps carries no information about x0, so v*(x, 1) = x - m exactly and one
  step lands every sample on m: what MSE regression of x0 would give."""
  z = jax.random.normal(jax.random.PRNGKey(1), (64, 3), jnp.float32)
  x = flow.sample(lambda x, t: v_star(x, t), None, z, num_inference_steps=1)
  np.testing.assert_allclose(np.asarray(x), np.broadcast_to(M, (64, 3)), atol=1e-6)


def test_sampler_visits_the_times_from_one_down_to_one_over_n():
  n, times = 8, []

  def record(x, t):  # scan traces the body once: read the times back through a callback
    jax.debug.callback(lambda t: times.append(float(np.asarray(t)[0])), t)
    return jnp.zeros_like(x)

  flow.sample(record, jax.random.PRNGKey(0), (2, 3), num_inference_steps=n)
  jax.effects_barrier()
  np.testing.assert_allclose(times, 1 - np.arange(n) / n, rtol=0, atol=1e-7)
  times.clear()  # midpoint: each step's start and half a step on (callbacks in either order)
  flow.sample(record, jax.random.PRNGKey(0), (2, 3), num_inference_steps=n, method="midpoint")
  jax.effects_barrier()
  np.testing.assert_allclose(sorted(times, reverse=True), 1 - np.arange(2 * n) / (2 * n),
                             rtol=0, atol=1e-7)


def test_shape_argument_draws_the_noise_from_the_key():
  x = flow.sample(lambda x, t: jnp.zeros_like(x), jax.random.PRNGKey(3), (4, 5, 2),
                  num_inference_steps=3)
  np.testing.assert_array_equal(x, jax.random.normal(jax.random.PRNGKey(3), (4, 5, 2)))


def test_clip_bounds_the_final_sample_only():
  z = jnp.full((2, 3), 5.0)
  x = flow.sample(lambda x, t: jnp.zeros_like(x), None, z, num_inference_steps=2, clip=1.0)
  np.testing.assert_array_equal(x, jnp.ones((2, 3)))


def test_interpolation_endpoints_and_velocity_target():
  k0, k1 = jax.random.split(jax.random.PRNGKey(0))
  x0 = jax.random.normal(k0, (3, 4, 2))
  eps = jax.random.normal(k1, (3, 4, 2))
  t = jnp.array([0.0, 0.25, 1.0])
  xt = flow.interpolate(x0, eps, t)
  np.testing.assert_array_equal(xt[0], x0[0])
  np.testing.assert_array_equal(xt[2], eps[2])
  np.testing.assert_allclose(xt[1], 0.75 * x0[1] + 0.25 * eps[1], rtol=1e-6)
  # the target is the path's time derivative
  h = 1e-3
  fd = (flow.interpolate(x0, eps, t + h) - flow.interpolate(x0, eps, t - h)) / (2 * h)
  np.testing.assert_allclose(fd, flow.velocity_target(x0, eps), rtol=1e-3, atol=1e-3)
  np.testing.assert_allclose(flow.network_time(t), [0.0, 25.0, 100.0])


@pytest.mark.parametrize("dist, mean, var", [
    ("uniform", 0.5, 1 / 12),
    # Beta(a, b) mean a / (a + b), variance ab / ((a + b)^2 (a + b + 1)), mapped by 0.001 + 0.999 b
    ("beta", 0.001 + 0.999 * 0.6, 0.999 ** 2 * 1.5 / (2.5 ** 2 * 3.5)),
])
def test_training_time_distributions_match_their_moments(dist, mean, var):
  t = np.asarray(flow.sample_time(jax.random.PRNGKey(0), 200_000, dist), np.float64)
  assert t.min() >= (0.0 if dist == "uniform" else 0.001) and t.max() <= 1.0
  assert abs(t.mean() - mean) < 3e-3 and abs(t.var() - var) < 2e-3, (t.mean(), t.var())


def test_bad_arguments_are_named():
  with pytest.raises(ValueError, match="time distribution 'logit'"):
    flow.sample_time(jax.random.PRNGKey(0), 4, "logit")
  with pytest.raises(ValueError, match="flow sampler 'heun'"):
    flow.sample(lambda x, t: x, jax.random.PRNGKey(0), (2, 3), num_inference_steps=2, method="heun")
  with pytest.raises(ValueError, match=">= 1"):
    flow.sample(lambda x, t: x, jax.random.PRNGKey(0), (2, 3), num_inference_steps=0)
  with pytest.raises(ValueError, match="noise shape"):
    flow.interpolate(jnp.zeros((2, 3)), jnp.zeros((2, 4)), jnp.zeros(2))
