"""End-to-end training behaviour: multimodality, resume, data parallelism, bad input."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, TINY_NET_FLAGS, tiny_config, write_bimodal, write_random


def _quiet(*a, **k):
  pass


def _params(workdir, ema=False):
  import jax
  from dpjax import policy as policy_lib
  _, params, _ = policy_lib.load(workdir, use_ema=ema)
  return jax.tree.leaves(jax.device_get(params))


def test_diffusion_and_flow_sample_both_modes_where_regression_averages(tmp_path):
  """The defining property of diffusion policies (Chi et al. Fig. 3) on a bimodal dataset, shared
  by flow matching; BC's regression averages the modes."""
  import jax
  import jax.numpy as jnp
  from dpjax import policy as policy_lib, train
  data = write_bimodal(tmp_path / "bimodal")
  # Reference diffusion settings (100 training steps, DDIM-10); the tiny net needs ~1k steps for
  # the deterministic DDIM sampler to land on the modes (DDPM gets there sooner). One U-Net level
  # does as well here as two (32, 64), in half the compile time: samples on a mode 0.973 / 0.938 /
  # 0.957 for training seeds 0 / 1 / 2, against 0.953 / 0.957 for seeds 0 / 1 with two levels.
  common = dict(dataset=data, num_steps=1200, batch_size=64, lr=1e-3, warmup_steps=20,
                log_every=1200, ckpt_every=1200, ema="off", down_dims=(32,), step_embed_dim=32,
                num_train_timesteps=100, num_inference_steps=10, sampler="ddim")
  train.train(tiny_config(workdir=str(tmp_path / "dp"), **common), log=_quiet)
  train.train(tiny_config(workdir=str(tmp_path / "bc"), policy="bc", **common), log=_quiet)
  # Flow matching with the same trunk and budget (its Euler sampler, not DDIM), 10 steps.
  train.train(tiny_config(workdir=str(tmp_path / "flow"), policy="flow",
                          **dict(common, sampler="")), log=_quiet)

  obs = jnp.tile(jnp.array([0.3, -0.2]), (256, 2, 1))

  def chunk_means(workdir, **overrides):
    pol, params, _ = policy_lib.load(str(tmp_path / workdir), **overrides)
    chunks = pol.normalizer.unnormalize(
        "action", pol.predict_chunk(params, pol.condition(pol.normalizer.normalize("obs", obs)),
                                    jax.random.PRNGKey(1)))
    return np.asarray(chunks).mean(axis=1)  # [256, 2]

  for name in ("dp", "flow"):
    means = chunk_means(name)
    mode_pos = np.linalg.norm(means - [0.8, 0.5], axis=1) < 0.2
    mode_neg = np.linalg.norm(means + [0.8, 0.5], axis=1) < 0.2
    assert mode_pos.mean() + mode_neg.mean() > 0.9, f"{name}: samples should sit on a mode"
    assert 0.3 < mode_pos.mean() < 0.7, f"{name}: both modes in roughly equal shares, got " \
                                        f"{mode_pos.mean()}"
  # One Euler step from pure noise is the learned field's conditional mean E[x0]: the average of
  # the two modes, as regression gives (tests/diffusion/test_flow.py has the closed form).
  one_step = chunk_means("flow", num_inference_steps=1).mean(axis=0)
  assert np.linalg.norm(one_step) < 0.3, one_step

  bc, bc_params, _ = policy_lib.load(str(tmp_path / "bc"))
  bc_chunk = bc.normalizer.unnormalize(
      "action", bc.predict_chunk(bc_params, bc.condition(bc.normalizer.normalize("obs", obs[:4])),
                                 None))
  bc_mean = np.asarray(bc_chunk).mean(axis=(0, 1))
  # MSE regression lands between the modes: far from both, near their average (0, 0).
  assert np.linalg.norm(bc_mean) < 0.3, bc_mean
  assert min(np.linalg.norm(bc_mean - [0.8, 0.5]), np.linalg.norm(bc_mean + [0.8, 0.5])) > 0.6


