"""launch.grid: expansion and validation, the local executor end to end (skip, re-evaluate,
resume, fail), and the SLURM executor with status and cancel where a SLURM cluster answers
(`bash launch/slurm_local.sh` starts a one-node one)."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, TINY_NET_FLAGS, write_random
from launch import grid

# The tests' one-level U-Net (conftest.TINY_NET), 2 steps; checkpoints at both steps so that
# removing the last one leaves exactly what a run killed between them leaves.
TINY_FLAGS = "\n".join(TINY_NET_FLAGS) + """
--obs_keys=state
--batch_size=8
--num_steps=2
--horizon=8
--n_action=4
--n_obs=2
--ckpt_every=1
--log_every=1
--val_ratio=0
--val_every=0
--num_train_timesteps=20
--num_inference_steps=3
--warmup_steps=1
"""
# Push-T rollouts of 4 control steps: enough for an eval.json, cheap to compile and run.
TINY_EVAL = {"episodes": 2, "flags": {"env": "pusht", "steps": 4, "strip_episodes": 0}}


def _tiny(tmp_path, **spec):
  """A tiny flagfile + dataset (the pusht env's 'state' observation is 5-d, its action 2-d)."""
  data = str(tmp_path / "data")
  if not os.path.exists(data):
    write_random(data, obs_dim=5, act_dim=2)
  (tmp_path / "tiny.flags").write_text(TINY_FLAGS + f"--dataset={data}\n")
  out = {"name": "tiny", "base_flagfile": str(tmp_path / "tiny.flags"), "eval": TINY_EVAL}
  out.update(spec)
  return out


def _write_spec(tmp_path, spec, name="spec.json"):
  path = tmp_path / name
  path.write_text(json.dumps(spec))
  return str(path)


@pytest.fixture(scope="session")
def jax_cache(tmp_path_factory):
  """One compilation cache for every grid of the session: runs differing only in seed (and the
  SLURM test's runs) then compile nothing."""
  return str(tmp_path_factory.mktemp("jax_cache"))


def _cli(args, cwd, env=None, timeout=300):
  e = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
  e.update(env or {})
  return subprocess.run([sys.executable, "-m", "launch.grid", *args], cwd=cwd, env=e,
                        capture_output=True, text=True, timeout=timeout)


def _fast_env(jax_cache):
  # XLA:CPU's cheapest optimisation level: these tests time compilation, not the programs.
  flags = os.environ.get("XLA_FLAGS", "")
  return {"JAX_COMPILATION_CACHE_DIR": jax_cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
          "XLA_FLAGS": f"{flags} --xla_backend_optimization_level=0 "
                       f"--xla_llvm_disable_expensive_passes=true".strip()}


# ============================================================================ expansion
def test_cartesian_product_names_dirs_and_commands(tmp_path):
  spec = _tiny(tmp_path, axes={"n_obs": [1, 2, 4], "n_action": [4, 8], "seed": [0, 1, 2]})
  runs = grid.expand(spec, str(tmp_path / "G"))
  assert len(runs) == 18 and len({r.name for r in runs}) == 18
  assert [r.name for r in runs[:2]] == ["n_obs=1,n_action=4,seed=0", "n_obs=1,n_action=4,seed=1"]
  run = next(r for r in runs if r.overrides == {"n_obs": 2, "n_action": 8, "seed": 0})
  assert run.name == "n_obs=2,n_action=8,seed=0"
  assert run.workdir == str(tmp_path / "G" / "runs" / run.name)
  assert run.eval_dir == os.path.join(run.workdir, "eval")
  assert run.num_steps == 2  # from the base flagfile
  assert run.train_cmd[1:3] == ("-m", "dpjax.train")
  assert {"--n_obs=2", "--n_action=8", "--seed=0", f"--workdir={run.workdir}"} <= set(run.train_cmd)
  # Axis values come after the flagfile, so they win (absl: the last occurrence counts).
  assert run.train_cmd.index("--n_action=8") > run.train_cmd.index(
      f"--flagfile={tmp_path / 'tiny.flags'}")
  assert f"--out={run.eval_dir}" in run.eval_cmd and "--episodes=2" in run.eval_cmd
  assert f"--checkpoint={run.workdir}/checkpoints" in run.eval_cmd

  odd = grid.expand(_tiny(tmp_path, axes={"lr": [1e-3, 1e-5], "down_dims": [[16, 32]],
                                          "cond_predict_scale": [False], "num_steps": [3]}),
                    str(tmp_path / "H"))
  assert odd[0].name == "lr=0.001,down_dims=16-32,cond_predict_scale=false,num_steps=3"
  assert odd[1].name.startswith("lr=1e-05,")
  assert {"--down_dims=16,32", "--nocond_predict_scale", "--lr=0.001"} <= set(odd[0].train_cmd)
  assert odd[0].num_steps == 3
  assert all(re.fullmatch(r"[A-Za-z0-9._,=+-]+", r.name) for r in runs + odd)


def test_coupled_axes_vary_together_and_the_cli_syntax_matches(tmp_path):
  spec = _tiny(tmp_path, axes={"n_obs": [1, 2], "n_action": [4, 8, 16], "horizon": [8, 16, 20]},
               coupled=[["n_action", "horizon"]])
  runs = grid.expand(spec, str(tmp_path / "G"))
  assert len(runs) == 6
  assert {(r.overrides["n_action"], r.overrides["horizon"]) for r in runs} == {(4, 8), (8, 16),
                                                                               (16, 20)}
  assert runs[0].name == "n_obs=1,n_action=4,horizon=8"
  axes, coupled = grid.parse_axes("n_obs=1,2 x n_action=4,8,16 + horizon=8,16,20")
  assert coupled == [["n_action", "horizon"]]
  cli_runs = grid.expand(_tiny(tmp_path, axes=axes, coupled=coupled), str(tmp_path / "G"))
  assert [r.name for r in cli_runs] == [r.name for r in runs]
  assert grid.parse_axes("down_dims=16,32;32,64 x seed=0")[0] == {
      "down_dims": ["16,32", "32,64"], "seed": ["0"]}
  with pytest.raises(grid.GridError, match="as many values"):
    grid.expand(_tiny(tmp_path, axes={"n_action": [4, 8], "horizon": [8]},
                      coupled=[["n_action", "horizon"]]))
  with pytest.raises(grid.GridError, match="repeats a value"):
    grid.expand(_tiny(tmp_path, axes={"seed": [0, 0]}))


def test_vmap_seeds_groups_a_settings_seeds_into_one_task(tmp_path):
  g = str(tmp_path / "G")
  spec = grid.load_spec(_tiny(tmp_path, axes={"n_obs": [1, 2], "seed": [0, 1, 2]},
                              vmap_seeds=True))
  runs = grid.expand(spec, g)
  assert [r.name for r in runs[:3]] == ["n_obs=1,seed=0", "n_obs=1,seed=1", "n_obs=1,seed=2"]
  group = os.path.join(g, "runs", "n_obs=1,seeds=0-1-2")
  assert [r.workdir for r in runs[:3]] == [os.path.join(group, f"seed_{s}") for s in range(3)]
  assert runs[1].eval_dir == os.path.join(group, "seed_1", "eval")
  assert {r.log for r in runs[:3]} == {os.path.join(g, "logs", "n_obs=1,seeds=0-1-2.log")}
  assert runs[1].train_cmd == runs[0].train_cmd
  assert {"--n_obs=1", "--seeds=0,1,2", f"--workdir={group}"} <= set(runs[0].train_cmd)
  assert not any(a.startswith("--seed=") for a in runs[0].train_cmd)
  assert f"--checkpoint={group}/seed_2/checkpoints" in runs[2].eval_cmd
  m = grid.write_manifest(g, spec, runs, {}, False, sys.executable, {}, log=lambda *a: None)
  ts = grid.tasks(m)
  assert [(t["index"], t["name"], [r["name"] for r in t["runs"]]) for t in ts] == [
      (0, "n_obs=1,seeds=0-1-2", ["n_obs=1,seed=0", "n_obs=1,seed=1", "n_obs=1,seed=2"]),
      (1, "n_obs=2,seeds=0-1-2", ["n_obs=2,seed=0", "n_obs=2,seed=1", "n_obs=2,seed=2"])]
  # Without vmap_seeds, task i is run i (what old manifests and `run-task GRID I` meant).
  plain = grid.load_spec(_tiny(tmp_path, axes={"seed": [0, 1]}))
  assert "vmap_seeds" not in plain  # so that existing grids' specs are unchanged
  pm = grid.write_manifest(str(tmp_path / "P"), plain, grid.expand(plain, str(tmp_path / "P")),
                           {}, False, sys.executable, {}, log=lambda *a: None)
  assert [(t["index"], [r["index"] for r in t["runs"]]) for t in grid.tasks(pm)] == [(0, [0]),
                                                                                   (1, [1])]
  # A resumed group trains only the seeds that need it, in one program per step they are at.
  before = {"a": {"step": 1}, "b": {"step": None}, "c": {"step": 1}}
  need = [dict(m["runs"][i], name=n) for i, n in enumerate("abc")]
  batches = grid._train_batches(need, before, ["seed"])
  assert [[r["name"] for r in rs] for rs, _ in batches] == [["a", "c"], ["b"]]
  assert "--seeds=0,2" in batches[0][1] and batches[0][1][-1] == f"--workdir={group}"
  assert "--seeds=1" in batches[1][1] and not any(a == "--seeds=0,1,2" for a in batches[1][1])

  with pytest.raises(grid.GridError, match="'seed' must be an axis of its own"):
    grid.load_spec(_tiny(tmp_path, axes={"lr": [1e-3]}, vmap_seeds=True))
  with pytest.raises(grid.GridError, match="'seed' must be an axis of its own"):
    grid.load_spec(_tiny(tmp_path, axes={"lr": [1e-3, 2e-3], "seed": [0, 1]},
                         coupled=[["lr", "seed"]], vmap_seeds=True))
  with pytest.raises(grid.GridError, match="'vmap_seeds' is true or false"):
    grid.load_spec(_tiny(tmp_path, axes={"seed": [0]}, vmap_seeds="yes"))
  with pytest.raises(grid.GridError, match="--seeds cannot be set in a grid.*make seed an axis"):
    grid.load_spec(_tiny(tmp_path, axes={"seed": [0]}, flags={"seeds": [0, 1]}))
  (tmp_path / "seeds.flags").write_text(TINY_FLAGS + f"--dataset={tmp_path / 'data'}\n"
                                        "--seeds=0,1\n")
  with pytest.raises(grid.GridError, match="base flagfile sets --seeds=0,1"):
    grid.check_runs(_tiny(tmp_path, base_flagfile=str(tmp_path / "seeds.flags"),
                          axes={"lr": [1e-3]}), [])
  # The trainer's own refusal of image observations under --seeds, made at launch.
  image = grid.load_spec(_tiny(tmp_path, axes={"seed": [0, 1]}, vmap_seeds=True,
                               flags={"obs_keys": ["image", "state"]}))
  bad = grid.check_runs(image, grid.expand(image, str(tmp_path / "I")))
  assert set(bad) == {"seed=0", "seed=1"} and all("image observations" in v for v in bad.values())
  # best/ of vmapped seeds is kept as a single run keeps it (by the in-loop evaluation's score),
  # so eval.checkpoint 'best' with --eval_env is a grid like any other.
  best = grid.load_spec(_tiny(tmp_path, axes={"seed": [0]}, vmap_seeds=True,
                              eval=dict(TINY_EVAL, checkpoint="best"), flags={"eval_env": "pusht"}))
  assert grid.check_runs(best, grid.expand(best, str(tmp_path / "B"))) == {}


def test_vmap_lrs_groups_a_settings_learning_rates_with_or_without_its_seeds(tmp_path):
  from dpjax import config as config_lib, seeds
  g = str(tmp_path / "G")
  axes = {"n_obs": [1, 2], "lr": [1e-3, 1e-4], "seed": [0, 1]}
  both = grid.load_spec(_tiny(tmp_path, axes=axes, vmap_seeds=True, vmap_lrs=True))
  runs = grid.expand(both, g)
  m = grid.write_manifest(g, both, runs, {}, False, sys.executable, {}, log=lambda *a: None)
  ts = grid.tasks(m)
  assert [(t["name"], len(t["runs"])) for t in ts] == [("n_obs=1,seeds=0-1,lrs=0.001-0.0001", 4),
                                                        ("n_obs=2,seeds=0-1,lrs=0.001-0.0001", 4)]
  group = os.path.join(g, "runs", ts[0]["name"])
  cmd = runs[0].train_cmd
  assert {"--n_obs=1", "--seeds=0,1", "--lrs=0.001,0.0001", f"--workdir={group}"} <= set(cmd)
  assert not any(a.startswith(("--seed=", "--lr=")) for a in cmd)
  # Each run's workdir is the one the trainer writes for its seed and rate.
  trainer = seeds.run_configs(config_lib.TrainConfig(workdir=group, seeds=(0, 1), lrs=(1e-3, 1e-4)))
  assert {(r.seed, r.lr): r.workdir for r in trainer} == {
      (r.overrides["seed"], r.overrides["lr"]): r.workdir for r in runs[:4]}
  assert runs[0].workdir == os.path.join(group, "lr_0.001_seed_0")
  # Resumed: a whole seeds x rates product at one step is one program, else one per rate.
  need = [dict(r, name=str(i)) for i, r in enumerate(m["runs"][:4])]  # lr-major: .001/0 .001/1 ...
  at = lambda *steps: {str(i): {"step": s} for i, s in enumerate(steps)}
  (whole,) = grid._train_batches(need, at(1, 1, 1, 1), ["seed", "lr"])
  assert "--seeds=0,1" in whole[1] and "--lrs=0.001,0.0001" in whole[1]
  split = grid._train_batches(need[1:], at(None, 1, 1, 1), ["seed", "lr"])
  assert [([r["name"] for r in rs], [a for a in c if a.startswith(("--seeds", "--lrs"))])
          for rs, c in split] == [(["1"], ["--seeds=1", "--lrs=0.001"]),
                                  (["2", "3"], ["--seeds=0,1", "--lrs=0.0001"])]
  # vmap_lrs alone: a task per setting and seed, each run in lr_<lr>.
  lrs_only = grid.load_spec(_tiny(tmp_path, axes=axes, vmap_lrs=True))
  runs = grid.expand(lrs_only, g)
  assert len({r.task for r in runs}) == 4
  assert runs[0].task == "n_obs=1,seed=0,lrs=0.001-0.0001"
  assert runs[0].workdir == os.path.join(g, "runs", runs[0].task, "lr_0.001")
  assert "--seed=0" in runs[0].train_cmd and "--lrs=0.001,0.0001" in runs[0].train_cmd

  with pytest.raises(grid.GridError, match="'lr' must be an axis of its own"):
    grid.load_spec(_tiny(tmp_path, axes={"seed": [0]}, vmap_lrs=True))
  with pytest.raises(grid.GridError, match="--lrs cannot be set in a grid.*vmap_lrs"):
    grid.load_spec(_tiny(tmp_path, axes={"seed": [0]}, flags={"lrs": [1e-3]}))
  (tmp_path / "lrs.flags").write_text(TINY_FLAGS + f"--dataset={tmp_path / 'data'}\n"
                                      "--lrs=0.001,0.01\n")
  with pytest.raises(grid.GridError, match="base flagfile sets --lrs=0.001,0.01"):
    grid.check_runs(_tiny(tmp_path, base_flagfile=str(tmp_path / "lrs.flags"),
                          axes={"seed": [0]}), [])


def test_local_order_puts_each_settings_first_seed_first():
  runs = [{"name": f"lr={lr},seed={s}", "overrides": {"lr": lr, "seed": s}}
          for lr in (1, 2) for s in (0, 1, 2)]
  order = [r["name"] for r in grid.compile_order(runs)]
  assert order == ["lr=1,seed=0", "lr=2,seed=0", "lr=1,seed=1", "lr=2,seed=1",
                   "lr=1,seed=2", "lr=2,seed=2"]
  no_seed = [{"name": str(i), "overrides": {"lr": i}} for i in range(3)]
  assert grid.compile_order(no_seed) == no_seed


def test_unknown_flags_are_named_with_close_matches(tmp_path):
  with pytest.raises(grid.GridError, match=r"unknown flag 'n_ob'.*did you mean n_obs"):
    grid.expand(_tiny(tmp_path, axes={"n_ob": [1, 2]}))
  with pytest.raises(grid.GridError, match=r"unknown flag 'learning_rate'"):
    grid.expand(_tiny(tmp_path, axes={"seed": [0]}, flags={"learning_rate": 1e-3}))
  with pytest.raises(grid.GridError, match=r"unknown spec keys \['axis'\]"):
    grid.load_spec(_tiny(tmp_path, axis={"seed": [0]}))
  with pytest.raises(grid.GridError, match="--workdir cannot be set"):
    grid.expand(_tiny(tmp_path, axes={"workdir": ["a", "b"]}))
  # Eval flags are checked against dpjax.eval's own flags.
  spec = _tiny(tmp_path, axes={"seed": [0]}, eval={"episodes": 2, "flags": {"stepz": 4}})
  with pytest.raises(grid.GridError, match=r"unknown flag 'stepz'.*did you mean steps"):
    grid.check_runs(spec, grid.expand(spec))


@pytest.mark.parametrize("axis,value,expect", [
    ("n_obs", "two", "not a valid integer for --n_obs"),
    ("n_obs", 2.5, "not a valid integer"),
    ("lr", "fast", "not a valid number for --lr"),
    ("cond_predict_scale", 1, "not a valid boolean"),
    ("down_dims", [16, "x"], "not a valid list of int"),
    ("net", "resnet", "is not one of"),
])
def test_value_type_errors(tmp_path, axis, value, expect):
  with pytest.raises(grid.GridError, match=re.escape(expect)):
    grid.expand(_tiny(tmp_path, axes={axis: [value]}))


def test_combinations_the_trainer_rejects_stop_the_launch_or_are_skipped(tmp_path):
  spec = _tiny(tmp_path, axes={"n_action": [4, 16], "horizon": [8, 9]},
               flags={"down_dims": [16, 32]})
  bad = grid.check_runs(spec, grid.expand(spec))
  # horizon 8 < n_obs - 1 + 16; 9 cannot be halved by the 2-level U-Net.
  assert set(bad) == {"n_action=4,horizon=9", "n_action=16,horizon=8", "n_action=16,horizon=9"}
  assert "too short" in bad["n_action=16,horizon=8"]
  assert "multiple of 2" in bad["n_action=4,horizon=9"]
  path = _write_spec(tmp_path, spec)
  with pytest.raises(grid.GridError, match=r"3 of 4 runs would be rejected"):
    grid.launch(path, str(tmp_path / "G"), dry_run=True, log=lambda *a: None)
  lines = []
  assert grid.launch(path, str(tmp_path / "G"), dry_run=True, skip_invalid=True,
                     log=lines.append) == 0
  assert any("leaving out 3 invalid runs" in l for l in lines), lines
  assert any("1 runs" in l and "1 to do" in l for l in lines), lines
  assert not os.path.exists(tmp_path / "G" / "manifest.json")  # a dry run writes nothing


def test_manifest_keys_and_refusal_of_another_spec(tmp_path):
  g = str(tmp_path / "G")
  spec = grid.load_spec(_tiny(tmp_path, axes={"seed": [0, 1]}, doc="first"))
  runs = grid.expand(spec, g)
  grid.write_manifest(g, spec, runs, {}, False, sys.executable, {}, log=lambda *a: None)
  with open(os.path.join(g, "manifest.json")) as f:
    m = json.load(f)
  assert m["name"] == "tiny" and m["axes"] == {"seed": [0, 1]} and m["spec"] == spec
  assert [r["name"] for r in m["runs"]] == ["seed=0", "seed=1"]
  for r, run in zip(m["runs"], runs):
    assert r["overrides"] == run.overrides and r["workdir"] == run.workdir
    assert r["eval_dir"] == run.eval_dir and r["train_cmd"] == list(run.train_cmd)
    assert r["eval_cmdline"].startswith(sys.executable)
  # The same grid with another doc is the same grid.
  same = grid.load_spec(dict(spec, doc="edited"))
  grid.write_manifest(g, same, runs, {}, False, sys.executable, {}, log=lambda *a: None)
  other = grid.load_spec(_tiny(tmp_path, axes={"seed": [0, 1, 2]}))
  with pytest.raises(grid.GridError, match=r"another spec \(differs in axes\).*--force"):
    grid.write_manifest(g, other, grid.expand(other, g), {}, False, sys.executable, {})
  lines = []
  grid.write_manifest(g, other, grid.expand(other, g), {}, True, sys.executable, {},
                      log=lines.append)
  assert "2 runs kept, 1 new" in lines[0]
  assert len(grid.load_manifest(g)["runs"]) == 3


def test_an_evaluation_under_other_eval_settings_is_stale(tmp_path):
  """A finished run's eval.json stops counting once the spec's eval changes (adopted with
  --force): the run is 'trained' again, the report leaves it out, and the next launch
  re-evaluates it. A record from before eval settings were recorded still counts."""
  from dpjax import report
  g = str(tmp_path / "G")
  spec = grid.load_spec(_tiny(tmp_path, axes={"seed": [0]}))
  grid.write_manifest(g, spec, grid.expand(spec, g), {}, False, sys.executable, {},
                      log=lambda *a: None)
  (run,) = grid.load_manifest(g)["runs"]
  os.makedirs(os.path.join(run["workdir"], "checkpoints", str(run["num_steps"])))
  os.makedirs(run["eval_dir"])
  with open(os.path.join(run["eval_dir"], "eval.json"), "w") as f:
    json.dump({"summary": {"success_rate": 0.5, "mean_max_coverage": 0.7}}, f)
  rec = {"state": "finished", "eval_step": run["num_steps"],
         "eval_settings": report.eval_settings(run)}
  with open(os.path.join(run["workdir"], grid.STATUS_FILE), "w") as f:
    json.dump(rec, f)
  assert grid.grid_status(g)[0]["status"] == "finished"
  assert report.load_grid(g)["runs"][0]["summary"]["success_rate"] == 0.5
  episodes = spec["eval"]["episodes"]
  other = grid.load_spec(dict(spec, eval=dict(spec["eval"], episodes=episodes + 1)))
  grid.write_manifest(g, other, grid.expand(other, g), {}, True, sys.executable, {},
                      log=lambda *a: None)
  (run2,) = grid.load_manifest(g)["runs"]
  assert report.eval_settings(run2) != report.eval_settings(run)
  assert f"--episodes={episodes + 1}" in report.eval_settings(run2)
  row = grid.grid_status(g)[0]
  assert row["status"] == "trained" and "other eval settings" in row["detail"], row
  entry = report.load_grid(g)["runs"][0]
  assert entry["summary"] is None and "other eval settings" in entry["reason"], entry
  # the same settings on another machine (interpreter, paths) are the same settings
  moved = dict(run, eval_cmd=["/other/python"] + run["eval_cmd"][1:3] + [
      a.replace(str(tmp_path), "/elsewhere") for a in run["eval_cmd"][3:]])
  assert report.eval_settings(moved) == report.eval_settings(run)
  # best vs last checkpoint is a setting
  best = grid.load_spec(dict(spec, eval=dict(spec["eval"], checkpoint="best")))
  (run3,) = grid.expand(best, g)
  assert report.eval_settings({"eval_cmd": list(run3.eval_cmd)})[0] == "checkpoint=best"
  assert report.eval_settings(run)[0] == "checkpoint=last"
  # a record without eval_settings (written before they were recorded) keeps its result
  del rec["eval_settings"]
  with open(os.path.join(run["workdir"], grid.STATUS_FILE), "w") as f:
    json.dump(rec, f)
  assert grid.grid_status(g)[0]["status"] == "finished"


def test_slurm_script_maps_array_tasks_to_the_runs_left(tmp_path):
  g = str(tmp_path / "G")
  spec = grid.load_spec(_tiny(tmp_path, axes={"seed": [0, 1, 2, 3]}))
  m = grid.write_manifest(g, spec, grid.expand(spec, g), {}, False, sys.executable, {},
                          log=lambda *a: None)
  todo = [grid.tasks(m)[1], grid.tasks(m)[3]]
  opts = grid.SlurmOptions(partition="gpu", time="1:00:00", gres="gpu:1", cpus_per_task=8,
                           mem="32G", max_running=1)
  script = grid.slurm_script(m, todo, opts)
  for line in ("#SBATCH --array=0-1%1", "#SBATCH --partition=gpu", "#SBATCH --time=1:00:00",
               "#SBATCH --gres=gpu:1", "#SBATCH --cpus-per-task=8", "#SBATCH --mem=32G",
               f"#SBATCH --output={g}/logs/slurm-%A_%a.out", "RUNS=(1 3)"):
    assert line in script.splitlines(), (line, script)
  # The array index picks the run: run the script's mapping with `exec` replaced by `echo`.
  shell = script.replace("exec ", "echo ")
  out = subprocess.run(["bash", "-c", shell], env=dict(os.environ, SLURM_ARRAY_TASK_ID="1"),
                       capture_output=True, text=True, check=True).stdout
  assert out.strip().endswith(f"run-task {g} 3"), out


@pytest.mark.parametrize("case", ["unknown_axis", "missing_flagfile", "unknown_executor",
                                  "no_sbatch", "bad_json", "not_a_grid_dir", "empty_manifest",
                                  "binary_manifest", "launch_over_foreign_manifest",
                                  "grid_dir_is_a_file"])
def test_cli_user_errors_exit_1_without_traceback(tmp_path, case):
  spec = _tiny(tmp_path, axes={"seed": [0, 1]})
  args = ["launch", "spec.json", f"--grid_dir={tmp_path / 'G'}"]
  env = None
  if case == "unknown_axis":
    spec["axes"] = {"horizn": [8]}
    expect = "horizn"
  elif case == "missing_flagfile":
    spec["base_flagfile"] = "nope.flags"
    expect = "nope.flags not found"
  elif case == "unknown_executor":
    args.append("--executor=kubernetes")
    expect = "invalid choice: 'kubernetes'"
  elif case == "no_sbatch":
    args.append("--executor=slurm")
    env = {"PATH": os.path.dirname(sys.executable)}  # python, but no SLURM tools
    expect = "sbatch not found"
  elif case == "bad_json":
    (tmp_path / "bad.json").write_text('{"name": "x", "axes": {')
    args[1] = "bad.json"
    expect = "not valid JSON"
  elif case == "not_a_grid_dir":
    args = ["status", str(tmp_path)]
    expect = "not a grid directory"
  elif case == "grid_dir_is_a_file":
    (tmp_path / "G").write_text("x")
    args = ["status", str(tmp_path / "G")]
    expect = "is a file, not a grid directory"
  else:  # a damaged or foreign manifest in the grid directory: named, and left as it was
    (tmp_path / "G").mkdir()
    body = b"\xff\xfe\x00{" if case == "binary_manifest" else b"{}"
    (tmp_path / "G" / "manifest.json").write_bytes(body)
    if case != "launch_over_foreign_manifest":
      args = ["status", str(tmp_path / "G")]
    expect = "not UTF-8" if case == "binary_manifest" else "is not a grid manifest (no name, spec, runs)"
  _write_spec(tmp_path, spec)
  r = _cli(args, cwd=str(tmp_path), env=env, timeout=120)
  assert r.returncode == 1, (r.stdout, r.stderr)
  assert expect in r.stderr, r.stderr
  assert "Traceback" not in r.stderr, r.stderr
  if case in ("empty_manifest", "binary_manifest", "launch_over_foreign_manifest"):
    assert (tmp_path / "G" / "manifest.json").read_bytes() == body
    assert sorted(os.listdir(tmp_path / "G")) == ["manifest.json"]


# ============================================================================ local executor
def _attempts(log_path):
  """The log's sections, one per attempt (split at the header lines)."""
  with open(log_path) as f:
    text = f.read()
  return [s for s in re.split(r"^===== attempt ", text, flags=re.M) if s.strip()]


def test_local_grid_runs_then_skips_reevaluates_and_resumes(tmp_path, jax_cache):
  spec = _tiny(tmp_path, base_flagfile="tiny.flags", axes={"seed": [0, 1], "lr": [1e-3, 2e-3]})
  _write_spec(tmp_path, spec)
  g = tmp_path / "G"
  env = _fast_env(jax_cache)
  t0 = time.time()
  r = _cli(["launch", "spec.json", f"--grid_dir={g}", "--parallel=2"], cwd=str(tmp_path),
           env=env)
  assert r.returncode == 0, r.stdout + r.stderr
  first_s = time.time() - t0
  m = grid.load_manifest(str(g))
  names = [run["name"] for run in m["runs"]]
  assert names == ["seed=0,lr=0.001", "seed=0,lr=0.002", "seed=1,lr=0.001", "seed=1,lr=0.002"]
  assert os.path.realpath(m["cwd"]) == os.path.realpath(tmp_path) and m["env"]["JAX_COMPILATION_CACHE_DIR"] == str(g / "jax_cache")
  assert [run["status"] for run in m["runs"]] == ["finished"] * 4
  for run in m["runs"]:
    with open(os.path.join(run["eval_dir"], "eval.json")) as f:
      result = json.load(f)
    assert len(result["episodes"]["score"]) == 2 and "mean_max_coverage" in result["summary"]
    assert grid.latest_step(run["workdir"]) == 2
    (section,) = _attempts(run["log"])
    assert "train: " in section and "eval: " in section and "finished at step 2" in section

  # 2. Launching again starts nothing: no log grows, no metrics line is written.
  logs = {run["name"]: open(run["log"]).read() for run in m["runs"]}
  metrics = {run["name"]: open(os.path.join(run["workdir"], "metrics.jsonl")).read()
             for run in m["runs"]}
  r = _cli(["launch", str(g)], cwd=ROOT, env=env)
  assert r.returncode == 0 and "nothing to do: all 4 runs finished" in r.stdout, r.stdout
  assert {run["name"]: open(run["log"]).read() for run in m["runs"]} == logs

  # 3. One run loses its evaluation; another is cut back to what a kill between its step-1 and
  # step-2 checkpoints leaves. Only the first is evaluated; the second resumes, then evaluates.
  # A third has its checkpoints deleted after it finished: its results stand, nothing reruns.
  evaluated, resumed = m["runs"][1], m["runs"][2]
  shutil.rmtree(evaluated["eval_dir"])
  shutil.rmtree(os.path.join(resumed["workdir"], "checkpoints", "2"))
  shutil.rmtree(os.path.join(m["runs"][3]["workdir"], "checkpoints"))
  assert grid.grid_status(str(g))[3]["detail"] == "checkpoints removed; results kept"
  st = {row["name"]: row["status"] for row in grid.grid_status(str(g))}
  assert st == {names[0]: "finished", names[1]: "trained", names[2]: "partial",
                names[3]: "finished"}
  r = _cli(["launch", str(g), "--parallel=2"], cwd=ROOT, env=env)
  assert r.returncode == 0, r.stdout + r.stderr
  assert "-> 2 to do" in r.stdout, r.stdout
  last = _attempts(evaluated["log"])[-1]
  assert len(_attempts(evaluated["log"])) == 2 and "was trained at step 2/2" in last
  assert "eval: " in last and "train: " not in last
  assert open(os.path.join(evaluated["workdir"], "metrics.jsonl")).read() == \
      metrics[evaluated["name"]]  # no training step was taken
  last = _attempts(resumed["log"])[-1]
  assert "was partial at step 1/2" in last and "resumed from" in last and "at step 1" in last
  assert "eval: " in last
  for name in (names[0], names[3]):
    run = m["runs"][names.index(name)]
    assert open(run["log"]).read() == logs[name]
  rows = grid.grid_status(str(g))
  assert [row["status"] for row in rows] == ["finished"] * 4
  record = grid.read_record(resumed)
  assert record["attempt"] == 2 and record["state"] == "finished" and record["eval_step"] == 2
  r = _cli(["status", str(g)], cwd=ROOT)
  assert r.returncode == 0 and "4 finished" in r.stdout and "| seed=1,lr=0.001 | finished | 2/2" \
      in r.stdout, r.stdout
  print(f"first launch {first_s:.0f} s")

  # 4. The report over this grid: one row per lr, the mean over both seeds of each run's result.
  import csv
  from dpjax import report
  report.report(str(g))
  with open(g / "report" / "report.csv") as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 2 and all(int(row["n_seeds"]) == 2 for row in rows), rows
  for row in rows:
    runs = [run for run in m["runs"] if float(run["overrides"]["lr"]) == float(row["lr"])]
    cov = [json.load(open(os.path.join(run["eval_dir"], "eval.json")))["summary"]
           ["mean_max_coverage"] for run in runs]
    assert float(row["mean_max_coverage_mean"]) == pytest.approx(np.mean(cov), abs=1e-6)
  assert os.path.getsize(g / "report" / "report.md") > 0

  # 5. A grid copied elsewhere (off the machine that ran it) shows the same status there.
  before = grid.grid_status(str(g))
  moved = tmp_path / "copied" / "G"
  shutil.move(str(g), str(moved))
  after = grid.grid_status(str(moved))
  assert [r["status"] for r in after] == ["finished"] * 4
  assert [dict(r, log=None) for r in after] == [dict(r, log=None) for r in before]
  assert all(r["log"].startswith(str(moved)) and os.path.exists(r["log"]) for r in after)
  header = grid.format_status(grid.load_manifest(str(moved)), after, str(moved)).splitlines()[0]
  assert f"({moved}, launched in {g})" in header, header


def test_vmapped_seeds_train_as_one_program_and_resume_apart(tmp_path, jax_cache):
  spec = _tiny(tmp_path, axes={"seed": [0, 1]})
  _write_spec(tmp_path, spec)
  g = tmp_path / "G"
  env = _fast_env(jax_cache)
  r = _cli(["launch", "spec.json", f"--grid_dir={g}", "--vmap_seeds"], cwd=str(tmp_path),
           env=env)
  assert r.returncode == 0, r.stdout + r.stderr
  assert "-> 2 to do in 1 vmapped seed groups" in r.stdout, r.stdout
  m = grid.load_manifest(str(g))
  assert m["spec"]["vmap_seeds"] is True
  assert [row["status"] for row in grid.grid_status(str(g))] == ["finished", "finished"]
  log = str(g / "logs" / "seeds=0-1.log")
  (section,) = _attempts(log)
  trains = [l for l in section.splitlines() if "] train: " in l and " -m dpjax.train " in l]
  assert len(trains) == 1 and "--seeds=0,1" in trains[0], trains
  assert "training 2 runs (seed=0, seed=1)" in section
  assert section.count("] eval: exit 0") == 2 and section.count("finished at step 2") == 2
  params = []
  for i, run in enumerate(m["runs"]):
    assert run["workdir"] == str(g / "runs" / "seeds=0-1" / f"seed_{i}")
    assert grid.latest_step(run["workdir"]) == 2 and grid.read_record(run)["state"] == "finished"
    with open(os.path.join(run["workdir"], "config.json")) as f:
      assert json.load(f)["seed"] == i
    with open(os.path.join(run["eval_dir"], "eval.json")) as f:
      assert len(json.load(f)["episodes"]["score"]) == 2
    params.append(open(os.path.join(run["workdir"], "metrics.jsonl")).read())
  assert params[0] != params[1]  # two seeds, two losses: not one run written twice

  # Seed 1 is cut back to its step-1 checkpoint (a kill between its checkpoints). Only seed 1
  # trains (resumed alone, `--seeds=1`) and is evaluated; finished seed 0 is left as it was.
  seed0, seed1 = m["runs"]
  shutil.rmtree(os.path.join(seed1["workdir"], "checkpoints", "2"))
  record0 = grid.read_record(seed0)
  r = _cli(["launch", str(g)], cwd=ROOT, env=env)
  assert r.returncode == 0, r.stdout + r.stderr
  last = _attempts(log)[-1]
  assert "was seed=0 finished at step 2/2; seed=1 partial at step 1/2" in last, last[:300]
  trains = [l for l in last.splitlines() if "] train: " in l and " -m dpjax.train " in l]
  assert len(trains) == 1 and "--seeds=1 " in trains[0] + " " and "--seeds=0" not in trains[0]
  assert "resumed 1 run from" in last and last.count("] eval: exit 0") == 1
  assert open(os.path.join(seed0["workdir"], "metrics.jsonl")).read() == params[0]
  assert grid.read_record(seed0) == record0 and grid.read_record(seed1)["attempt"] == 2
  assert [row["status"] for row in grid.grid_status(str(g))] == ["finished", "finished"]
  with pytest.raises(grid.GridError, match="task index 1 out of range: the grid has 1 tasks"):
    grid.run_task(str(g), 1)

  import csv
  from dpjax import report
  report.report(str(g))
  with open(g / "report" / "report.csv") as f:
    (row,) = list(csv.DictReader(f))
  assert int(row["n_seeds"]) == 2, row


def test_a_failing_run_is_failed_with_exit_code_and_error(tmp_path):
  # Episodes of 20 frames cannot fill a 32-step window: the trainer refuses the data (a check the
  # launcher cannot make without reading the dataset).
  spec = _tiny(tmp_path, axes={"horizon": [32]}, flags={"n_action": 8})
  _write_spec(tmp_path, spec)
  g = tmp_path / "G"
  r = _cli(["launch", "spec.json", f"--grid_dir={g}"], cwd=str(tmp_path))
  assert r.returncode == 1, r.stdout + r.stderr
  assert "failed" in r.stdout and "Traceback" not in r.stderr
  (row,) = grid.grid_status(str(g))
  assert row["status"] == "failed" and "train exited 1" in row["detail"], row
  run = grid.load_manifest(str(g))["runs"][0]
  record = grid.read_record(run)
  assert record["state"] == "failed" and record["exit_code"] == 1 and record["stage"] == "train"
  assert "short" in record["error"] and record["log"] == run["log"]
  assert os.path.exists(run["log"])


@pytest.mark.parametrize("sig,status,detail", [("TERM", "pending", "stopped (SIGTERM)"),
                                                ("INT", "pending", "stopped (SIGINT)"),
                                                ("KILL", "failed", "prepare exited -9")])
def test_a_stage_killed_by_a_stop_signal_is_stopped_not_failed(tmp_path, sig, status, detail):
  # scancel signals every process of the job in no set order, so a stage can die of its own
  # SIGTERM before the task's handler runs (it failed test_slurm_status_and_cancel once). The
  # stage here signals itself, so the task never sees the signal: a SIGTERM/SIGINT death is a stop
  # (launch again to resume), a SIGKILL (the OOM killer) stays a failure.
  spec = grid.load_spec(_write_spec(tmp_path, _tiny(tmp_path, axes={"seed": [0]}, prepare=[
      {"creates": str(tmp_path / "never"), "command": ["bash", "-c", f"kill -{sig} $$"]}])))
  g = str(tmp_path / "G")
  grid.write_manifest(g, spec, grid.expand(spec, g), {}, False, sys.executable, {},
                      log=lambda *a: None)
  r = _cli(["run-task", g, "0"], cwd=str(tmp_path))
  assert r.returncode == 128 + getattr(signal, f"SIG{sig}"), r.stdout + r.stderr
  (row,) = grid.grid_status(g)
  assert row["status"] == status and detail in row["detail"], row


def test_a_run_stopped_by_the_trainer_shows_the_trainers_reason(tmp_path, jax_cache):
  # The trainer can be stopped without this task seeing a signal (scancel reaches it first, or
  # its --time_limit): the status then gives the reason the trainer logged.
  spec = grid.load_spec(_write_spec(tmp_path, _tiny(tmp_path, axes={"seed": [0]},
                                                    flags={"time_limit": 0.001})))
  g = str(tmp_path / "G")
  grid.write_manifest(g, spec, grid.expand(spec, g), {}, False, sys.executable, {},
                      log=lambda *a: None)
  r = _cli(["run-task", g, "0"], cwd=str(tmp_path), env=_fast_env(jax_cache))
  assert r.returncode == 0, r.stdout + r.stderr
  (row,) = grid.grid_status(g)
  assert row["status"] == "partial" and row["step"] == 1, row
  assert "training stopped at step 1/2: --time_limit reached" in row["detail"], row


# ============================================================================ SLURM
def _slurm_up() -> bool:
  if not (shutil.which("sbatch") and shutil.which("sinfo") and shutil.which("squeue")):
    return False
  try:
    r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=10)
  except (OSError, subprocess.TimeoutExpired):
    return False
  return r.returncode == 0 and any(s.strip("*~#") in ("idle", "mixed", "allocated")
                                   for s in r.stdout.split())


