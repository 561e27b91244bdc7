"""ConditionalUnet1D vs the reference architecture and a float64 numpy forward."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.nets import UNET_DEFAULTS, count_params, make_denoiser
from dpjax.nets.layers import (
    CONV_IMPLS,
    conv1d_same,
    downsample_conv,
    group_norm,
    mish,
    sinusoidal_embedding,
    upsample_polyphase,
)

SMALL = dict(diffusion_step_embed_dim=8, down_dims=(8, 16), kernel_size=3, n_groups=2, cond_predict_scale=True)
# Wide enough (>= 32 input channels) that the "taps" convolutions are exercised.
WIDE = dict(diffusion_step_embed_dim=16, down_dims=(32, 64), kernel_size=5, n_groups=4, cond_predict_scale=True)


def _inputs(B, T, Da, Dc, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((B, T, Da)).astype(np.float32)
    t = rng.integers(0, 100, size=(B,)).astype(np.int32)
    c = rng.standard_normal((B, Dc)).astype(np.float32)
    return x, t, c


def _init(model, x, t, c, seed=0):
    """Random parameters with the model's tree and shapes.

    Drawn with numpy from ``eval_shape``: XLA:CPU compiles every threefry
    draw of ``model.init`` separately (~0.4 s per leaf), too slow for unit
    tests. The init itself is tested on single layers below. GroupNorm
    scales/biases and all biases are random too, so no term is trivially zero.
    """
    shapes = jax.eval_shape(model.init, jax.random.key(seed), jnp.asarray(x), jnp.asarray(t), jnp.asarray(c))
    rng = np.random.default_rng(seed + 100)

    def draw(path, leaf):
        name = jax.tree_util.keystr(path)
        if "norm" in name and "scale" in name:
            return jnp.asarray(1.0 + 0.1 * rng.standard_normal(leaf.shape), jnp.float32)
        fan_in = max(math.prod(leaf.shape[:-1]), 1)
        std = 0.1 if len(leaf.shape) == 1 else 1.0 / math.sqrt(fan_in)
        return jnp.asarray(std * rng.standard_normal(leaf.shape), jnp.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes["params"])


_JITTED = {}


def _apply(model, params, x, t, c):
    """Jitted forward, one compiled function per distinct model config."""
    if model not in _JITTED:
        _JITTED[model] = jax.jit(model.apply)
    return _JITTED[model]({"params": params}, x, t, c)


# ---------------------------------------------------------------- numpy float64 reference
def np_mish(x):
    return x * np.tanh(np.logaddexp(0.0, x))


def np_dense(p, x):
    return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def np_conv1d(p, x):
    """torch Conv1d(k, stride 1, padding k//2): out[t] = sum_j xpad[t + j] W[j] + b."""
    w = np.asarray(p["kernel"], np.float64)
    k = w.shape[0]
    T = x.shape[1]
    xp = np.pad(x, ((0, 0), (k // 2, k // 2), (0, 0)))
    out = sum(np.einsum("btc,co->bto", xp[:, j:j + T], w[j]) for j in range(k))
    return out + np.asarray(p["bias"], np.float64)


def np_downsample(p, x):
    """torch Conv1d(C, C, 3, stride=2, padding=1)."""
    w = np.asarray(p["kernel"], np.float64)
    T = x.shape[1]
    xp = np.pad(x, ((0, 0), (1, 1), (0, 0)))
    n_out = (T + 2 - 3) // 2 + 1
    out = np.zeros((x.shape[0], n_out, w.shape[2]))
    for m in range(n_out):
        for j in range(3):
            out[:, m] += xp[:, 2 * m + j] @ w[j]
    return out + np.asarray(p["bias"], np.float64)


def np_conv_transpose(p, x):
    """torch ConvTranspose1d(C, C, 4, stride=2, padding=1) from its definition.

    Input step i scatters x[i] @ W[j] to full-output position 2 i + j; the
    padding then crops one position from each end (length 2T + 2 -> 2T).
    """
    w = np.asarray(p["kernel"], np.float64)
    B, T, _ = x.shape
    full = np.zeros((B, 2 * (T - 1) + 4, w.shape[2]))
    for i in range(T):
        for j in range(4):
            full[:, 2 * i + j] += x[:, i] @ w[j]
    return full[:, 1:1 + 2 * T] + np.asarray(p["bias"], np.float64)


def np_group_norm(p, x, groups, eps=1e-5):
    B, T, C = x.shape
    g = x.reshape(B, T, groups, C // groups)
    mean = g.mean(axis=(1, 3), keepdims=True)
    var = ((g - mean) ** 2).mean(axis=(1, 3), keepdims=True)
    y = ((g - mean) / np.sqrt(var + eps)).reshape(B, T, C)
    return y * np.asarray(p["scale"], np.float64) + np.asarray(p["bias"], np.float64)


def np_conv_block(p, x, groups):
    return np_mish(np_group_norm(p["norm"], np_conv1d(p["conv"], x), groups))


def np_res_block(p, x, cond, groups, out_ch, predict_scale):
    h = np_conv_block(p["block_0"], x, groups)
    embed = np_dense(p["film"], np_mish(cond))
    if predict_scale:
        scale, bias = embed[:, :out_ch], embed[:, out_ch:]
        h = scale[:, None] * h + bias[:, None]
    else:
        h = h + embed[:, None]
    h = np_conv_block(p["block_1"], h, groups)
    res = np_conv1d(p["residual"], x) if "residual" in p else x
    return h + res


def np_sinusoidal(t, dim):
    half = dim // 2
    scale = math.log(10000.0) / (half - 1)
    freqs = np.exp(np.arange(half) * -scale)
    args = np.asarray(t, np.float64)[:, None] * freqs[None]
    return np.concatenate([np.sin(args), np.cos(args)], axis=-1)


def np_unet(params, x, t, cond, cfg):
    """ConditionalUnet1D.forward of diffusion_policy, written against the param tree."""
    dims = tuple(cfg["down_dims"])
    groups = cfg["n_groups"]
    ps = cfg["cond_predict_scale"]
    x = np.asarray(x, np.float64)
    emb = np_sinusoidal(t, cfg["diffusion_step_embed_dim"])
    emb = np_dense(params["step_encoder_dense_1"], np_mish(np_dense(params["step_encoder_dense_0"], emb)))
    cond = np.concatenate([emb, np.asarray(cond, np.float64)], axis=-1)
    skips = []
    h = x
    for i, d in enumerate(dims):
        h = np_res_block(params[f"down_{i}_res_0"], h, cond, groups, d, ps)
        h = np_res_block(params[f"down_{i}_res_1"], h, cond, groups, d, ps)
        skips.append(h)
        if i < len(dims) - 1:
            h = np_downsample(params[f"down_{i}_downsample"], h)
    h = np_res_block(params["mid_0"], h, cond, groups, dims[-1], ps)
    h = np_res_block(params["mid_1"], h, cond, groups, dims[-1], ps)
    for i, d in enumerate(reversed(dims[:-1])):
        h = np.concatenate([h, skips.pop()], axis=-1)
        h = np_res_block(params[f"up_{i}_res_0"], h, cond, groups, d, ps)
        h = np_res_block(params[f"up_{i}_res_1"], h, cond, groups, d, ps)
        h = np_conv_transpose(params[f"up_{i}_upsample"], h)
    h = np_conv_block(params["final_block"], h, groups)
    return np_conv1d(params["final_conv"], h)


# ---------------------------------------------------------------- parameter count / tree
def ref_param_count(Da, Dc, dsed, dims, k, predict_scale):
    """Parameter count of diffusion_policy's ConditionalUnet1D, from its layer list."""
    conv = lambda ci, co, kk: ci * co * kk + co
    lin = lambda i, o: i * o + o
    gn = lambda c: 2 * c
    cond_dim = dsed + Dc

    def res(ci, co):
        n = conv(ci, co, k) + gn(co) + conv(co, co, k) + gn(co)
        n += lin(cond_dim, 2 * co if predict_scale else co)
        return n + (conv(ci, co, 1) if ci != co else 0)

    n = lin(dsed, 4 * dsed) + lin(4 * dsed, dsed)
    all_dims = (Da,) + tuple(dims)
    in_out = list(zip(all_dims[:-1], all_dims[1:]))
    for i, (a, b) in enumerate(in_out):
        n += res(a, b) + res(b, b) + (conv(b, b, 3) if i < len(in_out) - 1 else 0)
    n += 2 * res(dims[-1], dims[-1])
    for a, b in reversed(in_out[1:]):
        n += res(2 * b, a) + res(a, a) + conv(a, a, 4)  # ConvTranspose1d(a, a, 4): same count
    return n + conv(dims[0], dims[0], k) + gn(dims[0]) + conv(dims[0], Da, 1)


def test_reference_param_count_push_t():
    model = make_denoiser("unet1d", 2, 40, 16)
    x = jax.ShapeDtypeStruct((2, 16, 2), jnp.float32)
    t = jax.ShapeDtypeStruct((2,), jnp.int32)
    c = jax.ShapeDtypeStruct((2, 40), jnp.float32)
    shapes = jax.eval_shape(model.init, jax.random.key(0), x, t, c)["params"]
    assert count_params(shapes) == 65_783_298
    assert ref_param_count(2, 40, 256, (256, 512, 1024), 5, True) == 65_783_298
    # Layer-for-layer spot checks of the reference widths.
    assert shapes["up_0_res_0"]["block_0"]["conv"]["kernel"].shape == (5, 2048, 512)
    assert shapes["up_0_res_0"]["residual"]["kernel"].shape == (1, 2048, 512)
    assert shapes["up_1_res_0"]["film"]["kernel"].shape == (296, 512)
    assert shapes["down_1_downsample"]["kernel"].shape == (3, 512, 512)
    assert shapes["up_1_upsample"]["kernel"].shape == (4, 256, 256)
    assert "down_2_downsample" not in shapes and "residual" not in shapes["mid_0"]
    assert shapes["final_conv"]["kernel"].shape == (1, 256, 2)


@pytest.mark.parametrize(
    "Da,Dc,dsed,dims,k,ps",
    [(2, 40, 256, (256, 512, 1024), 5, False), (3, 10, 16, (16, 32), 3, True), (7, 0, 32, (32, 64, 128, 256), 5, True)],
)
def test_param_count_matches_formula(Da, Dc, dsed, dims, k, ps):
    model = make_denoiser("unet1d", Da, Dc, 16, diffusion_step_embed_dim=dsed, down_dims=dims,
                          kernel_size=k, n_groups=8, cond_predict_scale=ps)
    args = [jax.ShapeDtypeStruct((1, 16, Da), jnp.float32), jax.ShapeDtypeStruct((1,), jnp.int32)]
    if Dc:
        args.append(jax.ShapeDtypeStruct((1, Dc), jnp.float32))
    shapes = jax.eval_shape(model.init, jax.random.key(0), *args)["params"]
    assert count_params(shapes) == ref_param_count(Da, Dc, dsed, dims, k, ps)


# ---------------------------------------------------------------- forward
@pytest.mark.parametrize(
    "dims,k,groups,T",
    [((8, 16), 3, 4, 8), ((8, 16, 32), 5, 4, 16), ((16, 32, 64), 3, 4, 32)],
)
def test_output_shapes(dims, k, groups, T):
    model = make_denoiser("unet1d", 3, 5, T, diffusion_step_embed_dim=8, down_dims=dims, kernel_size=k,
                          n_groups=groups)
    x, t, c = _inputs(2, T, 3, 5)
    params = _init(model, x, t, c)
    y = jax.eval_shape(model.apply, {"params": params}, x, t, c)
    assert y.shape == (2, T, 3) and y.dtype == jnp.float32
    y = jax.eval_shape(model.apply, {"params": params}, x[:1], t[:1], c[:1])
    assert y.shape == (1, T, 3)


@pytest.mark.parametrize("cfg,B", [(SMALL, 3), (WIDE, 32)])
def test_forward_matches_numpy_float64(cfg, B):
    """The default conv impl (every impl is checked on WIDE below)."""
    T, Da, Dc = 8, 2, 6
    model = make_denoiser("unet1d", Da, Dc, T, **cfg)
    x, t, c = _inputs(B, T, Da, Dc)
    params = _init(model, x, t, c)
    got = np.asarray(_apply(model, params, x, t, c))
    want = np_unet(params, x, t, c, cfg)
    scale = np.abs(want).max()
    assert scale > 0.1  # a meaningful, non-degenerate output
    np.testing.assert_allclose(got, want, atol=1e-5 * scale, rtol=1e-5)


def test_film_bias_only_matches_numpy():
    cfg = dict(SMALL, cond_predict_scale=False)
    model = make_denoiser("unet1d", 2, 6, 8, **cfg)
    x, t, c = _inputs(3, 8, 2, 6)
    params = _init(model, x, t, c)
    assert params["mid_0"]["film"]["kernel"].shape == (8 + 6, 16)
    got = np.asarray(_apply(model, params, x, t, c))
    want = np_unet(params, x, t, c, cfg)
    np.testing.assert_allclose(got, want, atol=1e-5 * np.abs(want).max(), rtol=1e-5)


def test_conv_impls_agree_with_numpy_and_each_other():
    """Every conv lowering computes the reference forward (float32 vs float64, ~1e-5)."""
    T, Da, Dc, B = 8, 2, 6, 32
    x, t, c = _inputs(B, T, Da, Dc)
    models = {impl: make_denoiser("unet1d", Da, Dc, T, conv_impl=impl, **WIDE) for impl in CONV_IMPLS}
    params = _init(models["im2col"], x, t, c)
    want = np_unet(params, x, t, c, WIDE)
    scale = np.abs(want).max()
    outs = {impl: np.asarray(_apply(m, params, x, t, c)) for impl, m in models.items()}
    for impl, y in outs.items():
        np.testing.assert_allclose(y, want, atol=1e-5 * scale, rtol=1e-5, err_msg=impl)
        np.testing.assert_allclose(y, outs["im2col"], atol=1e-5 * scale, rtol=1e-5, err_msg=impl)


# ---------------------------------------------------------------- building blocks
@pytest.mark.parametrize("impl", CONV_IMPLS)
@pytest.mark.parametrize("B,T,cin,cout,k", [(2, 6, 3, 5, 3), (3, 4, 40, 7, 5), (80, 4, 40, 8, 5), (2, 2, 48, 4, 5),
                                             (4, 5, 33, 6, 1)])
def test_conv1d_same_matches_numpy(impl, B, T, cin, cout, k):
    rng = np.random.default_rng(3)
    x = rng.standard_normal((B, T, cin)).astype(np.float32)
    w = rng.standard_normal((k, cin, cout)).astype(np.float32)
    got = np.asarray(jax.jit(conv1d_same, static_argnums=(2, 3))(jnp.asarray(x), jnp.asarray(w), None, impl))
    want = np_conv1d({"kernel": w, "bias": np.zeros(cout)}, x.astype(np.float64))
    np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("impl", CONV_IMPLS)
@pytest.mark.parametrize("B,T,cin,k", [(2, 6, 3, 3), (80, 4, 40, 5)])
def test_conv1d_same_gradients_match_numpy(impl, B, T, cin, k):
    """d<g, conv(x, W)>: dW[j] = sum_t xpad[t + j]^T g[t]; dx scatters g[t] W[j]^T back."""
    rng = np.random.default_rng(6)
    cout = 6
    x = rng.standard_normal((B, T, cin)).astype(np.float32)
    w = rng.standard_normal((k, cin, cout)).astype(np.float32)
    g = rng.standard_normal((B, T, cout)).astype(np.float32)
    loss = lambda x, w: jnp.sum(conv1d_same(x, w, None, impl) * g)
    dx, dw = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.asarray(x), jnp.asarray(w))
    p = k // 2
    xp = np.pad(x.astype(np.float64), ((0, 0), (p, p), (0, 0)))
    dxp = np.zeros_like(xp)
    want_dw = np.zeros((k, cin, cout))
    for j in range(k):
        want_dw[j] = np.einsum("btc,bto->co", xp[:, j:j + T], g)
        dxp[:, j:j + T] += g @ w[j].astype(np.float64).T
    np.testing.assert_allclose(np.asarray(dw), want_dw, atol=1e-3, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(dx), dxp[:, p:p + T], atol=1e-4, rtol=1e-5)


def test_resample_layers_match_torch_definitions():
    rng = np.random.default_rng(4)
    x = rng.standard_normal((2, 6, 5)).astype(np.float32)
    zero = np.zeros(7)
    w3 = rng.standard_normal((3, 5, 7)).astype(np.float32)
    w4 = rng.standard_normal((4, 5, 7)).astype(np.float32)
    down = np.asarray(downsample_conv(jnp.asarray(x), jnp.asarray(w3)))
    np.testing.assert_allclose(down, np_downsample({"kernel": w3, "bias": zero}, x.astype(np.float64)), atol=1e-5)
    up = np.asarray(upsample_polyphase(jnp.asarray(x), jnp.asarray(w4)))
    assert up.shape == (2, 12, 7)
    np.testing.assert_allclose(up, np_conv_transpose({"kernel": w4, "bias": zero}, x.astype(np.float64)), atol=1e-5)


def test_group_norm_mish_and_embedding_match_numpy():
    rng = np.random.default_rng(5)
    x = (3.0 * rng.standard_normal((2, 4, 12)) + 1.0).astype(np.float32)
    s = rng.standard_normal(12).astype(np.float32)
    b = rng.standard_normal(12).astype(np.float32)
    got = np.asarray(group_norm(jnp.asarray(x), 3, jnp.asarray(s), jnp.asarray(b)))
    np.testing.assert_allclose(got, np_group_norm({"scale": s, "bias": b}, x.astype(np.float64), 3), atol=1e-5)
    z = np.concatenate([np.linspace(-30, 30, 121), [-1e4, 1e4, 0.0]]).astype(np.float32)
    np.testing.assert_allclose(np.asarray(mish(jnp.asarray(z))), np_mish(z.astype(np.float64)), atol=1e-5, rtol=1e-6)
    ts = np.array([0, 1, 17, 99], np.int32)
    np.testing.assert_allclose(np.asarray(sinusoidal_embedding(jnp.asarray(ts), 16)), np_sinusoidal(ts, 16),
                               atol=1e-5)


def test_layer_init_follows_torch_defaults():
    """Conv/Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) weights and biases; GroupNorm ones/zeros."""
    from dpjax.nets.layers import Conv1d, GroupNorm, Upsample1d

    x = jnp.ones((2, 4, 40))
    cases = [(Conv1d(64, 5), 40 * 5), (Upsample1d(), 40 * 4)]
    for module, fan_in in cases:
        p = module.init(jax.random.key(0), x)["params"]
        bound = 1.0 / math.sqrt(fan_in)
        for leaf in (p["kernel"], p["bias"]):
            leaf = np.asarray(leaf)
            assert np.abs(leaf).max() <= bound and np.abs(leaf).max() > 0.9 * bound
            assert abs(leaf.mean()) < 0.1 * bound
    p = GroupNorm(8).init(jax.random.key(0), x)["params"]
    np.testing.assert_array_equal(p["scale"], np.ones(40))
    np.testing.assert_array_equal(p["bias"], np.zeros(40))


# ---------------------------------------------------------------- validation and dtypes
@pytest.mark.parametrize("horizon,dims", [(10, (8, 16, 32)), (6, (8, 16, 32)), (7, (8, 16))])
def test_horizon_the_unet_cannot_halve_raises(horizon, dims):
    with pytest.raises(ValueError, match="horizon"):
        make_denoiser("unet1d", 2, 4, horizon, down_dims=dims, n_groups=4)


def test_apply_with_wrong_horizon_raises():
    model = make_denoiser("unet1d", 2, 4, 8, diffusion_step_embed_dim=8, down_dims=(8, 16, 32), n_groups=4)
    x, t, c = _inputs(1, 8, 2, 4)
    params = _init(model, x, t, c)
    with pytest.raises(ValueError, match="horizon 6"):
        _apply(model, params, x[:, :6], t, c)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="unknown unet1d options"):
        make_denoiser("unet1d", 2, 4, 8, bogus=1)
    with pytest.raises(ValueError, match="n_groups"):
        make_denoiser("unet1d", 2, 4, 8, down_dims=(12, 16), n_groups=8)
    with pytest.raises(ValueError, match="conv_impl"):
        make_denoiser("unet1d", 2, 4, 8, conv_impl="fft")
    with pytest.raises(ValueError, match="kernel_size"):
        make_denoiser("unet1d", 2, 4, 8, kernel_size=4)


def test_default_conv_impl_is_a_known_impl():
    assert UNET_DEFAULTS["conv_impl"] in CONV_IMPLS


def test_auto_never_picks_lax_conv_for_a_kernel_longer_than_the_input():
    """lax.conv takes seconds there on XLA:CPU (profile_cpu); the choice is static per shape."""
    from dpjax.nets.layers import _auto_impl

    for batch in (1, 8, 256, 4096):
        for length in (1, 2, 4):
            for cin in (2, 64, 1024):
                assert _auto_impl(batch, length, cin, 5) != "xla"
    assert _auto_impl(256, 4, 1024, 5) == "taps"
    assert _auto_impl(1, 16, 256, 5) == "im2col"  # batch-1 sampling: one weight-streaming matmul


def test_auto_on_gpu_uses_lax_conv_for_training_shapes_and_im2col_for_sampling():
    """The H100 measurements behind the per-backend choice (BENCHMARKS.md, 2026-12-14)."""
    from dpjax.nets.layers import _auto_impl

    assert _auto_impl(256, 4, 1024, 5, "gpu") == "xla"   # the deepest level at batch 256
    assert _auto_impl(256, 16, 256, 5, "gpu") == "xla"
    assert _auto_impl(1, 16, 256, 5, "gpu") == "im2col"  # DDIM at batch 1: 4.6 ms vs 12.7 ms
    assert _auto_impl(256, 16, 2, 5, "gpu") == "im2col"  # the 2-channel action input
    assert _auto_impl(256, 4, 1024, 5, "cpu") == "taps"


def test_bfloat16_runs_and_is_close_to_float32():
    T, Da, Dc, B = 8, 2, 6, 32
    x, t, c = _inputs(B, T, Da, Dc)
    m32 = make_denoiser("unet1d", Da, Dc, T, **WIDE)
    m16 = make_denoiser("unet1d", Da, Dc, T, dtype=jnp.bfloat16, **WIDE)
    params = _init(m32, x, t, c)
    y32 = np.asarray(_apply(m32, params, x, t, c))
    y16 = _apply(m16, params, x, t, c)
    assert y16.dtype == jnp.float32
    assert jax.tree.leaves(params)[0].dtype == jnp.float32
    err = np.abs(np.asarray(y16) - y32).max() / np.abs(y32).max()
    assert 0 < err < 5e-2  # bf16 is really used (not bit-identical) but close
