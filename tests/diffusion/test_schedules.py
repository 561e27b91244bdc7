"""Schedules and forward process vs float64 numpy closed forms."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.diffusion import (
    NoiseSchedule,
    add_noise,
    make_schedule,
    predict_x0_and_eps,
    training_target,
)

RTOL = 1e-5


# ---------------------------------------------------------------- references
def ref_betas(name, T, beta_start=1e-4, beta_end=0.02):
    """Element-by-element float64 re-derivation (no linspace/vectorisation)."""
    out = []
    for i in range(T):
        frac = i / (T - 1) if T > 1 else 0.0
        if name == "linear":
            out.append(beta_start + (beta_end - beta_start) * frac)
        elif name == "scaled_linear":
            r = math.sqrt(beta_start) + (math.sqrt(beta_end) - math.sqrt(beta_start)) * frac
            out.append(r * r)
        elif name == "squaredcos_cap_v2":
            f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
            out.append(min(1.0 - f((i + 1) / T) / f(i / T), 0.999))
        else:
            raise AssertionError(name)
    return np.array(out, np.float64)


def ref_abar(betas):
    abar, acc = [], 1.0
    for b in betas:
        acc *= 1.0 - b
        abar.append(acc)
    return np.array(abar, np.float64)


NAMES = ["linear", "scaled_linear", "squaredcos_cap_v2"]


# ---------------------------------------------------------------- schedules
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("T", [1, 10, 100, 1000])
def test_schedule_values_match_closed_form(name, T):
    s = make_schedule(name, T)
    betas = ref_betas(name, T)
    for field in ("betas", "alphas", "alphas_cumprod"):
        assert getattr(s, field).dtype == jnp.float32
        assert getattr(s, field).shape == (T,)
    np.testing.assert_allclose(np.asarray(s.betas), betas, rtol=RTOL)
    np.testing.assert_allclose(np.asarray(s.alphas), 1.0 - betas, rtol=RTOL)
    np.testing.assert_allclose(np.asarray(s.alphas_cumprod), ref_abar(betas), rtol=RTOL)
    np.testing.assert_allclose(
        np.asarray(s.log_alphas_cumprod), np.log(ref_abar(betas)), rtol=RTOL, atol=1e-10
    )
    assert s.log_alphas_cumprod.dtype == jnp.float32
    assert s.num_train_timesteps == T


def test_custom_beta_range():
    s = make_schedule("linear", 50, beta_start=1e-3, beta_end=0.05)
    np.testing.assert_allclose(
        np.asarray(s.betas), ref_betas("linear", 50, 1e-3, 0.05), rtol=RTOL
    )
    s = make_schedule("scaled_linear", 50, beta_start=8.5e-4, beta_end=0.012)
    np.testing.assert_allclose(
        np.asarray(s.betas), ref_betas("scaled_linear", 50, 8.5e-4, 0.012), rtol=RTOL
    )


def test_known_constants():
    cos100 = make_schedule("squaredcos_cap_v2", 100)
    assert float(cos100.betas[-1]) == np.float32(0.999)  # the cap is hit
    assert np.all(np.diff(np.asarray(cos100.betas)) > 0)
    # Only the last beta is capped at T=100.
    assert float(cos100.betas[-2]) < 0.999

    lin = make_schedule("linear", 1000)
    assert float(lin.betas[0]) == np.float32(1e-4)
    assert float(lin.betas[-1]) == np.float32(0.02)
    # Ho et al. (2020) linear schedule: abar_T ~= 4.04e-5 (a well-known value).
    np.testing.assert_allclose(float(lin.alphas_cumprod[-1]), 4.0358e-5, rtol=1e-3)
    # Linear schedule: abar = cumprod(1 - linspace(1e-4, 0.02, T)).
    np.testing.assert_allclose(
        np.asarray(lin.alphas_cumprod),
        np.cumprod(1.0 - np.linspace(1e-4, 0.02, 1000)),
        rtol=RTOL,
    )
    sl = make_schedule("scaled_linear", 10, beta_start=0.01, beta_end=0.04)
    # sqrt endpoints 0.1 and 0.2 -> midpoint sqrt(beta) exactly linear.
    np.testing.assert_allclose(np.sqrt(np.asarray(sl.betas)), np.linspace(0.1, 0.2, 10), rtol=RTOL)


def test_defaults_and_static_fields():
    s = make_schedule()
    assert s.beta_schedule == "squaredcos_cap_v2"
    assert s.num_train_timesteps == 100
    assert s.prediction_type == "epsilon"
    assert s.clip_sample is True and s.clip_sample_range == 1.0
    leaves, treedef = jax.tree.flatten(s)
    assert len(leaves) == 4  # only the arrays are pytree leaves
    # A jitted function sees config as static Python values.
    @jax.jit
    def f(sched):
        assert isinstance(sched.num_train_timesteps, int)
        return sched.alphas_cumprod[sched.num_train_timesteps - 1]

    np.testing.assert_allclose(f(s), s.alphas_cumprod[-1])
    s2 = make_schedule(prediction_type="v_prediction", clip_sample=False, clip_sample_range=2.0)
    assert isinstance(s2, NoiseSchedule)
    assert (s2.prediction_type, s2.clip_sample, s2.clip_sample_range) == ("v_prediction", False, 2.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(name="cosine"),
        dict(name="LINEAR"),
        dict(num_train_timesteps=0),
        dict(num_train_timesteps=-5),
        dict(num_train_timesteps=2.5),
        dict(num_train_timesteps=True),
        dict(prediction_type="eps"),
        dict(name="linear", beta_start=0.0),
        dict(name="linear", beta_start=0.1, beta_end=0.01),
        dict(name="scaled_linear", beta_end=1.0),
        dict(clip_sample_range=0.0),
    ],
)
def test_bad_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        make_schedule(**kwargs)


# ---------------------------------------------------------------- forward process
def _data(seed, shape=(5, 4, 3)):
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=shape).astype(np.float32),
        rng.normal(size=shape).astype(np.float32),
    )


@pytest.mark.parametrize("name", NAMES)
def test_add_noise_matches_numpy(name):
    T = 100
    s = make_schedule(name, T)
    x0, eps = _data(0)
    t = np.array([0, 1, 37, 98, 99], np.int32)
    abar = ref_abar(ref_betas(name, T))[t][:, None, None]
    ref = np.sqrt(abar) * x0 + np.sqrt(1 - abar) * eps
    got = add_noise(s, jnp.asarray(x0), jnp.asarray(eps), jnp.asarray(t))
    assert got.shape == x0.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), ref, rtol=RTOL, atol=1e-6)
    # Scalar t broadcasts over the whole batch.
    got_s = add_noise(s, x0, eps, jnp.int32(37))
    np.testing.assert_allclose(np.asarray(got_s)[2], ref[2], rtol=RTOL, atol=1e-6)


def test_add_noise_is_jittable_and_vmappable():
    s = make_schedule("linear", 10)
    x0, eps = _data(1)
    t = jnp.array([0, 3, 5, 7, 9], jnp.int32)
    a = jax.jit(add_noise)(s, x0, eps, t)
    b = jax.vmap(lambda x, e, tt: add_noise(s, x[None], e[None], tt[None])[0])(x0, eps, t)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


def test_add_noise_bad_shapes():
    s = make_schedule()
    x0, eps = _data(2)
    with pytest.raises(ValueError):
        add_noise(s, x0, eps[:, :2], jnp.zeros(5, jnp.int32))
    with pytest.raises(ValueError):
        add_noise(s, x0, eps, jnp.zeros(4, jnp.int32))  # batch mismatch
    with pytest.raises(ValueError):
        add_noise(s, x0, eps, jnp.zeros((5, 1), jnp.int32))
    with pytest.raises(ValueError):
        add_noise(s, x0, eps, jnp.zeros(5, jnp.float32))  # float timesteps


@pytest.mark.parametrize("ptype", ["epsilon", "sample", "v_prediction"])
def test_training_target_and_inverse(ptype):
    s = make_schedule("squaredcos_cap_v2", 100, prediction_type=ptype)
    x0, eps = _data(3)
    t = np.array([0, 10, 50, 90, 98], np.int32)
    abar = ref_abar(ref_betas("squaredcos_cap_v2", 100))[t][:, None, None]
    ref = {
        "epsilon": eps.astype(np.float64),
        "sample": x0.astype(np.float64),
        "v_prediction": np.sqrt(abar) * eps - np.sqrt(1 - abar) * x0,
    }[ptype]
    target = training_target(s, x0, eps, t)
    np.testing.assert_allclose(np.asarray(target), ref, rtol=RTOL, atol=1e-6)

    # A perfect model (output == target) lets predict_x0_and_eps recover both.
    xt = add_noise(s, x0, eps, t)
    x0_hat, eps_hat = predict_x0_and_eps(s, target, xt, t)
    # Tolerances scale with 1/sqrt(abar) or 1/sqrt(1-abar) amplification.
    np.testing.assert_allclose(np.asarray(x0_hat), x0, rtol=1e-4, atol=2e-4)
    np.testing.assert_allclose(np.asarray(eps_hat), eps, rtol=1e-4, atol=2e-4)


@pytest.mark.parametrize("ptype", ["epsilon", "sample", "v_prediction"])
def test_predict_x0_and_eps_matches_numpy(ptype):
    s = make_schedule("linear", 100, prediction_type=ptype)
    out, xt = _data(4)
    t = np.array([0, 1, 49, 98, 99], np.int32)
    a = ref_abar(ref_betas("linear", 100))[t][:, None, None]
    o, x = out.astype(np.float64), xt.astype(np.float64)
    if ptype == "epsilon":
        eps = o
        x0 = (x - np.sqrt(1 - a) * eps) / np.sqrt(a)
    elif ptype == "sample":
        x0 = o
        eps = (x - np.sqrt(a) * x0) / np.sqrt(1 - a)
    else:
        x0 = np.sqrt(a) * x - np.sqrt(1 - a) * o
        eps = np.sqrt(a) * o + np.sqrt(1 - a) * x
    x0_hat, eps_hat = predict_x0_and_eps(s, out, xt, t)
    # Reconstructions like (x - sqrt(1-a) eps)/sqrt(a) amplify float32 input
    # rounding by 1/sqrt(a) (~160 at t=99 here); compare against the scale.
    np.testing.assert_allclose(np.asarray(x0_hat), x0, rtol=RTOL, atol=1e-6 / np.sqrt(a).min())
    np.testing.assert_allclose(np.asarray(eps_hat), eps, rtol=RTOL, atol=1e-6 / np.sqrt(1 - a).min())
