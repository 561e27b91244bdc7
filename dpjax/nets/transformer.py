"""Transformer denoiser in the style of diffusion_policy's ``TransformerForDiffusion``.

Tokens:
  * action tokens: ``Linear(Da, E)(x) + pos_emb`` (``horizon`` learned positions);
  * memory ``[time, obs_1..obs_n]``: the sinusoidal step embedding (width E)
    as the first token, then ``global_cond`` ``[B, Dc]`` reshaped to
    ``[B, n_cond_tokens, Dc / n_cond_tokens]`` and embedded by a Linear; a
    learned ``cond_pos_emb`` is added and the memory is encoded by an MLP
    (``n_cond_layers == 0``) or a pre-norm TransformerEncoder.

The trunk is a pre-norm TransformerDecoder (self-attention over action
tokens, cross-attention to the memory, GELU MLP of width 4E), then
LayerNorm + Linear head. With ``causal_attn`` action token ``t`` sees
action tokens ``<= t`` and memory tokens ``s <= t + 1`` (the time token and
the first ``t + 1`` observation tokens), the reference's masks. Dropout
follows PyTorch's layers: on the embeddings (``p_drop_emb``) and, with
``p_drop_attn``, on attention probabilities, each residual branch and
inside the MLP. Init follows the reference: Linear/attention weights
normal(0.02), biases zero, positional embeddings normal(0.02).
"""

from __future__ import annotations

from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from dpjax.nets.layers import Dense, Dtype, mish, sinusoidal_embedding

_normal = nn.initializers.normal(0.02)
_zeros = nn.initializers.zeros


def _dense(features, dtype, name):
    return Dense(features, dtype=dtype, kernel_init=_normal, bias_init=_zeros, name=name)


def _layer_norm(dtype, name):
    # PyTorch LayerNorm eps; stats in float32 whatever the compute dtype.
    return nn.LayerNorm(epsilon=1e-5, dtype=dtype, param_dtype=jnp.float32, name=name)


class MultiHeadAttention(nn.Module):
    """Multi-head attention with PyTorch ``nn.MultiheadAttention``'s parameters.

    Projections ``q: E->E``, ``kv: E->2E`` and ``out: E->E`` (each with
    bias): ``4E^2 + 4E`` parameters, as torch's packed ``in_proj`` + ``out_proj``.
    ``mask`` is boolean ``[Tq, Tk]``, True where attending is allowed.
    """

    n_head: int
    p_drop: float = 0.0
    dtype: Optional[Dtype] = None

    @nn.compact
    def __call__(self, q_in, kv_in, mask=None, train: bool = False):
        B, Tq, E = q_in.shape
        Tk = kv_in.shape[1]
        H = self.n_head
        D = E // H
        q = _dense(E, self.dtype, "query")(q_in).reshape(B, Tq, H, D)
        kv = _dense(2 * E, self.dtype, "key_value")(kv_in).reshape(B, Tk, 2, H, D)
        k, v = kv[:, :, 0], kv[:, :, 1]
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) / jnp.sqrt(D)
        if mask is not None:
            logits = jnp.where(mask[None, None], logits, jnp.finfo(jnp.float32).min)
        probs = jax.nn.softmax(logits, axis=-1)
        probs = nn.Dropout(self.p_drop, deterministic=not train)(probs)
        out = jnp.einsum("bhqk,bkhd->bqhd", probs.astype(v.dtype), v, preferred_element_type=jnp.float32)
        return _dense(E, self.dtype, "out")(out.reshape(B, Tq, E).astype(v.dtype))


class FeedForward(nn.Module):
    """Linear(E, 4E) -> GELU (exact) -> Dropout -> Linear(4E, E)."""

    p_drop: float = 0.0
    dtype: Optional[Dtype] = None

    @nn.compact
    def __call__(self, x, train: bool = False):
        E = x.shape[-1]
        h = _dense(4 * E, self.dtype, "dense_0")(x)
        h = jax.nn.gelu(h, approximate=False)
        h = nn.Dropout(self.p_drop, deterministic=not train)(h)
        return _dense(E, self.dtype, "dense_1")(h)