def test_resume_reproduces_uninterrupted_run(tmp_path, random_dataset):
  from dpjax import train
  full = tiny_config(workdir=str(tmp_path / "full"), dataset=random_dataset)
  train.train(full, log=_quiet)
  cut = full.replace(workdir=str(tmp_path / "cut"))
  train.train(cut, log=_quiet, stop_at=3)        # preempted after the step-3 checkpoint
  lines = []
  # Restarted with the same workdir, and profiled: after one step (its compilation), steps 5-6 are
  # traced, which must not change what is trained.
  train.train(cut.replace(profile_start=1, profile_steps=2), log=lines.append)
  assert any("resumed" in l and "step 3" in l for l in lines), lines
  for a, b in zip(_params(full.workdir), _params(cut.workdir)):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(_params(full.workdir, ema=True), _params(cut.workdir, ema=True)):
    np.testing.assert_array_equal(a, b)
  from dpjax import profiling
  assert any(l.startswith("profiled steps 5-6: ") for l in lines), lines
  s = profiling.summarize(profiling.load_events(os.path.join(cut.workdir, "profile")))
  assert s["steps"] == 2 and s["ops_per_step"] > 0
  assert 0 < s["busy_ms"] <= s["period_ms"] and s["idle_ms"] >= 0
  assert not os.path.exists(os.path.join(full.workdir, "profile"))


def test_ctrl_c_checkpoints_and_a_second_one_quits(tmp_path, random_dataset):
  """The first Ctrl-C stops like SIGTERM, after a checkpoint; a second one interrupts at once; a
  process that ignored SIGINT before (started in the background) still ignores it."""
  import signal
  from dpjax import checkpoint, train
  cfg = tiny_config(workdir=str(tmp_path / "run"), dataset=random_dataset, log_every=1,
                    ckpt_every=100)

  def ctrl_c_at_step_2(times):
    def log(line):
      if line.startswith("step 2/"):
        for _ in range(times):
          os.kill(os.getpid(), signal.SIGINT)
    return log
  outer = signal.getsignal(signal.SIGINT)
  try:
    signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal (xdist ignores it)
    out = train.train(cfg, log=ctrl_c_at_step_2(1))
    assert out["stopped"] == "SIGINT" and out["step"] == 3, out
    assert checkpoint.read_meta(cfg.workdir + "/checkpoints")[0] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler removed after
    with pytest.raises(KeyboardInterrupt):
      train.train(cfg.replace(workdir=str(tmp_path / "quit")), log=ctrl_c_at_step_2(2))
    quit_ckpts = tmp_path / "quit" / "checkpoints"  # quit before any checkpoint: none is written
    assert not quit_ckpts.exists() or not [d for d in os.listdir(quit_ckpts) if d.isdigit()]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = train.train(cfg.replace(workdir=str(tmp_path / "ignored")), log=ctrl_c_at_step_2(1))
    assert "stopped" not in out and out["step"] == cfg.num_steps, out
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
  finally:
    signal.signal(signal.SIGINT, outer)


def test_sigterm_and_time_limit_checkpoint_then_resume_identically(tmp_path, random_dataset):
  """A scheduler's SIGTERM (or --time_limit) stops after a checkpoint; the rerun loses nothing."""
  import signal
  from dpjax import checkpoint, train
  full = tiny_config(workdir=str(tmp_path / "full"), dataset=random_dataset, log_every=1)
  train.train(full, log=_quiet)

  def term_at_step_2(line):
    if line.startswith("step 2/"):
      os.kill(os.getpid(), signal.SIGTERM)   # arrives mid-run, as from `timeout` or SLURM
  cut = full.replace(workdir=str(tmp_path / "cut"))
  out = train.train(cut, log=term_at_step_2)
  assert out["stopped"] == "SIGTERM" and out["step"] == 3, out
  assert checkpoint.read_meta(cut.workdir + "/checkpoints")[0] == 3
  assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL   # handler removed afterwards
  timed = cut.replace(time_limit=1e-9)                         # expires at once: one more step
  assert train.train(timed, log=_quiet)["step"] == 4
  train.train(cut, log=_quiet)
  for a, b in zip(_params(full.workdir, ema=True), _params(cut.workdir, ema=True)):
    np.testing.assert_array_equal(a, b)


