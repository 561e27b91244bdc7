"""The image encoder: ResNet-18/GN trunk, spatial softmax, crops, torchvision weight loader."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.nets import count_params
from dpjax.nets.vision import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    ImageEncoder,
    ResNet18GN,
    SpatialSoftmax,
    center_crop,
    conv2d,
    conv2d_stem_im2col,
    load_torchvision_resnet18,
    normalize_images,
    param_count,
    random_crop,
)

TORCHVISION_TRUNK_PARAMS = 11_176_512  # resnet18 without fc (BN affine == GN affine)


def _random_params(model, *args, seed=0, **kwargs):
  """Numpy draws with the model's tree (model.init compiles every leaf's threefry: slow on CPU)."""
  shapes = jax.eval_shape(lambda: model.init({"params": jax.random.key(0), "crop": jax.random.key(1)},
                                             *args, **kwargs))["params"]
  rng = np.random.default_rng(seed + 100)

  def draw(path, leaf):
    name = jax.tree_util.keystr(path)
    if "scale" in name:
      return jnp.asarray(1.0 + 0.1 * rng.standard_normal(leaf.shape), jnp.float32)
    if "temperature" in name:
      return jnp.full(leaf.shape, 0.7, jnp.float32)
    fan_in = max(math.prod(leaf.shape[:-1]), 1)
    std = 0.1 if len(leaf.shape) == 1 else math.sqrt(2.0 / fan_in)
    return jnp.asarray(std * rng.standard_normal(leaf.shape), jnp.float32)

  return jax.tree_util.tree_map_with_path(draw, shapes)


# ---------------------------------------------------------------- closed-form topology count
def _resnet18_trunk_count(widths=(64, 128, 256, 512)):
  """ResNet-18 without fc from its topology: bias-free convs, 2 affine params per norm channel."""
  conv = lambda cin, cout, k: cin * cout * k * k
  norm = lambda c: 2 * c
  total = conv(3, widths[0], 7) + norm(widths[0])
  cin = widths[0]
  for s, width in enumerate(widths):
    for b in range(2):
      total += conv(cin, width, 3) + norm(width) + conv(width, width, 3) + norm(width)
      if cin != width or (s > 0 and b == 0):  # torchvision: a projection wherever stride is 2
        total += conv(cin, width, 1) + norm(width)
      cin = width
  return total


def test_param_count_matches_topology_and_torchvision():
  x = jnp.zeros((1, 32, 32, 3))
  assert _resnet18_trunk_count() == TORCHVISION_TRUNK_PARAMS
  assert param_count(ResNet18GN(), x) == TORCHVISION_TRUNK_PARAMS
  # + SpatialSoftmax 1x1 conv 512 -> 32 (with bias) + Linear(64, 64).
  enc = param_count(ImageEncoder(feature_dim=64), jnp.zeros((1, 84, 84, 3), jnp.uint8))
  assert enc == TORCHVISION_TRUNK_PARAMS + (512 * 32 + 32) + (64 * 64 + 64) == 11_197_088
  # Counts do not depend on the image size; learnable temperature adds one scalar.
  assert param_count(ImageEncoder(learnable_temperature=True), jnp.zeros((1, 64, 64, 3))) == enc + 1


def test_narrow_trunk_keeps_the_topology():
  widths = (16, 16, 32, 32)
  x = jnp.zeros((1, 48, 48, 3))
  assert param_count(ResNet18GN(widths=widths), x) == _resnet18_trunk_count(widths)
  trunk = ResNet18GN(widths=widths)
  y = jax.eval_shape(lambda x: trunk.init_with_output(jax.random.key(0), x)[0], x)
  assert y.shape == (1, 2, 2, 32)
  enc = param_count(ImageEncoder(feature_dim=8, num_kp=4, widths=widths), x)
  assert enc == _resnet18_trunk_count(widths) + (32 * 4 + 4) + (8 * 8 + 8)
  with pytest.raises(ValueError, match="multiple of 16"):
    param_count(ResNet18GN(widths=(8, 16, 32, 32)), x)


def test_shapes():
  for hw, out_hw in ((84, 3), (96, 3), (64, 2), (32, 1)):
    y = jax.eval_shape(lambda x: ResNet18GN().init_with_output(jax.random.key(0), x)[0],
                       jnp.zeros((2, hw, hw, 3)))
    assert y.shape == (2, out_hw, out_hw, 512), hw
  enc = ImageEncoder(feature_dim=48, crop_size=84)
  f = lambda x, train: enc.init_with_output({"params": jax.random.key(0), "crop": jax.random.key(1)},
                                            x, train=train)[0]
  assert jax.eval_shape(lambda x: f(x, True), jnp.zeros((3, 96, 96, 3), jnp.uint8)).shape == (3, 48)
  assert jax.eval_shape(lambda x: f(x, False), jnp.zeros((3, 2, 96, 96, 3), jnp.uint8)).shape == (3, 2, 48)
  with pytest.raises(ValueError):
    jax.eval_shape(lambda x: f(x, False), jnp.zeros((3, 96, 96, 1)))


# ---------------------------------------------------------------- float64 numpy trunk
def np_conv2d(x, w, stride, pad):
  """torch Conv2d (no bias) on NHWC float64 from its definition; w is HWIO."""
  kh, kw, _, _ = w.shape
  xp = np.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
  ho = (x.shape[1] + 2 * pad - kh) // stride + 1
  wo = (x.shape[2] + 2 * pad - kw) // stride + 1
  out = np.zeros((x.shape[0], ho, wo, w.shape[3]))
  for i in range(kh):
    for j in range(kw):
      patch = xp[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride]
      out += patch @ w[i, j]
  return out


def np_gn(p, x, eps=1e-5):
  B, H, W, C = x.shape
  g = x.reshape(B, H, W, C // 16, 16)
  mean = g.mean(axis=(1, 2, 4), keepdims=True)
  var = ((g - mean) ** 2).mean(axis=(1, 2, 4), keepdims=True)
  y = ((g - mean) / np.sqrt(var + eps)).reshape(B, H, W, C)
  return y * np.asarray(p["scale"], np.float64) + np.asarray(p["bias"], np.float64)


def np_maxpool(x):
  xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
  ho, wo = (x.shape[1] - 1) // 2 + 1, (x.shape[2] - 1) // 2 + 1
  out = np.full((x.shape[0], ho, wo, x.shape[3]), -np.inf)
  for i in range(3):
    for j in range(3):
      out = np.maximum(out, xp[:, i:i + 2 * (ho - 1) + 1:2, j:j + 2 * (wo - 1) + 1:2])
  return out


def np_resnet18(p, x):
  w = lambda q: np.asarray(q["kernel"], np.float64)
  relu = lambda v: np.maximum(v, 0.0)
  h = relu(np_gn(p["bn1"], np_conv2d(x, w(p["conv1"]), 2, 3)))
  h = np_maxpool(h)
  for s in range(4):
    for b in range(2):
      q = p[f"layer{s + 1}_{b}"]
      stride = 2 if (s > 0 and b == 0) else 1
      y = relu(np_gn(q["bn1"], np_conv2d(h, w(q["conv1"]), stride, 1)))
      y = np_gn(q["bn2"], np_conv2d(y, w(q["conv2"]), 1, 1))
      if "downsample_0" in q:
        h = np_gn(q["downsample_1"], np_conv2d(h, w(q["downsample_0"]), stride, 0))
      h = relu(y + h)
  return h


@pytest.mark.parametrize("stem_impl", ["xla", "im2col"])
def test_trunk_matches_float64_reference(stem_impl):
  # 40 px: odd sizes on the way down (20 -> 10 -> 5 -> 3 -> 2) exercise torch's rounding.
  x = np.random.default_rng(0).standard_normal((2, 40, 40, 3)).astype(np.float32)
  model = ResNet18GN(stem_impl=stem_impl)
  p = _random_params(model, jnp.asarray(x))
  y = jax.jit(model.apply)({"params": p}, jnp.asarray(x))
  ref = np_resnet18(p, x.astype(np.float64))
  assert y.shape == ref.shape == (2, 2, 2, 512)
  np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-3, atol=1e-3 * np.abs(ref).max())


def test_stem_lowerings_agree():
  rng = np.random.default_rng(1)
  x = rng.standard_normal((2, 17, 14, 3)).astype(np.float32)  # odd and non-square
  k = rng.standard_normal((7, 7, 3, 8)).astype(np.float32)
  ref = np_conv2d(x.astype(np.float64), k.astype(np.float64), 2, 3)
  for fn in (conv2d, conv2d_stem_im2col):
    np.testing.assert_allclose(np.asarray(fn(jnp.asarray(x), jnp.asarray(k), 2, 3)), ref, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- spatial softmax
def np_spatial_softmax(p, x, temperature):
  """robomimic's definition, float64: grids meshgrid(linspace(-1,1,W), linspace(-1,1,H))."""
  B, H, W, C = x.shape
  f = x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)  # [B,H,W,K]
  K = f.shape[-1]
  f = f.transpose(0, 3, 1, 2).reshape(B * K, H * W) / temperature
  a = np.exp(f - f.max(axis=1, keepdims=True))
  a /= a.sum(axis=1, keepdims=True)
  pos_x, pos_y = np.meshgrid(np.linspace(-1.0, 1.0, W), np.linspace(-1.0, 1.0, H))
  ex = (a * pos_x.reshape(1, -1)).sum(1, keepdims=True)
  ey = (a * pos_y.reshape(1, -1)).sum(1, keepdims=True)
  return np.concatenate([ex, ey], 1).reshape(B, K * 2)