class EncoderLayer(nn.Module):
    """Pre-norm encoder layer: ``x += SA(LN(x))``; ``x += FF(LN(x))``."""

    n_head: int
    p_drop: float = 0.0
    dtype: Optional[Dtype] = None

    @nn.compact
    def __call__(self, x, train: bool = False):
        drop = lambda y: nn.Dropout(self.p_drop, deterministic=not train)(y)
        h = _layer_norm(self.dtype, "norm_0")(x)
        x = x + drop(MultiHeadAttention(self.n_head, self.p_drop, self.dtype, name="self_attn")(h, h, None, train))
        h = _layer_norm(self.dtype, "norm_1")(x)
        return x + drop(FeedForward(self.p_drop, self.dtype, name="mlp")(h, train))


class DecoderLayer(nn.Module):
    """Pre-norm decoder layer: self-attention, cross-attention, MLP, each residual."""

    n_head: int
    p_drop: float = 0.0
    dtype: Optional[Dtype] = None

    @nn.compact
    def __call__(self, x, memory, self_mask=None, memory_mask=None, train: bool = False):
        drop = lambda y: nn.Dropout(self.p_drop, deterministic=not train)(y)
        h = _layer_norm(self.dtype, "norm_0")(x)
        x = x + drop(MultiHeadAttention(self.n_head, self.p_drop, self.dtype, name="self_attn")(h, h, self_mask, train))
        h = _layer_norm(self.dtype, "norm_1")(x)
        x = x + drop(
            MultiHeadAttention(self.n_head, self.p_drop, self.dtype, name="cross_attn")(h, memory, memory_mask, train)
        )
        h = _layer_norm(self.dtype, "norm_2")(x)
        return x + drop(FeedForward(self.p_drop, self.dtype, name="mlp")(h, train))


def check_transformer_args(
    horizon: int, global_cond_dim: int, n_layer: int, n_head: int, n_emb: int,
    p_drop_emb: float, p_drop_attn: float, n_cond_layers: int, n_cond_tokens: int,
) -> None:
    """Raise ValueError for a transformer config that cannot run."""
    if horizon <= 0:
        raise ValueError(f"horizon must be positive, got {horizon}")
    if n_layer < 1:
        raise ValueError(f"n_layer must be >= 1, got {n_layer}")
    if n_head < 1 or n_emb % n_head != 0:
        raise ValueError(f"n_emb={n_emb} must be divisible by n_head={n_head}")
    if n_emb < 4 or n_emb % 2 != 0:
        raise ValueError(f"n_emb must be even and >= 4 (sinusoidal time token), got {n_emb}")
    for name, p in (("p_drop_emb", p_drop_emb), ("p_drop_attn", p_drop_attn)):
        if not 0.0 <= p < 1.0:
            raise ValueError(f"{name} must be in [0, 1), got {p}")
    if n_cond_layers < 0:
        raise ValueError(f"n_cond_layers must be >= 0, got {n_cond_layers}")
    if n_cond_tokens < 1:
        raise ValueError(f"n_cond_tokens must be >= 1, got {n_cond_tokens}")
    if global_cond_dim <= 0 or global_cond_dim % n_cond_tokens != 0:
        raise ValueError(
            f"global_cond_dim={global_cond_dim} must be positive and divisible by n_cond_tokens={n_cond_tokens}"
        )