def _env(**extra):
  """The environment of a CLI or worker subprocess: this checkout, the CPU backend."""
  return dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu", **extra)


def _run(args, timeout=300):
  return subprocess.run([sys.executable, *args], cwd=ROOT, env=_env(), capture_output=True,
                        text=True, timeout=timeout)


def test_two_hosts_of_two_devices_match_one_device(tmp_path, random_dataset):
  """Data parallelism over hosts and over the devices of each: two CPU processes on localhost
  (jax.distributed), two emulated devices each, train as one 4-device mesh and end where a
  single device does. (One run covers both: a separate one-process 4-device test cost another
  ~140 s of compiling on 2 cores for the same sharded step.)"""
  import socket
  from dpjax import train
  with socket.socket() as s:
    s.bind(("localhost", 0))
    port = s.getsockname()[1]
  script = f"""
import sys
sys.path.insert(0, {ROOT!r}); sys.path.insert(0, {os.path.join(ROOT, 'tests')!r})
from conftest import tiny_config
from dpjax import train
cfg = tiny_config(workdir={str(tmp_path / 'mh')!r}, dataset={random_dataset!r}, num_steps=3,
                  ckpt_every=3, coordinator_address='localhost:{port}', num_processes=2,
                  process_id=int(sys.argv[1]))
train.train(cfg, log=lambda *a: None)
import jax
print('processes', jax.process_count(), 'devices', len(jax.devices()),
      'local', len(jax.local_devices()))
"""
  flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
  e = _env(XLA_FLAGS=flags.strip())
  procs = [subprocess.Popen([sys.executable, "-c", script, str(i)], cwd=ROOT, env=e, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in range(2)]
  outs = [p.communicate(timeout=400) for p in procs]
  for p, (out, err) in zip(procs, outs):
    assert p.returncode == 0, err[-3000:]
    assert "processes 2 devices 4 local 2" in out, out
  single = tiny_config(workdir=str(tmp_path / "single"), dataset=random_dataset, num_steps=3,
                       ckpt_every=3)
  train.train(single, log=_quiet)
  for a, b in zip(_params(single.workdir), _params(str(tmp_path / "mh"))):
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("case", ["unknown_flag", "missing_dataset", "nan_dataset", "bad_horizon",
                                  "short_episodes", "zero_obs", "zero_ckpt_every",
                                  "eval_env_mismatch", "seeds_eval_env_mismatch",
                                  "flow_with_ddim"])
def test_train_cli_rejects_bad_input(tmp_path, case):
  data = write_random(tmp_path / "data")
  args = ["-m", "dpjax.train", f"--workdir={tmp_path / 'run'}", f"--dataset={data}",
          "--obs_keys=state", *TINY_NET_FLAGS, "--batch_size=8", "--num_steps=2", "--horizon=8",
          "--n_action=4"]
  expect = None
  if case == "unknown_flag":
    args.append("--horizn=8")
    expect = "horizn"
  elif case == "missing_dataset":
    args[3] = f"--dataset={tmp_path / 'nope'}"
    expect = "nope"
  elif case == "nan_dataset":
    from dpjax.data import EpisodeStore
    bad = write_random(tmp_path / "bad")
    store = EpisodeStore.load(bad)
    store.data["action"][5, 1] = np.nan
    # Bypass the writer's validation the way a buggy external tool would.
    np.savez(os.path.join(bad, "data.npz"), **{f"data/{k}": v for k, v in store.data.items()},
             episode_ends=store.episode_ends)
    args[3] = f"--dataset={bad}"
    expect = "nan"
  elif case == "bad_horizon":
    args += ["--horizon=10", "--n_action=4", "--down_dims=16,32,64"]
    expect = "horizon"
  elif case == "short_episodes":
    args += ["--horizon=32", "--n_action=8", "--n_obs=2"]
    expect = "short"
  elif case == "zero_obs":  # once an internal window-padding error, not naming the flag
    args.append("--n_obs=0")
    expect = "--n_obs=0 must be"
  elif case == "flow_with_ddim":  # a diffusion flagfile's sampler under --policy=flow
    args += ["--policy=flow", "--sampler=ddim"]
    expect = "--sampler=ddim does not sample a flow policy; use euler"
  elif case == "zero_ckpt_every":  # once a ZeroDivisionError traceback at the first step
    args.append("--ckpt_every=0")
    expect = "--ckpt_every=0 must be"
  elif case in ("eval_env_mismatch", "seeds_eval_env_mismatch"):
    # 3-D observations for an env that gives 5: found once the model exists (it once left the
    # run's config.json behind)
    args.append("--eval_env=pusht")
    args += ["--seeds=0,1"] if case.startswith("seeds") else []
    expect = "the env gives 5"
  r = _run(args)
  assert r.returncode != 0, r.stdout[-2000:]
  assert expect in (r.stderr + r.stdout).lower(), r.stderr[-2000:]
  assert "Traceback" not in r.stderr, r.stderr[-3000:]
  if case != "unknown_flag":  # refused before anything is written: no run directory left
    assert not os.path.exists(tmp_path / "run"), os.listdir(tmp_path / "run")


@pytest.mark.parametrize("field,value", [
    ("n_obs", 0), ("n_action", -1), ("horizon", 0), ("batch_size", 0), ("num_steps", 0),
    ("log_every", 0), ("ckpt_every", 0), ("keep_ckpts", 0), ("warmup_steps", -1),
    ("lr", 0.0), ("lr", float("nan")), ("lr", float("inf")), ("b1", 1.0), ("b2", -0.1),
    ("weight_decay", -1e-6), ("ema_power", 0.0), ("ema_max_decay", 1.0), ("val_ratio", 1.0),
    ("eta", 1.5), ("time_limit", -1.0), ("num_steps", 2.5)])
def test_config_check_names_the_bad_flag(field, value):
  from dpjax.config import TrainConfig
  assert TrainConfig().check() == TrainConfig()  # the reference defaults are all usable
  with pytest.raises(ValueError, match=f"--{field}="):
    TrainConfig().replace(**{field: value}).check()


@pytest.mark.parametrize("policy,field,value,match", [
    ("flow", "sampler", "ddim", "does not sample a flow policy; use euler"),
    ("diffusion", "sampler", "euler", "does not sample a diffusion policy; use ddim or ddpm"),
    ("flow", "beta_schedule", "linear", "diffusion setting that --policy=flow would ignore"),
    ("flow", "prediction_type", "sample", "diffusion setting"),
    ("flow", "timestep_spacing", "trailing", "diffusion setting"),
    ("flow", "eta", 0.5, "diffusion setting"),
    ("flow", "num_train_timesteps", 50, "diffusion setting")])
def test_config_check_keeps_diffusion_and_flow_settings_apart(policy, field, value, match):
  from dpjax import config, policy as policy_lib
  from dpjax.config import TrainConfig
  # config.py names the samplers without importing jax: they must be the policies' own
  assert config._SAMPLERS == {"diffusion": policy_lib.DiffusionPolicy.SAMPLERS,
                              "flow": policy_lib.FlowPolicy.SAMPLERS}
  assert set(config.CHOICES["sampler"]) == {"", *sum(config._SAMPLERS.values(), ())}
  for ok in ("diffusion", "flow", "bc"):
    TrainConfig(policy=ok).check()
  TrainConfig(policy="flow", sampler="euler", flow_time_dist="beta").check()
  TrainConfig(policy="bc", beta_schedule="linear").check()  # BC ignores all of them, as before
  with pytest.raises(ValueError, match=f"--{field}={value}.*{match}"):
    TrainConfig(policy=policy, **{field: value}).check()


def test_eval_videos_need_an_eval_env_and_pyav(tmp_path, random_dataset, monkeypatch):
  """Both refused while the run is set up, before any of its files is written (the first before
  any data is read)."""
  from dpjax import train
  cfg = tiny_config(workdir=str(tmp_path / "run"), dataset=random_dataset, eval_videos=2)
  with pytest.raises(ValueError, match="--eval_videos=2 records videos of the in-loop "
                                       "evaluation: pass --eval_env too"):
    train.train(cfg, log=_quiet)
  monkeypatch.setitem(sys.modules, "av", None)   # as if PyAV were not installed
  with pytest.raises(ImportError, match=r"--eval_videos needs PyAV: pip install 'dpjax\[video\]'"):
    train.train(cfg.replace(eval_env="pusht"), log=_quiet)
  assert not os.path.exists(tmp_path / "run" / "config.json")


def test_checkpoint_from_another_config_is_rejected(tmp_path, random_dataset):
  from dpjax import train
  cfg = tiny_config(workdir=str(tmp_path / "run"), dataset=random_dataset, num_steps=3)
  train.train(cfg, log=_quiet)
  with pytest.raises(ValueError, match="down_dims"):
    train.train(cfg.replace(down_dims=(24,), num_steps=6), log=_quiet)
  # Resumed on another dataset of the same keys but other sizes: named before the model is built.
  wide = write_random(tmp_path / "wide", obs_dim=5)
  with pytest.raises(ValueError, match="trained on 3-D observations per step, but --dataset=.* "
                                       "gives 5-D ones"):
    train.train(cfg.replace(dataset=wide, num_steps=6), log=_quiet)
  # ... of the same sizes but other values (another seed's episodes): named too.
  other_data = write_random(tmp_path / "other", seed=1)
  with pytest.raises(ValueError, match="is not the data .* was trained on \\(8 episodes, 160 "
                                       "frames against 8 and 160; the same sizes, other values"):
    train.train(cfg.replace(dataset=other_data, num_steps=6), log=_quiet)
  # The same data under another path resumes (a dataset may move).
  import shutil
  moved = shutil.copytree(random_dataset, tmp_path / "moved")
  assert train.train(cfg.replace(dataset=str(moved), num_steps=4), log=_quiet)["step"] == 4
  # The policy loader names mismatching parameter shapes when the stored config is bypassed.
  import jax
  from dpjax import checkpoint, policy as policy_lib, state as state_lib
  from dpjax.data.normalize import Normalizer
  _, meta = checkpoint.read_meta(cfg.workdir)
  # The checkpoint names the stack it was computed on (a seed reproduces a run only there).
  assert meta["runinfo"]["packages"]["jax"] == jax.__version__
  assert meta["runinfo"]["device"] == jax.devices()[0].device_kind and meta["runinfo"]["cpu"]
  other = cfg.replace(down_dims=(24,))
  pol = policy_lib.make_policy(other, Normalizer.from_dict(meta["normalizer"]), 3, 2)
  abstract = jax.eval_shape(lambda: state_lib.init_state(pol, other, jax.random.PRNGKey(0), 3))
  with pytest.raises(checkpoint.CheckpointError, match="does not match"):
    checkpoint.restore_state(cfg.workdir, abstract)


def test_damaged_checkpoint_is_named_without_a_traceback_flood(tmp_path, random_dataset):
  from dpjax import train
  cfg = tiny_config(workdir=str(tmp_path / "run"), dataset=random_dataset, num_steps=6)
  train.train(cfg, log=_quiet)
  data_dir = os.path.join(cfg.workdir, "checkpoints", "6", "state")
  files = [os.path.join(d, f) for d, _, fs in os.walk(data_dir) for f in fs
           if os.sep + "d" + os.sep in os.path.join(d, f)]
  biggest = max(files, key=os.path.getsize)
  with open(biggest, "r+b") as f:  # a partial copy: the array chunks end early
    f.truncate(os.path.getsize(biggest) // 4)
  r = _run(["-m", "dpjax.eval", f"--checkpoint={cfg.workdir}", "--env=pusht", "--episodes=2",
            f"--out={tmp_path / 'eval'}"])
  assert r.returncode == 1, r.stdout[-2000:]
  assert "damaged or incomplete" in r.stderr, r.stderr[-3000:]
  here = os.path.join(cfg.workdir, "checkpoints", "6")
  assert f"checkpoint 3 remains: move this one aside (mv {here} {here}.damaged) to resume or " \
      "evaluate from step 3" in r.stderr, r.stderr[-3000:]
  # Orbax's abandoned reads once printed hundreds of 'Event loop is closed' tracebacks here, and
  # asyncio logged each abandoned read ('Task/Future exception was never retrieved'), in 2 of 6
  # runs even after the first fix: the one-line error must be all there is.
  assert "Traceback" not in r.stderr and "never retrieved" not in r.stderr, r.stderr[-3000:]
  assert r.stderr.strip().count("\n") == 0, r.stderr[-3000:]
  assert not os.path.exists(tmp_path / "eval")


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, random_dataset):
  from dpjax import checkpoint, train
  # A learning rate that diverges within a few steps; every step is a checkpoint candidate.
  cfg = tiny_config(workdir=str(tmp_path / "run"), dataset=random_dataset, num_steps=40,
                    lr=1e12, warmup_steps=0, grad_clip_norm=0.0, log_every=1, ckpt_every=1)
  with pytest.raises(train.TrainingError, match="last good checkpoint is step"):
    train.train(cfg, log=_quiet)
  step, meta = checkpoint.read_meta(cfg.workdir)
  assert np.isfinite(meta["metrics"]["loss"])
  assert all(np.all(np.isfinite(p)) for p in _params(cfg.workdir))


def test_short_episodes_are_reported_by_count(tmp_path):
  from dpjax import train
  from dpjax.data import EpisodeStore
  rng = np.random.default_rng(0)
  eps = [{"obs/state": rng.standard_normal((n, 3)).astype(np.float32),
          "action": rng.standard_normal((n, 2)).astype(np.float32)} for n in (20,) * 6 + (3, 2)]
  data = str(tmp_path / "mixed")
  EpisodeStore.from_episodes(eps, {"env": "synthetic"}).save(data)
  lines = []
  train.train(tiny_config(workdir=str(tmp_path / "run"), dataset=data, num_steps=1, ckpt_every=1),
              log=lines.append)
  assert any("2 of 8 training episodes are shorter" in l for l in lines), lines


def test_main_job_stops_without_a_report_when_training_is_stopped(tmp_path):
  """The main job under a scheduler's limit: training checkpoints and stops (here --time_limit),
  and the job ends there instead of evaluating a half-trained policy into the report."""
  data = write_random(tmp_path / "data")
  root = tmp_path / "job"
  r = _run(["-m", "dpjax.main", f"--root={root}", f"--demo_dataset={data}", "--obs_keys=state",
            *TINY_NET_FLAGS, "--batch_size=8", "--horizon=8", "--n_action=4", "--num_steps=50",
            "--log_every=1", "--time_limit=0.001"])
  assert r.returncode == 0, r.stderr[-3000:]
  assert "stopped at step 1 of 50" in r.stdout and "rerun the same command" in r.stdout, r.stdout
  assert "[3/4]" not in r.stdout and not (root / "report.md").exists()
  assert os.path.isdir(root / "diffusion" / "checkpoints") and not (root / "bc").exists()
