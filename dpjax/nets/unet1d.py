"""Conditional 1-D U-Net denoiser (Chi et al. 2023, ``ConditionalUnet1D``).

Layer for layer the reference network, so parameter counts and semantics
match (the Push-T config has 65,783,298 parameters), but computed
channels-last, with the resampling convolutions written as matmuls and the
stride-1 convolutions lowered per shape (``conv_impl``; see
:mod:`dpjax.nets.layers` and :mod:`dpjax.nets.profile_cpu` for why).

Top-level parameter names (``i`` is the level)::

  step_encoder_dense_0, step_encoder_dense_1
  down_i_res_0, down_i_res_1, down_i_downsample (all but the last level)
  mid_0, mid_1
  up_i_res_0, up_i_res_1, up_i_upsample
  final_block/{conv, norm}, final_conv

and inside each residual block ``block_0/{conv, norm}``, ``film``,
``block_1/{conv, norm}`` and ``residual`` (only when the width changes).
"""

from __future__ import annotations

from typing import Optional, Sequence

import flax.linen as nn
import jax.numpy as jnp

from dpjax.nets.layers import (
    CONV_IMPLS,
    Conv1d,
    Dense,
    Downsample1d,
    Dtype,
    GroupNorm,
    Upsample1d,
    mish,
    sinusoidal_embedding,
)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    features: int
    kernel_size: int
    n_groups: int = 8
    dtype: Optional[Dtype] = None
    conv_impl: str = "auto"

    @nn.compact
    def __call__(self, x):
        x = Conv1d(self.features, self.kernel_size, dtype=self.dtype, impl=self.conv_impl, name="conv")(x)
        x = GroupNorm(self.n_groups, dtype=self.dtype, name="norm")(x)
        return mish(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM conditioning in between and a residual path.

    FiLM: ``Mish -> Linear(cond_dim, 2 * out)``; the first ``out`` outputs are
    the per-channel scale, the last ``out`` the bias (``out = scale * h + bias``).
    Without ``cond_predict_scale`` the Linear has ``out`` outputs, added as a bias.
    """

    features: int
    kernel_size: int = 3
    n_groups: int = 8
    cond_predict_scale: bool = False
    dtype: Optional[Dtype] = None
    conv_impl: str = "auto"

    @nn.compact
    def __call__(self, x, cond):
        out = self.features
        h = Conv1dBlock(out, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, name="block_0")(x)
        n_film = 2 * out if self.cond_predict_scale else out
        embed = Dense(n_film, dtype=self.dtype, name="film")(mish(cond))
        embed = embed.astype(jnp.float32)[:, None, :]  # broadcast over time
        if self.cond_predict_scale:
            h = embed[..., :out] * h + embed[..., out:]
        else:
            h = h + embed
        h = h.astype(x.dtype if self.dtype is None else self.dtype)
        h = Conv1dBlock(out, self.kernel_size, self.n_groups, self.dtype, self.conv_impl, name="block_1")(h)
        if x.shape[-1] != out:
            res = Conv1d(out, 1, dtype=self.dtype, impl=self.conv_impl, name="residual")(x)
        else:
            res = x
        return h + res.astype(h.dtype)


def check_unet_args(
    horizon: Optional[int],
    down_dims: Sequence[int],
    kernel_size: int,
    n_groups: int,
    diffusion_step_embed_dim: int,
    conv_impl: str = "auto",
) -> None:
    """Raise ValueError for a U-Net config that cannot run (or not as the reference)."""
    if len(down_dims) < 1:
        raise ValueError("down_dims must name at least one level")
    if any(int(d) <= 0 for d in down_dims):
        raise ValueError(f"down_dims must be positive, got {tuple(down_dims)}")
    for d in down_dims:
        if d % n_groups != 0:
            raise ValueError(f"down_dims entry {d} is not divisible by n_groups={n_groups}")
    if kernel_size < 1 or kernel_size % 2 != 1:
        raise ValueError(f"kernel_size must be a positive odd number (length-preserving), got {kernel_size}")
    if diffusion_step_embed_dim < 4 or diffusion_step_embed_dim % 2 != 0:
        raise ValueError(f"diffusion_step_embed_dim must be even and >= 4, got {diffusion_step_embed_dim}")
    if conv_impl not in CONV_IMPLS:
        raise ValueError(f"unknown conv_impl {conv_impl!r}; choose one of {CONV_IMPLS}")
    if horizon is not None:
        n_down = len(down_dims) - 1
        factor = 2**n_down
        if horizon <= 0 or horizon % factor != 0:
            raise ValueError(
                f"horizon {horizon} cannot be downsampled {n_down} times by the U-Net; "
                f"use a multiple of {factor}"
            )


class ConditionalUnet1D(nn.Module):
    """The diffusion_policy 1-D conditional U-Net (global conditioning only).

    Attributes:
      input_dim: action dimension ``Da`` (also the output width).
      global_cond_dim: width of ``global_cond`` (0 for none).
      diffusion_step_embed_dim: sinusoidal/step-MLP width.
      down_dims: channels per level; ``len(down_dims) - 1`` downsamplings.
      kernel_size: odd conv kernel size.
      n_groups: GroupNorm groups.
      cond_predict_scale: FiLM predicts scale and bias (True) or bias only.
      dtype: matmul compute dtype (e.g. ``jnp.bfloat16``); params stay float32,
        norms and accumulation are float32, the output is float32.
      conv_impl: lowering of the stride-1 convs, one of ``CONV_IMPLS``:
        ``'auto'`` (default: fastest per shape on XLA:CPU), ``'im2col'``,
        ``'taps'`` or ``'xla'``; all compute the same function.
    """

    input_dim: int
    global_cond_dim: int = 0
    diffusion_step_embed_dim: int = 256
    down_dims: Sequence[int] = (256, 512, 1024)
    kernel_size: int = 3
    n_groups: int = 8
    cond_predict_scale: bool = False
    dtype: Optional[Dtype] = None
    conv_impl: str = "auto"

    @nn.compact
    def __call__(self, x, t, global_cond=None, train: bool = False):
        """Predict the denoising target for ``x`` ``[B, T, Da]`` at steps ``t`` ``[B]``.

        ``train`` is accepted for interface parity; the U-Net has no dropout.
        """
        del train
        down_dims = tuple(self.down_dims)
        if x.ndim != 3 or x.shape[-1] != self.input_dim:
            raise ValueError(f"x must be [B, T, {self.input_dim}], got {x.shape}")
        B, T, _ = x.shape
        check_unet_args(T, down_dims, self.kernel_size, self.n_groups, self.diffusion_step_embed_dim, self.conv_impl)
        t = jnp.asarray(t)
        if t.ndim == 0:
            t = jnp.broadcast_to(t, (B,))
        if t.shape != (B,):
            raise ValueError(f"t must be a scalar or [B]={B}, got shape {t.shape}")

        dt = jnp.float32 if self.dtype is None else self.dtype
        kw = dict(
            kernel_size=self.kernel_size,
            n_groups=self.n_groups,
            cond_predict_scale=self.cond_predict_scale,
            dtype=self.dtype,
            conv_impl=self.conv_impl,
        )

        # Step encoder: sinusoidal -> Linear(4d) -> Mish -> Linear(d).
        dsed = self.diffusion_step_embed_dim
        emb = sinusoidal_embedding(t, dsed)
        emb = Dense(4 * dsed, dtype=self.dtype, name="step_encoder_dense_0")(emb)
        emb = Dense(dsed, dtype=self.dtype, name="step_encoder_dense_1")(mish(emb))
        cond = emb.astype(jnp.float32)
        if self.global_cond_dim:
            if global_cond is None or global_cond.shape != (B, self.global_cond_dim):
                shape = None if global_cond is None else global_cond.shape
                raise ValueError(f"global_cond must be [B, {self.global_cond_dim}] = [{B}, {self.global_cond_dim}], got {shape}")
            cond = jnp.concatenate([cond, global_cond.astype(jnp.float32)], axis=-1)
        elif global_cond is not None:
            raise ValueError("global_cond given but the U-Net was built with global_cond_dim=0")

        h = x.astype(dt)
        skips = []
        for i, dim_out in enumerate(down_dims):
            h = ConditionalResidualBlock1D(dim_out, name=f"down_{i}_res_0", **kw)(h, cond)
            h = ConditionalResidualBlock1D(dim_out, name=f"down_{i}_res_1", **kw)(h, cond)
            skips.append(h)
            if i < len(down_dims) - 1:
                h = Downsample1d(dtype=self.dtype, name=f"down_{i}_downsample")(h)

        h = ConditionalResidualBlock1D(down_dims[-1], name="mid_0", **kw)(h, cond)
        h = ConditionalResidualBlock1D(down_dims[-1], name="mid_1", **kw)(h, cond)

        # The reference pops the deepest skip first and upsamples at every up
        # level (its is_last test never fires), so the lengths line up.
        all_dims = (self.input_dim,) + down_dims
        levels = list(zip(all_dims[:-1], all_dims[1:]))[1:]
        for i, (dim_in, _) in enumerate(reversed(levels)):
            h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = ConditionalResidualBlock1D(dim_in, name=f"up_{i}_res_0", **kw)(h, cond)
            h = ConditionalResidualBlock1D(dim_in, name=f"up_{i}_res_1", **kw)(h, cond)
            h = Upsample1d(dtype=self.dtype, name=f"up_{i}_upsample")(h)

        h = Conv1dBlock(down_dims[0], self.kernel_size, self.n_groups, self.dtype, self.conv_impl, name="final_block")(h)
        out = Conv1d(self.input_dim, 1, dtype=self.dtype, impl=self.conv_impl, name="final_conv")(h)
        return out.astype(jnp.float32)
