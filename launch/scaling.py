"""Data-parallel scaling of `dpjax.train` over the devices of one host (issue 9).

    python -m launch.scaling --flagfile=experiments/pusht_state.flags --dataset=data/pusht_200 \\
        --devices=1,2,4,8 --per_device_batch=256 --scaling_steps=1000 --out=runs/scaling_state
    python -m launch.scaling --flagfile=experiments/pusht_image.flags --dataset=data/pusht_200 \\
        --devices=1,2,4,8 --per_device_batch=64 --scaling_steps=600 --out=runs/scaling_image
    # the plumbing on a CPU, with fake devices and a small U-Net:
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m launch.scaling \\
        --flagfile=experiments/pusht_state.flags --dataset=data/pusht_200 --down_dims=32,64 \\
        --devices=1,2,4 --per_device_batch=16 --scaling_steps=40 --log_every=10 --out=/tmp/scaling

The model, data and optimiser are given as for `python -m dpjax.train` (a --flagfile and any of
its flags; --log_every sets the timed windows). For each device count n, one training run of
`--scaling_steps` steps at a fixed per-device batch (global batch n x per_device_batch) with
`--num_devices=n`; and for n > 1 the same run on one device at
that global batch. The trainer draws the same windows and noise whatever the device count (the
batch is only laid out across the devices), so the two loss curves must agree up to the order of
floating-point reductions: the table reports their largest relative difference over the logged
windows. Speeds are total steps over total time of every logged window but the first (which
holds the compilation). Scaling efficiency = samples/s on n devices / (n x samples/s on one
device at the per-device batch).

Each run is `dpjax.train.train` in this process (the flagfile's model, optimiser and data;
validation, in-loop evaluation and intermediate checkpoints off) in OUT/<run>; a finished run is
reused when the command is repeated (so a call cut short continues), an unfinished one is
restarted. The table goes to stdout, OUT/scaling.md and OUT/scaling.json.
"""
from __future__ import annotations

import json
import os
import shutil

from absl import app, flags

from dpjax import config as config_lib
from dpjax import tables
from dpjax import train  # defines every dpjax.train flag: the model is given as for training

_DEVICES = flags.DEFINE_list("devices", ["1", "2", "4", "8"], "device counts to run")
_PER_DEVICE = flags.DEFINE_integer("per_device_batch", 256, "batch per device")
_STEPS = flags.DEFINE_integer("scaling_steps", 1000, "training steps per run")
_OUT = flags.DEFINE_string("out", "runs/scaling", "directory of the runs and the table")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "rerun finished runs too")


class ScalingError(RuntimeError):
  pass


