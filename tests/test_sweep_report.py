"""Evaluation-time sweeps (dpjax.sweep) and grid / sweep reports (dpjax.report).

The sweep runs on a tiny untrained diffusion checkpoint in a toy 2-D reaching env registered here:
Push-T's MJX physics costs ~15 s of CPU compilation per sweep point, which is the cost of the
physics, not of the sweep. The report runs on synthetic grid and sweep directories whose numbers
are known, so means, stds, "best setting" and missing runs are checked against hand computations.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, tiny_config

TOY = "_sweep_toy"
T_TRAIN = 8          # num_train_timesteps of the tiny checkpoint
PNG = b"\x89PNG\r\n\x1a\n"
NOT_METRICS = {"run_s", "compile_s", "seconds", "sampler", "timestep_spacing"}


@dataclasses.dataclass(frozen=True)
class ToyConfig:
  episode_length: int = 12


class ToyEnv:
  """x' = x + 0.1 clip(a, -1, 1) from a random start in [-1, 1]^2; coverage = 1 - |x|."""

  action_size = 2
  score_metric = "reward"
  control_dt = 0.1

  def __init__(self, cfg):
    self.episode_length = cfg.episode_length
    self.observation_shapes = {"state": (2,)}

  @property
  def action_low(self):
    import jax.numpy as jnp
    return -jnp.ones(2, jnp.float32)

  @property
  def action_high(self):
    import jax.numpy as jnp
    return jnp.ones(2, jnp.float32)

  def _state(self, x, step):
    import jax.numpy as jnp
    from envs.base import State
    dist = jnp.linalg.norm(x)
    cov = jnp.clip(1.0 - dist, 0.0, 1.0)
    metrics = {"coverage": cov, "reward": cov, "success": (dist < 0.3).astype(jnp.float32)}
    return State(pipeline_state=x, obs={"state": x}, reward=cov,
                 done=step >= self.episode_length, metrics=metrics, info={"step": step})

  def reset(self, rng):
    import jax
    import jax.numpy as jnp
    return self._state(jax.random.uniform(rng, (2,), jnp.float32, -1.0, 1.0), jnp.int32(0))

  def reset_to_state(self, vec):
    import jax.numpy as jnp
    return self._state(jnp.asarray(vec, jnp.float32), jnp.int32(0))

  def state_vector(self, state):
    return state.pipeline_state

  def step(self, state, action):
    import jax.numpy as jnp
    x = state.pipeline_state + 0.1 * jnp.clip(action, -1.0, 1.0)
    return self._state(x, state.info["step"] + 1)


def _register_toy():
  import envs
  envs.register(TOY, ToyEnv, default_config=ToyConfig)


def _quiet(*a, **k):
  pass


def _make_ckpt(workdir, drop_config_keys=(), **overrides):
  """A tiny untrained diffusion checkpoint in `workdir` (another policy through `overrides`); its
  stored config lacks `drop_config_keys` (a checkpoint saved before those fields existed)."""
  import jax
  from dpjax import checkpoint, policy as policy_lib, state as state_lib
  from dpjax.data.normalize import Normalizer
  _register_toy()
  cfg = tiny_config(workdir=workdir, obs_keys=("state",), n_obs=2, n_action=4, horizon=8,
                    down_dims=(8,), step_embed_dim=8, n_groups=4, kernel_size=3,
                    num_train_timesteps=T_TRAIN, num_inference_steps=2, sampler="ddim")
  cfg = cfg.replace(**overrides)
  rng = np.random.default_rng(0)
  norm = Normalizer.fit({"obs": rng.uniform(-1, 1, (64, 2)), "action": rng.uniform(-1, 1, (64, 2))},
                        {"obs": "limits", "action": "limits"})
  policy = policy_lib.make_policy(cfg, norm, 2, 2)
  # Random leaves of the right shapes: compiling the real initialiser costs ~10 s of CPU.
  abstract = jax.eval_shape(lambda: state_lib.init_state(policy, cfg, jax.random.PRNGKey(0), 2))
  fill = lambda a: (rng.normal(0.0, 0.3, a.shape) if np.issubdtype(a.dtype, np.floating)
                    else np.zeros(a.shape)).astype(a.dtype)
  state = jax.tree.map(fill, abstract)
  config = {k: v for k, v in cfg.to_dict().items() if k not in drop_config_keys}
  meta = dict(config=config, normalizer=norm.to_dict(), obs_dim=2, action_dim=2,
              dataset_meta={"env": TOY})
  ck = checkpoint.Checkpointer(workdir)
  ck.save(0, state, meta)
  ck.close()
  return workdir


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
  """A tiny untrained diffusion checkpoint (what a sweep does is independent of training)."""
  return _make_ckpt(str(tmp_path_factory.mktemp("sweep") / "run"))


def _metrics(summary):
  return {k: v for k, v in summary.items() if k not in NOT_METRICS}


