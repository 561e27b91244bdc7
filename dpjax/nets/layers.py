"""Shared building blocks for the denoiser networks.

Everything here works on channels-last arrays ``[B, T, C]``. Convolution
kernels are stored as ``[k, Cin, Cout]`` with PyTorch's tap order, so a
reference ``torch.nn.Conv1d`` weight ``w[o, c, j]`` maps to ``kernel[j, c, o]``
and a ``torch.nn.ConvTranspose1d`` weight ``w[c, o, j]`` maps to
``kernel[j, c, o]``. The *compute* form is chosen for speed, not for
resemblance (numbers in :mod:`dpjax.nets.profile_cpu`): XLA:CPU is very slow
on transposed convolutions and on ``lax.conv`` when the kernel is longer than
the input (the U-Net's deepest level), so the resampling convs are always
matmuls and the stride-1 convs pick a lowering per shape (``conv_impl``).
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

Dtype = Any
Array = jax.Array

CONV_IMPLS = ("auto", "im2col", "taps", "xla")
# Below this input width a per-tap matmul is too thin to be efficient; "taps" uses im2col.
TAPS_MIN_CHANNELS = 32
# "auto" (see _auto_impl) uses im2col below this many rows (batch * length): with few
# rows a conv just streams its weights once, which one matmul does best.
AUTO_TAPS_MIN_ROWS = 256


def mish(x: Array) -> Array:
    """Mish activation ``x * tanh(softplus(x))``.

    Uses the identity ``tanh(log(1 + e^x)) = n / (n + 2)`` with
    ``n = e^x (e^x + 2)``: one exp and one divide instead of exp, log1p and
    tanh. The exponent is clamped at 20, where the ratio is 1 in float32,
    which keeps ``n`` finite; the clamp also gives the right slope (1) there.
    """
    e = jnp.exp(jnp.minimum(x, 20.0).astype(jnp.result_type(x, jnp.float32)))
    n = e * (e + 2.0)
    return (x * (n / (n + 2.0))).astype(x.dtype)


def sinusoidal_embedding(t: Array, dim: int) -> Array:
    """Sinusoidal timestep embedding, laid out as in diffusion_policy.

    ``freq_i = exp(-i * log(10000) / (half - 1))`` for ``i < half = dim // 2``;
    the output is ``[sin(t * freq), cos(t * freq)]`` (all sines first).

    Args:
      t: timesteps, shape ``[B]`` (int or float) or a scalar.
      dim: embedding width, even and at least 4.

    Returns:
      float32 array ``[B, dim]`` (``[1, dim]`` for a scalar ``t``).
    """
    if dim % 2 != 0 or dim < 4:
        raise ValueError(f"sinusoidal embedding dim must be even and >= 4, got {dim}")
    t = jnp.asarray(t, jnp.float32)
    if t.ndim == 0:
        t = t[None]
    if t.ndim != 1:
        raise ValueError(f"timesteps must have shape [B], got {t.shape}")
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * (-math.log(10000.0) / (half - 1)))
    args = t[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


def torch_uniform_init(fan_in: int) -> Callable:
    """PyTorch's default Linear/Conv init: ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``.

    (``kaiming_uniform_(a=sqrt(5))`` reduces to this bound.) Used for weights
    and biases alike so a fresh network starts from the same distribution as
    the reference.
    """
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _compute_dtype(dtype: Optional[Dtype], *arrays) -> Dtype:
    return dtype if dtype is not None else jnp.result_type(*arrays)


def _matmul(x: Array, w: Array, dtype: Dtype) -> Array:
    """``x[..., K] @ w[K, N]`` in ``dtype`` with float32 accumulation."""
    y = lax.dot_general(
        x.astype(dtype),
        w.astype(dtype),
        (((x.ndim - 1,), (0,)), ((), ())),
        preferred_element_type=jnp.float32,
    )
    return y


def _shift(x: Array, offset: int) -> Array:
    """``out[:, t] = x[:, t + offset]`` along axis 1, zero outside the range."""
    if offset == 0:
        return x
    T = x.shape[1]
    if abs(offset) >= T:
        return jnp.zeros_like(x)
    pad = [(0, 0)] * x.ndim
    if offset > 0:
        pad[1] = (0, offset)
        return jnp.pad(x[:, offset:], pad)
    pad[1] = (-offset, 0)
    return jnp.pad(x[:, :offset], pad)


def conv1d_same(x: Array, kernel: Array, dtype: Optional[Dtype] = None, impl: str = "auto") -> Array:
    """Stride-1 Conv1d with zero padding ``k // 2`` (PyTorch ``padding=k//2``).

    ``out[t] = sum_j x[t + j - k//2] @ kernel[j]``. The lowerings compute the
    same function (float32 results agree to ~1e-6 relative):

    * ``'im2col'``: stack the k shifted copies along channels, one matmul with
      ``K = k * Cin`` (multiplies the zero padding too);
    * ``'taps'``: one matmul per tap over only the rows it reaches (no padding
      multiplied; inputs narrower than ``TAPS_MIN_CHANNELS`` use im2col);
    * ``'xla'``: ``lax.conv_general_dilated`` (NWC/WIO);
    * ``'auto'`` (the default): per shape and backend, the fastest measured,
      see :func:`_auto_impl`.

    Args:
      x: ``[B, T, Cin]``.
      kernel: ``[k, Cin, Cout]`` with odd ``k``.
      dtype: matmul input dtype (accumulation is float32); default: promote
        ``x`` and ``kernel``.
      impl: one of ``CONV_IMPLS``.

    Returns:
      float32 ``[B, T, Cout]``.
    """
    k, cin, cout = kernel.shape
    if k % 2 != 1:
        raise ValueError(f"conv kernel size must be odd to keep the length, got {k}")
    if x.shape[-1] != cin:
        raise ValueError(f"conv input has {x.shape[-1]} channels, kernel expects {cin}")
    if impl not in CONV_IMPLS:
        raise ValueError(f"unknown conv impl {impl!r}; choose one of {CONV_IMPLS}")
    dtype = _compute_dtype(dtype, x, kernel)
    p = k // 2
    if impl == "auto":
        impl = _auto_impl(x.shape[0], x.shape[1], cin, k, jax.default_backend())
    if impl == "taps" and cin < TAPS_MIN_CHANNELS:
        impl = "im2col"
    if impl == "xla":
        return lax.conv_general_dilated(
            x.astype(dtype),
            kernel.astype(dtype),
            window_strides=(1,),
            padding=[(p, p)],
            dimension_numbers=("NWC", "WIO", "NWC"),
            preferred_element_type=jnp.float32,
        )
    if k == 1:
        return _matmul(x, kernel[0], dtype)
    xc = x.astype(dtype)
    if impl == "taps":
        return _conv_taps(xc, kernel, dtype)
    cols = jnp.concatenate([_shift(xc, j - p) for j in range(k)], axis=-1)
    return _matmul(cols, kernel.reshape(k * cin, cout), dtype)


def _auto_impl(batch: int, length: int, cin: int, k: int, backend: str = "cpu") -> str:
    """The fastest lowering for one conv shape, measured per backend.

    * few rows (``batch * length < AUTO_TAPS_MIN_ROWS``, e.g. sampling at
      batch 1), thin inputs (the action channels) or ``k == 1``: im2col, one
      matmul that streams the weights once (on the H100 too: DDIM-10 at
      batch 1 took 4.6 ms with im2col and 12.7 ms with ``lax.conv``);
    * on GPU otherwise ``lax.conv``: cuDNN handles every length, and the
      reference train step took 11.7 ms with it against 13.8 ms with the
      CPU choice below (H100, BENCHMARKS.md);
    * on CPU with ``length >= k``: ``lax.conv``, the fastest there (forward
      and both gradients);
    * on CPU with ``length < k`` (the U-Net's deepest level, ``T = 4, k = 5``):
      per-tap matmuls. XLA:CPU's ``lax.conv`` is pathological there (seconds
      instead of milliseconds for the forward and the input gradient) and
      im2col spends 30% of its work on the zero padding.
    """
    if k == 1 or cin < TAPS_MIN_CHANNELS or batch * length < AUTO_TAPS_MIN_ROWS:
        return "im2col"
    if backend != "cpu":
        return "xla"
    return "xla" if length >= k else "taps"


def _conv_taps(x: Array, kernel: Array, dtype: Dtype) -> Array:
    """Stride-1 'same' conv as one matmul per tap on the rows the tap reaches.

    Tap ``j`` (offset ``o = j - k//2``) adds ``x[t + o] @ kernel[j]`` to the
    outputs ``t`` with ``0 <= t + o < T``, so it only multiplies those
    ``T - |o|`` rows: the zero padding is never multiplied (im2col multiplies
    it, which is 30% of the work at ``T = 4, k = 5``).
    """
    k = kernel.shape[0]
    T = x.shape[1]
    p = k // 2
    # split (not k slices): its transpose concatenates the per-tap weight
    # gradients instead of zero-padding each one to the full kernel and adding.
    taps = jnp.split(kernel, k, axis=0)
    out = None
    for j in range(k):
        o = j - p
        n = T - abs(o)
        if n <= 0:
            continue
        src = x[:, max(o, 0):max(o, 0) + n]
        y = _matmul(src, taps[j][0], dtype)
        lo = max(-o, 0)
        if n < T:
            y = jnp.pad(y, ((0, 0), (lo, T - n - lo), (0, 0)))
        out = y if out is None else out + y
    return out


def downsample_conv(x: Array, kernel: Array, dtype: Optional[Dtype] = None) -> Array:
    """PyTorch ``Conv1d(k=3, stride=2, padding=1)`` on an even-length input.

    ``out[m] = x[2m-1] @ kernel[0] + x[2m] @ kernel[1] + x[2m+1] @ kernel[2]``,
    computed as one matmul on the stacked taps (a free reshape pairs
    ``x[2m], x[2m+1]``; ``x[2m-1]`` is the previous pair's second half).

    Args:
      x: ``[B, T, C]`` with even ``T``.
      kernel: ``[3, C, Cout]``.

    Returns:
      float32 ``[B, T // 2, Cout]``.
    """
    B, T, C = x.shape
    if kernel.shape[:2] != (3, C):
        raise ValueError(f"downsample kernel must be [3, {C}, Cout], got {kernel.shape}")
    if T % 2 != 0:
        raise ValueError(f"downsample needs an even length, got {T}")
    dtype = _compute_dtype(dtype, x, kernel)
    pairs = x.astype(dtype).reshape(B, T // 2, 2 * C)
    prev = _shift(pairs[..., C:], -1)
    cols = jnp.concatenate([prev, pairs], axis=-1)
    return _matmul(cols, kernel.reshape(3 * C, kernel.shape[-1]), dtype)


def upsample_polyphase(x: Array, kernel: Array, dtype: Optional[Dtype] = None) -> Array:
    """PyTorch ``ConvTranspose1d(k=4, stride=2, padding=1)``: length ``T -> 2T``.

    The transposed conv writes ``x[i] @ kernel[j]`` to output ``2i - 1 + j``.
    Split by output parity (polyphase) it is
    ``out[2m] = x[m] @ kernel[1] + x[m-1] @ kernel[3]`` and
    ``out[2m+1] = x[m] @ kernel[2] + x[m+1] @ kernel[0]``.
    All four taps come from one matmul ``x @ [k0 k1 k2 k3]`` (no zero
    padding of the input, no wasted products); the shifts and the
    interleave are cheap copies. XLA:CPU runs this an order of magnitude
    faster than a strided transposed convolution.

    Args:
      x: ``[B, T, Cin]``.
      kernel: ``[4, Cin, Cout]`` in PyTorch tap order.

    Returns:
      float32 ``[B, 2T, Cout]``.
    """
    B, T, C = x.shape
    if kernel.shape[:2] != (4, C):
        raise ValueError(f"upsample kernel must be [4, {C}, Cout], got {kernel.shape}")
    cout = kernel.shape[-1]
    dtype = _compute_dtype(dtype, x, kernel)
    w = jnp.transpose(kernel, (1, 0, 2)).reshape(C, 4 * cout)
    y = _matmul(x, w, dtype).reshape(B, T, 4, cout)
    even = y[:, :, 1] + _shift(y[:, :, 3], -1)
    odd = y[:, :, 2] + _shift(y[:, :, 0], 1)
    return jnp.stack([even, odd], axis=2).reshape(B, 2 * T, cout)


def group_norm(x: Array, num_groups: int, scale: Array, bias: Array, eps: float = 1e-5) -> Array:
    """GroupNorm over (time, channels-in-group) of ``[B, T, C]``, stats in float32."""
    B, T, C = x.shape
    if C % num_groups != 0:
        raise ValueError(f"{C} channels cannot be split into {num_groups} groups")
    xf = x.astype(jnp.float32).reshape(B, T, num_groups, C // num_groups)
    mean = jnp.mean(xf, axis=(1, 3), keepdims=True)
    centered = xf - mean
    var = jnp.mean(jnp.square(centered), axis=(1, 3), keepdims=True)
    y = (centered * lax.rsqrt(var + eps)).reshape(B, T, C)
    return y * scale.astype(jnp.float32) + bias.astype(jnp.float32)


class Dense(nn.Module):
    """Linear layer ``y = x @ kernel + bias``; kernel ``[in, out]``.

    The default init is PyTorch's (uniform, bound ``1/sqrt(in)``); the
    transformer passes normal(0.02)/zeros like the reference.
    """

    features: int
    use_bias: bool = True
    dtype: Optional[Dtype] = None
    param_dtype: Dtype = jnp.float32
    kernel_init: Optional[Callable] = None
    bias_init: Optional[Callable] = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        fan_in = x.shape[-1]
        kinit = self.kernel_init or torch_uniform_init(fan_in)
        kernel = self.param("kernel", kinit, (fan_in, self.features), self.param_dtype)
        dtype = _compute_dtype(self.dtype, x, kernel)
        y = _matmul(x, kernel, dtype)
        if self.use_bias:
            binit = self.bias_init or torch_uniform_init(fan_in)
            bias = self.param("bias", binit, (self.features,), self.param_dtype)
            y = y + bias.astype(jnp.float32)
        return y.astype(dtype)


class Conv1d(nn.Module):
    """Stride-1 'same' Conv1d (PyTorch ``Conv1d(cin, cout, k, padding=k//2)``)."""

    features: int
    kernel_size: int
    dtype: Optional[Dtype] = None
    param_dtype: Dtype = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        cin = x.shape[-1]
        k = self.kernel_size
        init = torch_uniform_init(cin * k)
        kernel = self.param("kernel", init, (k, cin, self.features), self.param_dtype)
        bias = self.param("bias", init, (self.features,), self.param_dtype)
        dtype = _compute_dtype(self.dtype, x, kernel)
        y = conv1d_same(x, kernel, dtype, self.impl) + bias.astype(jnp.float32)
        return y.astype(dtype)


class Downsample1d(nn.Module):
    """PyTorch ``Conv1d(dim, dim, 3, stride=2, padding=1)``: halves the length."""

    dtype: Optional[Dtype] = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = x.shape[-1]
        init = torch_uniform_init(c * 3)
        kernel = self.param("kernel", init, (3, c, c), self.param_dtype)
        bias = self.param("bias", init, (c,), self.param_dtype)
        dtype = _compute_dtype(self.dtype, x, kernel)
        return (downsample_conv(x, kernel, dtype) + bias.astype(jnp.float32)).astype(dtype)


class Upsample1d(nn.Module):
    """PyTorch ``ConvTranspose1d(dim, dim, 4, stride=2, padding=1)``: doubles the length."""

    dtype: Optional[Dtype] = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = x.shape[-1]
        # torch's fan_in for a transposed-conv weight [Cin, Cout, k] is Cout * k.
        init = torch_uniform_init(c * 4)
        kernel = self.param("kernel", init, (4, c, c), self.param_dtype)
        bias = self.param("bias", init, (c,), self.param_dtype)
        dtype = _compute_dtype(self.dtype, x, kernel)
        return (upsample_polyphase(x, kernel, dtype) + bias.astype(jnp.float32)).astype(dtype)


class GroupNorm(nn.Module):
    """GroupNorm with per-channel affine (PyTorch ``nn.GroupNorm``, eps 1e-5)."""

    num_groups: int
    epsilon: float = 1e-5
    dtype: Optional[Dtype] = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype)
        y = group_norm(x, self.num_groups, scale, bias, self.epsilon)
        return y.astype(_compute_dtype(self.dtype, x, scale))


def count_params(params) -> int:
    """Total number of scalars in a parameter pytree (arrays or ShapeDtypeStructs)."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(params)))
