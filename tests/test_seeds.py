"""Seeds and learning rates trained as one vmapped program are the single runs, and resume like
them."""
from __future__ import annotations

import json
import os

import numpy as np

from conftest import tiny_config


def _quiet(*a, **k):
  pass


def _leaves(workdir, ema=True):
  import jax
  from dpjax import policy as policy_lib
  _, params, meta = policy_lib.load(workdir, use_ema=ema)
  return jax.tree.leaves(jax.device_get(params)), meta


def test_vmapped_seeds_and_learning_rates_match_single_runs_and_resume(tmp_path,
                                                                       random_dataset):
  """--seeds x --lrs: each of the 4 runs is the single run with its --seed and --lr."""
  import pytest
  from dpjax import seeds as seeds_lib, train
  # val_ratio > 0: each seed has its own episode split, hence window table and normaliser, and
  # validation batches; best/ is kept by validation loss, in both.
  base = tiny_config(dataset=random_dataset, val_ratio=0.25, num_steps=6, ckpt_every=3,
                     val_every=3, val_batches=2)
  # (seed, lr) of the single runs to compare with: one rate, so that the second single run loads
  # the first one's compiled step from the cache (the rate is a constant of a single run's step)
  pairs = ((0, 1e-3), (3, 1e-3))
  for s, lr in pairs:
    train.train(base.replace(seed=s, lr=lr, workdir=str(tmp_path / f"single_{s}")), log=_quiet)
  cfg = base.replace(workdir=str(tmp_path / "batched"), seeds=(0, 3), lrs=(1e-4, 1e-3))
  runs = seeds_lib.run_configs(cfg)
  assert [(os.path.basename(r.workdir), r.seed, r.lr) for r in runs] == [
      ("lr_0.0001_seed_0", 0, 1e-4), ("lr_0.0001_seed_3", 3, 1e-4),
      ("lr_0.001_seed_0", 0, 1e-3), ("lr_0.001_seed_3", 3, 1e-3)]
  workdir = {(r.seed, r.lr): r.workdir for r in runs}
  seeds_lib.train_seeds(cfg, log=_quiet, stop_at=3)          # preempted after the step-3 save
  lines = []
  # resumed, and one step after the resume traced (the comparisons below: it changes nothing)
  finals = seeds_lib.train_seeds(cfg.replace(profile_start=1, profile_steps=1), log=lines.append)
  assert any("resumed 4 runs" in l and "step 3" in l for l in lines), lines
  assert [f["step"] for f in finals] == [6] * 4
  from dpjax import profiling
  assert any(l.startswith("profiled steps 5-5: ") for l in lines), lines
  assert profiling.summarize(profiling.load_events(os.path.join(cfg.workdir, "profile")))[
      "steps"] == 1

  for s, lr in pairs:
    single, single_meta = _leaves(str(tmp_path / f"single_{s}"))
    batched, meta = _leaves(workdir[s, lr])
    assert meta["normalizer"] == single_meta["normalizer"]
    assert meta["config"]["seed"] == s and meta["n_train_episodes"] == single_meta["n_train_episodes"]
    assert meta["config"]["lr"] == lr and meta["trained_with_lrs"] == [1e-4, 1e-3]
    for a, b in zip(single, batched):
      # vmap batches the matmuls, which may reassociate float32 sums: equal to rounding.
      np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6)
    # The same validation (losses at steps 3 and 6), the same best/ step, the same logged rate.
    rows = [[json.loads(l) for l in open(os.path.join(w, "metrics.jsonl"))]
            for w in (str(tmp_path / f"single_{s}"), workdir[s, lr])]
    assert [r["lr"] for r in rows[1]] == pytest.approx([r["lr"] for r in rows[0]], rel=1e-6)
    val = [{r["step"]: r["val_loss"] for r in rs if "val_loss" in r} for rs in rows]
    assert sorted(val[0]) == [3, 6] and sorted(val[1]) == [3, 6], val
    np.testing.assert_allclose([val[1][k] for k in (3, 6)], [val[0][k] for k in (3, 6)],
                               rtol=1e-4)
    assert meta["step"] == single_meta["step"] == max(val[0], key=lambda k: -val[0][k])
  # Different seeds and rates really differ (the test would pass trivially if every run were
  # seed 0, or every run used the last rate).
  a, _ = _leaves(workdir[0, 1e-3])
  for other in ((3, 1e-3), (0, 1e-4)):
    b, _ = _leaves(workdir[other])
    assert max(np.abs(x - y).max() for x, y in zip(a, b)) > 1e-3, other
  summary = json.load(open(os.path.join(cfg.workdir, "seeds.json")))
  assert summary["seeds"] == [0, 3] and summary["lrs"] == [1e-4, 1e-3]
  assert summary["workdirs"] == [r.workdir for r in runs]
  # The single-run command resumes a run (its config: the one single_3 compiled), and only with
  # its own rate.
  lines = []
  out = train.train(runs[3].replace(num_steps=9), log=lines.append)
  assert out["step"] == 9 and any("resumed" in l and "step 6" in l for l in lines), lines
  with pytest.raises(ValueError, match="lr: checkpoint 0.0001 vs now 0.001"):
    train.train(runs[0].replace(lr=1e-3, num_steps=7), log=_quiet)