def test_sweep_plan_is_the_product_of_the_lists(ckpt):
  from dpjax import policy as policy_lib, sweep as sweep_lib
  policy, _, _ = policy_lib.load(ckpt)
  points = sweep_lib.plan(policy, [1, 8], ["ddim", "ddpm"], [2, 4])
  assert sorted(points) == sorted((m, k, n, "leading") for m in ("ddim", "ddpm") for k in (1, 8)
                                  for n in (2, 4))
  # the checkpoint's own setting
  assert sweep_lib.plan(policy, [], [], []) == [("ddim", 2, 4, "leading")]
  points = sweep_lib.plan(policy, [1, 2], ["ddim"], [], ["leading", "trailing"])
  assert points == [("ddim", k, 4, sp) for sp in ("leading", "trailing") for k in (1, 2)]
  with pytest.raises(sweep_lib.SweepError, match=r"unknown timestep spacing 'uniform'.*trailing"):
    sweep_lib.plan(policy, [1], ["ddim"], [4], ["leading", "uniform"])
  with pytest.raises(sweep_lib.SweepError, match="repeated"):
    sweep_lib.plan(policy, [1], ["ddim"], [4], ["trailing", "trailing"])


def test_sweep_paired_points_resume_and_skip(ckpt, tmp_path):
  from dpjax import sweep as sweep_lib
  out = str(tmp_path / "sw")
  logs = []
  first = sweep_lib.sweep(ckpt, TOY, 16, [1], ["ddim", "ddpm"], [4], 7, out, log=logs.append,
                          latency_iters=2)
  assert [line.split(":")[0] for line in logs] == ["eval ddim steps=1 n_action=4",
                                                   "eval ddpm steps=1 n_action=4"]
  with open(os.path.join(out, "sweep.json")) as f:
    on_disk = json.load(f)
  assert on_disk["points"] == json.loads(json.dumps(first["points"]))
  assert (on_disk["env"], on_disk["episodes"], on_disk["seed"]) == (TOY, 16, 7)
  ddim1, ddpm1 = on_disk["points"]
  for p in on_disk["points"]:
    assert p["summary"]["n_episodes"] == 16
    assert math.isfinite(p["latency_ms"]) and p["latency_ms"] > 0 and p["compile_s"] > 0
  # One denoising step is x0 = the model's prediction for both samplers (DDPM adds no noise at
  # t = 0), so with the SAME reset states and noise keys the two points agree exactly: this holds
  # only because the points are paired.
  assert _metrics(ddim1["summary"]) == _metrics(ddpm1["summary"])

  # A wider request (an interrupted sweep rerun) measures only the new points; old entries stay.
  logs = []
  second = sweep_lib.sweep(ckpt, TOY, 16, [1, T_TRAIN], ["ddim", "ddpm"], [4], 7, out,
                           log=logs.append, latency_iters=2)
  assert [line.split(":")[0] for line in logs] == [
      "skip ddim steps=1 n_action=4", f"eval ddim steps={T_TRAIN} n_action=4",
      "skip ddpm steps=1 n_action=4", f"eval ddpm steps={T_TRAIN} n_action=4"]
  with open(os.path.join(out, "sweep.json")) as f:
    on_disk2 = json.load(f)
  assert on_disk2["points"][:2] == on_disk["points"]
  by = {sweep_lib.point_key(p): p for p in on_disk2["points"]}
  assert sorted(by) == sorted((m, k, 4, "leading") for m in ("ddim", "ddpm")
                              for k in (1, T_TRAIN))
  # With all T steps DDPM injects noise that DDIM (eta = 0) does not: the sampler was applied.
  assert (_metrics(by[("ddim", T_TRAIN, 4, "leading")]["summary"])
          != _metrics(by[("ddpm", T_TRAIN, 4, "leading")]["summary"]))
  table = sweep_lib.format_table(second["points"])
  assert table.count("\n") == 1 + 4 and f"| ddpm | {T_TRAIN} | 4 |" in table
  assert "spacing" not in table  # all 'leading': the table reads as before spacings were swept

  # The same request again runs nothing and leaves the file as it was.
  logs = []
  sweep_lib.sweep(ckpt, TOY, 16, [1, T_TRAIN], ["ddim", "ddpm"], [4], 7, out, log=logs.append)
  assert len(logs) == 4 and all(line.startswith("skip ") for line in logs)
  with open(os.path.join(out, "sweep.json")) as f:
    assert json.load(f) == on_disk2

  # Another seed into the same OUT would mix unpaired points: refused.
  with pytest.raises(sweep_lib.SweepError, match="seed"):
    sweep_lib.sweep(ckpt, TOY, 16, [1], ["ddim"], [4], 8, out, log=_quiet)


