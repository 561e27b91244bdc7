"""Checkpoints: train state + the full config + normaliser statistics, through Orbax.

A workdir holds two managers: `checkpoints/` keeps the last N steps (resume), `best/` keeps the
single best step by the validation/evaluation metric (deployment). Each checkpoint holds
  state  the TrainState pytree (params, EMA params, optimiser state, step, rng)
  meta   JSON: {'config': ..., 'normalizer': ..., 'obs_dim', 'action_dim', 'metrics', ...}
so `dpjax.policy_io.load(dir)` needs nothing else.
"""
from __future__ import annotations

import contextlib
import logging
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
  """A checkpoint is missing, corrupt, or does not match the configuration."""


def _manager(directory: str, max_to_keep: int, best: bool, create: bool = True):
  options = ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep,
      best_fn=(lambda m: float(m["best_metric"])) if best else None,
      best_mode="max",
      keep_checkpoints_without_metrics=not best,
      create=create,
      enable_async_checkpointing=False,  # a save returns only once it is on disk
  )
  # Explicit handlers let item_metadata() describe a checkpoint before anything is restored.
  handlers = {"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()}
  return ocp.CheckpointManager(os.path.abspath(directory), options=options,
                               item_handlers=handlers)


class Checkpointer:
  """Last-N and best-by-metric checkpoints of one run directory."""

  def __init__(self, workdir: str, keep: int = 3):
    self.workdir = os.path.abspath(workdir)
    self.last = _manager(os.path.join(self.workdir, "checkpoints"), keep, best=False)
    self.best = _manager(os.path.join(self.workdir, "best"), 1, best=True)

  def latest_step(self) -> int | None:
    return self.last.latest_step()

  def save(self, step: int, state, meta: dict[str, Any], best_metric: float | None = None):
    args = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))
    self.last.save(step, args=args, force=True)
    if best_metric is not None and np.isfinite(best_metric):
      self.best.save(step, args=args, metrics={"best_metric": float(best_metric)}, force=True)
    self.last.wait_until_finished()
    self.best.wait_until_finished()

  def close(self):
    self.last.close()
    self.best.close()


@contextlib.contextmanager
def _opened(directory: str, step: int | None):
  """(manager directory, a read-only manager, the step: the given one or the latest); the
  manager is closed on leaving, whatever happens inside."""
  directory = resolve_dir(directory)
  mngr = _manager(directory, 1, best=False, create=False)
  try:
    step = mngr.latest_step() if step is None else step
    if step is None:
      raise CheckpointError(f"no checkpoint found in {directory}")
    steps = mngr.all_steps()
    if step not in steps:
      raise CheckpointError(f"no checkpoint at step {step} in {directory}; "
                            f"available: {sorted(steps)}")
    yield directory, mngr, step
  finally:
    mngr.close()


def read_meta(directory: str, step: int | None = None) -> tuple[int, dict[str, Any]]:
  """The JSON metadata of a checkpoint directory (a workdir, its checkpoints/ or best/)."""
  with _opened(directory, step) as (directory, mngr, step):
    try:
      meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many types for unreadable files
      raise CheckpointError(
          f"checkpoint {directory} step {step}: cannot read metadata ({e})") from e
  return step, meta


def restore_state(directory: str, abstract_state, step: int | None = None):
  """Restore a TrainState onto the shardings of `abstract_state` (from jax.eval_shape).

  A checkpoint from another configuration fails with the names of the mismatching parameters
  instead of an opaque error. Shapes are compared only when the restore fails (Orbax's strict
  restore refuses any shape or structure mismatch), because reading the per-array metadata first
  costs as much as most of the restore (0.6 s against 0.8 s for a 400-array test state).
  """
  with _opened(directory, step) as (directory, mngr, step):
    # A checkpoint written on N devices (or hosts) restores onto this process's devices: leaves
    # without a target sharding go to the first local device.
    local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    target = jax.tree.map(
        lambda x: x if getattr(x, "sharding", None) is not None
        else jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=local), abstract_state)
    # Before the restore, not after a failure: the abandoned reads report from TensorStore's
    # threads as soon as the restore gives up, racing the `except` below.
    _quiet_abandoned_reads(directory)
    try:
      restored = mngr.restore(step, args=ocp.args.Composite(
          state=ocp.args.StandardRestore(target, strict=True)))["state"]
    except Exception as e:
      try:
        stored = mngr.item_metadata(step)["state"]
      except Exception as e_meta:
        raise CheckpointError(f"checkpoint {directory} step {step}: cannot read "
                              f"({_brief(e_meta)})") from None
      _check_shapes(stored, abstract_state, f"{directory} step {step}")
      earlier = sorted(s for s in mngr.all_steps() if s < step)
      here = os.path.join(directory, str(step))
      hint = (f"; checkpoint {earlier[-1]} remains: move this one aside (mv {here} "
              f"{here}.damaged) to resume or evaluate from step {earlier[-1]}" if earlier
              else "; no earlier checkpoint remains")
      raise CheckpointError(f"checkpoint {directory} step {step}: cannot restore, the files are "
                            f"damaged or incomplete ({_brief(e)}){hint}") from None
  return step, restored