@pytest.mark.parametrize("learnable", [False, True])
def test_spatial_softmax_matches_numpy(learnable):
  rng = np.random.default_rng(2)
  x = rng.standard_normal((3, 4, 6, 10)).astype(np.float32)  # H != W: catches an x/y swap
  model = SpatialSoftmax(num_kp=5, learnable_temperature=learnable)
  p = _random_params(model, jnp.asarray(x))
  y = model.apply({"params": p}, jnp.asarray(x))
  temp = float(p["temperature"][0]) if learnable else 1.0
  assert y.shape == (3, 10)
  np.testing.assert_allclose(np.asarray(y), np_spatial_softmax(p, x.astype(np.float64), temp), atol=1e-5)


def test_peaked_map_gives_its_coordinates():
  H, W, C = 5, 7, 3
  x = np.zeros((1, H, W, C), np.float32)
  spots = [(0, 0), (4, 2), (1, 6)]  # (row i, column j) per channel
  for c, (i, j) in enumerate(spots):
    x[0, i, j, c] = 50.0
  y = np.asarray(SpatialSoftmax(num_kp=None).apply({}, jnp.asarray(x))).reshape(C, 2)
  for c, (i, j) in enumerate(spots):
    np.testing.assert_allclose(y[c], [-1 + 2 * j / (W - 1), -1 + 2 * i / (H - 1)], atol=1e-4)