@pytest.mark.parametrize("steps,samplers,n_actions,match", [
    ([T_TRAIN + 1], ["ddim"], [4], r"num_inference_steps=9 is not in \[1, num_train_timesteps=8\]"),
    ([0], ["ddim"], [4], "num_inference_steps=0"),
    ([2], ["dpm"], [4], "unknown sampler 'dpm'"),
    ([2], ["euler"], [4], "unknown sampler 'euler' for a diffusion policy"),
    ([2], ["ddim"], [8], r"n_action=8 does not fit .* must be in \[1, 7\]"),
])
def test_sweep_refuses_bad_settings_before_evaluating(ckpt, tmp_path, steps, samplers, n_actions,
                                                      match):
  from dpjax import sweep as sweep_lib
  out = tmp_path / "sw"
  with pytest.raises(sweep_lib.SweepError, match=match):
    sweep_lib.sweep(ckpt, TOY, 4, steps, samplers, n_actions, 0, str(out), log=_quiet)
  assert not (out / "sweep.json").exists()


def test_flow_checkpoint_sweeps_euler_steps_past_the_diffusion_range(tmp_path):
  """A flow-matching checkpoint: Euler steps in any number (continuous time), no diffusion
  sampler, spacing or other diffusion setting, and points that differ with the step count."""
  from dpjax import policy as policy_lib, report, sweep as sweep_lib
  ckpt = _make_ckpt(str(tmp_path / "flow"), policy="flow", sampler="", num_train_timesteps=100)
  policy, _, _ = policy_lib.load(ckpt)
  assert (policy.kind, policy.sampler, policy.max_inference_steps) == ("flow", "euler", None)
  assert sweep_lib.plan(policy, [], [], []) == [("euler", 2, 4, "uniform")]
  assert len(sweep_lib.plan(policy, [1, 16, 500], [], [])) == 3
  assert sweep_lib.plan(policy, [2], ["euler", "midpoint"], []) == [
      ("euler", 2, 4, "uniform"), ("midpoint", 2, 4, "uniform")]
  with pytest.raises(sweep_lib.SweepError, match="unknown sampler 'ddim' for a flow policy"):
    sweep_lib.plan(policy, [2], ["ddim"], [])
  with pytest.raises(sweep_lib.SweepError, match="spacing 'trailing' for a flow policy"):
    sweep_lib.plan(policy, [2], [], [], ["trailing"])
  for override in (dict(timestep_spacing="trailing"), dict(eta=0.5), dict(sampler="ddpm")):
    with pytest.raises(ValueError, match="diffusion setting|does not sample a flow policy"):
      policy_lib.load(ckpt, **override)

  logs = []
  out = str(tmp_path / "sw")
  result = sweep_lib.sweep(ckpt, TOY, 16, [1, 3], [], [4], 7, out, log=logs.append,
                           latency_iters=2)
  assert [line.split(":")[0] for line in logs] == ["eval euler steps=1 n_action=4",
                                                   "eval euler steps=3 n_action=4"]
  assert result["num_train_timesteps"] is None and result["eta"] == 0.0
  one, three = result["points"]
  assert _metrics(one["summary"]) != _metrics(three["summary"])
  table = sweep_lib.format_table(result["points"])
  assert "| euler | 3 | 4 |" in table and "spacing" not in table
  report.report(out, str(tmp_path / "rep"))  # its only spacing, 'uniform', is not a column
  with open(tmp_path / "rep" / "report.md") as f:
    md = f.read()
  assert "flow matching (euler ODE steps)" in md and "spacing" not in md and "| euler | 3 | 4 |" in md


def test_policy_timestep_spacing_reaches_the_sampler(ckpt):
  import jax
  import jax.numpy as jnp
  from dpjax import diffusion, policy as policy_lib
  trailing, params, _ = policy_lib.load(ckpt, num_inference_steps=1, timestep_spacing="trailing")
  assert trailing.timestep_spacing == "trailing"
  leading = trailing.with_sampler("ddim", 1, 0.0, timestep_spacing="leading")
  assert leading.timestep_spacing == "leading"
  assert trailing.with_sampler("ddpm", 2).timestep_spacing == "trailing"  # None: keeps its own
  cond = jnp.asarray(np.random.default_rng(0).normal(size=(3, 2 * 2)), jnp.float32)
  key = jax.random.PRNGKey(5)
  chunk_t = np.asarray(jax.jit(trailing.predict_chunk)(params, cond, key))
  chunk_l = np.asarray(jax.jit(leading.predict_chunk)(params, cond, key))
  denoise = lambda x, t: trailing.apply_net(params, x, t, cond).astype(jnp.float32)
  direct = jax.jit(lambda k: diffusion.sample(
      denoise, trailing.schedule, k, (3, 8, 2), num_inference_steps=1,
      timestep_spacing="trailing"))(key)
  # One DDIM step from t = T - 1 divides by sqrt(abar_{T-1}) (163x for this checkpoint's 8-step
  # cosine schedule, 2,029x at 100 steps), so the float32 rounding of two separately compiled
  # programs (a few ulp in the predicted noise) reaches ~1e-6 / sqrt(abar) in the unclipped
  # chunk entries: 4.8e-6 on one CI host, where a 1e-6 tolerance failed.
  amp = 1.0 / np.sqrt(float(trailing.schedule.alphas_cumprod[-1]))
  tol = 1e-6 * amp
  np.testing.assert_allclose(chunk_t, np.asarray(direct), rtol=0, atol=tol)
  # One step at t = T - 1 vs one at t = 0: different denoiser calls, chunks far apart.
  assert np.max(np.abs(chunk_t - chunk_l)) > 10 * tol
  with pytest.raises(ValueError, match=r"unknown timestep_spacing 'uniform'.*'trailing'"):
    trailing.with_sampler("ddim", 1, timestep_spacing="uniform")
  with pytest.raises(ValueError, match="unknown timestep_spacing"):
    policy_lib.load(ckpt, timestep_spacing="Trailing")