needs_slurm = pytest.mark.skipif(
    not _slurm_up(), reason="no SLURM cluster answers (sbatch/sinfo); start a one-node one with "
                            "`bash launch/slurm_local.sh` (root, Debian)")


def _job_tasks(job_id) -> list[str]:
  r = subprocess.run(["squeue", "-h", "-r", "-j", str(job_id), "-o", "%i %T"],
                     capture_output=True, text=True, timeout=30)
  return r.stdout.split("\n") if r.returncode == 0 and r.stdout.strip() else []


def _wait(predicate, timeout, what):
  t0 = time.time()
  while time.time() - t0 < timeout:
    if predicate():
      return time.time() - t0
    time.sleep(1)
  raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@needs_slurm
def test_slurm_array_runs_the_grid(tmp_path, jax_cache):
  spec = _tiny(tmp_path, axes={"seed": [0, 1]})
  _write_spec(tmp_path, spec)
  g = tmp_path / "G"
  r = _cli(["launch", "spec.json", f"--grid_dir={g}", "--executor=slurm", "--cpus_per_task=1",
            "--parallel=2"], cwd=str(tmp_path), env=_fast_env(jax_cache))
  assert r.returncode == 0 and "submitted SLURM job" in r.stdout, r.stdout + r.stderr
  (job,) = grid.load_manifest(str(g))["slurm_jobs"]
  assert job["runs"] == ["seed=0", "seed=1"] and os.path.exists(job["script"])
  try:
    _wait(lambda: not _job_tasks(job["job_id"]), 120, f"SLURM job {job['job_id']}")
  finally:
    subprocess.run(["scancel", str(job["job_id"])], capture_output=True)
  r = _cli(["status", str(g), "--json"], cwd=ROOT)
  rows = json.loads(r.stdout)
  assert [row["status"] for row in rows] == ["finished", "finished"], rows
  for i, name in enumerate(job["runs"]):
    out = g / "logs" / f"slurm-{job['job_id']}_{i}.out"
    assert out.exists(), sorted(os.listdir(g / "logs"))
    assert "finished at step 2" in out.read_text()
    log = (g / "logs" / f"{name}.log").read_text()
    assert f"slurm job {job['job_id']}_{i}" in log and "eval: exit 0" in log
    assert (g / "runs" / name / "eval" / "eval.json").exists()
  # Everything finished: launching again submits nothing.
  r = _cli(["launch", str(g), "--executor=slurm"], cwd=ROOT)
  assert r.returncode == 0 and "nothing to do" in r.stdout, r.stdout + r.stderr
  assert len(grid.load_manifest(str(g))["slurm_jobs"]) == 1