def read_metrics(workdir: str) -> list[dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  records = []
  with open(path, encoding="utf-8", errors="replace") as f:
    for i, line in enumerate(f, 1):
      if not line.strip():
        continue
      try:
        records.append(json.loads(line))
      except ValueError as e:
        raise ScalingError(f"{path}, line {i}: not a JSON record ({e}); delete {workdir} or pass "
                           f"--overwrite to train that run again") from e
      if not isinstance(records[-1], dict) or "step" not in records[-1]:
        raise ScalingError(f"{path}, line {i}: not a metrics record of dpjax.train; delete "
                           f"{workdir} or pass --overwrite to train that run again")
  return records


def steady_rate(records: list[dict]) -> float:
  """Steps/s over every logged window but the first: total steps / total time."""
  steps = secs = 0.0
  for prev, rec in zip(records, records[1:]):
    n = rec["step"] - prev["step"]
    steps += n
    secs += n / rec["steps_per_s"]
  if secs <= 0:
    raise ScalingError("fewer than two logged windows: raise --scaling_steps or lower --log_every")
  return steps / secs


def loss_gap(a: list[dict], b: list[dict]) -> float:
  """Largest relative difference of the window-mean losses logged at the same steps."""
  la, lb = {r["step"]: r["loss"] for r in a}, {r["step"]: r["loss"] for r in b}
  common = sorted(set(la) & set(lb))
  if not common:
    raise ScalingError("the two runs logged no common step")
  return max(abs(la[s] - lb[s]) / max(abs(lb[s]), 1e-12) for s in common)


def train_run(cfg, name: str, n_devices: int, batch: int, log=print) -> list[dict]:
  """One training run (reused when it finished before); its metrics records."""
  import dataclasses
  workdir = os.path.join(_OUT.value, name)
  done = [] if _OVERWRITE.value else read_metrics(workdir)
  if done and done[-1]["step"] >= _STEPS.value:
    log(f"{name}: finished before, reused")
    return done
  shutil.rmtree(workdir, ignore_errors=True)  # no intermediate checkpoint: start again
  run_cfg = dataclasses.replace(
      cfg, workdir=workdir, num_devices=n_devices, batch_size=batch, num_steps=_STEPS.value,
      ckpt_every=_STEPS.value, val_every=0, eval_env="")
  log(f"{name}: {n_devices} device(s), global batch {batch}")
  try:
    train.train(run_cfg, log=lambda *a: None)
  except (ValueError, FileNotFoundError, train.TrainingError) as e:
    raise ScalingError(f"{name}: dpjax.train failed: {e}") from e
  return read_metrics(workdir)


def table(rows: list[dict]) -> str:
  cols = [("devices", "devices"), ("global_batch", "global batch"), ("steps_per_s", "steps/s"),
          ("samples_per_s", "samples/s"), ("efficiency", "scaling efficiency"),
          ("one_device_samples_per_s", "1 device, same global batch: samples/s"),
          ("loss_gap", "loss curve vs 1 device (max rel. diff)"), ("final_loss", "final loss")]
  return tables.markdown(rows, cols, fmt=".4g")


def scaling(log=print) -> list[dict]:
  from dpjax import cli
  counts = cli.ints(_DEVICES.value, "--devices")
  if not counts or min(counts) < 1:
    raise ScalingError(f"--devices={','.join(_DEVICES.value)}: device counts must be >= 1")
  try:
    cfg = config_lib.config_from_flags()
  except ValueError as e:
    raise ScalingError(str(e)) from e
  if not cfg.dataset:
    raise ScalingError("--dataset is required (or a --flagfile that sets it)")
  cli.ensure_dir(_OUT.value, "--out")
  import jax
  available = jax.device_count()
  per = _PER_DEVICE.value
  runs, rows = {}, []
  for n in sorted(set(counts) | {1}):
    if n > available:
      log(f"{n} devices: skipped, only {available} available")
      continue
    runs[(n, n * per)] = train_run(cfg, f"dev{n}_batch{n * per}", n, n * per, log)
    base = runs[(1, per)]
    rate = steady_rate(runs[(n, n * per)])
    row = dict(devices=n, global_batch=n * per, steps_per_s=rate, samples_per_s=rate * n * per,
               final_loss=runs[(n, n * per)][-1]["loss"])
    row["efficiency"] = row["samples_per_s"] / (n * steady_rate(base) * per)
    if n > 1:
      one = train_run(cfg, f"dev1_batch{n * per}", 1, n * per, log)
      row["one_device_samples_per_s"] = steady_rate(one) * n * per
      row["loss_gap"] = loss_gap(runs[(n, n * per)], one)
    rows.append(row)
    log(table(rows[-1:]))
  with open(os.path.join(_OUT.value, "scaling.json"), "w") as f:
    json.dump(dict(rows=rows, config=cfg.to_dict(), per_device_batch=per,
                   steps=_STEPS.value, available_devices=available), f, indent=1)
  with open(os.path.join(_OUT.value, "scaling.md"), "w") as f:
    f.write(table(rows) + "\n")
  return rows


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  config_lib.quiet_libraries()
  from dpjax import cli

  rows = cli.exit_on_user_error(scaling, errors=(ScalingError,))
  print()
  print(table(rows))


if __name__ == "__main__":
  from dpjax import cli as _cli
  _cli.run(main)
