"""Image encoder of the vision-conditioned diffusion policy (Chi et al. 2023).

The reference's image policy (``DiffusionUnetHybridImagePolicy``) encodes each
RGB frame with robomimic's ``VisualCore``: a torchvision ResNet-18 with the
global pool and fc removed (``ResNet18Conv``), every BatchNorm2d replaced by
``GroupNorm(num_groups=C // 16, C)`` (``obs_encoder_group_norm=True``; BN
statistics would mix samples of the small, highly correlated robot batches),
then ``SpatialSoftmax(num_kp=32)`` -> flatten ``[B, 64]`` ->
``Linear(64, feature_dimension=64)`` (robomimic's default
``core_kwargs.feature_dimension`` is 64, which the reference keeps). Train-time
augmentation is a random 84 x 84 crop of the 96 x 96 Push-T frame, a centre crop
at evaluation.

Everything is channels-last (NHWC images, HWIO kernels). Convs are
``lax.conv_general_dilated`` except the 7 x 7 / 2 stem, whose lowering is an
option (``stem_impl``): see :func:`conv2d_stem_im2col` and the profile
numbers in :class:`ResNet18GN`.

Parameter names follow torchvision's so :func:`load_torchvision_resnet18` is a
rename plus a transpose::

  conv1, bn1, layer{1..4}_{0,1}/{conv1, bn1, conv2, bn2[, downsample_0, downsample_1]}

(GroupNorms keep the ``bn`` names of the BatchNorms they replace.)
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Union

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dpjax.nets.layers import Dense, count_params, group_norm, torch_uniform_init

Array = jax.Array

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
STEM_IMPLS = ("xla", "im2col")
# Channels per GroupNorm group, as the reference's BN -> GN replacement.
GN_CHANNELS_PER_GROUP = 16
STAGE_WIDTHS = (64, 128, 256, 512)
BLOCKS_PER_STAGE = 2


def _kaiming_normal_fan_out(key, shape, dtype=jnp.float32):
  """torchvision's ResNet conv init: ``kaiming_normal_(mode='fan_out', relu)`` on HWIO."""
  kh, kw, _, cout = shape
  std = math.sqrt(2.0 / (kh * kw * cout))
  return std * jax.random.normal(key, shape, dtype)


def conv2d(x: Array, kernel: Array, stride: int, padding: int) -> Array:
  """torch ``Conv2d(bias=False, stride, padding)`` on NHWC with an HWIO kernel."""
  return lax.conv_general_dilated(
      x, kernel, window_strides=(stride, stride), padding=[(padding, padding)] * 2,
      dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=jnp.float32)


