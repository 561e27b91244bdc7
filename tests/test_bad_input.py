"""Bad input stops with an error naming the problem: counts no run can use (zero episodes, a zero
batch, negative steps) stop every command line naming the flag, with exit code 1 and nothing
written (`--batch=0` once looped forever in the collector); a checkpoint evaluated in a task it
was not trained on is refused before the rollout is traced."""
import json
import os
import subprocess
import sys

import pytest

from conftest import ROOT


def _cli(*args, timeout=120):
  return subprocess.run([sys.executable, "-m", *map(str, args)], cwd=ROOT, capture_output=True,
                        text=True, timeout=timeout, env=dict(os.environ, JAX_PLATFORMS="cpu"))


@pytest.mark.parametrize("module,bad", [
    ("dpjax.collect", "--batch=0"),
    ("dpjax.collect", "--episodes=0"),
    ("dpjax.collect", "--steps=-1"),
    ("dpjax.eval", "--episodes=0"),
    ("dpjax.eval", "--steps=-3"),
    ("dpjax.eval", "--latency_iters=0"),
    ("dpjax.sweep", "--latency_iters=0"),
    ("dpjax.main", "--collect_batch=0"),
    ("dpjax.main", "--lr=0"),
])
def test_out_of_range_flag_is_named(tmp_path, module, bad):
  out = tmp_path / "out"
  args = {"dpjax.collect": [f"--out={out}"], "dpjax.eval": [f"--checkpoint={tmp_path}", f"--out={out}"],
          "dpjax.sweep": [f"--checkpoint={tmp_path}", f"--out={out}"],
          "dpjax.main": [f"--root={out}"]}[module]
  r = _cli(module, *args, bad)
  assert r.returncode == 1, (r.stdout[-1000:], r.stderr[-2000:])
  assert bad.split("=")[0] in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
  assert not out.exists()


def test_collect_refuses_a_zero_batch():
  from dpjax import collect
  with pytest.raises(ValueError, match="batch=0"):
    collect.collect("pusht", 4, batch=0)


def _policy(obs_keys, obs_dim, action_dim):
  import numpy as np
  from dpjax import policy as policy_lib
  from dpjax.config import TrainConfig
  from dpjax.data.normalize import Normalizer
  cfg = TrainConfig(obs_keys=obs_keys, down_dims=(16, 32), n_groups=4, step_embed_dim=16)
  normalizer = Normalizer.fit({"obs": np.random.rand(10, obs_dim), "action": np.random.rand(10, action_dim)},
                              {"obs": "limits", "action": "limits"})
  return policy_lib.make_policy(cfg, normalizer, obs_dim, action_dim)


@pytest.mark.parametrize("obs_keys,obs_dim,action_dim,match", [
    (("joint_pos",), 16, 2, "does not observe"),        # a hand policy in Push-T
    (("agent_pos",), 3, 2, "takes 3 low-dim observation values per step, the env gives 2"),
    (("agent_pos",), 2, 7, "outputs 7-D actions"),
])
def test_policy_from_another_task_is_refused(obs_keys, obs_dim, action_dim, match):
  from dpjax import eval as eval_lib
  assert eval_lib.make_env("pusht", _policy(("agent_pos",), 2, 2)) is not None  # the matching one
  with pytest.raises(ValueError, match=match):
    eval_lib.make_env("pusht", _policy(obs_keys, obs_dim, action_dim))


def _files(path):
  """Every file under `path` with its bytes: what a refused command must leave as it was."""
  out = {}
  for d, _, names in os.walk(path):
    for n in names:
      with open(os.path.join(d, n), "rb") as f:
        out[os.path.relpath(os.path.join(d, n), path)] = f.read()
  return out


@pytest.mark.parametrize("case", ["empty_policies", "unknown_policy", "missing_demo_dataset",
                                  "missing_encoder", "root_is_a_file"])
def test_main_job_refuses_bad_flags_before_any_stage(tmp_path, random_dataset, case):
  """The main job checks its own flags before collecting or training: an empty --policies once
  ran no stage and wrote an empty report over the previous one (exit 0), and a --demo_dataset
  path that did not exist was collected into."""
  root = tmp_path / "root"
  root.mkdir()
  (root / "report.md").write_text("# an earlier report\n")
  (root / "report.json").write_text("[{\"policy\": \"diffusion\"}]\n")
  before = _files(tmp_path)
  args = ["dpjax.main", f"--root={root}", f"--demo_dataset={random_dataset}", "--obs_keys=state"]
  expect = {"empty_policies": "--policies is empty", "unknown_policy": "--policies: unknown 'bogus'",
            "missing_demo_dataset": "--demo_dataset=", "missing_encoder": "--pretrained_encoder=",
            "root_is_a_file": "is a file, not a directory"}[case]
  if case == "empty_policies":
    args.append("--policies=")
  elif case == "unknown_policy":
    args.append("--policies=diffusion,bogus")
  elif case == "missing_demo_dataset":
    args[2] = f"--demo_dataset={tmp_path / 'no_such_dataset'}"
  elif case == "missing_encoder":
    args.append(f"--pretrained_encoder={tmp_path / 'nope.npz'}")
  else:
    args[1] = f"--root={root / 'report.md'}"
  r = _cli(*args)
  assert r.returncode == 1, (r.stdout[-1000:], r.stderr[-2000:])
  assert expect in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
  assert "[1/4]" not in r.stdout, r.stdout[-1000:]   # no stage started
  assert _files(tmp_path) == before
  assert not (tmp_path / "no_such_dataset").exists()