@needs_slurm
def test_slurm_status_and_cancel(tmp_path):
  # The task sleeps in its prepare step, so it is surely still running when it is cancelled.
  spec = _tiny(tmp_path, axes={"seed": [0]},
               prepare=[{"creates": str(tmp_path / "never"), "command": ["sleep", "300"]}])
  _write_spec(tmp_path, spec)
  g = tmp_path / "G"
  r = _cli(["launch", "spec.json", f"--grid_dir={g}", "--executor=slurm", "--cpus_per_task=1"],
           cwd=str(tmp_path))
  assert r.returncode == 0, r.stdout + r.stderr
  job_id = grid.load_manifest(str(g))["slurm_jobs"][0]["job_id"]
  try:
    _wait(lambda: "seed=0 | running" in _cli(["status", str(g)], cwd=ROOT).stdout, 60,
          "the task to run")
    r = _cli(["status", str(g)], cwd=ROOT)
    assert f"slurm task {job_id}_0" in r.stdout and f"{job_id} (active)" in r.stdout, r.stdout
    r = _cli(["launch", str(g), "--executor=slurm"], cwd=ROOT)  # no second copy while it runs
    assert r.returncode == 1 and "still queued or running" in r.stderr, r.stderr
    r = _cli(["cancel", str(g)], cwd=ROOT)
    assert r.returncode == 0 and f"cancelled SLURM job {job_id}" in r.stdout, r.stdout + r.stderr
    _wait(lambda: not _job_tasks(job_id), 60, f"job {job_id} to leave the queue")
  finally:
    subprocess.run(["scancel", str(job_id)], capture_output=True)
  (row,) = grid.grid_status(str(g))
  assert row["status"] == "pending" and "stopped (SIGTERM)" in row["detail"], row
  assert "nothing to cancel" in _cli(["cancel", str(g)], cwd=ROOT).stdout