def test_duplicate_seeds_rejected(tmp_path, random_dataset):
  import pytest
  from dpjax import seeds as seeds_lib
  with pytest.raises(ValueError, match="duplicates"):
    seeds_lib.train_seeds(tiny_config(dataset=random_dataset, workdir=str(tmp_path / "x"),
                                      seeds=(1, 1)), log=_quiet)


def test_bad_learning_rates_rejected(tmp_path, random_dataset):
  import pytest
  from dpjax import seeds as seeds_lib
  base = tiny_config(dataset=random_dataset, workdir=str(tmp_path / "x"))
  with pytest.raises(ValueError, match="--lrs has duplicates"):
    seeds_lib.train_seeds(base.replace(lrs=(1e-4, 1e-4)), log=_quiet)
  with pytest.raises(ValueError, match="--lrs: -0.001 must be a finite number > 0"):
    seeds_lib.train_seeds(base.replace(lrs=(1e-4, -1e-3)), log=_quiet)
  assert not os.path.exists(tmp_path / "x")  # refused before anything is written


def test_vmapped_runs_evaluate_in_the_loop_as_single_runs(tmp_path):
  """--eval_env under --seeds: each run is evaluated on its own episodes at the single run's
  steps, with the single run's results and videos, and best/ is kept by its score."""
  import pytest
  from conftest import write_random
  from dpjax import seeds as seeds_lib, train
  data = write_random(tmp_path / "data", obs_dim=5, act_dim=2)  # Push-T's 'state' is 5-d
  base = tiny_config(dataset=data, num_steps=2, ckpt_every=2, log_every=1, eval_env="pusht",
                     eval_every=1, eval_episodes=2, eval_steps=4, eval_videos=1)
  train.train(base.replace(seed=1, workdir=str(tmp_path / "single")), log=_quiet)
  cfg = base.replace(workdir=str(tmp_path / "batched"), seeds=(0, 1))
  lines = []
  seeds_lib.train_seeds(cfg, log=lines.append)
  assert any("eval_mean_score seed=0:" in l for l in lines), lines

  def evals(workdir):
    rows = [json.loads(l) for l in open(os.path.join(workdir, "metrics.jsonl"))]
    return {r["step"]: (r["eval_mean_score"], r["eval_smoothness"]) for r in rows
            if "eval_mean_score" in r}

  single, batched = evals(str(tmp_path / "single")), evals(seeds_lib.seed_workdir(cfg.workdir, 1))
  assert sorted(single) == sorted(batched) == [1, 2]
  # The score (Push-T coverage: the reset states, in 4 steps) and the smoothness of the actions
  # taken (the policy's weights and sampling noise) are the single run's.
  for k in (1, 2):
    assert batched[k] == pytest.approx(single[k], rel=1e-4, abs=1e-6), k
  assert single[1][1] != single[2][1]  # the smoothness does see the weights
  # Each seed has its own evaluation episodes (reset states), as its single run would.
  assert evals(seeds_lib.seed_workdir(cfg.workdir, 0))[1][0] != batched[1][0]
  # best/ is chosen by the evaluation score, in both.
  _, single_meta = _leaves(str(tmp_path / "single"))
  _, meta = _leaves(seeds_lib.seed_workdir(cfg.workdir, 1))
  assert meta["step"] == single_meta["step"]
  assert meta["metrics"]["eval_mean_score"] == pytest.approx(single_meta["metrics"]["eval_mean_score"])
  # --eval_videos=1: each evaluation's first episode in WORKDIR/videos/step_S, 4 steps + the
  # state after the last; the vmapped run's are its single run's (the same states to rounding).
  import av

  def frames(workdir, step):
    with av.open(os.path.join(workdir, "videos", f"step_{step}", "episode_000.mp4")) as c:
      return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)]).astype(float)

  for k in (1, 2):
    a, b = frames(str(tmp_path / "single"), k), frames(seeds_lib.seed_workdir(cfg.workdir, 1), k)
    assert a.shape == b.shape == (5, 256, 256, 3)
    assert np.abs(a - b).mean() < 0.5
    other = frames(seeds_lib.seed_workdir(cfg.workdir, 0), k)   # seed 0: other reset states
    assert np.abs(a - other).mean() > 3.0