def conv2d_stem_im2col(x: Array, kernel: Array, stride: int, padding: int) -> Array:
  """The same conv as :func:`conv2d` as one matmul on explicitly gathered patches.

  With 3 input channels the stem's lax.conv is a very thin contraction; the
  patch matrix ``[B, Ho, Wo, k*k*3]`` makes it one wide matmul (147 deep).
  The patch order (row tap, column tap, channel) matches the HWIO kernel's
  reshape.
  """
  kh, kw, cin, cout = kernel.shape
  B, H, W, _ = x.shape
  xp = jnp.pad(x, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
  ho = (H + 2 * padding - kh) // stride + 1
  wo = (W + 2 * padding - kw) // stride + 1
  cols = [xp[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride]
          for i in range(kh) for j in range(kw)]
  patches = jnp.concatenate(cols, axis=-1)
  return jnp.einsum("bhwk,ko->bhwo", patches, kernel.reshape(kh * kw * cin, cout),
                    preferred_element_type=jnp.float32)


def max_pool_3x3_s2(x: Array) -> Array:
  """torch ``MaxPool2d(3, stride=2, padding=1)``: the padding never wins (-inf)."""
  return lax.reduce_window(x, -jnp.inf, lax.max, (1, 3, 3, 1), (1, 2, 2, 1),
                           ((0, 0), (1, 1), (1, 1), (0, 0)))


class Conv2d(nn.Module):
  """Bias-free square conv (torchvision ResNet convs have no bias)."""

  features: int
  kernel_size: int
  stride: int = 1
  padding: int = 0
  impl: str = "xla"

  @nn.compact
  def __call__(self, x: Array) -> Array:
    k = self.kernel_size
    kernel = self.param("kernel", _kaiming_normal_fan_out, (k, k, x.shape[-1], self.features))
    fn = conv2d_stem_im2col if self.impl == "im2col" else conv2d
    return fn(x, kernel, self.stride, self.padding)


class GroupNorm2d(nn.Module):
  """``nn.GroupNorm(C // 16, C)`` on NHWC: stats over (H, W, channels of a group)."""

  channels_per_group: int = GN_CHANNELS_PER_GROUP
  epsilon: float = 1e-5

  @nn.compact
  def __call__(self, x: Array) -> Array:
    B, H, W, C = x.shape
    if C % self.channels_per_group != 0:
      raise ValueError(f"{C} channels are not a multiple of {self.channels_per_group}")
    scale = self.param("scale", nn.initializers.ones, (C,))
    bias = self.param("bias", nn.initializers.zeros, (C,))
    y = group_norm(x.reshape(B, H * W, C), C // self.channels_per_group, scale, bias, self.epsilon)
    return y.reshape(B, H, W, C)


class BasicBlock(nn.Module):
  """torchvision BasicBlock: conv3x3-GN-ReLU-conv3x3-GN, plus identity or 1x1/s projection, ReLU."""

  features: int
  stride: int = 1

  @nn.compact
  def __call__(self, x: Array) -> Array:
    h = Conv2d(self.features, 3, self.stride, 1, name="conv1")(x)
    h = nn.relu(GroupNorm2d(name="bn1")(h))
    h = Conv2d(self.features, 3, 1, 1, name="conv2")(h)
    h = GroupNorm2d(name="bn2")(h)
    if self.stride != 1 or x.shape[-1] != self.features:
      x = Conv2d(self.features, 1, self.stride, 0, name="downsample_0")(x)
      x = GroupNorm2d(name="downsample_1")(x)
    return nn.relu(h + x)


class ResNet18GN(nn.Module):
  """ResNet-18 trunk with GroupNorm, no global pool, no fc: ``[B, H, W, 3] -> [B, H/32, W/32, 512]``.

  Sizes round up at each stride-2 step (84 -> 42 -> 21 -> 11 -> 6 -> 3; 96 ->
  ... -> 3), as in torch. 11,176,512 parameters, as torchvision's trunk with BN.
  ``widths`` (channels of the four stages; the stem has ``widths[0]``) can shrink
  the trunk for CPU-sized runs; only the default loads torchvision weights.

  ``stem_impl`` picks the 7 x 7 / 2 stem's lowering; both compute the same
  function. Measured on the 2-core Ice Lake Xeon (jax 0.10.2, shared), batch
  8 at 84 px, forward + backward (jitted, min of 5): stem alone 7.4 ms with
  lax.conv vs 11.5 ms im2col; whole ImageEncoder (96 px random-cropped to 84)
  139 ms vs 141 ms. XLA:CPU is not pathological on these 2-D convs (unlike
  the 1-D U-Net's ``T < k`` case), so ``'xla'`` is the default.
  """

  stem_impl: str = "xla"
  widths: tuple = STAGE_WIDTHS

  @nn.compact
  def __call__(self, x: Array) -> Array:
    if len(self.widths) != len(STAGE_WIDTHS):
      raise ValueError(f"ResNet18GN needs {len(STAGE_WIDTHS)} stage widths, got {self.widths}")
    if self.stem_impl not in STEM_IMPLS:
      raise ValueError(f"unknown stem_impl {self.stem_impl!r}; choose one of {STEM_IMPLS}")
    if x.ndim != 4 or x.shape[-1] != 3:
      raise ValueError(f"ResNet18GN expects NHWC RGB [B, H, W, 3], got {x.shape}")
    x = x.astype(jnp.float32)
    x = Conv2d(self.widths[0], 7, 2, 3, impl=self.stem_impl, name="conv1")(x)
    x = nn.relu(GroupNorm2d(name="bn1")(x))
    x = max_pool_3x3_s2(x)
    for s, width in enumerate(self.widths):
      for b in range(BLOCKS_PER_STAGE):
        stride = 2 if (s > 0 and b == 0) else 1
        x = BasicBlock(width, stride, name=f"layer{s + 1}_{b}")(x)
    return x


class SpatialSoftmax(nn.Module):
  """robomimic's SpatialSoftmax: 1x1 conv to ``num_kp`` maps, softmax over H*W, expected (x, y).

  Coordinates are ``linspace(-1, 1)`` grids with x along the width (columns)
  and y along the height (rows), as the reference's
  ``meshgrid(linspace(-1, 1, W), linspace(-1, 1, H))``. The output is
  ``[B, 2 * num_kp]`` laid out ``(x_0, y_0, x_1, y_1, ...)`` like the
  reference's flattened ``[B, K, 2]`` keypoints. The temperature is a fixed
  ``temperature`` unless ``learnable_temperature`` (then a parameter
  initialised to it). ``num_kp=None`` skips the 1x1 conv (one keypoint per
  input channel).
  """

  num_kp: Optional[int] = 32
  temperature: float = 1.0
  learnable_temperature: bool = False

  @nn.compact
  def __call__(self, x: Array) -> Array:
    B, H, W, C = x.shape
    x = x.astype(jnp.float32)
    if self.num_kp is not None:
      init = torch_uniform_init(C)  # torch Conv2d(C, K, 1) default init, with bias
      kernel = self.param("kernel", init, (C, self.num_kp))
      bias = self.param("bias", init, (self.num_kp,))
      x = jnp.einsum("bhwc,ck->bhwk", x, kernel) + bias
    if self.learnable_temperature:
      temp = self.param("temperature", nn.initializers.constant(self.temperature), (1,))[0]
    else:
      temp = self.temperature
    K = x.shape[-1]
    logits = jnp.transpose(x, (0, 3, 1, 2)).reshape(B, K, H * W) / temp
    attn = jax.nn.softmax(logits, axis=-1)
    pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, W), np.linspace(-1.0, 1.0, H))
    grid = jnp.asarray(np.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=-1), jnp.float32)
    keypoints = attn @ grid  # [B, K, 2]
    return keypoints.reshape(B, 2 * K)