# ---------------------------------------------------------------- crops
def _offset_of(window, image, size):
  """The unique (y, x) at which ``window`` is ``image[y:y+size, x:x+size]``."""
  hits = [(y, x) for y in range(image.shape[0] - size + 1) for x in range(image.shape[1] - size + 1)
          if np.array_equal(image[y:y + size, x:x + size], window)]
  assert len(hits) == 1, hits
  return hits[0]


def test_random_crop_windows_offsets_and_determinism():
  rng = np.random.default_rng(3)
  size = 12
  imgs = rng.random((8, 20, 24, 3)).astype(np.float32)
  out = np.asarray(random_crop(jax.random.key(0), jnp.asarray(imgs), size))
  assert out.shape == (8, size, size, 3)
  offsets = [_offset_of(out[b], imgs[b], size) for b in range(8)]
  assert len(set(offsets)) > 1, offsets
  again = np.asarray(random_crop(jax.random.key(0), jnp.asarray(imgs), size))
  np.testing.assert_array_equal(out, again)
  other = np.asarray(random_crop(jax.random.key(1), jnp.asarray(imgs), size))
  assert not np.array_equal(out, other)
  # uint8 stays uint8 and jit works.
  u8 = (imgs * 255).astype(np.uint8)
  out8 = jax.jit(random_crop, static_argnums=2)(jax.random.key(0), jnp.asarray(u8), size)
  assert out8.dtype == jnp.uint8


def test_random_crop_history_shares_offset():
  rng = np.random.default_rng(4)
  size = 8
  imgs = rng.random((5, 3, 14, 14, 3)).astype(np.float32)
  out = np.asarray(random_crop(jax.random.key(7), jnp.asarray(imgs), size))
  assert out.shape == (5, 3, size, size, 3)
  per_sample = []
  for b in range(5):
    offs = {_offset_of(out[b, t], imgs[b, t], size) for t in range(3)}
    assert len(offs) == 1, offs
    per_sample.append(offs.pop())
  assert len(set(per_sample)) > 1


def test_center_crop_and_errors():
  imgs = np.random.default_rng(5).random((2, 96, 96, 3)).astype(np.float32)
  np.testing.assert_array_equal(np.asarray(center_crop(jnp.asarray(imgs), 84)), imgs[:, 6:90, 6:90])
  hist = imgs.reshape(1, 2, 96, 96, 3)
  np.testing.assert_array_equal(np.asarray(center_crop(jnp.asarray(hist), 84)), hist[:, :, 6:90, 6:90])
  with pytest.raises(ValueError):
    center_crop(jnp.asarray(imgs), 97)
  with pytest.raises(ValueError):
    random_crop(jax.random.key(0), jnp.asarray(imgs), 0)