def test_single_and_vmapped_runs_do_not_share_a_workdir(tmp_path):
  """A --seeds/--lrs set and a single run never mix in one workdir, and a set grown by a new
  rate is refused with what to do; each refusal comes before anything is created."""
  import pytest
  from dpjax import seeds as seeds_lib, train
  base = tiny_config(dataset=str(tmp_path / "unread"))  # refused before any data is read
  single = tmp_path / "single"
  (single / "checkpoints" / "6").mkdir(parents=True)
  with pytest.raises(ValueError, match="holds a single run \\(checkpoints at step 6\\)"):
    seeds_lib.train_seeds(base.replace(workdir=str(single), seeds=(0, 1)), log=_quiet)
  assert sorted(os.listdir(single)) == ["checkpoints"]

  vm = tmp_path / "set"
  for lr in (1e-4, 1e-3):
    (tmp_path / seeds_lib.run_dir(str(vm), 0, lr) / "checkpoints" / "3").mkdir(parents=True)
  before = sorted(os.listdir(vm))
  with pytest.raises(ValueError, match=r"runs at step 3 \(.*\) but none yet for lr=0.003.*"
                                       r"another --workdir"):
    seeds_lib.train_seeds(base.replace(workdir=str(vm), seeds=(0,), lrs=(1e-4, 1e-3, 3e-3)),
                          log=_quiet)
  assert sorted(os.listdir(vm)) == before      # no lr_0.003_seed_0 left behind
  with pytest.raises(ValueError, match="holds the runs of a --seeds/--lrs set"):
    train.train(base.replace(workdir=str(vm)), log=_quiet)
  from dpjax import checkpoint    # and evaluating the set's directory names its runs
  with pytest.raises(checkpoint.CheckpointError, match=r"holds the runs of a --seeds/--lrs set "
                     r"\(lr_0.0001_seed_0, lr_0.001_seed_0\); pass one of them, e.g. .*lr_0.0001"):
    checkpoint.resolve_dir(str(vm))
  assert sorted(os.listdir(vm)) == before      # no checkpoints/ of a single run
  (vm / "lr_0.001_seed_0" / "checkpoints" / "6").mkdir()
  with pytest.raises(ValueError, match="different steps .* resume them one by one"):
    seeds_lib.train_seeds(base.replace(workdir=str(vm), seeds=(0,), lrs=(1e-4, 1e-3)), log=_quiet)