def _check_crop(h: int, w: int, size: int):
  if not 0 < size <= min(h, w):
    raise ValueError(f"crop size {size} does not fit images of {h} x {w}")


def random_crop(rng: Array, images: Array, size: int) -> Array:
  """Random ``size x size`` windows, one independent offset per sample.

  ``images`` is ``[B, H, W, C]`` or ``[B, T, H, W, C]``; in the second form all
  T frames of a sample's observation history share its offset, so the
  encoder sees a consistent view over the history. (The reference flattens
  B*T before robomimic's CropRandomizer, i.e. crops frames independently;
  sharing is a deliberate choice here.) Offsets are uniform over all valid
  positions ``0..H-size`` and ``0..W-size``.
  """
  if images.ndim not in (4, 5):
    raise ValueError(f"images must be [B, H, W, C] or [B, T, H, W, C], got {images.shape}")
  H, W = images.shape[-3], images.shape[-2]
  _check_crop(H, W, size)
  B = images.shape[0]
  ky, kx = jax.random.split(rng)
  oy = jax.random.randint(ky, (B,), 0, H - size + 1)
  ox = jax.random.randint(kx, (B,), 0, W - size + 1)

  def one(img, y, x):
    start = (0,) * (img.ndim - 3) + (y, x, 0)
    shape = img.shape[:-3] + (size, size, img.shape[-1])
    return lax.dynamic_slice(img, start, shape)

  return jax.vmap(one)(images, oy, ox)


def center_crop(images: Array, size: int) -> Array:
  """Central ``size x size`` window of ``[..., H, W, C]`` (torchvision CenterCrop's rounding)."""
  H, W = images.shape[-3], images.shape[-2]
  _check_crop(H, W, size)
  top = int(round((H - size) / 2.0))
  left = int(round((W - size) / 2.0))
  return images[..., top:top + size, left:left + size, :]