def test_checkpoint_saved_before_timestep_spacing_loads_as_leading(tmp_path):
  from dpjax import checkpoint, config as config_lib, policy as policy_lib, sweep as sweep_lib
  old = _make_ckpt(str(tmp_path / "old"), drop_config_keys=("timestep_spacing",))
  _, meta = checkpoint.read_meta(old)
  assert "timestep_spacing" not in meta["config"]
  assert config_lib.TrainConfig.from_dict(meta["config"]).timestep_spacing == "leading"
  policy, _, _ = policy_lib.load(old)
  assert policy.timestep_spacing == "leading"
  assert sweep_lib.plan(policy, [], [], []) == [("ddim", 2, 4, "leading")]
  policy, _, _ = policy_lib.load(old, timestep_spacing="linspace")  # a runtime override
  assert policy.timestep_spacing == "linspace"


def test_sweep_cli_timestep_spacings_resume_a_sweep_json_written_before_them(ckpt, tmp_path):
  """A sweep.json whose points have no timestep_spacing (written before spacings were swept)
  counts them as 'leading': the CLI with --timestep_spacings=leading,trailing skips that point
  and measures only the trailing one, on the same episodes."""
  from dpjax import sweep as sweep_lib
  out = str(tmp_path / "sw")
  sweep_lib.sweep(ckpt, TOY, 8, [1], ["ddim"], [4], 7, out, log=_quiet, latency_iters=1)
  path = os.path.join(out, "sweep.json")
  with open(path) as f:
    old = json.load(f)
  for p in old["points"]:
    del p["timestep_spacing"], p["summary"]["timestep_spacing"]
  with open(path, "w") as f:
    json.dump(old, f)
  r = subprocess.run([sys.executable, "-c", LAUNCH, "dpjax.sweep", f"--checkpoint={ckpt}",
                      f"--env={TOY}", "--episodes=8", "--seed=7", "--num_inference_steps=1",
                      "--samplers=ddim", "--n_action=4", "--timestep_spacings=leading,trailing",
                      "--latency_iters=1", f"--out={out}"], cwd=ROOT, capture_output=True,
                     text=True, timeout=300,
                     env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"))
  assert r.returncode == 0, r.stderr[-3000:]
  assert "skip ddim steps=1 n_action=4: already in" in r.stdout
  assert "eval ddim steps=1 n_action=4 spacing=trailing:" in r.stdout
  with open(path) as f:
    new = json.load(f)
  assert new["points"][0] == old["points"][0]  # kept as it was
  by = {sweep_lib.point_key(p): p for p in new["points"]}
  assert sorted(by) == [("ddim", 1, 4, "leading"), ("ddim", 1, 4, "trailing")]
  assert by[("ddim", 1, 4, "trailing")]["summary"]["timestep_spacing"] == "trailing"
  # One step at t = T - 1 instead of t = 0 moves the untrained policy's actions.
  assert (_metrics(by[("ddim", 1, 4, "leading")]["summary"])
          != _metrics(by[("ddim", 1, 4, "trailing")]["summary"]))
  assert "| ddim | 1 | 4 | trailing |" in r.stdout and "| ddim | 1 | 4 | leading |" in r.stdout


def test_sweep_cli_error_and_exit_code(ckpt, tmp_path):
  r = subprocess.run([sys.executable, "-m", "dpjax.sweep", f"--checkpoint={ckpt}",
                      f"--env={TOY}", "--num_inference_steps=2,100", f"--out={tmp_path}"],
                     cwd=ROOT, capture_output=True, text=True, timeout=300,
                     env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"))
  assert r.returncode == 1
  assert "error: num_inference_steps=100 is not in [1, num_train_timesteps=8]" in r.stderr
  assert not (tmp_path / "sweep.json").exists()


# Runs a module's absl main with the toy env registered: python -c LAUNCH MODULE --flags...
LAUNCH = ("import sys; sys.path.insert(0, 'tests'); import test_sweep_report as t; "
          "t._register_toy(); import importlib; from absl import app; "
          "m = importlib.import_module(sys.argv.pop(1)); m.define_flags(); app.run(m.main)")


def test_eval_cli_reports_chunk_latency(ckpt, tmp_path):
  r = subprocess.run([sys.executable, "-c", LAUNCH, "dpjax.eval", f"--checkpoint={ckpt}",
                      "--episodes=4", "--strip_episodes=0", "--latency_iters=2",
                      "--timestep_spacing=trailing", "--temporal_ensemble=0.01",
                      f"--out={tmp_path}"], cwd=ROOT, capture_output=True, text=True, timeout=300,
                     env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"))
  assert r.returncode == 0, r.stderr[-3000:]
  with open(tmp_path / "eval.json") as f:
    summary = json.load(f)["summary"]
  assert summary["env"] == TOY and summary["n_episodes"] == 4
  # The policy info: the checkpoint's sampler and steps, the spacing the flag chose, and
  # ensembling's coefficient with its one executed action per plan.
  assert (summary["sampler"], summary["num_inference_steps"], summary["timestep_spacing"]) == (
      "ddim", 2, "trailing")
  assert (summary["temporal_ensemble"], summary["n_action"]) == (0.01, 1)
  assert math.isfinite(summary["latency_ms"]) and 0 < summary["latency_ms"] < 10_000
  assert "chunk ms" in r.stdout and "| ensemble m |" in r.stdout


def test_eval_cli_refuses_settings_it_cannot_run_before_evaluating(ckpt, tmp_path):
  """--videos where the env has no renderer (the toy), where PyAV is missing, or at an odd size;
  temporal ensembling with --n_action or a non-finite coefficient: one error line, exit status
  1, before the evaluation runs (no eval.json)."""
  import re
  cases = (("", ["--videos=1"], r"env '_sweep_toy' has no renderer"),
           ("sys.modules['av'] = None; ", ["--videos=1"],
            r"--videos needs PyAV: pip install 'dpjax\[video\]'"),
           ("", ["--videos=1", "--video_size=99"], r"--video_size=99: must be even"),
           ("", ["--temporal_ensemble=0.01", "--n_action=2"],
            r"--n_action=2 with --temporal_ensemble: .* pass one of the two"),
           ("", ["--temporal_ensemble=nan"], r"coefficient must be a finite number, got nan"))
  for i, (pre, args, want) in enumerate(cases):
    out = tmp_path / str(i)
    r = subprocess.run([sys.executable, "-c", "import sys; " + pre + LAUNCH, "dpjax.eval",
                        f"--checkpoint={ckpt}", "--episodes=2", f"--out={out}"] + args,
                       cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"))
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 1 and last.startswith("error: ") and re.search(want, last), r.stderr
    assert not (out / "eval.json").exists()


def test_video_cameras_are_checked_against_the_env():
  from dpjax import eval as eval_lib
  with pytest.raises(ValueError, match="env 'pusht' has no model cameras"):
    eval_lib.video_env("pusht", 64, "front")
  with pytest.raises(ValueError, match=r"--video_camera=side: env 'arm_block_push' has the "
                                       r"cameras \['front', 'top'\]"):
    eval_lib.video_env("arm_block_push", 64, "side")
  assert eval_lib.video_env("hand_reorient", 64, "front").config.render_size == 64


# ============================================================================ reports
# Synthetic grid: success / coverage / smoothness per (num_inference_steps, n_action) over seeds.
SUCCESS = {(2, 4): [0.2, 0.4, 0.6], (2, 8): [0.1, 0.1, 0.4], (8, 4): [0.5, 0.7, 0.9],
           (8, 8): [0.6, 0.7, None]}           # None: that run has no results
COVERAGE = {(2, 4): [0.5, 0.5, 0.5], (2, 8): [0.9, 0.8, 0.7], (8, 4): [0.6, 0.6, 0.6],
            (8, 8): [0.7, 0.7, None]}
SMOOTH = {(2, 4): [3.0, 3.0, 3.0], (2, 8): [2.0, 4.0, 6.0], (8, 4): [5.0, 5.0, 5.0],
          (8, 8): [1.0, 2.0, None]}
LATENCY = {8: [10.0, 12.0, 14.0]}            # in the eval summaries of the k = 8 runs only
SWEEP_LATENCY = 3.5                          # from a sweep.json beside the (2, 4) runs


def _write_json(path, obj):
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(obj, f)


def _make_grid(root):
  runs = []
  for (k, n), values in SUCCESS.items():
    for seed, v in enumerate(values):
      name = f"k{k}_n{n}_s{seed}"
      workdir = os.path.join(root, "runs", name)
      eval_dir = os.path.join("runs", name, "eval")  # relative to the grid dir
      runs.append(dict(name=name, overrides={"num_inference_steps": k, "n_action": n,
                                             "seed": seed},
                       workdir=workdir, eval_dir=eval_dir, status="done"))
      if v is None:
        continue
      summary = dict(success_rate=v, mean_max_coverage=COVERAGE[(k, n)][seed],
                     smoothness=SMOOTH[(k, n)][seed], sampler="ddim", num_inference_steps=k,
                     n_action=n)
      if k in LATENCY:
        summary["latency_ms"] = LATENCY[k][seed]
      _write_json(os.path.join(root, eval_dir, "eval.json"), {"summary": summary, "episodes": {}})
      if (k, n) == (2, 4):
        _write_json(os.path.join(workdir, "sweep", "sweep.json"), {"points": [
            dict(sampler="ddim", num_inference_steps=2, n_action=8, latency_ms=99.0, summary={}),
            dict(sampler="ddim", num_inference_steps=2, n_action=4, latency_ms=SWEEP_LATENCY,
                 summary={})]})
  _write_json(os.path.join(root, "manifest.json"), dict(
      name="toygrid", spec={"base": "experiments/x.flags"},
      axes={"num_inference_steps": [2, 8], "n_action": [4, 8], "seed": [0, 1, 2]}, runs=runs))
  return root


def _csv_rows(path):
  with open(path) as f:
    return {(r["num_inference_steps"], r["n_action"]): r for r in csv.DictReader(f)}


def test_grid_report_means_stds_best_and_missing(tmp_path):
  from dpjax import report
  grid = _make_grid(str(tmp_path / "grid"))
  table = report.report(grid)
  out = os.path.join(grid, "report")
  rows = _csv_rows(os.path.join(out, "report.csv"))
  assert sorted(rows) == [("2", "4"), ("2", "8"), ("8", "4"), ("8", "8")]
  for (k, n), values in SUCCESS.items():
    r = rows[(str(k), str(n))]
    have = [i for i, v in enumerate(values) if v is not None]
    assert int(r["n_seeds"]) == len(have) and int(r["n_missing"]) == 3 - len(have)
    for key, src in [("success_rate", SUCCESS), ("mean_max_coverage", COVERAGE),
                     ("smoothness", SMOOTH)]:
      vals = [src[(k, n)][i] for i in have]
      assert float(r[f"{key}_mean"]) == pytest.approx(np.mean(vals), abs=1e-12)
      assert float(r[f"{key}_std"]) == pytest.approx(np.std(vals, ddof=1), abs=1e-12)  # ddof=1
  # Hand-computed: (2, 8) success 0.1, 0.1, 0.4 -> mean 0.2, sample std sqrt(0.03).
  assert float(rows[("2", "8")]["success_rate_std"]) == pytest.approx(math.sqrt(0.03), abs=1e-12)
  # Latency: from the eval summaries (k = 8), from the sweep beside the run (2, 4), else none.
  assert float(rows[("8", "4")]["latency_ms_mean"]) == pytest.approx(12.0)
  assert float(rows[("8", "4")]["latency_ms_std"]) == pytest.approx(2.0)
  assert float(rows[("8", "8")]["latency_ms_mean"]) == pytest.approx(11.0)
  assert float(rows[("2", "4")]["latency_ms_mean"]) == pytest.approx(SWEEP_LATENCY)
  assert rows[("2", "8")]["latency_ms_mean"] == "" and rows[("2", "8")]["latency_ms_std"] == ""

  with open(os.path.join(out, "report.md")) as f:
    md = f.read()
  assert table in md and "| 8 | 4 | 3 | 0.700 ± 0.200 |" in table
  assert "| 2 | 8 | 3 | 0.200 ± 0.173 | 0.800 ± 0.100 | 4.000 ± 2.000 | — |" in table
  assert ("- best success (highest): num_inference_steps=8, n_action=4: 0.700 ± 0.200 (3 seeds)"
          in md)
  assert ("- best mean max coverage (highest): num_inference_steps=2, n_action=8: 0.800 ± 0.100"
          in md)
  assert "- best smoothness (lowest): num_inference_steps=8, n_action=8: 1.500 ± 0.707" in md
  assert "- best chunk ms (lowest): num_inference_steps=2, n_action=4: 3.500" in md
  assert "## Missing runs (1 of 12)" in md and "- k8_n8_s2: no " in md

  # Marginal over n_action, per seed first; seed 2 of k = 8 has only the n_action = 4 run.
  marg = {v: (m, s, n) for v, m, s, n in report.marginal(report.load_grid(grid),
                                                         "num_inference_steps")}
  per_seed = {2: [0.15, 0.25, 0.5], 8: [0.55, 0.7, 0.9]}
  for k, seed_means in per_seed.items():
    assert marg[k][0] == pytest.approx(np.mean(seed_means), abs=1e-12)
    assert marg[k][1] == pytest.approx(np.std(seed_means, ddof=1), abs=1e-12)
    assert marg[k][2] == 3
  for name in ("success_vs_num_inference_steps.png", "success_vs_n_action.png"):
    with open(os.path.join(out, name), "rb") as f:
      assert f.read(8) == PNG
  assert not os.path.exists(os.path.join(out, "success_vs_n_obs.png"))  # not a swept axis


def test_grid_report_follows_a_moved_grid_with_absolute_paths(tmp_path):
  """launch/grid.py writes absolute paths; a grid copied off the machine that ran it reports."""
  import json
  import shutil
  from dpjax import report
  grid = _make_grid(str(tmp_path / "ran_here"))
  with open(os.path.join(grid, "manifest.json")) as f:
    m = json.load(f)
  m["grid_dir"] = grid
  for run in m["runs"]:
    run["eval_dir"] = os.path.join(grid, run["eval_dir"])
  _write_json(os.path.join(grid, "manifest.json"), m)
  before = report.report(grid)
  moved = str(tmp_path / "copied" / "grid")
  shutil.move(grid, moved)
  assert report.report(moved) == before
  assert sum(r["summary"] is not None for r in report.load_grid(moved)["runs"]) == 11


def _make_sweep(root):
  points = []
  for sampler, succ in [("ddim", [0.1, 0.5, 0.6]), ("ddpm", [0.0, 0.2, 0.7])]:
    for k, s, lat in zip([1, 4, 16], succ, [1.0, 2.0, 6.0]):
      points.append(dict(sampler=sampler, num_inference_steps=k, n_action=8, latency_ms=lat,
                         compile_s=1.0, summary=dict(success_rate=s, mean_max_coverage=s + 0.1,
                                                     smoothness=1.0 + k, mean_score=s)))
  _write_json(os.path.join(root, "sweep.json"), dict(checkpoint="/x", env="pusht", episodes=10,
                                                     seed=1, num_train_timesteps=100,
                                                     points=points))
  return root


def test_sweep_report_table_csv_and_plots(tmp_path):
  from dpjax import report
  sweep_dir = _make_sweep(str(tmp_path / "sweep"))
  out = str(tmp_path / "rep")
  table = report.report(sweep_dir, out)
  assert table.count("\n") == 1 + 6
  assert "| ddpm | 16 | 8 | 0.700 | 0.800 | 17.000 | 6.000 |" in table
  with open(os.path.join(out, "report.csv")) as f:
    rows = list(csv.DictReader(f))
  assert [(r["sampler"], r["num_inference_steps"]) for r in rows][:3] == [
      ("ddim", "1"), ("ddim", "4"), ("ddim", "16")]
  assert float(rows[5]["success_rate"]) == 0.7 and float(rows[5]["latency_ms"]) == 6.0
  with open(os.path.join(out, "report.md")) as f:
    md = f.read()
  assert "- best success (highest): sampler=ddpm, num_inference_steps=16, n_action=8: 0.700" in md
  assert "- best chunk ms (lowest): sampler=ddim, num_inference_steps=1, n_action=8: 1.000" in md
  for name in ("success_vs_num_inference_steps.png", "latency_vs_num_inference_steps.png"):
    with open(os.path.join(out, name), "rb") as f:
      assert f.read(8) == PNG
  # Points without a timestep_spacing (all 'leading'): no spacing column anywhere.
  assert "spacing" not in table and "spacing" not in md and "timestep_spacing" not in rows[0]


def test_sweep_report_splits_by_timestep_spacing(tmp_path, monkeypatch):
  from dpjax import diffusion, report
  assert report.SPACINGS == diffusion.TIMESTEP_SPACINGS
  sweep_dir = _make_sweep(str(tmp_path / "sweep"))
  with open(os.path.join(sweep_dir, "sweep.json")) as f:
    sw = json.load(f)
  # The ddim points again with 'trailing' (better at 1 step); the old ones have no spacing key.
  for p, succ in zip([p for p in sw["points"] if p["sampler"] == "ddim"], [0.4, 0.55, 0.6]):
    sw["points"].append(dict(p, timestep_spacing="trailing",
                             summary=dict(p["summary"], success_rate=succ)))
  _write_json(os.path.join(sweep_dir, "sweep.json"), sw)
  plots = {}
  monkeypatch.setattr(report, "plot_lines",
                      lambda path, title, xl, yl, series: plots.update({os.path.basename(path):
                                                                        series}))
  out = str(tmp_path / "rep")
  table = report.report(sweep_dir, out)
  assert table.splitlines()[0].startswith("| sampler | steps | n_action | spacing | success |")
  assert table.count("\n") == 1 + 9
  assert "| ddim | 1 | 8 | leading | 0.100 |" in table
  assert "| ddim | 1 | 8 | trailing | 0.400 |" in table
  with open(os.path.join(out, "report.csv")) as f:
    rows = list(csv.DictReader(f))
  assert [(r["sampler"], r["timestep_spacing"], r["num_inference_steps"]) for r in rows][:6] == [
      ("ddim", "leading", "1"), ("ddim", "leading", "4"), ("ddim", "leading", "16"),
      ("ddim", "trailing", "1"), ("ddim", "trailing", "4"), ("ddim", "trailing", "16")]
  series = {label: (xs, ys) for label, xs, ys, _ in plots["success_vs_num_inference_steps.png"]}
  assert series == {"ddim leading, n_action=8": ([1, 4, 16], [0.1, 0.5, 0.6]),
                    "ddim trailing, n_action=8": ([1, 4, 16], [0.4, 0.55, 0.6]),
                    "ddpm leading, n_action=8": ([1, 4, 16], [0.0, 0.2, 0.7])}
  with open(os.path.join(out, "report.md")) as f:
    md = f.read()
  assert ("- best success (highest): sampler=ddpm, num_inference_steps=16, n_action=8, "
          "timestep_spacing=leading: 0.700") in md


def test_grid_latency_from_a_sweep_matches_the_timestep_spacing(tmp_path):
  from dpjax import report
  sweep_dir = tmp_path / "run" / "sweep"
  _write_json(str(sweep_dir / "sweep.json"), {"points": [
      dict(sampler="ddim", num_inference_steps=2, n_action=4, latency_ms=1.0),  # old: leading
      dict(sampler="ddim", num_inference_steps=2, n_action=4, timestep_spacing="trailing",
           latency_ms=2.0)]})
  run = dict(workdir=str(tmp_path / "run"), overrides={})
  summary = dict(sampler="ddim", num_inference_steps=2, n_action=4)
  assert report._sweep_latency(run, summary, str(tmp_path)) == 1.0
  assert report._sweep_latency(run, dict(summary, timestep_spacing="trailing"),
                               str(tmp_path)) == 2.0
  assert report._sweep_latency(dict(run, overrides={"timestep_spacing": "linspace"}), summary,
                               str(tmp_path)) is None


def test_report_cli(tmp_path):
  grid = _make_grid(str(tmp_path / "grid"))
  env = dict(os.environ, PYTHONPATH=ROOT)
  r = subprocess.run([sys.executable, "-m", "dpjax.report", grid, f"--out={tmp_path / 'o'}"],
                     cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
  assert r.returncode == 0, r.stderr[-2000:]
  assert "| 8 | 4 | 3 | 0.700 ± 0.200 |" in r.stdout
  assert (tmp_path / "o" / "report.csv").exists()
  r = subprocess.run([sys.executable, "-m", "dpjax.report", str(tmp_path / "o")], cwd=ROOT,
                     capture_output=True, text=True, timeout=120, env=env)
  assert r.returncode == 1 and "error: " in r.stderr and "neither manifest.json" in r.stderr


def _coupled_grid(root, axes, coupled, success):
  """A grid of eval.json summaries: success[(setting tuple)] = per-seed success rates."""
  runs = []
  names = [a for a in axes if a != "seed"]
  for setting, values in success.items():
    for seed, v in enumerate(values):
      overrides = dict(zip(names, setting), seed=seed)
      name = ",".join(f"{a}={x}" for a, x in overrides.items())
      eval_dir = os.path.join("runs", name, "eval")
      runs.append(dict(name=name, overrides=overrides, eval_dir=eval_dir))
      _write_json(os.path.join(root, eval_dir, "eval.json"),
                  {"summary": dict(success_rate=v, mean_max_coverage=v, smoothness=1.0),
                   "episodes": {}})
  with open(os.path.join(root, "manifest.json"), "w") as f:
    json.dump(dict(name="coupled", axes=axes, coupled=coupled, runs=runs), f)
  return root


def test_plot_lines_split_by_a_coupled_partner_only_where_it_varies(tmp_path):
  from dpjax import report
  # Diffusion steps coupled with the schedule: at 100 both schedules ran, so one line each.
  success = {(10, "cos"): [0.1, 0.3], (50, "cos"): [0.5, 0.7], (100, "cos"): [0.6, 0.8],
             (100, "linear"): [0.2, 0.4]}
  grid = _coupled_grid(str(tmp_path / "d"), {"num_train_timesteps": [10, 50, 100, 100],
                                             "beta_schedule": ["cos", "cos", "cos", "linear"],
                                             "seed": [0, 1]},
                       [["num_train_timesteps", "beta_schedule"]], success)
  g = report.load_grid(grid)
  assert report.line_partners(g, "num_train_timesteps") == ["beta_schedule"]
  series = {label: (xs, ys, errs) for label, xs, ys, errs in
            report.plot_series(g, "num_train_timesteps")}
  assert sorted(series) == ["beta_schedule=cos", "beta_schedule=linear"]
  xs, ys, errs = series["beta_schedule=cos"]
  assert xs == [10, 50, 100] and ys == pytest.approx([0.2, 0.6, 0.7])
  assert errs == pytest.approx([np.std([0.1, 0.3], ddof=1)] * 3)
  assert series["beta_schedule=linear"][:2] == ([100], pytest.approx([0.3]))
  # Without the split, 100 would be the average of both schedules (0.5), hiding the difference.
  assert dict((p[0], p[1]) for p in report.marginal(g, "num_train_timesteps"))[100] == \
      pytest.approx(0.5)
  report.report(grid)
  with open(os.path.join(grid, "report", "success_vs_num_train_timesteps.png"), "rb") as f:
    assert f.read(8) == PNG
  # A partner the axis determines (horizon of n_action) stays one line, averaged over n_obs.
  success = {(1, 4, 16): [0.5, 0.5], (1, 16, 20): [0.2, 0.4], (2, 4, 16): [0.7, 0.7],
             (2, 16, 20): [0.0, 0.2]}
  grid = _coupled_grid(str(tmp_path / "h"), {"n_obs": [1, 2], "n_action": [4, 16],
                                             "horizon": [16, 20], "seed": [0, 1]},
                       [["n_action", "horizon"]], success)
  g = report.load_grid(grid)
  assert report.line_partners(g, "n_action") == []
  ((label, xs, ys, _),) = report.plot_series(g, "n_action")
  assert label == "all" and xs == [4, 16] and ys == pytest.approx([0.6, 0.2])