@pytest.mark.parametrize("case", ["json_inside_dataset", "json_exists", "json_is_a_dir",
                                  "plots_is_a_file"])
def test_inspect_never_writes_into_the_dataset_or_over_a_file(tmp_path, random_dataset, case):
  other = tmp_path / "other.json"
  other.write_text("{\"mine\": 1}\n")
  flag = {"json_inside_dataset": f"--json={random_dataset}/meta.json",
          "json_exists": f"--json={other}", "json_is_a_dir": f"--json={tmp_path}",
          "plots_is_a_file": f"--plots={other}"}[case]
  expect = {"json_inside_dataset": "is inside the dataset", "json_exists": "pass --overwrite",
            "json_is_a_dir": "is a directory", "plots_is_a_file": "--plots="}[case]
  before = _files(tmp_path)
  r = _cli("dpjax.data", "inspect", random_dataset, flag)
  assert r.returncode == 1, (r.stdout[-1000:], r.stderr[-2000:])
  assert expect in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
  assert _files(tmp_path) == before
  if case == "json_exists":  # --overwrite is the way to replace a report
    r = _cli("dpjax.data", "inspect", random_dataset, flag, "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "episodes" in other.read_text()


@pytest.mark.parametrize("module,args,expect", [
    ("dpjax.train", ["--workdir={file}", "--dataset={data}", "--obs_keys=state", "--num_steps=1"],
     "--workdir={file} is a file, not a directory"),
    ("launch.scaling", ["--dataset={data}", "--obs_keys=state", "--devices=1,two", "--out={out}"],
     "--devices: 'two' is not an integer"),
    ("launch.scaling", ["--dataset={data}", "--obs_keys=state", "--devices=1", "--out={file}"],
     "--out={file} is a file, not a directory"),
    ("dpjax.bench", ["--what=ddim", "--down_dims=64,abc", "--iters=1"],
     "--down_dims: 'abc' is not an integer"),
    ("dpjax.bench", ["--what=speed"], "--what: unknown benchmark 'speed'"),
])
def test_output_paths_and_integer_lists_are_named(tmp_path, random_dataset, module, args, expect):
  f = tmp_path / "afile"
  f.write_text("keep me\n")
  fill = dict(file=f, data=random_dataset, out=tmp_path / "out")
  r = _cli(module, *[a.format(**fill) for a in args])
  assert r.returncode == 1, (r.stdout[-1000:], r.stderr[-2000:])
  assert expect.format(**fill) in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
  assert f.read_text() == "keep me\n" and not (tmp_path / "out").exists()


@pytest.mark.parametrize("case", ["manifest_is_a_list", "sweep_point_without_keys",
                                  "grid_without_results"])
def test_report_of_a_damaged_directory_names_it_and_writes_nothing(tmp_path, case):
  from dpjax import report
  d = tmp_path / "d"
  d.mkdir()
  if case == "manifest_is_a_list":
    (d / "manifest.json").write_text("[]")
    expect = "has no 'runs' list"
  elif case == "sweep_point_without_keys":
    (d / "sweep.json").write_text('{"points": [{"sampler": "ddim", "summary": {}}]}')
    expect = "point 0 has no num_inference_steps, n_action"
  else:  # launched, nothing evaluated yet: a report of dashes would look like a result
    runs = [{"name": f"seed={s}", "overrides": {"seed": s}, "eval_dir": f"runs/seed={s}/eval"}
            for s in (0, 1)]
    (d / "manifest.json").write_text(json.dumps({"name": "g", "axes": {"seed": [0, 1]},
                                                 "runs": runs}))
    expect = r"none of the 2 runs of .* has results yet \(seed=0: no .*eval.json; seed=1: "
  with pytest.raises(report.ReportError, match=expect):
    report.report(str(d))
  assert not (d / "report").exists()


@pytest.mark.parametrize("args,error", [
    (["inspekt", "x"], "error: unknown command 'inspekt'; the commands are inspect, filter, convert"),
    (["inspect"], "error: inspect takes DATASET, got 0 path argument(s)"),
    (["convert", "a"], "error: convert takes SRC DST, got 1 path argument(s): a"),
    ([], "error: give a command: inspect, filter, convert"),
])
def test_dataset_tool_usage_errors_end_with_the_error(args, error):
  r = _cli("dpjax.data", *args)
  assert r.returncode == 1
  lines = r.stderr.strip().splitlines()
  assert lines[0] == "usage:" and lines[-1] == error, r.stderr
  assert len(lines) == 5, r.stderr  # the three command lines, no flag dump


def test_an_unknown_flag_in_a_nested_flagfile_is_named_with_its_file_and_line(tmp_path):
  inner = tmp_path / "inner.flags"
  inner.write_text("--num_steps=3\n# a comment\n--bogus_steps=1\n")
  outer = tmp_path / "outer.flags"
  outer.write_text(f"--batch_size=8\n--flagfile={inner}\n")
  r = _cli("dpjax.train", f"--flagfile={outer}", f"--workdir={tmp_path / 'w'}")
  assert r.returncode == 1
  assert r.stderr.strip() == (f"error: Unknown command line flag 'bogus_steps' (in {inner} line "
                              f"3; did you mean --num_steps?). Pass --helpfull to list the "
                              f"flags"), r.stderr
  assert not (tmp_path / "w").exists()
  r = _cli("dpjax.eval", "--episodes=many")
  assert r.returncode == 1 and r.stderr.startswith("error: flag --episodes=many: ") \
      and r.stderr.strip().count("\n") == 0, r.stderr
