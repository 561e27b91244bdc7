"""The main job, end to end: collect demos -> train (diffusion + BC) -> batched eval -> report.

    python -m dpjax.main --flagfile=experiments/pusht_quickstart.flags

Every stage writes into --root and is skipped when its output already exists, so a killed job
restarts where it stopped (training itself resumes from its last checkpoint). A training run
stopped by SIGTERM, the first Ctrl-C or --time_limit ends the job there, with no evaluation and
no report.
The training flags (`--num_steps`, `--down_dims`, ...) are those of `dpjax.train`.
"""
from __future__ import annotations

import json
import os
import time

from absl import app, flags

from dpjax import config as config_lib
from dpjax import train as train_lib  # defines the training flags

_ROOT = flags.DEFINE_string("root", "runs/quickstart", "directory for the dataset, runs and report")
_ENV = flags.DEFINE_string("env", "pusht", "registered env")
_DEMOS = flags.DEFINE_integer("demos", 100, "expert episodes to collect", lower_bound=1)
_COLLECT_BATCH = flags.DEFINE_integer("collect_batch", 50, "episodes per collection batch",
                                      lower_bound=1)
_DEMO_DATASET = flags.DEFINE_string("demo_dataset", "",
                                    "use this existing dataset (any format dpjax.train reads) "
                                    "instead of collecting into ROOT/demos")
_POLICIES = flags.DEFINE_list("policies", ["diffusion", "bc"], "policies to train and compare")
_EVAL_EPISODES = flags.DEFINE_integer("episodes", 100, "evaluation episodes per policy",
                                      lower_bound=1)
_EVAL_SEED = flags.DEFINE_integer("eval_seed", 100_000, "seed of the evaluation reset states")

FLAGS = flags.FLAGS


def run(log=print) -> list[dict] | None:
  """The job; returns the report's rows, or None when a training run was stopped early."""
  import jax
  from dpjax import collect as collect_lib, eval as eval_lib, policy as policy_lib
  from dpjax import cli
  # Bad flags fail here, before anything is collected, trained or written.
  base = config_lib.config_from_flags().check()
  policies = _check_policies(_POLICIES.value)
  if _DEMO_DATASET.value and not os.path.isdir(_DEMO_DATASET.value):
    raise ValueError(f"--demo_dataset={_DEMO_DATASET.value}: no such directory (leave it empty to "
                     f"collect demos into --root)")
  train_lib.check_pretrained_encoder(base)
  root = cli.ensure_dir(os.path.abspath(_ROOT.value), "--root")
  t_start = time.time()

  # ------------------------------------------------------------------ 1. demonstrations
  dataset = _DEMO_DATASET.value or os.path.join(root, "demos")
  if not _DEMO_DATASET.value and not os.path.exists(os.path.join(dataset, "meta.json")):
    log(f"[1/4] collecting {_DEMOS.value} expert demos in {_ENV.value} -> {dataset}")
    store = collect_lib.collect(_ENV.value, _DEMOS.value, seed=FLAGS.seed,
                                batch=min(_COLLECT_BATCH.value, _DEMOS.value), log=log)
    store.save(dataset)
  else:
    log(f"[1/4] using demos in {dataset}")

  # ------------------------------------------------------------------ 2. training
  rows, evaluators = [], {}
  for i, kind in enumerate(policies):
    workdir = os.path.join(root, kind)
    cfg = base.replace(policy=kind, dataset=dataset, workdir=workdir)
    log(f"[2/4] training {kind} ({i + 1}/{len(policies)}) -> {workdir}")
    t0 = time.time()
    metrics = train_lib.train(cfg, log=log)
    train_s = time.time() - t0
    if metrics.get("stopped"):
      # A preempted job (SIGTERM, --time_limit) ends here: evaluating a half-trained policy would
      # put a row in the report that says nothing about the configured run.
      log(f"[2/4] {kind} stopped at step {metrics.get('step', '?')} of {cfg.num_steps} "
          f"({metrics['stopped']}): no evaluation or report this time; rerun the same command "
          f"to resume")
      return None

    # ---------------------------------------------------------------- 3. batched evaluation
    log(f"[3/4] evaluating {kind} on {_EVAL_EPISODES.value} episodes")
    policy, params, meta = policy_lib.load(workdir)
    ev = eval_lib.Evaluator(_ENV.value, policy, _EVAL_EPISODES.value, seed=_EVAL_SEED.value)
    evaluators[kind] = (ev, meta["obs_dim"])
    summary = ev.run(params)
    summary.update(policy=kind, train_s=round(train_s, 1), compile_s=ev.compile_s,
                   run_s=summary.pop("seconds"))
    rows.append(summary)

  # untrained reference point: the same diffusion policy at initialisation, through the same
  # compiled evaluation program (only the parameters differ)
  if "diffusion" in evaluators:
    ev, obs_dim = evaluators["diffusion"]
    init = ev.policy.init_params(jax.random.PRNGKey(FLAGS.seed), obs_dim)
    summary = ev.run(init)
    summary.update(policy="untrained", run_s=summary.pop("seconds"), compile_s=ev.compile_s)
    rows.append(summary)

  # ------------------------------------------------------------------ 4. report
  table = eval_lib.format_table(rows)
  from dpjax import runinfo
  info = runinfo.runinfo()
  with open(os.path.join(root, "report.md"), "w") as f:
    f.write(f"# {_ENV.value}: {len(rows)} policies, {_EVAL_EPISODES.value} episodes each\n\n")
    f.write(table + "\n\n")
    # a seed reproduces these numbers on this stack (dpjax.runinfo: other CPUs round differently)
    f.write(f"Computed on {info['device']} ({info['cpu']}), Python {info['python']}, "
            + ", ".join(f"{k} {v}" for k, v in info["packages"].items() if v) + ".\n")
  with open(os.path.join(root, "report.json"), "w") as f:
    json.dump(rows, f, indent=1)
  log("[4/4] report (" + os.path.join(root, "report.md") + f"), total {time.time() - t_start:.0f}s")
  log(table)
  return rows


def _check_policies(names: list[str]) -> list[str]:
  known = config_lib.CHOICES["policy"]
  if not names:
    raise ValueError(f"--policies is empty; name one or more of {', '.join(known)}")
  bad = [n for n in names if n not in known]
  if bad:
    raise ValueError(f"--policies: unknown {', '.join(map(repr, bad))}; use {', '.join(known)}")
  if len(set(names)) != len(names):
    raise ValueError(f"--policies repeats a policy: {','.join(names)}")
  return list(names)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from dpjax import cli
  from dpjax.config import quiet_libraries
  quiet_libraries()
  cli.exit_on_user_error(run, errors=(train_lib.TrainingError, RuntimeError))


if __name__ == "__main__":
  from dpjax import cli as _cli
  _cli.run(main)
