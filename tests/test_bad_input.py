"""Bad input stops with an error naming the problem: counts no run can use (zero episodes, a zero
batch, negative steps) stop every command line naming the flag, with exit code 1 and nothing
written (`--batch=0` once looped forever in the collector); a checkpoint evaluated in a task it
was not trained on is refused before the rollout is traced."""
import os
import subprocess
import sys

import pytest

from conftest import ROOT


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
  r = subprocess.run([sys.executable, "-m", module, *args, bad], cwd=ROOT, capture_output=True,
                     text=True, timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"))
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