def normalize_images(images: Array, imagenet_norm: bool = True) -> Array:
  """uint8 -> [0, 1] float32 (floats are taken to be in [0, 1] already), then ImageNet mean/std."""
  if images.dtype == jnp.uint8:
    x = images.astype(jnp.float32) / 255.0
  else:
    x = images.astype(jnp.float32)
  if imagenet_norm:
    x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
  return x


class ImageEncoder(nn.Module):
  """RGB frames -> features: normalise, [crop], ResNet18GN, SpatialSoftmax, Linear.

  Args (attributes):
    feature_dim: output width (reference: 64).
    num_kp: spatial-softmax keypoints (reference: 32).
    imagenet_norm: subtract ImageNet mean / divide by std after scaling to
      [0, 1]. diffusion_policy's own ``MultiImageObsEncoder`` exposes this
      flag; the robomimic encoder of the hybrid policy only divides by 255.
    crop_size: if set, ``train=True`` takes a random crop (rng stream
      ``'crop'``, offsets shared over a sample's frames) and ``train=False``
      the centre crop, as the reference's CropRandomizer. ``None``: the
      caller crops (then train and eval compute the same function: there is
      no dropout and GroupNorm has no batch statistics).
    temperature / learnable_temperature: see :class:`SpatialSoftmax`.
    stem_impl, widths: see :class:`ResNet18GN`.

  Call: ``images`` ``[B, H, W, 3]`` or ``[B, T, H, W, 3]`` (uint8 or float in
  [0, 1]) -> float32 ``[B, feature_dim]`` or ``[B, T, feature_dim]``.
  """

  feature_dim: int = 64
  num_kp: int = 32
  imagenet_norm: bool = True
  crop_size: Optional[int] = None
  temperature: float = 1.0
  learnable_temperature: bool = False
  stem_impl: str = "xla"
  widths: tuple = STAGE_WIDTHS

  @nn.compact
  def __call__(self, images: Array, train: bool = False) -> Array:
    if images.ndim not in (4, 5) or images.shape[-1] != 3:
      raise ValueError(f"images must be [B, H, W, 3] or [B, T, H, W, 3], got {images.shape}")
    if self.crop_size is not None:
      if train:
        images = random_crop(self.make_rng("crop"), images, self.crop_size)
      else:
        images = center_crop(images, self.crop_size)
    lead = images.shape[:-3]
    x = normalize_images(images, self.imagenet_norm).reshape((-1,) + images.shape[-3:])
    x = ResNet18GN(stem_impl=self.stem_impl, widths=tuple(self.widths), name="backbone")(x)
    x = SpatialSoftmax(self.num_kp, self.temperature, self.learnable_temperature, name="pool")(x)
    x = Dense(self.feature_dim, name="proj")(x)
    return x.astype(jnp.float32).reshape(lead + (self.feature_dim,))


# ------------------------------------------------------------------ torchvision weights
def _trunk_layout():
  """(flax path, torch prefix, kind) for every conv / norm of the trunk."""
  out = [(("conv1",), "conv1", "conv"), (("bn1",), "bn1", "norm")]
  for s, width in enumerate(STAGE_WIDTHS):
    for b in range(BLOCKS_PER_STAGE):
      blk, pre = f"layer{s + 1}_{b}", f"layer{s + 1}.{b}"
      for n in ("conv1", "bn1", "conv2", "bn2"):
        out.append(((blk, n), f"{pre}.{n}", "conv" if n.startswith("conv") else "norm"))
      if s > 0 and b == 0:
        out.append(((blk, "downsample_0"), f"{pre}.downsample.0", "conv"))
        out.append(((blk, "downsample_1"), f"{pre}.downsample.1", "norm"))
  return out


# BatchNorm entries GroupNorm has no use for, and the classifier the trunk drops.
_DROPPED_BN = ("running_mean", "running_var", "num_batches_tracked")
_DROPPED = ("fc.weight", "fc.bias")


