"""TransformerDenoiser: shapes, masks, dropout and parameter count."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.nets import TRANSFORMER_DEFAULTS, count_params, make_denoiser

TINY = dict(n_layer=2, n_head=2, n_emb=16, p_drop_emb=0.0, p_drop_attn=0.3, n_cond_tokens=2)
T, DA, DC = 8, 2, 6


def _inputs(B=2, steps=T, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((B, steps, DA)).astype(np.float32)
    t = rng.integers(0, 100, size=(B,)).astype(np.int32)
    c = rng.standard_normal((B, DC)).astype(np.float32)
    return x, t, c


def _params(model, x, t, c, seed=0):
    """Random parameters for the model's tree (numpy draws on eval_shape; see test_unet1d)."""
    shapes = jax.eval_shape(model.init, jax.random.key(0), x, t, c)["params"]
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = jax.tree_util.keystr(path)
        if "norm" in name or "ln_f" in name:
            base = 1.0 if "scale" in name else 0.0
            return jnp.asarray(base + 0.1 * rng.standard_normal(leaf.shape), jnp.float32)
        fan_in = max(math.prod(leaf.shape[:-1]), 1)
        std = 0.1 if len(leaf.shape) == 1 else 1.0 / math.sqrt(fan_in)
        return jnp.asarray(std * rng.standard_normal(leaf.shape), jnp.float32)

    return jax.tree_util.tree_map_with_path(draw, shapes)


_JITTED = {}


def _apply(model, params, x, t, c, train=False, key=None):
    k = (model, train)
    if k not in _JITTED:
        if train:
            _JITTED[k] = jax.jit(lambda p, x, t, c, key: model.apply(
                {"params": p}, x, t, c, train=True, rngs={"dropout": key}))
        else:
            _JITTED[k] = jax.jit(lambda p, x, t, c, key: model.apply({"params": p}, x, t, c))
    return np.asarray(_JITTED[k](params, x, t, c, key))


