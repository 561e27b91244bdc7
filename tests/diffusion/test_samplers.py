"""DDPM / DDIM steps and the scanned sampler vs float64 numpy references."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.diffusion import (
    TIMESTEP_SPACINGS,
    ddim_step,
    ddpm_step,
    inference_timesteps,
    make_schedule,
    sample,
    timestep_pairs,
)

PTYPES = ["epsilon", "sample", "v_prediction"]


# ---------------------------------------------------------------- numpy references
def ref_abar(name, T):
    """float64 abar_t of the named schedule, from the closed forms."""
    i = np.arange(T, dtype=np.float64)
    if name == "linear":
        betas = 1e-4 + (0.02 - 1e-4) * i / max(T - 1, 1)
    elif name == "squaredcos_cap_v2":
        f = lambda u: np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
        betas = np.minimum(1 - f((i + 1) / T) / f(i / T), 0.999)
    else:
        raise AssertionError(name)
    return np.exp(np.cumsum(np.log1p(-betas)))


def ref_x0_eps(ptype, out, x, a):
    if ptype == "epsilon":
        return (x - np.sqrt(1 - a) * out) / np.sqrt(a), out
    if ptype == "sample":
        return out, (x - np.sqrt(a) * out) / np.sqrt(1 - a)
    x0 = np.sqrt(a) * x - np.sqrt(1 - a) * out
    return x0, np.sqrt(a) * out + np.sqrt(1 - a) * x


def ref_ddpm_step(abar, ptype, clip, out, t, prev_t, x, z):
    """diffusers DDPMScheduler.step, fixed_small, in float64."""
    a_t = abar[t]
    a_p = abar[prev_t] if prev_t >= 0 else 1.0
    x0, _ = ref_x0_eps(ptype, out, x, a_t)
    if clip is not None:
        x0 = np.clip(x0, -clip, clip)
    cur_alpha = a_t / a_p
    cur_beta = 1 - cur_alpha
    mean = (np.sqrt(a_p) * cur_beta / (1 - a_t)) * x0 + (
        np.sqrt(cur_alpha) * (1 - a_p) / (1 - a_t)
    ) * x
    if t > 0:
        var = max((1 - a_p) / (1 - a_t) * cur_beta, 1e-20)
        mean = mean + np.sqrt(var) * z
    return mean


def ref_ddim_step(abar, ptype, clip, out, t, prev_t, x, eta, z):
    """Song et al. (2021) eq. 12 in float64, diffusers conventions."""
    a_t = abar[t]
    a_p = abar[prev_t] if prev_t >= 0 else 1.0
    x0, eps = ref_x0_eps(ptype, out, x, a_t)
    if clip is not None:
        x0 = np.clip(x0, -clip, clip)
    sigma = eta * np.sqrt((1 - a_p) / (1 - a_t)) * np.sqrt(1 - a_t / a_p)
    return np.sqrt(a_p) * x0 + np.sqrt(max(1 - a_p - sigma**2, 0.0)) * eps + sigma * z


def _rand(seed, shape=(4, 8, 2), scale=1.0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=shape).astype(np.float32) * scale for _ in range(3)]


def _close(got, ref):
    # rtol 1e-5 plus an absolute floor for cancellations near zero.
    np.testing.assert_allclose(np.asarray(got, np.float64), ref, rtol=1e-5, atol=2e-6)


# ---------------------------------------------------------------- timesteps
def test_inference_timesteps_leading_spacing():
    np.testing.assert_array_equal(inference_timesteps(100, 10), np.arange(90, -1, -10))
    np.testing.assert_array_equal(inference_timesteps(10, 10), np.arange(9, -1, -1))
    # T // n = 62 (floor), 'leading' starts at 0.
    ts = inference_timesteps(1000, 16)
    assert ts[0] == 930 and ts[-1] == 0 and len(ts) == 16
    assert np.all(np.diff(ts) == -62)
    assert inference_timesteps(7, 1).tolist() == [0]
    t, p = timestep_pairs(100, 8)  # step ratio 12
    np.testing.assert_array_equal(p, t - 12)
    assert p[-1] == -12 and np.all(p[:-1] >= 0)
    assert t.dtype == np.int32 and p.dtype == np.int32


@pytest.mark.parametrize("n", [0, -1, 101, 2.0, None])
def test_inference_timesteps_bad_counts(n):
    with pytest.raises(ValueError):
        inference_timesteps(100, n)


# Written out by hand for T = 100 (np.round rounds halves to even: trailing n = 8 goes through
# 100 - 12.5 i = 100, 87.5, 75, 62.5, 50, 37.5, 25, 12.5 -> 100, 88, 75, 62, 50, 38, 25, 12;
# n = 3 through 100, 66.67, 33.33; linspace n = 8 through 99 i / 7 = 0, 14.14, 28.29, 42.43,
# 56.57, 70.71, 84.86, 99).
SPACING_CASES = {
    ("leading", 1): [0],
    ("leading", 3): [66, 33, 0],
    ("leading", 8): [84, 72, 60, 48, 36, 24, 12, 0],
    ("leading", 10): [90, 80, 70, 60, 50, 40, 30, 20, 10, 0],
    ("trailing", 1): [99],
    ("trailing", 3): [99, 66, 32],
    ("trailing", 8): [99, 87, 74, 61, 49, 37, 24, 11],
    ("trailing", 10): [99, 89, 79, 69, 59, 49, 39, 29, 19, 9],
    ("linspace", 1): [0],
    ("linspace", 3): [99, 50, 0],
    ("linspace", 8): [99, 85, 71, 57, 42, 28, 14, 0],
    ("linspace", 10): [99, 88, 77, 66, 55, 44, 33, 22, 11, 0],
}


def _diffusers_timesteps(spacing, T, n):
    """diffusers' set_timesteps (steps_offset = 0), written out again."""
    if spacing == "leading":
        return (np.arange(0, n) * (T // n)).round()[::-1].astype(np.int64)
    if spacing == "trailing":
        return np.round(np.arange(T, 0, -T / n)).astype(np.int64) - 1
    return np.linspace(0, T - 1, n).round()[::-1].copy().astype(np.int64)


@pytest.mark.parametrize("spacing,n", sorted(SPACING_CASES))
def test_timestep_spacings_hand_written(spacing, n):
    want = SPACING_CASES[(spacing, n)]
    assert _diffusers_timesteps(spacing, 100, n).tolist() == want  # the table is diffusers'
    ts = inference_timesteps(100, n, spacing)
    assert ts.dtype == np.int32 and ts.tolist() == want
    t, p = timestep_pairs(100, n, spacing)
    assert t.tolist() == want and p.dtype == np.int32
    if spacing == "leading":
        assert p.tolist() == [x - 100 // n for x in want]
    else:  # the next timestep of the sequence, and -1 (clean) after the last
        assert p.tolist() == want[1:] + [-1]


# Worked by hand for T other than 100 (the formulas below would repeat the library's own
# expressions): trailing round(T - k T / n) - 1, leading k (T // n) reversed, linspace
# round(k (T - 1) / (n - 1)) reversed.
SPACING_CASES_OTHER_T = {
    ("trailing", 1000, 3): [999, 666, 332],   # 1000, 666.7, 333.3 -> 1000, 667, 333; minus 1
    ("trailing", 7, 3): [6, 4, 1],            # 7, 4.67, 2.33 -> 7, 5, 2; minus 1
    ("leading", 7, 3): [4, 2, 0],             # 7 // 3 = 2
    ("linspace", 7, 3): [6, 3, 0],
    ("leading", 1000, 3): [666, 333, 0],
    ("linspace", 10, 4): [9, 6, 3, 0],
}


@pytest.mark.parametrize("spacing,T,n", sorted(SPACING_CASES_OTHER_T))
def test_timestep_spacings_hand_written_other_T(spacing, T, n):
    assert inference_timesteps(T, n, spacing).tolist() == SPACING_CASES_OTHER_T[(spacing, T, n)]


@pytest.mark.parametrize("T", [1, 7, 10, 60, 100, 1000])
def test_timestep_spacings_against_diffusers_formulas(T):
    for n in sorted({1, 2, 3, 5, 8, 10, 16, T // 3, T // 2, T - 1, T} & set(range(1, T + 1))):
        for spacing in TIMESTEP_SPACINGS:
            ts = inference_timesteps(T, n, spacing)
            ref = _diffusers_timesteps(spacing, T, n)
            assert ts.tolist() == ref.tolist(), (spacing, T, n)
            assert len(ts) == n and ts.max() <= T - 1 and ts.min() >= 0
            assert np.all(np.diff(ts) < 0)
            t, p = timestep_pairs(T, n, spacing)
            assert np.all(p < t) and np.all(p[:-1] >= 0) and p[-1] < 0
            if spacing != "leading":
                np.testing.assert_array_equal(p[:-1], t[1:])
        assert inference_timesteps(T, n, "trailing")[0] == T - 1
        assert inference_timesteps(T, n, "leading")[-1] == 0
    # n == T: every spacing is every timestep.
    for spacing in TIMESTEP_SPACINGS:
        np.testing.assert_array_equal(inference_timesteps(T, T, spacing), np.arange(T)[::-1])


def test_trailing_keeps_n_steps_where_the_float_arange_overshoots():
    # np.arange(100, 0, -100/29) has 30 values (float rounding of the stop test), the last one
    # rounding to 0 -> timestep -1; the first 29 are diffusers' and a valid sequence.
    raw = np.round(np.arange(100, 0, -100 / 29)).astype(np.int64) - 1
    assert len(raw) == 30 and raw[-1] == -1
    ts = inference_timesteps(100, 29, "trailing")
    assert ts.tolist() == raw[:29].tolist() and ts[-1] == 2


def test_trailing_prev_is_t_minus_step_ratio_when_n_divides_T():
    """diffusers' DDIMScheduler steps to t - T // n; that is the next timestep whenever the
    trailing spacing is uniform (T % n == 0)."""
    for n in (1, 2, 4, 5, 10, 20, 25, 50, 100):
        t, p = timestep_pairs(100, n, "trailing")
        np.testing.assert_array_equal(p, t - 100 // n)
    t, p = timestep_pairs(100, 3, "trailing")  # 99, 66, 32: not uniform, so they differ
    assert p.tolist() == [66, 32, -1] and (t - 100 // 3).tolist() == [66, 33, -1]


@pytest.mark.parametrize("spacing", ["Trailing", "uniform", "", None])
def test_unknown_timestep_spacing_is_refused(spacing):
    with pytest.raises(ValueError, match="leading.*trailing.*linspace"):
        inference_timesteps(100, 10, spacing)
    with pytest.raises(ValueError, match="unknown timestep_spacing"):
        sample(lambda x, t: x, make_schedule(), jax.random.key(0), (2, 3),
               num_inference_steps=4, timestep_spacing=spacing)


def test_linspace_with_more_steps_than_timesteps_is_refused():
    with pytest.raises(ValueError, match="num_inference_steps"):
        inference_timesteps(10, 11, "linspace")


# ---------------------------------------------------------------- single steps
STEP_CASES = [(99, 98), (50, 49), (1, 0), (0, -1), (90, 80), (10, 0), (0, -10)]


@pytest.mark.parametrize("ptype", PTYPES)
@pytest.mark.parametrize("clip", [True, False])
def test_ddpm_step_matches_reference(ptype, clip):
    s = make_schedule("squaredcos_cap_v2", 100, prediction_type=ptype, clip_sample=clip)
    abar = ref_abar("squaredcos_cap_v2", 100)
    for i, (t, p) in enumerate(STEP_CASES):
        out, x, z = _rand(i)
        ref = ref_ddpm_step(abar, ptype, 1.0 if clip else None, out, t, p, x, z)
        got = ddpm_step(s, jnp.asarray(out), jnp.int32(t), jnp.int32(p), jnp.asarray(x), jnp.asarray(z))
        _close(got, ref)


def test_ddpm_step_equals_ho_et_al_mean_full_steps():
    """With n == T, no clipping and eps-prediction, the DDPM mean is
    1/sqrt(alpha_t) (x_t - beta_t / sqrt(1 - abar_t) eps) (Ho et al. eq. 11)
    and the std is sqrt(beta_tilde)."""
    s = make_schedule("linear", 1000, clip_sample=False)
    beta = np.linspace(1e-4, 0.02, 1000)
    abar = np.cumprod(1 - beta)
    for t in [999, 500, 1]:
        eps, x, z = _rand(t)
        mean = (x - beta[t] / np.sqrt(1 - abar[t]) * eps) / np.sqrt(1 - beta[t])
        beta_tilde = (1 - abar[t - 1]) / (1 - abar[t]) * beta[t]
        got = ddpm_step(s, eps, jnp.int32(t), jnp.int32(t - 1), x, z)
        np.testing.assert_allclose(np.asarray(got), mean + np.sqrt(beta_tilde) * z, rtol=1e-5, atol=1e-6)
        got_mean = ddpm_step(s, eps, jnp.int32(t), jnp.int32(t - 1), x, None)
        np.testing.assert_allclose(np.asarray(got_mean), mean, rtol=1e-5, atol=1e-6)
    # t = 0: no noise whatever the noise input.
    eps, x, z = _rand(7)
    a = ddpm_step(s, eps, jnp.int32(0), jnp.int32(-1), x, z)
    b = ddpm_step(s, eps, jnp.int32(0), jnp.int32(-1), x, 100 * z)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(
        np.asarray(a), (x - np.sqrt(1 - abar[0]) * eps) / np.sqrt(abar[0]), rtol=1e-5, atol=1e-6
    )


@pytest.mark.parametrize("ptype", PTYPES)
@pytest.mark.parametrize("eta", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("clip", [True, False])
def test_ddim_step_matches_reference(ptype, eta, clip):
    s = make_schedule("squaredcos_cap_v2", 100, prediction_type=ptype, clip_sample=clip)
    abar = ref_abar("squaredcos_cap_v2", 100)
    for i, (t, p) in enumerate(STEP_CASES):
        out, x, z = _rand(100 + i)
        ref = ref_ddim_step(abar, ptype, 1.0 if clip else None, out, t, p, x, eta, z)
        got = ddim_step(s, jnp.asarray(out), jnp.int32(t), jnp.int32(p), jnp.asarray(x), eta, jnp.asarray(z))
        _close(got, ref)


def test_ddim_eta0_ignores_noise_and_eta1_matches_ddpm_variance():
    s = make_schedule("linear", 100, clip_sample=False)
    out, x, z = _rand(5)
    a = ddim_step(s, out, jnp.int32(40), jnp.int32(30), x, 0.0, None)
    b = ddim_step(s, out, jnp.int32(40), jnp.int32(30), x, 0.0, z)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    with pytest.raises(ValueError):
        ddim_step(s, out, jnp.int32(40), jnp.int32(30), x, 0.5, None)
    # eta = 1: sigma^2 equals DDPM's posterior variance, so the noise parts
    # agree: (step(z) - step(0)) is identical for both samplers.
    zero = np.zeros_like(z)
    d_ddim = ddim_step(s, out, 40, 30, x, 1.0, z) - ddim_step(s, out, 40, 30, x, 1.0, zero)
    d_ddpm = ddpm_step(s, out, 40, 30, x, z) - ddpm_step(s, out, 40, 30, x, zero)
    np.testing.assert_allclose(np.asarray(d_ddim), np.asarray(d_ddpm), rtol=1e-4, atol=1e-6)
    # ...and so are the means (DDIM eta=1 is DDPM's posterior mean).
    np.testing.assert_allclose(
        np.asarray(ddim_step(s, out, 40, 30, x, 1.0, zero)),
        np.asarray(ddpm_step(s, out, 40, 30, x, None)),
        rtol=1e-4,
        atol=1e-5,
    )


@pytest.mark.parametrize("step", ["ddpm", "ddim"])
def test_per_example_timesteps(step):
    """A [B] timestep vector equals stepping each example with its own t."""
    s = make_schedule("squaredcos_cap_v2", 100, prediction_type="v_prediction")
    out, x, z = _rand(9)
    t = jnp.array([99, 50, 1, 0], jnp.int32)
    p = jnp.array([98, 40, 0, -1], jnp.int32)
    if step == "ddpm":
        f = lambda o, tt, pp, xx, zz: ddpm_step(s, o, tt, pp, xx, zz)
    else:
        f = lambda o, tt, pp, xx, zz: ddim_step(s, o, tt, pp, xx, 0.5, zz)
    batched = f(out, t, p, x, z)
    for b in range(4):
        one = f(out[b : b + 1], t[b], p[b], x[b : b + 1], z[b : b + 1])
        np.testing.assert_allclose(np.asarray(batched[b]), np.asarray(one[0]), rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------- full sampler
X_STAR = np.array([[0.3, -0.7], [0.9, 0.1], [-0.5, 0.25]], np.float32)  # [H, D]


def oracle(schedule, x_star):
    """Exact denoiser when the data distribution is the single point x*."""
    abar = schedule.alphas_cumprod

    def fn(x_t, t):
        assert t.shape == (x_t.shape[0],) and t.dtype == jnp.int32
        a = abar[t][:, None, None]
        eps = (x_t - jnp.sqrt(a) * x_star) / jnp.sqrt(1 - a)
        x0 = jnp.broadcast_to(x_star, x_t.shape)
        return {
            "epsilon": eps,
            "sample": x0,
            "v_prediction": jnp.sqrt(a) * eps - jnp.sqrt(1 - a) * x0,
        }[schedule.prediction_type]

    return fn


@pytest.mark.parametrize(
    "ptype,method,n,eta",
    [(p, "ddim", 10, 0.0) for p in PTYPES]
    + [(p, "ddpm", 100, 0.0) for p in PTYPES]
    + [("epsilon", "ddim", 10, 0.5), ("v_prediction", "ddpm", 10, 0.0)],
)
def test_oracle_denoiser_recovers_point(ptype, method, n, eta):
    s = make_schedule("squaredcos_cap_v2", 100, prediction_type=ptype)
    run = jax.jit(
        lambda key: sample(oracle(s, X_STAR), s, key, (6, 3, 2), num_inference_steps=n, method=method, eta=eta)
    )
    x = run(jax.random.key(0))
    assert x.shape == (6, 3, 2) and x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(x), np.broadcast_to(X_STAR, (6, 3, 2)), atol=1e-4)


def test_oracle_recovers_point_without_clipping_linear():
    s = make_schedule("linear", 1000, clip_sample=False)
    x_star = 3.0 * X_STAR  # outside the clip range: only exact steps recover it
    x = jax.jit(lambda k: sample(oracle(s, x_star), s, k, (4, 3, 2), num_inference_steps=20))(
        jax.random.key(1)
    )
    np.testing.assert_allclose(np.asarray(x), np.broadcast_to(x_star, x.shape), atol=1e-3)


@functools.partial(jax.jit, static_argnames=("method",))
def _one_step(s, out, t, p, x, z, eta, method):
    if method == "ddpm":
        return ddpm_step(s, out, t, p, x, z)
    return ddim_step(s, out, t, p, x, eta, z)


def _python_loop(denoise_fn, s, key, shape, n, method, eta):
    """Reference chain: a Python loop of (jitted) single steps."""
    init_key, loop_key = jax.random.split(key)
    x = jax.random.normal(init_key, shape, jnp.float32)
    keys = jax.random.split(loop_key, n)
    ts, ps = timestep_pairs(s.num_train_timesteps, n)
    for i, (t, p) in enumerate(zip(ts, ps)):
        out = denoise_fn(x, jnp.full((shape[0],), t, jnp.int32))
        z = jax.random.normal(keys[i], shape, jnp.float32)
        x = _one_step(s, out, jnp.int32(t), jnp.int32(p), x, z, eta, method)
    return x


def _toy_denoiser(params, x, t):
    # Nonlinear in x and t so errors in the timestep wiring show up.
    return jnp.tanh(x * params["w"] + params["b"] * (t[:, None, None] / 50.0))


PARAMS = {"w": jnp.float32(0.7), "b": jnp.float32(-0.3)}


@pytest.mark.parametrize("method,n,eta", [("ddpm", 12, 0.0), ("ddim", 7, 0.0), ("ddim", 5, 0.5)])
def test_scan_equals_python_loop(method, n, eta):
    s = make_schedule("squaredcos_cap_v2", 60, prediction_type="epsilon")
    fn = functools.partial(_toy_denoiser, PARAMS)
    key = jax.random.key(3)
    got = jax.jit(lambda k: sample(fn, s, k, (3, 4, 2), num_inference_steps=n, method=method, eta=eta))(key)
    ref = _python_loop(fn, s, key, (3, 4, 2), n, method, eta)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-5, atol=1e-6)


def _linear_denoiser_np(x, t):
    """A fixed closed-form denoiser, linear in x and t (float64 numpy; t a scalar)."""
    return 0.6 * x - 0.4 * np.roll(x, 1, axis=-1) + 0.004 * t - 0.1


def _linear_denoiser(x, t):
    return 0.6 * x - 0.4 * jnp.roll(x, 1, axis=-1) + 0.004 * t[:, None, None].astype(x.dtype) - 0.1


@pytest.mark.parametrize("spacing,n", [("trailing", 3), ("trailing", 8), ("trailing", 10),
                                       ("linspace", 8)])
@pytest.mark.parametrize("clip", [True, False])
def test_ddim_chain_matches_float64_numpy(spacing, n, clip):
    """The whole scanned DDIM (eta = 0) chain vs a float64 numpy re-computation that walks the
    diffusers timesteps, each step going to the next timestep (to clean after the last)."""
    T = 100
    s = make_schedule("squaredcos_cap_v2", T, clip_sample=clip)
    abar = ref_abar("squaredcos_cap_v2", T)
    x_T = np.random.default_rng(n).normal(size=(4, 6, 2)).astype(np.float32)
    got = jax.jit(lambda x: sample(_linear_denoiser, s, jax.random.key(0), x,
                                   num_inference_steps=n, timestep_spacing=spacing))(x_T)
    ts = _diffusers_timesteps(spacing, T, n)
    x = x_T.astype(np.float64)
    for i, t in enumerate(ts):
        prev = ts[i + 1] if i + 1 < n else -1
        x = ref_ddim_step(abar, "epsilon", 1.0 if clip else None, _linear_denoiser_np(x, t),
                          t, prev, x, 0.0, 0.0)
    np.testing.assert_allclose(np.asarray(got, np.float64), x, rtol=1e-4, atol=2e-5)
    # The spacing was applied: 'leading' visits other timesteps and ends elsewhere.
    lead = sample(_linear_denoiser, s, jax.random.key(0), x_T, num_inference_steps=n)
    assert np.max(np.abs(np.asarray(lead) - np.asarray(got))) > 1e-2


@pytest.mark.parametrize("n", [3, 8])
def test_ddpm_chain_trailing_matches_float64_numpy(n):
    """One DDPM chain with trailing spacing, its noise drawn as `sample` documents it (x_T from
    init_key, step i from split(loop_key, n)[i]), vs float64 numpy steps."""
    T = 100
    s = make_schedule("squaredcos_cap_v2", T, clip_sample=True)
    abar = ref_abar("squaredcos_cap_v2", T)
    key = jax.random.key(11)
    shape = (4, 6, 2)
    got = jax.jit(lambda k: sample(_linear_denoiser, s, k, shape, num_inference_steps=n,
                                   method="ddpm", timestep_spacing="trailing"))(key)
    init_key, loop_key = jax.random.split(key)
    x = np.asarray(jax.random.normal(init_key, shape, jnp.float32), np.float64)
    zs = [np.asarray(jax.random.normal(k, shape, jnp.float32), np.float64)
          for k in jax.random.split(loop_key, n)]
    ts = _diffusers_timesteps("trailing", T, n)
    for i, t in enumerate(ts):
        prev = ts[i + 1] if i + 1 < n else -1
        x = ref_ddpm_step(abar, "epsilon", 1.0, _linear_denoiser_np(x, t), t, prev, x, zs[i])
    np.testing.assert_allclose(np.asarray(got, np.float64), x, rtol=1e-4, atol=2e-5)


def test_one_step_trailing_denoises_where_leading_does_not():
    """Why 'trailing' exists. Data x0 ~ N(c, sd^2) per coordinate, with its exact
    epsilon-predictor. One DDIM step with 'trailing' is a call at t = T - 1 (x_T is pure noise,
    as the chain assumes) that goes to clean: x0_hat = E[x0 | x_T] ~ c. With 'leading' the one
    call is at t = 0, where the denoiser takes its input for nearly clean data: it returns
    E[x0 | x_0 = x_T] ~ x_T, far from the data."""
    s = make_schedule("squaredcos_cap_v2", 100, clip_sample=False)
    abar = ref_abar("squaredcos_cap_v2", 100)
    c, sd = X_STAR, 0.1

    def eps_gauss(x_t, t):
        a = s.alphas_cumprod[t][:, None, None]
        return jnp.sqrt(1 - a) * (x_t - jnp.sqrt(a) * c) / (a * sd**2 + 1 - a)

    key = jax.random.key(0)
    x_T = np.asarray(jax.random.normal(jax.random.split(key)[0], (256, 3, 2)), np.float64)
    one = lambda fn, sp: np.asarray(sample(fn, s, key, (256, 3, 2), num_inference_steps=1,
                                           timestep_spacing=sp), np.float64)
    trailing, leading = one(eps_gauss, "trailing"), one(eps_gauss, "leading")
    assert np.max(np.abs(trailing - c)) < 2e-3
    # Leading returns the posterior mean at t = 0, in closed form
    # E[x0 | x_t] = c + sqrt(a) sd^2 / (a sd^2 + 1 - a) (x_t - sqrt(a) c) with a = abar_0.
    a0 = abar[0]
    want = c + np.sqrt(a0) * sd**2 / (a0 * sd**2 + 1 - a0) * (x_T - np.sqrt(a0) * c)
    np.testing.assert_allclose(leading, want, rtol=1e-4, atol=1e-4)
    assert np.mean(np.abs(leading - c)) > 0.5                       # far from the data
    assert np.mean(np.abs(leading - x_T)) < 0.1 * np.mean(np.abs(x_T - c))  # ~ the noise
    # With a point mass (sd -> 0) the exact predictor knows x0 = c at every t, so one step
    # recovers c from either end: the failure needs a denoiser that trusts its t, as a trained
    # one does.
    assert np.max(np.abs(one(oracle(s, X_STAR), "trailing") - c)) < 2e-3
    assert np.max(np.abs(one(oracle(s, X_STAR), "leading") - c)) < 2e-3


def test_initial_noise_array_and_determinism():
    s = make_schedule("squaredcos_cap_v2", 50)
    fn = functools.partial(_toy_denoiser, PARAMS)
    x_T = jax.random.normal(jax.random.key(0), (2, 4, 2))
    ddim = jax.jit(lambda k: sample(fn, s, k, x_T, num_inference_steps=10))
    # eta = 0 DDIM is a deterministic map of x_T: the key does not matter.
    np.testing.assert_array_equal(np.asarray(ddim(jax.random.key(1))), np.asarray(ddim(jax.random.key(2))))
    ddpm_from = jax.jit(lambda x0, k: sample(fn, s, k, x0, num_inference_steps=10, method="ddpm"))
    ddpm = lambda k: ddpm_from(x_T, k)
    assert not np.allclose(np.asarray(ddpm(jax.random.key(1))), np.asarray(ddpm(jax.random.key(2))))
    # Passing the array equals passing the shape that draws it from init_key.
    key = jax.random.key(4)
    init_key, _ = jax.random.split(key)
    x_T2 = jax.random.normal(init_key, (2, 4, 2))
    from_shape = jax.jit(lambda k: sample(fn, s, k, (2, 4, 2), num_inference_steps=10, method="ddpm"))
    # Two programs (the draw fused into the sampler or not) may round differently; a wrong key
    # would give unrelated values, O(1) apart.
    np.testing.assert_allclose(np.asarray(ddpm_from(x_T2, key)), np.asarray(from_shape(key)),
                               rtol=1e-5, atol=1e-5)


def test_jit_vmap_and_nested_scan_with_traced_params():
    s = make_schedule("squaredcos_cap_v2", 40)

    def policy(params, key):
        return sample(
            lambda x, t: _toy_denoiser(params, x, t), s, key, (2, 4, 2), num_inference_steps=8, method="ddpm"
        )

    keys = jax.random.split(jax.random.key(5), 3)
    jpolicy = jax.jit(policy)
    single = [np.asarray(jpolicy(PARAMS, k)) for k in keys]
    batched = jax.jit(jax.vmap(policy, in_axes=(None, 0)))(PARAMS, keys)
    np.testing.assert_allclose(np.asarray(batched), np.stack(single), rtol=1e-5, atol=1e-6)

    # Inside an outer scan (e.g. an env rollout), params traced as carry.
    def rollout_step(params, key):
        return params, policy(params, key)

    _, scanned = jax.jit(lambda p, ks: jax.lax.scan(rollout_step, p, ks))(PARAMS, keys)
    np.testing.assert_allclose(np.asarray(scanned), np.stack(single), rtol=1e-5, atol=1e-6)

    # Gradients flow through the sampler to the params (needed by some
    # fine-tuning methods); check against a finite difference.
    loss = jax.jit(lambda w: jnp.sum(policy({"w": w, "b": PARAMS["b"]}, keys[0]) ** 2))
    g = jax.grad(loss)(jnp.float32(0.7))
    fd = (loss(jnp.float32(0.7 + 1e-2)) - loss(jnp.float32(0.7 - 1e-2))) / 2e-2
    np.testing.assert_allclose(float(g), float(fd), rtol=2e-2, atol=1e-3)


def test_gaussian_data_statistics_ddpm():
    """With the exact denoiser for 1-D Gaussian data N(mu, s^2), full-step DDPM
    reproduces the data mean and std (the discretisation error of T=1000
    ancestral sampling is far below the Monte-Carlo tolerance)."""
    mu, sd = 0.4, 0.3
    s = make_schedule("linear", 1000, clip_sample=False)

    def eps_oracle(x_t, t):
        a = s.alphas_cumprod[t][:, None]
        # E[eps | x_t] for x0 ~ N(mu, sd^2): Cov(eps, x_t) / Var(x_t) * (x_t - E x_t).
        return jnp.sqrt(1 - a) * (x_t - jnp.sqrt(a) * mu) / (a * sd**2 + 1 - a)

    x = jax.jit(lambda k: sample(eps_oracle, s, k, (4000, 1), num_inference_steps=1000, method="ddpm"))(
        jax.random.key(6)
    )
    x = np.asarray(x)[:, 0].astype(np.float64)
    # Monte-Carlo std errors: mean sd/sqrt(N) ~ 0.005, std ~ sd/sqrt(2N) ~ 0.0034.
    assert abs(x.mean() - mu) < 0.02
    assert abs(x.std() - sd) < 0.015


@pytest.mark.parametrize(
    "kwargs",
    [dict(num_inference_steps=0), dict(num_inference_steps=101), dict(num_inference_steps=-3),
     dict(num_inference_steps=10, method="euler")],
)
def test_sample_bad_arguments(kwargs):
    s = make_schedule("squaredcos_cap_v2", 100)
    with pytest.raises(ValueError):
        sample(lambda x, t: x, s, jax.random.key(0), (2, 3), **kwargs)


def test_denoiser_shape_mismatch_raises():
    s = make_schedule()
    with pytest.raises(ValueError):
        sample(lambda x, t: x[:, :1], s, jax.random.key(0), (2, 3), num_inference_steps=4)