class TransformerDenoiser(nn.Module):
    """Transformer denoiser; defaults are the reference Push-T low-dim config.

    Attributes:
      input_dim: action dimension ``Da`` (also the output width).
      global_cond_dim: width of ``global_cond``, split into ``n_cond_tokens`` tokens.
      horizon: number of action tokens (length of ``pos_emb``).
      n_layer, n_head, n_emb: decoder depth, heads and width.
      p_drop_emb, p_drop_attn: dropout rates (used only with ``train=True``).
      causal_attn: causal self-attention and the reference memory mask.
      n_cond_layers: 0 for an MLP memory encoder, else encoder layers.
      n_cond_tokens: observation tokens (e.g. ``n_obs_steps``).
      dtype: matmul compute dtype; params float32, output float32.
    """

    input_dim: int
    global_cond_dim: int
    horizon: int
    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 256
    p_drop_emb: float = 0.0
    p_drop_attn: float = 0.3
    causal_attn: bool = True
    n_cond_layers: int = 0
    n_cond_tokens: int = 1
    dtype: Optional[Dtype] = None

    @nn.compact
    def __call__(self, x, t, global_cond, train: bool = False):
        """Predict the denoising target for ``x`` ``[B, T, Da]`` (``T <= horizon``)."""
        check_transformer_args(
            self.horizon, self.global_cond_dim, self.n_layer, self.n_head, self.n_emb,
            self.p_drop_emb, self.p_drop_attn, self.n_cond_layers, self.n_cond_tokens,
        )
        if x.ndim != 3 or x.shape[-1] != self.input_dim:
            raise ValueError(f"x must be [B, T, {self.input_dim}], got {x.shape}")
        B, T, _ = x.shape
        if T > self.horizon:
            raise ValueError(f"x has {T} steps but the transformer was built for horizon {self.horizon}")
        if global_cond is None or global_cond.shape != (B, self.global_cond_dim):
            shape = None if global_cond is None else global_cond.shape
            raise ValueError(f"global_cond must be [{B}, {self.global_cond_dim}], got {shape}")
        t = jnp.asarray(t)
        if t.ndim == 0:
            t = jnp.broadcast_to(t, (B,))
        if t.shape != (B,):
            raise ValueError(f"t must be a scalar or [B]={B}, got shape {t.shape}")

        E = self.n_emb
        drop_emb = nn.Dropout(self.p_drop_emb, deterministic=not train)
        n_mem = 1 + self.n_cond_tokens

        # Memory: [time token, observation tokens].
        time_tok = sinusoidal_embedding(t, E)[:, None, :]
        obs = global_cond.reshape(B, self.n_cond_tokens, self.global_cond_dim // self.n_cond_tokens)
        obs_tok = _dense(E, self.dtype, "cond_obs_emb")(obs.astype(jnp.float32)).astype(jnp.float32)
        cond_pos = self.param("cond_pos_emb", _normal, (1, n_mem, E), jnp.float32)
        # Residual streams stay float32; Dense casts its input to the compute dtype.
        mem = drop_emb(jnp.concatenate([time_tok, obs_tok], axis=1) + cond_pos)
        if self.n_cond_layers == 0:
            h = _dense(4 * E, self.dtype, "cond_encoder_dense_0")(mem)
            mem = _dense(E, self.dtype, "cond_encoder_dense_1")(mish(h))
        else:
            for i in range(self.n_cond_layers):
                mem = EncoderLayer(self.n_head, self.p_drop_attn, self.dtype, name=f"cond_encoder_{i}")(mem, train)

        # Action tokens.
        tok = _dense(E, self.dtype, "input_emb")(x.astype(jnp.float32)).astype(jnp.float32)
        pos = self.param("pos_emb", _normal, (1, self.horizon, E), jnp.float32)
        h = drop_emb(tok + pos[:, :T])

        self_mask = memory_mask = None
        if self.causal_attn:
            ti = jnp.arange(T)[:, None]
            self_mask = jnp.arange(T)[None, :] <= ti
            # Memory token s is visible to action t iff s <= t + 1 (s = 0 is time).
            memory_mask = jnp.arange(n_mem)[None, :] <= ti + 1

        for i in range(self.n_layer):
            h = DecoderLayer(self.n_head, self.p_drop_attn, self.dtype, name=f"decoder_{i}")(
                h, mem, self_mask, memory_mask, train
            )
        h = _layer_norm(self.dtype, "ln_f")(h)
        return _dense(self.input_dim, self.dtype, "head")(h).astype(jnp.float32)