class _AbandonedReadFilter(logging.Filter):
  """Drops asyncio's '... exception was never retrieved' records of reads from the checkpoint
  directories being restored (their messages name the file read)."""

  def __init__(self):
    super().__init__()
    self.dirs: set[str] = set()

  def filter(self, record):
    if "exception was never retrieved" not in str(record.msg):
      return True
    text = record.getMessage() + (str(record.exc_info[1]) if record.exc_info else "")
    return not any(d in text for d in self.dirs)


_READ_FILTER = _AbandonedReadFilter()


def _quiet_abandoned_reads(directory: str):
  """When a restore fails, the reads of the other arrays still finish in TensorStore's threads
  and report to Orbax's event loop, which is closed by then: each prints an unraisable
  'Event loop is closed' traceback (749 of them for one damaged Push-T checkpoint), and asyncio
  logs each abandoned read task or future ('Task/Future exception was never retrieved') with its
  read error again, burying the one-line error. Drop exactly those (a restore that succeeds
  raises neither); everything else still reaches the previous hook and the log."""
  import sys
  _READ_FILTER.dirs.add(os.path.abspath(directory))
  logger = logging.getLogger("asyncio")
  if _READ_FILTER not in logger.filters:
    logger.addFilter(_READ_FILTER)
  previous = sys.unraisablehook
  if getattr(previous, "_dpjax_quiet", False):
    return

  def hook(u):
    text = str(u.exc_value)
    if not (text == "Event loop is closed" or "error while reading array index" in text):
      previous(u)

  hook._dpjax_quiet = True
  sys.unraisablehook = hook


def _brief(e: Exception) -> str:
  """The first line of an Orbax/TensorStore error, without the store spec it appends."""
  text = str(e).split("See full TensorStore details")[0].strip().splitlines()
  text = text[0] if text else type(e).__name__
  return text if len(text) <= 300 else text[:300] + " ..."


def _check_shapes(stored, abstract, where: str):
  want = _path_shapes(_as_plain(abstract))
  have = _path_shapes(stored)
  missing = sorted(set(want) - set(have))
  extra = sorted(set(have) - set(want))
  bad = sorted(k for k in set(want) & set(have) if want[k] != have[k])
  if missing or extra or bad:
    lines = [f"checkpoint {where} does not match the configuration:"]
    lines += [f"  {k}: checkpoint {have[k]} vs config {want[k]}" for k in bad[:8]]
    if len(bad) > 8:
      lines.append(f"  ... and {len(bad) - 8} more mismatching shapes")
    if missing:
      lines.append(f"  missing in checkpoint: {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    if extra:
      lines.append(f"  not in the config: {extra[:5]}{' ...' if len(extra) > 5 else ''}")
    raise CheckpointError("\n".join(lines))


def _path_shapes(tree) -> dict[str, tuple | None]:
  """'params/down_0/kernel' -> shape, with dict keys, indices and attributes spelled alike."""
  out = {}
  for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
    name = "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)
    shape = getattr(leaf, "shape", None)
    out[name] = None if shape is None else tuple(shape)
  return out


def _as_plain(tree):
  """Live state -> nested dicts the way Orbax stores it (dataclasses and NamedTuples by field)."""
  if hasattr(tree, "__dataclass_fields__"):
    return {k: _as_plain(getattr(tree, k)) for k in tree.__dataclass_fields__}
  if isinstance(tree, tuple) and hasattr(tree, "_fields"):
    return {k: _as_plain(getattr(tree, k)) for k in tree._fields}
  if isinstance(tree, dict):
    return {k: _as_plain(v) for k, v in tree.items()}
  if isinstance(tree, (list, tuple)):
    return {str(i): _as_plain(v) for i, v in enumerate(tree)}
  return tree


def resolve_dir(directory: str) -> str:
  """Accept a run workdir (uses best/ if present, else checkpoints/) or a manager directory."""
  directory = os.path.abspath(directory)
  if not os.path.isdir(directory):
    raise CheckpointError(f"checkpoint directory {directory} does not exist")
  for sub in ("best", "checkpoints"):
    cand = os.path.join(directory, sub)
    if os.path.isdir(cand) and any(n.isdigit() for n in os.listdir(cand)):
      return cand
  if any(n.isdigit() for n in os.listdir(directory)):
    return directory
  from dpjax.seeds import vmapped_runs_in  # (seeds imports this module: import here)
  runs = vmapped_runs_in(directory)
  if runs:
    raise CheckpointError(f"no checkpoint found in {directory}: it holds the runs of a "
                          f"--seeds/--lrs set ({', '.join(runs)}); pass one of them, e.g. "
                          f"{os.path.join(directory, runs[0])}")
  raise CheckpointError(f"no checkpoint found in {directory}")