def ref_param_count(Da, Dc, horizon, L, E, n_tok, n_cond_layers):
    """The reference TransformerForDiffusion's parameters, layer by layer."""
    lin = lambda i, o: i * o + o
    ln = 2 * E
    mha = 4 * E * E + 4 * E  # torch MultiheadAttention: in_proj 3E x E (+3E), out_proj E x E (+E)
    mlp = lin(E, 4 * E) + lin(4 * E, E)
    n = lin(Da, E) + horizon * E  # input_emb, pos_emb
    n += lin(Dc // n_tok, E) + (1 + n_tok) * E  # cond_obs_emb, cond_pos_emb (time token first)
    if n_cond_layers == 0:
        n += lin(E, 4 * E) + lin(4 * E, E)
    else:
        n += n_cond_layers * (2 * ln + mha + mlp)
    n += L * (3 * ln + 2 * mha + mlp)  # decoder: self-attn, cross-attn, MLP, three norms
    return n + ln + lin(E, Da)  # ln_f, head


@pytest.mark.parametrize("Da,Dc,horizon,L,E,n_tok,n_cond_layers", [
    (2, 40, 16, 8, 256, 2, 0),  # the Push-T low-dim config
    (10, 20, 10, 3, 64, 4, 2),
])
def test_param_count_matches_formula(Da, Dc, horizon, L, E, n_tok, n_cond_layers):
    model = make_denoiser("transformer", Da, Dc, horizon, n_layer=L, n_emb=E, n_cond_tokens=n_tok,
                          n_cond_layers=n_cond_layers)
    args = (jax.ShapeDtypeStruct((1, horizon, Da), jnp.float32), jax.ShapeDtypeStruct((1,), jnp.int32),
            jax.ShapeDtypeStruct((1, Dc), jnp.float32))
    shapes = jax.eval_shape(model.init, jax.random.key(0), *args)["params"]
    assert count_params(shapes) == ref_param_count(Da, Dc, horizon, L, E, n_tok, n_cond_layers)


@pytest.mark.parametrize("steps", [T, 5])
def test_output_shapes(steps):
    model = make_denoiser("transformer", DA, DC, T, **TINY)
    x, t, c = _inputs(3, steps)
    params = _params(model, *_inputs(3))
    y = jax.eval_shape(model.apply, {"params": params}, x, t, c)
    assert y.shape == (3, steps, DA) and y.dtype == jnp.float32
    with pytest.raises(ValueError, match="horizon"):
        jax.eval_shape(model.apply, {"params": params}, *_inputs(3, T + 1))


def test_causal_self_attention():
    """With causal_attn a later action token cannot change earlier outputs; without it, it does."""
    x, t, c = _inputs()
    x2 = x.copy()
    x2[:, 5] += 1.0
    for causal in (True, False):
        model = make_denoiser("transformer", DA, DC, T, causal_attn=causal, **TINY)
        params = _params(model, x, t, c)
        y, y2 = _apply(model, params, x, t, c), _apply(model, params, x2, t, c)
        assert np.abs(y2[:, 5:] - y[:, 5:]).max() > 1e-3
        if causal:
            np.testing.assert_allclose(y2[:, :5], y[:, :5], atol=1e-6)
        else:
            assert np.abs(y2[:, :5] - y[:, :5]).max() > 1e-3


def test_causal_memory_mask():
    """Action t sees the time token and observation tokens 0..t (memory index s <= t + 1)."""
    x, t, c = _inputs()
    c2 = c.copy()
    c2[:, DC // 2:] += 1.0  # the second observation token (memory index 2): hidden from action 0
    for causal in (True, False):
        model = make_denoiser("transformer", DA, DC, T, causal_attn=causal, **TINY)
        params = _params(model, x, t, c)
        y, y2 = _apply(model, params, x, t, c), _apply(model, params, x, t, c2)
        assert np.abs(y2[:, 1:] - y[:, 1:]).max() > 1e-3
        if causal:
            np.testing.assert_allclose(y2[:, 0], y[:, 0], atol=1e-6)
        else:
            assert np.abs(y2[:, 0] - y[:, 0]).max() > 1e-3


def test_dropout_only_in_training():
    x, t, c = _inputs()
    model = make_denoiser("transformer", DA, DC, T, **dict(TINY, n_layer=1, p_drop_emb=0.1))
    params = _params(model, x, t, c)
    k1, k2 = jax.random.key(1), jax.random.key(2)
    ev = _apply(model, params, x, t, c)
    np.testing.assert_array_equal(ev, _apply(model, params, x, t, c))
    tr1 = _apply(model, params, x, t, c, train=True, key=k1)
    np.testing.assert_array_equal(tr1, _apply(model, params, x, t, c, train=True, key=k1))
    assert np.abs(tr1 - _apply(model, params, x, t, c, train=True, key=k2)).max() > 1e-3
    assert np.abs(tr1 - ev).max() > 1e-3
    # Zero rates: training mode is the eval forward.
    model0 = make_denoiser("transformer", DA, DC, T, **dict(TINY, n_layer=1, p_drop_attn=0.0))
    np.testing.assert_allclose(_apply(model0, params, x, t, c, train=True, key=k1),
                               _apply(model0, params, x, t, c), atol=1e-6)


def test_bfloat16_runs_and_is_close_to_float32():
    x, t, c = _inputs()
    m32 = make_denoiser("transformer", DA, DC, T, **TINY)
    m16 = make_denoiser("transformer", DA, DC, T, **dict(TINY, dtype=jnp.bfloat16))
    params = _params(m32, x, t, c)
    y32 = _apply(m32, params, x, t, c)
    y16 = _apply(m16, params, x, t, c)
    assert y16.dtype == np.float32
    err = np.abs(y16 - y32).max() / np.abs(y32).max()
    assert 0 < err < 5e-2


def test_bad_configs_raise():
    with pytest.raises(ValueError, match="divisible by n_head"):
        make_denoiser("transformer", DA, DC, T, n_emb=18, n_head=4)
    with pytest.raises(ValueError, match="n_cond_tokens"):
        make_denoiser("transformer", DA, 7, T, n_cond_tokens=2)
    with pytest.raises(ValueError, match="p_drop_attn"):
        make_denoiser("transformer", DA, DC, T, p_drop_attn=1.0)
    with pytest.raises(ValueError, match="unknown transformer options"):
        make_denoiser("transformer", DA, DC, T, down_dims=(8,))
    assert TRANSFORMER_DEFAULTS["causal_attn"] is True