def load_torchvision_resnet18(path_or_arrays: Union[str, Mapping[str, Any]],
                              keep_bn_affine: bool = True) -> dict:
  """Params of :class:`ResNet18GN` from a torchvision ``resnet18`` state_dict saved as ``.npz``.

  Nothing is downloaded: save ``{k: v.numpy() for k, v in
  torchvision.models.resnet18(weights=...).state_dict().items()}`` with
  ``np.savez`` yourself. Conv weights go OIHW -> HWIO. BatchNorm running
  statistics and ``fc`` are dropped (GroupNorm normalises per sample; the
  trunk has no classifier). The BN affine weight/bias become the GroupNorm
  scale/bias when ``keep_bn_affine`` (the default; the normalised activations
  are not the same as BN's, so this is only a starting point), otherwise the
  GroupNorms start at 1 / 0, which is what the reference does: its
  ``replace_submodules(..., GroupNorm(C // 16, C))`` builds fresh GroupNorms
  and keeps nothing of the BatchNorms (and the Push-T image configs train
  from scratch, ``pretrained=False``/``weights=None``).

  Raises ValueError on a missing, unexpected or misshapen entry, so a
  checkpoint of another architecture cannot load silently.

  Returns the params tree for ``ResNet18GN``; put it under ``'backbone'`` of
  an :class:`ImageEncoder`'s params.
  """
  if isinstance(path_or_arrays, str):
    with np.load(path_or_arrays) as f:
      arrays = {k: f[k] for k in f.files}
  else:
    arrays = {k: np.asarray(v) for k, v in path_or_arrays.items()}
  used = set()
  params: dict = {}

  def take(name):
    if name not in arrays:
      raise ValueError(f"torchvision state_dict lacks {name!r}")
    used.add(name)
    return np.asarray(arrays[name], np.float32)

  for fpath, pre, kind in _trunk_layout():
    if kind == "conv":
      leaf = {"kernel": jnp.asarray(np.transpose(take(f"{pre}.weight"), (2, 3, 1, 0)))}
    else:
      w, b = take(f"{pre}.weight"), take(f"{pre}.bias")
      for extra in _DROPPED_BN:
        if f"{pre}.{extra}" in arrays:
          used.add(f"{pre}.{extra}")
      if not keep_bn_affine:
        w, b = np.ones_like(w), np.zeros_like(b)
      leaf = {"scale": jnp.asarray(w), "bias": jnp.asarray(b)}
    node = params
    for key in fpath[:-1]:
      node = node.setdefault(key, {})
    node[fpath[-1]] = leaf
  used.update(k for k in _DROPPED if k in arrays)
  unexpected = sorted(set(arrays) - used)
  if unexpected:
    raise ValueError(f"unexpected entries in the resnet18 state_dict: {unexpected[:8]}")
  expected = jax.eval_shape(ResNet18GN().init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))["params"]
  bad = []

  def check(p, want, got):
    if tuple(want.shape) != tuple(got.shape):
      bad.append(f"{jax.tree_util.keystr(p)}: {got.shape} != {want.shape}")

  if jax.tree.structure(expected) != jax.tree.structure(params):
    raise ValueError("converted params do not have ResNet18GN's tree")
  jax.tree_util.tree_map_with_path(check, expected, params)
  if bad:
    raise ValueError(f"misshapen resnet18 weights: {bad[:8]}")
  return params


def param_count(module: nn.Module, *example_args, **example_kwargs) -> int:
  """Number of parameters of ``module`` for these example inputs (no compute: eval_shape)."""
  shapes = jax.eval_shape(lambda a, k: module.init(jax.random.key(0), *a, **k), example_args, example_kwargs)
  return count_params(shapes["params"])


__all__ = [
    "BasicBlock",
    "GroupNorm2d",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "ImageEncoder",
    "ResNet18GN",
    "STEM_IMPLS",
    "SpatialSoftmax",
    "center_crop",
    "load_torchvision_resnet18",
    "normalize_images",
    "param_count",
    "random_crop",
]
