"""End to end on CPU: expert demos in MJX Push-T -> train -> batched eval CLI -> learned > untrained."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from conftest import ROOT


def _quiet(*a, **k):
  pass


def test_collect_train_eval_beats_untrained(tmp_path):
  # The BC baseline learns Push-T within a CPU test budget (diffusion needs more steps; its
  # learning is checked on the bimodal task in test_train.py and by the main job).
  import jax
  from dpjax import collect, eval as eval_lib, policy as policy_lib, train
  from dpjax.config import TrainConfig

  store = collect.collect("pusht", 48, seed=0, batch=48, log=_quiet)
  assert store.n_episodes == 48
  assert store.meta["env"] == "pusht" and all(store.meta["per_episode"]["success"])
  # Demonstrations end where the expert first succeeds.
  assert store.episode_lengths().max() < 300
  data = str(tmp_path / "demos")
  store.save(data)

  assert set(store.meta["per_episode"]) >= {"success", "spin", "side"}  # strategy labels
  cfg = TrainConfig(workdir=str(tmp_path / "bc"), dataset=data, obs_keys=("keypoints",),
                    policy="bc", down_dims=(32, 64), kernel_size=5, n_groups=8,
                    step_embed_dim=64, batch_size=64, num_steps=3000, lr=1e-3, warmup_steps=50,
                    log_every=3000, ckpt_every=3000, val_every=0, val_ratio=0.0)
  train.train(cfg, log=_quiet)

  # The eval CLI: one compiled batched program, per-episode JSON and an image strip.
  out = tmp_path / "eval"
  r = subprocess.run([sys.executable, "-m", "dpjax.eval", f"--checkpoint={cfg.workdir}",
                      "--env=pusht", "--episodes=64", "--steps=300", f"--out={out}",
                      "--strip_episodes=2", "--videos=2", "--video_size=128"], cwd=ROOT, capture_output=True, text=True,
                     env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"), timeout=600)
  assert r.returncode == 0, r.stderr[-3000:]
  with open(out / "eval.json") as f:
    result = json.load(f)
  assert len(result["episodes"]["score"]) == 64
  assert os.path.getsize(out / "rollouts.png") > 1000
  trained = result["summary"]["mean_max_coverage"]

  policy, _, meta = policy_lib.load(cfg.workdir)
  untrained_params = policy.init_params(jax.random.PRNGKey(0), meta["obs_dim"])
  # The CLI's default eval seed, and its program (it keeps the strip episodes' states), so the
  # test run's compilation cache serves this compile (the Evaluator places these uncommitted
  # parameters as the CLI's restored ones: eval.on_one_device).
  ev = eval_lib.Evaluator("pusht", policy, 64, seed=100_000, keep_states=2)
  untrained_result, _ = ev.run_full(untrained_params)
  untrained = float(np.mean(untrained_result["max_coverage"]))
  # Paired over the same 64 reset states, the trained policy's gain in max coverage must be
  # well clear of the episodes' spread (3 standard errors) and large enough to mean something.
  # The same seed trains to other weights on another CPU model (dpjax/runinfo.py): at 1,200
  # steps and 32 episodes this gained ~0.14 on Xeon hosts but 0.066 (se 0.021) on an AMD EPYC
  # one. At 3,000 steps and 64 episodes the EPYC host measured 0.289 trained against 0.106
  # untrained, a gain of 0.183 with se 0.036.
  gain = np.asarray(result["episodes"]["max_coverage"]) - np.asarray(untrained_result["max_coverage"])
  se = gain.std(ddof=1) / np.sqrt(len(gain))
  assert np.isfinite(trained) and gain.mean() > max(3 * se, 0.05), (trained, untrained, se)

  # The videos of the first two episodes: one frame per control step and one after the last, at
  # the control rate, and they start from those episodes' reset states (the same for any
  # parameters: the untrained evaluation's first kept states), rendered at --video_size (128 px
  # here: rendering 602 frames at the default 256 took ~7 s on 2 CPU cores; at 64, H.264's
  # error is too close to the differences checked).
  import av
  render = eval_lib.video_env("pusht", 128)
  first = eval_lib.render_states(render, untrained_result["kept_states"][0])
  for i in range(2):
    with av.open(str(out / "videos" / f"episode_{i:03d}.mp4")) as c:
      assert c.streams.video[0].average_rate == 10
      frames = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    assert frames.shape == (result["episodes"]["length"][i] + 1, 128, 128, 3), frames.shape
    err = np.abs(frames[0].astype(float) - first[i]).mean()
    # H.264 is lossy: measured 0.53 and 0.61 levels mean error, 5.5 against the other
    # episode's start, and 4.1 and 2.5 between an episode's last frame and its start
    assert err < 1.5, (i, err)
    assert np.abs(frames[-1].astype(float) - first[i]).mean() > 2 * err  # the scene moved
  assert np.abs(first[0].astype(float) - first[1]).mean() > 3.0   # two different episodes
