"""Seeds trained as one vmapped program are the single-seed runs, and resume like them."""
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


def test_vmapped_seeds_match_single_runs_and_resume(tmp_path, random_dataset):
  from dpjax import seeds as seeds_lib, train
  # val_ratio > 0: each seed has its own episode split, hence window table and normaliser, and
  # validation batches; best/ is kept by validation loss, in both.
  base = tiny_config(dataset=random_dataset, val_ratio=0.25, num_steps=6, ckpt_every=3,
                     val_every=3, val_batches=2)
  for s in (0, 3):
    train.train(base.replace(seed=s, workdir=str(tmp_path / f"single_{s}")), log=_quiet)
  cfg = base.replace(workdir=str(tmp_path / "batched"), seeds=(0, 3))
  seeds_lib.train_seeds(cfg, log=_quiet, stop_at=3)          # preempted after the step-3 save
  lines = []
  finals = seeds_lib.train_seeds(cfg, log=lines.append)      # resumed
  assert any("resumed 2 seeds" in l and "step 3" in l for l in lines), lines
  assert [f["step"] for f in finals] == [6, 6]

  for s in (0, 3):
    single, single_meta = _leaves(str(tmp_path / f"single_{s}"))
    batched, meta = _leaves(seeds_lib.seed_workdir(cfg.workdir, s))
    assert meta["normalizer"] == single_meta["normalizer"]
    assert meta["config"]["seed"] == s and meta["n_train_episodes"] == single_meta["n_train_episodes"]
    for a, b in zip(single, batched):
      # vmap batches the matmuls, which may reassociate float32 sums: equal to rounding.
      np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6)
    # The same validation (losses at steps 3 and 6) and the same best/ step.
    val = [[json.loads(l) for l in open(os.path.join(w, "metrics.jsonl"))]
           for w in (str(tmp_path / f"single_{s}"), seeds_lib.seed_workdir(cfg.workdir, s))]
    val = [{r["step"]: r["val_loss"] for r in rows if "val_loss" in r} for rows in val]
    assert sorted(val[0]) == [3, 6] and sorted(val[1]) == [3, 6], val
    np.testing.assert_allclose([val[1][k] for k in (3, 6)], [val[0][k] for k in (3, 6)],
                               rtol=1e-4)
    assert meta["step"] == single_meta["step"] == max(val[0], key=lambda k: -val[0][k])
  # Different seeds really differ (the test would pass trivially if every seed were seed 0).
  a, _ = _leaves(seeds_lib.seed_workdir(cfg.workdir, 0))
  b, _ = _leaves(seeds_lib.seed_workdir(cfg.workdir, 3))
  assert max(np.abs(x - y).max() for x, y in zip(a, b)) > 1e-3
  summary = json.load(open(os.path.join(cfg.workdir, "seeds.json")))
  assert summary["seeds"] == [0, 3] and len(summary["workdirs"]) == 2


def test_seed_workdir_resumes_with_the_single_run_command(tmp_path, random_dataset):
  from dpjax import seeds as seeds_lib, train
  cfg = tiny_config(dataset=random_dataset, workdir=str(tmp_path / "b"), seeds=(1, 2),
                    num_steps=3, ckpt_every=3)
  seeds_lib.train_seeds(cfg, log=_quiet)
  lines = []
  out = train.train(cfg.replace(seeds=(), seed=2, num_steps=5,
                                workdir=seeds_lib.seed_workdir(cfg.workdir, 2)),
                    log=lines.append)
  assert out["step"] == 5 and any("resumed" in l for l in lines), lines


def test_duplicate_seeds_rejected(tmp_path, random_dataset):
  import pytest
  from dpjax import seeds as seeds_lib
  with pytest.raises(ValueError, match="duplicates"):
    seeds_lib.train_seeds(tiny_config(dataset=random_dataset, workdir=str(tmp_path / "x"),
                                      seeds=(1, 1)), log=_quiet)
