"""Denoiser networks: the conditional 1-D U-Net and the transformer.

Both are Flax linen modules called as ``model.apply({'params': p}, x, t,
global_cond, train=False, rngs=...)`` with ``x`` ``[B, T, Da]``, ``t`` ``[B]``
and ``global_cond`` ``[B, Dc]``, returning float32 ``[B, T, Da]``. The
transformer draws from the ``'dropout'`` rng only when ``train=True``.
"""

from __future__ import annotations


import flax.linen as nn

from dpjax.nets.layers import count_params, mish, sinusoidal_embedding
from dpjax.nets.transformer import TransformerDenoiser, check_transformer_args
from dpjax.nets.unet1d import ConditionalUnet1D, check_unet_args

DENOISERS = ("unet1d", "transformer")

# Reference defaults: diffusion_policy's Push-T low-dim configs.
UNET_DEFAULTS = dict(
    diffusion_step_embed_dim=256,
    down_dims=(256, 512, 1024),
    kernel_size=5,
    n_groups=8,
    cond_predict_scale=True,
    dtype=None,
    conv_impl="auto",
)
TRANSFORMER_DEFAULTS = dict(
    n_layer=8,
    n_head=4,
    n_emb=256,
    p_drop_emb=0.0,
    p_drop_attn=0.3,
    causal_attn=True,
    n_cond_layers=0,
    n_cond_tokens=1,
    dtype=None,
)


def _positive_int(name, value):
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def make_denoiser(name: str, action_dim: int, global_cond_dim: int, horizon: int, **kwargs) -> nn.Module:
    """Build a validated denoiser.

    Args:
      name: ``'unet1d'`` or ``'transformer'``.
      action_dim: ``Da``.
      global_cond_dim: ``Dc`` (observation features, flattened over steps).
      horizon: action chunk length ``T`` the network will see.
      **kwargs: overrides of ``UNET_DEFAULTS`` / ``TRANSFORMER_DEFAULTS``
        (``dtype`` is the matmul compute dtype, e.g. ``jnp.bfloat16``).

    Raises:
      ValueError: unknown name or keyword, or a config that cannot run, e.g.
        a horizon the U-Net cannot halve ``len(down_dims) - 1`` times.
    """
    if name not in DENOISERS:
        raise ValueError(f"unknown denoiser {name!r}; choose one of {DENOISERS}")
    _positive_int("action_dim", action_dim)
    _positive_int("horizon", horizon)
    if isinstance(global_cond_dim, bool) or not isinstance(global_cond_dim, int) or global_cond_dim < 0:
        raise ValueError(f"global_cond_dim must be a non-negative int, got {global_cond_dim!r}")
    defaults = UNET_DEFAULTS if name == "unet1d" else TRANSFORMER_DEFAULTS
    unknown = sorted(set(kwargs) - set(defaults))
    if unknown:
        raise ValueError(f"unknown {name} options {unknown}; allowed: {sorted(defaults)}")
    cfg = {**defaults, **kwargs}
    if name == "unet1d":
        cfg["down_dims"] = tuple(int(d) for d in cfg["down_dims"])
        check_unet_args(horizon, cfg["down_dims"], cfg["kernel_size"], cfg["n_groups"],
                        cfg["diffusion_step_embed_dim"], cfg["conv_impl"])
        return ConditionalUnet1D(input_dim=action_dim, global_cond_dim=global_cond_dim, **cfg)
    check_transformer_args(horizon, global_cond_dim, cfg["n_layer"], cfg["n_head"], cfg["n_emb"],
                           cfg["p_drop_emb"], cfg["p_drop_attn"], cfg["n_cond_layers"], cfg["n_cond_tokens"])
    return TransformerDenoiser(input_dim=action_dim, global_cond_dim=global_cond_dim, horizon=horizon, **cfg)


__all__ = [
    "DENOISERS",
    "TRANSFORMER_DEFAULTS",
    "UNET_DEFAULTS",
    "ConditionalUnet1D",
    "TransformerDenoiser",
    "count_params",
    "make_denoiser",
    "mish",
    "sinusoidal_embedding",
]