@pytest.mark.parametrize("name,n_runs", [("pusht_horizons", 27), ("pusht_horizons_short", 27),
                                         ("pusht_diffusion_short", 12), ("pusht_flow_short", 9),
                                         ("pusht_diffusion_cpu", 12), ("pusht_cpu_2x2", 4)])
def test_shipped_grids_expand_and_pass_the_trainer_checks(tmp_path, name, n_runs):
  with grid._chdir(ROOT):  # spec paths are relative to the repository root
    spec = grid.load_spec(f"experiments/grids/{name}.json")
    runs = grid.expand(spec, str(tmp_path / "G"))
    assert len(runs) == n_runs and grid.check_runs(spec, runs) == {}
  assert "python -m launch.grid launch experiments/grids/" in spec["doc"]
  if name == "pusht_horizons":
    assert spec["eval"]["episodes"] == 500
    assert {(r.overrides["n_obs"], r.overrides["n_action"]) for r in runs} == {
        (o, a) for o in (1, 2, 4) for a in (4, 8, 16)}
    assert {r.overrides["seed"] for r in runs} == {0, 1, 2}
  if name in ("pusht_diffusion_short", "pusht_diffusion_cpu"):
    assert {(r.overrides["num_train_timesteps"], r.overrides["beta_schedule"]) for r in runs} == {
        (10, "squaredcos_cap_v2"), (50, "squaredcos_cap_v2"), (100, "squaredcos_cap_v2"),
        (100, "linear")}
  if name == "pusht_flow_short":  # each policy with its own sampler (the base flagfile's is DDIM)
    assert {(r.overrides["policy"], r.overrides["flow_time_dist"]) for r in runs} == {
        ("diffusion", "uniform"), ("flow", "uniform"), ("flow", "beta")}
