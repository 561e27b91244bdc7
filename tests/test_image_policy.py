"""Image-conditioned policies: rendered frames -> ImageEncoder -> denoiser, trained and evaluated.

The module's demos are 4 short expert episodes in MJX Push-T (states only; frames are rendered
from them), shared by the tests below; the model is experiments/pusht_image_cpu.flags with
fewer steps and a smaller frame (48 px) so each compilation stays small on CPU.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from conftest import ROOT, TINY_NET, write_random

CPU_FLAGS = os.path.join(ROOT, "experiments", "pusht_image_cpu.flags")


def _quiet(*a, **k):
  pass


def flagfile_config(path, **overrides):
  """The TrainConfig a flagfile describes (parsed by the CLI's own absl flags), then overrides."""
  from absl import flags
  from dpjax import config as config_lib
  fv = flags.FlagValues()
  config_lib.define_flags(fv)
  fv(["test", f"--flagfile={path}"])
  return config_lib.config_from_flags(fv).replace(**overrides)


def small_config(data, workdir, **kw):
  base = dict(dataset=data, workdir=workdir, render_size=48, crop_size=40,
              encoder_widths=(16, 16, 16, 16), encoder_feature_dim=16, encoder_num_kp=8,
              **TINY_NET, n_action=4, horizon=8, batch_size=16, num_steps=8, warmup_steps=2,
              log_every=1, ckpt_every=8, num_train_timesteps=20, num_inference_steps=3, eval_env="",
              eval_episodes=3, eval_steps=8)
  base.update(kw)
  return flagfile_config(CPU_FLAGS, **base)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
  from dpjax import collect
  store = collect.collect("pusht", 4, seed=0, batch=4, n_steps=40, keep_failures=True,
                          log=_quiet)
  assert "state" in store.data and not any("image" in k for k in store.data)  # states only
  path = str(tmp_path_factory.mktemp("image_demos") / "demos")
  store.save(path)
  return path


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
  """A short image run with the final evaluation done in training, on the in-memory EMA params."""
  from dpjax import train
  cfg = small_config(demos, str(tmp_path_factory.mktemp("image_run") / "run"), num_steps=12,
                     ckpt_every=12, eval_env="pusht", encoder_lr_scale=0.5)
  lines = []
  metrics = train.train(cfg, log=lines.append)
  return cfg, metrics, lines


def test_cpu_flagfile_describes_an_image_policy():
  cfg = flagfile_config(CPU_FLAGS)
  ref = flagfile_config(os.path.join(ROOT, "experiments", "pusht_image.flags"))
  assert cfg.obs_keys == ref.obs_keys == ("image", "agent_pos")
  assert (ref.encoder_widths, ref.encoder_num_kp, ref.down_dims) == (
      (64, 128, 256, 512), 32, (256, 512, 1024))
  assert (ref.n_obs, ref.horizon, ref.n_action, ref.crop_size, ref.batch_size) == (2, 16, 8, 84, 64)
  from dpjax import policy as policy_lib
  enc, size = policy_lib.make_encoder(cfg)
  assert size == cfg.render_size <= 96 and enc.crop_size == cfg.crop_size < size


def test_image_training_learns_and_evaluates(trained):
  cfg, metrics, lines = trained
  assert any("rendered" in l and "48 px" in l for l in lines), lines
  with open(os.path.join(cfg.workdir, "metrics.jsonl")) as f:
    losses = [json.loads(l)["loss"] for l in f]
  assert len(losses) == cfg.num_steps and np.all(np.isfinite(losses))
  assert np.mean(losses[-4:]) < np.mean(losses[:4]), losses
  # The evaluation ran in Push-T with frames rendered inside the rollout.
  assert metrics["eval_n_episodes"] == cfg.eval_episodes
  assert np.isfinite(metrics["eval_mean_score"]) and metrics["eval_mean_length"] == cfg.eval_steps
  with open(os.path.join(cfg.workdir, "config.json")) as f:
    assert json.load(f)["obs_keys"] == ["image", "agent_pos"]


def test_reloaded_checkpoint_reproduces_the_training_evaluation(trained):
  import jax
  from dpjax import eval as eval_lib, policy as policy_lib, rollout as rollout_lib
  cfg, metrics, _ = trained
  policy, params, meta = policy_lib.load(cfg.workdir)
  assert set(params) == {"net", "encoder"}
  env = eval_lib.make_env("pusht", policy)
  assert env.observation_shapes["image"] == (48, 48, 3)
  # The trainer's evaluator: same seed, episodes and steps; every action enters smoothness/jerk.
  res = jax.device_get(jax.jit(lambda p, r: rollout_lib.rollout(
      env, policy, p, r, cfg.eval_episodes, cfg.eval_steps, record=True))(
          params, jax.random.PRNGKey(cfg.seed + 12345)))
  summary = rollout_lib.summarize(res)
  for k in ("mean_score", "smoothness", "jerk", "mean_max_coverage"):
    assert summary[k] == pytest.approx(metrics[f"eval_{k}"], rel=1e-5, abs=1e-6), k
  actions = np.asarray(res["trajectory"]["action"])
  act_min = policy.normalizer.unnormalize("action", -np.ones((1, 2), np.float32))
  act_max = policy.normalizer.unnormalize("action", np.ones((1, 2), np.float32))
  # clip_sample keeps chunks in [-1, 1]: actions stay in the demos' range (inside the board).
  assert np.all(actions >= np.asarray(act_min) - 1e-3)
  assert np.all(actions <= np.asarray(act_max) + 1e-3)
  assert np.all((actions >= 0) & (actions <= 512))
  # The policy saw the env's rendered frames: its image history is the last observed frames.
  assert res["final_policy_state"].images["image"].shape == (cfg.eval_episodes, 2, 48, 48, 3)


def test_temporal_ensemble_drives_an_image_policy(trained):
  """ACT's ensembling on an image checkpoint: the frame history is kept as with the receding
  horizon, every step adds one plan to the running sums (after T >= K - 1 steps the slot for
  step T + j holds K - 1 - j plans, weighing sum_i exp(-m i)), and each executed action is a
  convex combination of clipped chunks, so inside the demos' action range."""
  import jax
  from dpjax import eval as eval_lib, policy as policy_lib, rollout as rollout_lib
  cfg, _, _ = trained
  policy, params, _ = policy_lib.load(cfg.workdir)
  pol = policy_lib.with_temporal_ensemble(policy, 0.3)
  env = eval_lib.make_env("pusht", pol)
  res = jax.device_get(jax.jit(lambda p, r: rollout_lib.rollout(
      env, pol, p, r, cfg.eval_episodes, cfg.eval_steps, record=True))(
          params, jax.random.PRNGKey(1)))
  k = policy.chunk.horizon - policy.chunk.n_obs + 1
  assert cfg.eval_steps >= k - 1
  ens = res["final_policy_state"].ensemble
  np.testing.assert_array_equal(ens.count, np.arange(k - 1, -1, -1))
  want = [np.sum(np.exp(-0.3 * np.arange(c))) for c in range(k - 1, -1, -1)]
  np.testing.assert_allclose(ens.weight, want, rtol=1e-6)
  assert res["final_policy_state"].images["image"].shape == (cfg.eval_episodes, 2, 48, 48, 3)
  actions = np.asarray(res["trajectory"]["action"])
  lo, hi = np.asarray(policy.normalizer.unnormalize("action", np.array([[-1, -1], [1, 1]], np.float32)))
  assert np.all(np.isfinite(actions)) and np.all(actions >= lo - 1e-3) and np.all(actions <= hi + 1e-3)


def test_sweep_of_an_image_checkpoint_reproduces_its_evaluation(trained, tmp_path):
  """dpjax.sweep builds the image env an image policy needs; its point at the checkpoint's own
  settings, seed and episodes is the trainer's final evaluation."""
  from dpjax import sweep
  cfg, metrics, _ = trained
  out = sweep.sweep(cfg.workdir, "pusht", cfg.eval_episodes, [], [], [], cfg.seed + 12345,
                    str(tmp_path / "sweep"), log=_quiet, episode_steps=cfg.eval_steps,
                    latency_iters=1)
  (point,) = out["points"]
  # the config's sampler "" is the diffusion policy's first, DDIM
  assert (point["sampler"], point["num_inference_steps"]) == (cfg.sampler or "ddim",
                                                              cfg.num_inference_steps)
  for k in ("mean_score", "smoothness", "mean_max_coverage"):
    assert point["summary"][k] == pytest.approx(metrics[f"eval_{k}"], rel=1e-5, abs=1e-6), k


def test_frozen_encoder_stays_fixed_while_the_denoiser_trains(demos, tmp_path):
  import jax
  from dpjax import policy as policy_lib, train
  cfg = small_config(demos, str(tmp_path / "frozen"), freeze_encoder=True, num_steps=4,
                     ckpt_every=2)
  lines = []
  train.train(cfg, log=lines.append)
  assert any("frozen encoder: cached features of" in l for l in lines), lines
  for ema in (False, True):
    _, early, _ = policy_lib.load(cfg.workdir, use_ema=ema, step=2)
    _, late, _ = policy_lib.load(cfg.workdir, use_ema=ema, step=4)
    for a, b in zip(jax.tree.leaves(early["encoder"]), jax.tree.leaves(late["encoder"])):
      np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    changed = [not np.array_equal(a, b) for a, b in
               zip(jax.tree.leaves(early["net"]), jax.tree.leaves(late["net"]))]
    assert np.mean(changed) > 0.5, "the denoiser must keep training"


def test_encoder_lr_scale_and_freezing_act_on_the_encoder_subtree_only():
  import jax.numpy as jnp
  from dpjax import optim
  params = {"net": {"w": jnp.ones(3)}, "encoder": {"backbone": {"w": jnp.ones(3)}}}
  grads = {"net": {"w": jnp.asarray([1.0, -2.0, 3.0])},
           "encoder": {"backbone": {"w": jnp.asarray([1.0, -2.0, 3.0])}}}
  for scale in (0.1, 0.0):
    cfg = optim.OptimConfig(lr=1e-2, warmup_steps=0, schedule="constant", weight_decay=1e-2,
                            group_lr_scales=(("encoder", scale),))
    tx = optim.make_optimizer(cfg)
    updates, _ = tx.update(grads, tx.init(params), params)
    net, enc = np.asarray(updates["net"]["w"]), np.asarray(updates["encoder"]["backbone"]["w"])
    assert np.all(np.abs(net) > 0)
    np.testing.assert_allclose(enc, scale * net, rtol=1e-6, atol=0)  # weight decay scales too
  # EMA keeps leaves that did not move bit-identical (0.9 e + 0.1 e rounds off for ~4% of them).
  e = {"w": jnp.asarray(np.random.default_rng(0).standard_normal(1000), jnp.float32)}
  assert np.array_equal(np.asarray(optim.ema_update(e, e, jnp.float32(0.9))["w"]),
                        np.asarray(e["w"]))


def _random_params(policy, obs_dim, seed=0):
  """Numpy draws in the policy's params tree (init would compile threefry for every leaf)."""
  import jax
  import jax.numpy as jnp
  shapes = jax.eval_shape(lambda: policy.init_params(jax.random.PRNGKey(0), obs_dim))
  rng = np.random.default_rng(seed)

  def draw(path, leaf):
    if "scale" in jax.tree_util.keystr(path):
      return jnp.asarray(1.0 + 0.1 * rng.standard_normal(leaf.shape), jnp.float32)
    fan_in = max(math.prod(leaf.shape[:-1]), 1)
    return jnp.asarray(rng.standard_normal(leaf.shape) / math.sqrt(fan_in), jnp.float32)

  return jax.tree_util.tree_map_with_path(draw, shapes)


def test_policy_crops_randomly_in_training_and_centrally_otherwise():
  import dataclasses
  import jax
  import jax.numpy as jnp
  from dpjax import policy as policy_lib
  from dpjax.data.normalize import Normalizer
  from dpjax.nets import vision
  cfg = flagfile_config(CPU_FLAGS, render_size=42, crop_size=40, encoder_widths=(16,) * 4,
                        encoder_feature_dim=8, encoder_num_kp=4, **TINY_NET)
  norm = Normalizer.fit({"obs": np.array([[0.0, 0.0], [512.0, 512.0]], np.float32),
                         "action": np.array([[0.0, 0.0], [512.0, 512.0]], np.float32)},
                        {"obs": "limits", "action": "limits"})
  policy = policy_lib.make_policy(cfg, norm, 2, 2)
  params = _random_params(policy, 2)
  images = jnp.asarray(np.random.default_rng(1).integers(0, 256, (2, 2, 42, 42, 3)), jnp.uint8)
  obs = jnp.zeros((2, 2, 2), jnp.float32)
  cond = jax.jit(lambda p, x, k, train: policy.condition(obs, p, {"image": x}, train=train, key=k),
                 static_argnames="train")
  plain = dataclasses.replace(policy.encoder, crop_size=None)
  feats = lambda x: plain.apply({"params": params["encoder"]}, x)  # encoder without its own crop

  # 40 px leaves the trunk a 2 x 2 map, so the spatial softmax sees where things are.
  ev = np.asarray(cond(params, images, None, train=False))
  # Layout per observation step: [image features (8), low-dim obs (2)], steps back to back.
  assert ev.shape == (2, 2 * (8 + 2))
  centre = np.asarray(feats(vision.center_crop(images, 40)))  # offset (1, 1)
  np.testing.assert_allclose(ev.reshape(2, 2, 10)[..., :8], centre, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(ev, np.asarray(cond(params, images, None, train=False)))

  windows = {(y, x): np.asarray(feats(images[:, :, y:y + 40, x:x + 40]))
             for y in range(3) for x in range(3)}
  draws = set()
  for i in range(6):
    tr = np.asarray(cond(params, images, jax.random.PRNGKey(i), train=True)).reshape(2, 2, 10)
    for b in range(2):
      # Each sample is one of the 9 windows, the same window for both frames of its history.
      hit = [w for w, f in windows.items() if np.allclose(tr[b, :, :8], f[b], rtol=1e-5, atol=1e-5)]
      assert len(hit) == 1, hit
      draws.add((i, b, hit[0]))
  assert len({w for _, _, w in draws}) > 1, "random crops must vary with the key"
  # The training loss draws its crops from its key: the same key reproduces it exactly.
  batch = {"obs": obs, "image": images, "action": jnp.zeros((2, cfg.horizon, 2))}
  loss = jax.jit(policy.loss)
  assert float(loss(params, batch, jax.random.PRNGKey(3))) == float(
      loss(params, batch, jax.random.PRNGKey(3)))


def test_pretrained_encoder_replaces_the_trunk_of_params_and_ema(tmp_path):
  import importlib.util
  import jax.numpy as jnp
  from dpjax import state as state_lib, train
  spec = importlib.util.spec_from_file_location(
      "test_vision", os.path.join(ROOT, "tests", "nets", "test_vision.py"))
  test_vision = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(test_vision)
  sd = test_vision._synthetic_torchvision_resnet18(np.random.default_rng(0))
  path = str(tmp_path / "resnet18.npz")
  np.savez(path, **sd)
  params = {"net": {"w": jnp.zeros(2)}, "encoder": {"backbone": None, "proj": {"w": jnp.ones(2)}}}
  st = state_lib.TrainState(step=jnp.zeros((), jnp.int32), params=params, ema_params=params,
                            opt_state=(), rng=jnp.zeros(2, jnp.uint32))
  out = train._with_pretrained_encoder(st, path, lambda tree: tree)
  for p in (out.params, out.ema_params):
    np.testing.assert_array_equal(np.asarray(p["encoder"]["backbone"]["conv1"]["kernel"]),
                                  sd["conv1.weight"].transpose(2, 3, 1, 0))
    assert p["encoder"]["proj"] is params["encoder"]["proj"] and p["net"] is params["net"]


@pytest.mark.parametrize("case", ["env_without_images", "crop_too_large", "image_only",
                                  "eval_env_without_images", "pretrained_missing",
                                  "pretrained_narrow"])
def test_bad_image_configs_fail_clearly(tmp_path, case):
  from dpjax import train
  data = write_random(tmp_path / "synthetic")  # meta env 'synthetic', no states to render
  cfg = small_config(data, str(tmp_path / "run"), obs_keys=("image", "state"))
  if case == "env_without_images":
    with pytest.raises(ValueError, match="cannot render"):
      train.train(cfg, log=_quiet)
  elif case == "crop_too_large":
    with pytest.raises(ValueError, match="crop_size=50 does not fit --render_size=48"):
      train.train(cfg.replace(crop_size=50), log=_quiet)
  elif case == "image_only":
    with pytest.raises(ValueError, match="low-dim key"):
      train.train(cfg.replace(obs_keys=("image",)), log=_quiet)
  elif case == "pretrained_missing":
    with pytest.raises(FileNotFoundError, match="nope.npz: no such file"):
      train.train(cfg.replace(pretrained_encoder=str(tmp_path / "nope.npz")), log=_quiet)
  elif case == "pretrained_narrow":
    np.savez(tmp_path / "w.npz", x=np.zeros(1))
    with pytest.raises(ValueError, match="needs --encoder_widths=64,128,256,512"):
      train.train(cfg.replace(pretrained_encoder=str(tmp_path / "w.npz")), log=_quiet)
  else:
    import envs
    from dpjax import eval as eval_lib, policy as policy_lib
    from dpjax.data.normalize import Normalizer
    norm = Normalizer.fit({"obs": np.zeros((2, 3), np.float32),
                           "action": np.ones((2, 2), np.float32)},
                          {"obs": "limits", "action": "limits"})
    policy = policy_lib.make_policy(cfg, norm, 3, 2)
    with pytest.raises(ValueError, match=r"needs \(48, 48, 3\) image observations \['image'\]"):
      eval_lib.Evaluator(envs.make("pusht"), policy, 2, 4)
    with pytest.raises(ValueError, match="needs"):
      eval_lib.Evaluator(envs.make("pusht", image_obs=True, render_size=32), policy, 2, 4)


def test_rasterised_block_area_matches_the_exact_geometry():
  """Block pixels of a 512 px render (one sample per board unit) vs the exact area they depict.

  The block is drawn as its two rectangles filled plus an outline of half-width r = 2 around
  each, i.e. the T dilated by a disk of radius r. Its exact area (Steiner's formula for a
  polygon with 6 convex and 2 reflex right-angled corners) is
  area + r * perimeter + r^2 * (6 * pi / 4 - 2) = 6300 + 960 + 6 pi - 8.

  Tolerance: a pixel-centre count is an unbiased estimate of an area under random sub-pixel
  placement and errs only along the boundary. Treating its ~P = 493 unit crossings as
  independent errors uniform in [-1/2, 1/2] gives sigma = sqrt(P / 12) ~ 6.4 px per pose;
  straight edges correlate them, so allow 8 sigma (~51 px, 0.7%) per pose and 4 sigma / sqrt(n)
  for the mean over n random poses. A wrong outline width (1 instead of 2) is off by ~480 px.
  """
  import jax
  import jax.numpy as jnp
  from envs.pusht import geometry, render as render_lib
  r = 2.0
  bar, stem = geometry.BLOCK_BOXES
  w = lambda b: b[2] - b[0]
  h = lambda b: b[3] - b[1]
  perimeter = 2 * w(bar) + 2 * h(bar) + 2 * h(stem)  # outer boundary of the T: 480
  assert geometry.BLOCK_AREA == w(bar) * h(bar) + w(stem) * h(stem) == 6300
  exact = geometry.BLOCK_AREA + r * perimeter + r * r * (6 * math.pi / 4 - 2)
  assert exact == pytest.approx(7252 + 6 * math.pi)
  sigma = math.sqrt((perimeter + 2 * math.pi * r) / 12)

  rng = np.random.default_rng(0)
  n = 8
  poses = np.stack([rng.uniform(150, 360, n), rng.uniform(150, 360, n),
                    rng.uniform(0, 2 * np.pi, n)], 1).astype(np.float32)
  agent = jnp.asarray([20.0, 20.0])  # a corner away from the block (it is drawn on top)
  imgs = jax.jit(jax.vmap(lambda p: render_lib.render(agent, p, size=512)))(jnp.asarray(poses))
  imgs = np.asarray(imgs)
  block = (np.all(imgs == render_lib.BLOCK_FILL, -1) | np.all(imgs == render_lib.BLOCK_EDGE, -1))
  counts = block.sum(axis=(1, 2)).astype(np.float64)
  errors = counts - exact
  assert np.all(np.abs(errors) < 8 * sigma), (errors, sigma)
  assert abs(errors.mean()) < 4 * sigma / math.sqrt(n), (errors, sigma)
  # The interior fill alone is the T shrunk by the outline: clearly less than the exact T area.
  fill = np.all(imgs == render_lib.BLOCK_FILL, -1).sum(axis=(1, 2))
  assert np.all(fill < geometry.BLOCK_AREA - r * perimeter * 0.9)