def test_normalize_images():
  u8 = np.array([[[[0, 128, 255]]]], np.uint8)
  f = u8.astype(np.float32) / 255.0
  np.testing.assert_allclose(np.asarray(normalize_images(jnp.asarray(u8), False)), f)
  np.testing.assert_allclose(np.asarray(normalize_images(jnp.asarray(u8))),
                             (f - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(normalize_images(jnp.asarray(f))), np.asarray(normalize_images(jnp.asarray(u8))),
                             rtol=1e-6)


# ---------------------------------------------------------------- encoder: jit, gradients, train vs eval
def test_encoder_jit_gradients_and_train_eval():
  imgs = jnp.asarray(np.random.default_rng(6).integers(0, 256, (2, 64, 64, 3)), jnp.uint8)
  enc = ImageEncoder(feature_dim=16)
  p = _random_params(enc, imgs)
  apply = jax.jit(enc.apply, static_argnames="train")

  def loss(params):
    return jnp.sum(enc.apply({"params": params}, imgs, train=True) ** 2)

  val, grads = jax.jit(jax.value_and_grad(loss))(p)
  assert np.isfinite(float(val))
  leaves = jax.tree.leaves(grads)
  assert all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
  assert float(jnp.abs(grads["backbone"]["conv1"]["kernel"]).max()) > 0  # the trunk is trained
  # No dropout and no batch statistics: train and eval are the same function.
  np.testing.assert_array_equal(np.asarray(apply({"params": p}, imgs, train=True)),
                                np.asarray(apply({"params": p}, imgs, train=False)))
  # Per-sample: GroupNorm does not mix the batch.
  np.testing.assert_allclose(np.asarray(apply({"params": p}, imgs[:1])), np.asarray(apply({"params": p}, imgs))[:1],
                             rtol=1e-5, atol=1e-5)


def test_encoder_crop_is_the_only_train_eval_difference():
  # 66 -> 64: 3 x 3 possible windows, so the train output can be matched against all of them.
  imgs = jnp.asarray(np.random.default_rng(7).integers(0, 256, (2, 66, 66, 3)), jnp.uint8)
  enc = ImageEncoder(feature_dim=16, crop_size=64)
  p = _random_params(enc, imgs)
  apply = jax.jit(enc.apply, static_argnames="train")
  plain = jax.jit(ImageEncoder(feature_dim=16).apply)
  windows = jnp.stack([imgs[:, y:y + 64, x:x + 64] for y in range(3) for x in range(3)], 1)  # [B, 9, ...]
  per_window = np.asarray(plain({"params": p}, windows.reshape(-1, 64, 64, 3))).reshape(2, 9, 16)
  ev = np.asarray(apply({"params": p}, imgs, train=False))
  np.testing.assert_allclose(ev, per_window[:, 4], rtol=1e-5, atol=1e-5)  # centre = offset (1, 1)
  k = jax.random.key(3)
  tr = np.asarray(apply({"params": p}, imgs, train=True, rngs={"crop": k}))
  for b in range(2):
    match = [w for w in range(9) if np.allclose(tr[b], per_window[b, w], rtol=1e-5, atol=1e-5)]
    assert len(match) == 1, match
  np.testing.assert_array_equal(tr, np.asarray(apply({"params": p}, imgs, train=True, rngs={"crop": k})))
  draws = {np.asarray(apply({"params": p}, imgs, train=True, rngs={"crop": jax.random.key(i)})).tobytes()
           for i in range(6)}
  assert len(draws) > 1


# ---------------------------------------------------------------- torchvision loader
def _synthetic_torchvision_resnet18(rng):
  """A state_dict with torchvision resnet18's 122 names and shapes (random values)."""
  sd = {"conv1.weight": rng.standard_normal((64, 3, 7, 7))}

  def bn(prefix, c):
    sd[f"{prefix}.weight"] = rng.standard_normal(c)
    sd[f"{prefix}.bias"] = rng.standard_normal(c)
    sd[f"{prefix}.running_mean"] = rng.standard_normal(c)
    sd[f"{prefix}.running_var"] = rng.random(c) + 0.5
    sd[f"{prefix}.num_batches_tracked"] = np.array(100, np.int64)

  bn("bn1", 64)
  cin = 64
  for s, width in enumerate((64, 128, 256, 512)):
    for b in range(2):
      pre = f"layer{s + 1}.{b}"
      sd[f"{pre}.conv1.weight"] = rng.standard_normal((width, cin, 3, 3))
      bn(f"{pre}.bn1", width)
      sd[f"{pre}.conv2.weight"] = rng.standard_normal((width, width, 3, 3))
      bn(f"{pre}.bn2", width)
      if cin != width:
        sd[f"{pre}.downsample.0.weight"] = rng.standard_normal((width, cin, 1, 1))
        bn(f"{pre}.downsample.1", width)
      cin = width
  sd["fc.weight"] = rng.standard_normal((1000, 512))
  sd["fc.bias"] = rng.standard_normal(1000)
  return {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in sd.items()}


def test_torchvision_loader_mapping(tmp_path):
  sd = _synthetic_torchvision_resnet18(np.random.default_rng(8))
  assert len(sd) == 122
  path = str(tmp_path / "resnet18.npz")
  np.savez(path, **sd)
  params = load_torchvision_resnet18(path)

  want = jax.eval_shape(ResNet18GN().init, jax.random.key(0), jnp.zeros((1, 32, 32, 3)))["params"]
  assert jax.tree.structure(params) == jax.tree.structure(want)
  assert count_params(params) == TORCHVISION_TRUNK_PARAMS
  # Every trainable torchvision tensor except fc lands in its own param (all values are distinct
  # random draws, so a swap of two same-shaped tensors, bn1 with bn2 or block 0 with block 1,
  # fails here), and together they are the whole trunk.
  consumed = 0
  for name, v in sd.items():
    mod, leaf = name.rsplit(".", 1)
    if name.startswith("fc.") or leaf not in ("weight", "bias"):
      continue
    parts = mod.split(".")
    node = params[mod] if len(parts) == 1 else params[f"{parts[0]}_{parts[1]}"]["_".join(parts[2:])]
    field = "kernel" if v.ndim == 4 else ("scale" if leaf == "weight" else "bias")
    want_v = v.transpose(2, 3, 1, 0) if v.ndim == 4 else v
    np.testing.assert_array_equal(np.asarray(node[field]), want_v, err_msg=name)
    consumed += v.size
  assert consumed == TORCHVISION_TRUNK_PARAMS

  w = sd["layer3.0.conv2.weight"]  # OIHW [256, 256, 3, 3]
  k = np.asarray(params["layer3_0"]["conv2"]["kernel"])  # HWIO
  assert k.shape == (3, 3, 256, 256)
  assert k[2, 0, 5, 7] == w[7, 5, 2, 0]
  np.testing.assert_array_equal(k, w.transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(np.asarray(params["conv1"]["kernel"]), sd["conv1.weight"].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(np.asarray(params["layer2_0"]["downsample_0"]["kernel"])[0, 0],
                                sd["layer2.0.downsample.0.weight"][:, :, 0, 0].T)
  np.testing.assert_array_equal(np.asarray(params["layer4_1"]["bn2"]["scale"]), sd["layer4.1.bn2.weight"])
  np.testing.assert_array_equal(np.asarray(params["layer2_0"]["downsample_1"]["bias"]), sd["layer2.0.downsample.1.bias"])

  # The reference's fresh GroupNorms: 1 / 0.
  reset = load_torchvision_resnet18(sd, keep_bn_affine=False)
  np.testing.assert_array_equal(np.asarray(reset["bn1"]["scale"]), np.ones(64))
  np.testing.assert_array_equal(np.asarray(reset["layer1_1"]["bn1"]["bias"]), np.zeros(64))
  np.testing.assert_array_equal(np.asarray(reset["conv1"]["kernel"]), np.asarray(params["conv1"]["kernel"]))

  # Loaded params run inside the encoder.
  enc = ImageEncoder(feature_dim=8)
  x = jnp.zeros((1, 32, 32, 3), jnp.uint8)
  ep = _random_params(enc, x)
  ep["backbone"] = params
  assert jax.eval_shape(lambda q: enc.apply({"params": q}, x), ep).shape == (1, 8)


def test_torchvision_loader_rejects_mismatches():
  sd = _synthetic_torchvision_resnet18(np.random.default_rng(9))
  extra = dict(sd, **{"layer5.0.conv1.weight": np.zeros((1,), np.float32)})
  with pytest.raises(ValueError, match="unexpected"):
    load_torchvision_resnet18(extra)
  missing = {k: v for k, v in sd.items() if k != "layer1.1.bn2.bias"}
  with pytest.raises(ValueError, match="lacks"):
    load_torchvision_resnet18(missing)
  wrong = dict(sd, **{"layer1.0.conv1.weight": np.zeros((64, 64, 5, 5), np.float32)})
  with pytest.raises(ValueError, match="misshapen"):
    load_torchvision_resnet18(wrong)
