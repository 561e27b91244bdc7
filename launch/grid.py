"""Ablation grids: every combination of a few training flags, trained, evaluated, resumable.

    python -m launch.grid launch experiments/grids/pusht_cpu_2x2.json
    python -m launch.grid launch experiments/grids/pusht_horizons.json --parallel=2 --devices=0,1
    python -m launch.grid launch experiments/grids/pusht_horizons.json --executor=slurm \\
        --gres=gpu:1 --cpus_per_task=8 --time=2:00:00 --parallel=8
    python -m launch.grid launch experiments/pusht_state.flags --axes="seed=0,1,2" --grid_dir=grids/s
    python -m launch.grid status grids/pusht_horizons      # table of runs; squeue for SLURM jobs
    python -m launch.grid cancel grids/pusht_horizons      # scancel the grid's SLURM jobs

A spec (experiments/grids/*.json) names a base flagfile of `dpjax.train`, fixed extra flags, the
axes and the evaluation:

    {"name": "pusht_horizons", "doc": "...", "base_flagfile": "experiments/pusht_state.flags",
     "flags": {"num_steps": 60000}, "axes": {"n_obs": [1, 2, 4], "n_action": [4, 8, 16],
     "horizon": [16, 16, 20], "seed": [0, 1, 2]}, "coupled": [["n_action", "horizon"]],
     "eval": {"episodes": 500, "flags": {"env": "pusht"}, "checkpoint": "last"},
     "prepare": [{"creates": "data/pusht_200/meta.json", "command": ["python", "-m", ...]}]}

Axes multiply; a `coupled` group of axes (equal-length lists) varies together, as one axis. On the
command line `--axes="n_obs=1,2,4 x n_action=4,8,16 + horizon=16,16,20 x seed=0,1,2"` ('x'
multiplies, '+' couples; list-valued flags take ';' between values: `down_dims=64,128;128,256`)
replaces the spec's axes. `prepare` steps (e.g. collecting the demonstrations) run once, before the
first task needs them, under a lock; a step is skipped when its `creates` path exists. Relative
paths are relative to the directory the grid is launched from; the manifest records it and every
task runs there.

Each run is one task: `python -m dpjax.train --flagfile=BASE [flags] [axis values]
--workdir=GRID_DIR/runs/NAME`, then `python -m dpjax.eval --checkpoint=... --out=.../eval`, as
subprocesses whose output is appended to GRID_DIR/logs/NAME.log (a header line per attempt).
Both executors run exactly that task (`python -m launch.grid run-task GRID_DIR INDEX`): the local
one as N processes at a time (`--parallel`, GPUs assigned round-robin from `--devices` through
CUDA_VISIBLE_DEVICES; every setting's first seed first, so later seeds hit the compilation
cache), the SLURM one as one `sbatch --array` job over the tasks still to do.

With `"vmap_seeds": true` in the spec (or `launch --vmap_seeds`), the runs of one setting that
differ only in the seed axis are one task instead: `dpjax.train [flags] --seeds=0,1,2
--workdir=GRID_DIR/runs/GROUP` trains them as one vmapped program (dpjax/seeds.py; worth it where a
small model leaves the accelerator idle: 4 seeds in 1.17x one seed's step time on an H100), each
seed in GRID_DIR/runs/GROUP/seed_<s>, then each is evaluated on its own; GROUP is the run name with
`seeds=0-1-2` for the seed, and the group shares logs/GROUP.log. Every run keeps its own status,
and a resumed group trains only its seeds that need it. Image policies cannot be vmapped yet.
`"vmap_lrs": true` (`--vmap_lrs`) does the same for the values of an `lr` axis (`--lrs=...`, each
run in GROUP/lr_<lr>); with both, one task trains a setting's seeds x learning rates
(GROUP/lr_<lr>_seed_<s>).

Status of a run, from its directory (nothing else needs to survive a crash):
  finished  eval.json exists (for the final checkpoint) and the last checkpoint's step == num_steps
            (or the checkpoints were deleted after a finished attempt evaluated step num_steps)
  trained   training done, evaluation missing (or stale, or failed: then `failed`)
  partial   checkpoints exist, training not done (preempted, --time_limit, SIGTERM, killed)
  pending   nothing yet
  failed    the last attempt exited non-zero (runs/NAME/status.json keeps the stage, exit code,
            the error line and the log path), or died without a record (killed)
  running / queued   an attempt is alive (local process, or SLURM array task per squeue)
Launching again skips finished runs, evaluates trained ones, and resumes partial ones (the trainer
resumes from its workdir by itself). "Step == num_steps" is judged against the grid's num_steps,
so raising num_steps in the spec (with --force) turns finished runs into partial ones.

Validation happens at launch, before anything runs: axis and flag names against TrainConfig (an
unknown name is an error naming it and its close matches), values against each field's type and
choices, the base flagfile through the trainer's own absl flags, eval flags through dpjax.eval's,
and every combination through the trainer's cheap structural checks (the policy is built without
initialising it: horizon >= n_obs - 1 + n_action, a horizon the U-Net can halve, inference steps
<= training steps, ...). A rejected combination stops the launch with its reason, or with
--skip_invalid is left out of the grid (manifest "skipped"). What needs the data or the devices
(episodes shorter than a window, batch size vs device count) is left to each run: it fails with
status `failed` and the trainer's error line.

GRID_DIR layout:
  manifest.json            spec, axes, runs (name, overrides, workdir, eval_dir, commands, status)
                           and the SLURM jobs; written atomically
  runs/NAME/               the run's --workdir (checkpoints/, best/, metrics.jsonl, config.json)
                           (vmapped: runs/GROUP/seed_<s>/, lr_<lr>/ or lr_<lr>_seed_<s>/)
  runs/NAME/eval/eval.json its evaluation;   runs/NAME/status.json  its last attempt
  logs/NAME.log            every attempt of the run;   logs/slurm-JOB_TASK.out  SLURM's own
  slurm/submit-K.sbatch    the generated batch scripts
  jax_cache/               JAX's persistent compilation cache, shared by the runs (runs that differ
                           only in seed compile nothing); --compile_cache=none turns it off
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import fcntl
import itertools
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from typing import Any, Callable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPEC_KEYS = ("name", "doc", "base_flagfile", "flags", "axes", "coupled", "eval", "prepare",
             "vmap_seeds", "vmap_lrs")
# spec key: (the axis whose values it trains as one program, the trainer flag that takes them)
VMAP_KEYS = {"vmap_seeds": ("seed", "seeds"), "vmap_lrs": ("lr", "lrs")}
VMAP_FLAGS = dict(VMAP_KEYS.values())  # axis: trainer flag
EVAL_KEYS = ("episodes", "flags", "checkpoint")
RESERVED = {"workdir": "the grid sets --workdir=GRID_DIR/runs/NAME",
            "flagfile": "name it as the spec's base_flagfile",
            "seeds": "make seed an axis; \"vmap_seeds\": true trains its values as one vmapped "
                     "program",
            "lrs": "make lr an axis; \"vmap_lrs\": true trains its values as one vmapped "
                   "program"}
EVAL_RESERVED = {"checkpoint": "the grid evaluates the run's workdir (eval.checkpoint: last|best)",
                 "out": "the grid writes GRID_DIR/runs/NAME/eval", "episodes": "use eval.episodes"}
DEFAULT_EVAL = {"episodes": 100, "flags": {}, "checkpoint": "last"}
MANIFEST = "manifest.json"
STATUS_FILE = "status.json"


class GridError(Exception):
  """A user error (bad spec, flag or grid dir): the CLI prints it and exits 1, no traceback."""


def _now() -> str:
  return time.strftime("%Y-%m-%dT%H:%M:%S")


def _read_json(path: str, default=None):
  try:
    with open(path, encoding="utf-8") as f:
      return json.load(f)
  except FileNotFoundError:
    return default
  except json.JSONDecodeError as e:
    raise GridError(f"{path} is not valid JSON (line {e.lineno}, column {e.colno}): {e.msg}")
  except UnicodeDecodeError:
    raise GridError(f"{path} is not a JSON text file (not UTF-8)")
  except OSError as e:
    raise GridError(f"cannot read {path}: {e.strerror or e}")


def write_json_atomic(path: str, obj) -> None:
  """Readers (report, status, a SLURM task) never see half a file: write aside, then rename."""
  tmp = f"{path}.tmp.{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1)
    f.write("\n")
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


@contextlib.contextmanager
def _locked(path: str):
  """An exclusive flock on `path`: tasks on one host (or a shared filesystem) take turns."""
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "a") as f:
    fcntl.flock(f, fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)


# ============================================================================ flags and values
def _fields() -> dict[str, Any]:
  import dataclasses as dc
  from dpjax.config import TrainConfig
  return {f.name: f.default for f in dc.fields(TrainConfig)}


def _kind(default) -> str:
  if isinstance(default, bool):
    return "boolean (true/false)"
  if isinstance(default, int):
    return "integer"
  if isinstance(default, float):
    return "number"
  if isinstance(default, tuple):
    return f"list of {type(default[0]).__name__}"
  return "string"


def _unknown_flag(name: str, known, where: str, what: str) -> GridError:
  close = difflib.get_close_matches(name, list(known), n=3, cutoff=0.6)
  hint = f"; did you mean {', '.join(close)}?" if close else ""
  return GridError(f"{where}: unknown flag {name!r} ({what}){hint}")


def _scalar(cast, value):
  """One value of an int/float/str/bool field, from JSON or from command-line text."""
  if cast is bool:
    if isinstance(value, bool):
      return value
    if isinstance(value, str) and value.lower() in ("true", "false"):
      return value.lower() == "true"
    raise ValueError(value)
  if isinstance(value, bool):
    raise ValueError(value)
  if cast is int:
    if isinstance(value, float) and not value.is_integer():
      raise ValueError(value)
    return int(value.strip()) if isinstance(value, str) else int(value)
  if cast is float:
    return float(value)
  if not isinstance(value, str):
    raise ValueError(value)
  return value


def normalize_value(name: str, value, where: str):
  """`value` as the TrainConfig field `name` holds it (lists for tuple fields), or GridError."""
  from dpjax.config import CHOICES
  fields = _fields()
  if name in RESERVED:
    raise GridError(f"{where}: --{name} cannot be set in a grid ({RESERVED[name]})")
  if name not in fields:
    raise _unknown_flag(name, fields, where, "axes and flags are dpjax.train flags")
  default = fields[name]
  try:
    if isinstance(default, tuple):
      items = value.split(",") if isinstance(value, str) else value
      if not isinstance(items, (list, tuple)) or not items:
        raise ValueError(value)
      out = [_scalar(type(default[0]), x) for x in items]
    else:
      out = _scalar(type(default), value)
  except (ValueError, TypeError):
    raise GridError(f"{where}: {value!r} is not a valid {_kind(default)} for --{name}") from None
  if name in CHOICES and out not in CHOICES[name]:
    raise GridError(f"{where}: --{name}={out!r} is not one of {list(CHOICES[name])}")
  return out


def flag_arg(name: str, value) -> str:
  """The command-line form of one flag (absl: --name=v, --name / --noname, lists comma-joined)."""
  if isinstance(value, bool):
    return f"--{name}" if value else f"--no{name}"
  if isinstance(value, (list, tuple)):
    return f"--{name}=" + ",".join(str(x) for x in value)
  return f"--{name}={value!r}" if isinstance(value, float) else f"--{name}={value}"


def _format_value(value) -> str:
  if isinstance(value, bool):
    return "true" if value else "false"
  if isinstance(value, float):
    return repr(value)
  if isinstance(value, (list, tuple)):
    return "-".join(_format_value(x) for x in value)
  return str(value)


def run_name(overrides: dict) -> str:
  """`n_obs=2,n_action=8,seed=0`: readable, stable, and safe as a file name."""
  name = ",".join(f"{k}={_format_value(v)}" for k, v in overrides.items())
  name = re.sub(r"[^A-Za-z0-9._,=+-]", "_", name)
  if len(name) > 200:  # file names stop at 255 bytes; keep it unique with a digest
    import hashlib
    name = name[:180] + "-" + hashlib.sha1(name.encode()).hexdigest()[:12]
  return name


def parse_axes(text: str) -> tuple[dict[str, list], list[list[str]]]:
  """`n_obs=1,2 x n_action=4,8 + horizon=8,16 x seed=0,1` -> (axes, coupled groups)."""
  fields = _fields()
  axes, coupled = {}, []
  for factor in re.split(r"\s+x\s+", text.strip()):
    group = []
    for part in factor.split("+"):
      name, eq, values = part.strip().partition("=")
      name = name.strip()
      if not eq or not name or not values.strip():
        raise GridError(f"--axes: {part.strip()!r} is not NAME=V1,V2,... (axes are separated by "
                        f"' x ', coupled axes by ' + ')")
      if name in axes:
        raise GridError(f"--axes: axis {name!r} is given twice")
      sep = ";" if isinstance(fields.get(name), tuple) else ","
      axes[name] = [v.strip() for v in values.split(sep)]
      group.append(name)
    if len(group) > 1:
      coupled.append(group)
  return axes, coupled


# ============================================================================ spec
def load_spec(source, axes: str | None = None, cwd: str | None = None) -> dict:
  """A validated, normalised spec from a JSON file, a dict, or a dpjax.train flagfile.

  Normalised: values typed as the TrainConfig fields hold them, paths absolute (relative to
  `cwd`, default the current directory), eval filled in (None when the spec has "eval": false).
  Normalising a normalised spec changes nothing, so a manifest's spec can be loaded again.
  """
  cwd = cwd or os.getcwd()
  if isinstance(source, str):
    path = os.path.join(cwd, source)
    if source.endswith(".flags"):
      if not os.path.isfile(path):
        raise GridError(f"flagfile {source} not found (relative to {cwd})")
      spec = {"name": os.path.splitext(os.path.basename(source))[0], "base_flagfile": source}
    else:
      if not os.path.isfile(path):
        raise GridError(f"grid spec {source} not found (relative to {cwd})")
      spec = _read_json(path)
      if not isinstance(spec, dict):
        raise GridError(f"{source}: a grid spec is a JSON object")
  else:
    spec = json.loads(json.dumps(source))  # a deep copy, JSON types only
  if axes is not None:
    spec["axes"], spec["coupled"] = parse_axes(axes)
  where = spec.get("name", "grid spec")
  unknown = sorted(set(spec) - set(SPEC_KEYS))
  if unknown:
    raise GridError(f"{where}: unknown spec keys {unknown}; a spec has {list(SPEC_KEYS)}")
  name = spec.get("name")
  if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9._-]+", name):
    raise GridError(f"grid spec: 'name' must be a non-empty file-name-safe string, got {name!r}")
  out = {"name": name}
  if spec.get("doc"):
    out["doc"] = str(spec["doc"])
  if spec.get("base_flagfile"):
    flagfile = os.path.join(cwd, spec["base_flagfile"])
    if not os.path.isfile(flagfile):
      raise GridError(f"{where}: base_flagfile {spec['base_flagfile']} not found (relative "
                      f"paths are taken from the launch directory {cwd})")
    out["base_flagfile"] = os.path.abspath(flagfile)
  fixed = spec.get("flags") or {}
  if not isinstance(fixed, dict):
    raise GridError(f"{where}: 'flags' must be an object {{flag: value}}")
  out["flags"] = {k: normalize_value(k, v, f"{where} flags") for k, v in fixed.items()}
  out["axes"], out["coupled"] = _normalize_axes(spec, where)
  both = sorted(set(out["flags"]) & set(out["axes"]))
  if both:
    raise GridError(f"{where}: {both} are both fixed flags and axes")
  out["eval"] = _normalize_eval(spec.get("eval", {}), where)
  out["prepare"] = _normalize_prepare(spec.get("prepare") or [], where, cwd)
  for key, (axis, _) in VMAP_KEYS.items():
    vmap = spec.get(key, False)
    if not isinstance(vmap, bool):
      raise GridError(f"{where}: {key!r} is true or false, got {vmap!r}")
    if vmap:  # only when on, so that the specs (and manifests) of grids without it are unchanged
      if axis not in out["axes"] or any(axis in g for g in out["coupled"]):
        raise GridError(f"{where}: {key} trains the values of the {axis!r} axis as one program, "
                        f"so {axis!r} must be an axis of its own (not coupled); axes: "
                        f"{list(out['axes'])}")
      out[key] = True
  return out


def vmapped_axes(spec: dict) -> list[str]:
  """The axes whose values one task trains as one vmapped program ('seed', 'lr'), or []."""
  return [axis for key, (axis, _) in VMAP_KEYS.items() if spec.get(key)]


def _normalize_axes(spec: dict, where: str) -> tuple[dict, list]:
  axes = spec.get("axes")
  if not isinstance(axes, dict) or not axes:
    raise GridError(f"{where}: 'axes' must be a non-empty object {{flag: [values]}} "
                    f"(or pass --axes=...)")
  out = {}
  for name, values in axes.items():
    if not isinstance(values, list) or not values:
      raise GridError(f"{where}: axis {name!r} needs a non-empty list of values")
    out[name] = [normalize_value(name, v, f"{where} axis {name}") for v in values]
  coupled = spec.get("coupled") or []
  if not isinstance(coupled, list) or not all(isinstance(g, list) for g in coupled):
    raise GridError(f"{where}: 'coupled' must be a list of lists of axis names")
  used = set()
  for group in coupled:
    missing = [a for a in group if a not in out]
    if missing:
      raise GridError(f"{where}: coupled axes {missing} are not in 'axes' ({list(out)})")
    if len(group) < 2 or used & set(group) or len(set(group)) != len(group):
      raise GridError(f"{where}: coupled group {group} needs 2+ distinct axes, each in one group")
    used |= set(group)
    lengths = {a: len(out[a]) for a in group}
    if len(set(lengths.values())) != 1:
      raise GridError(f"{where}: coupled axes vary together and need as many values each; "
                      f"got {lengths}")
  for group in [g for g in coupled] + [[a] for a in out if a not in used]:
    seen = [json.dumps([out[a][i] for a in group]) for i in range(len(out[group[0]]))]
    if len(set(seen)) != len(seen):
      raise GridError(f"{where}: axis {' + '.join(group)} repeats a value: "
                      f"{[json.loads(v) for v in seen]}")
  return out, [list(g) for g in coupled]


def _normalize_eval(ev, where: str) -> dict | None:
  if ev is False or ev is None:
    return None
  if not isinstance(ev, dict):
    raise GridError(f"{where}: 'eval' must be an object {{episodes, flags, checkpoint}} or false")
  unknown = sorted(set(ev) - set(EVAL_KEYS))
  if unknown:
    raise GridError(f"{where}: unknown eval keys {unknown}; eval has {list(EVAL_KEYS)}")
  out = dict(DEFAULT_EVAL, **ev)
  if isinstance(out["episodes"], bool) or not isinstance(out["episodes"], int) \
      or out["episodes"] < 1:
    raise GridError(f"{where}: eval.episodes must be a positive integer, got {out['episodes']!r}")
  if out["checkpoint"] not in ("last", "best"):
    raise GridError(f"{where}: eval.checkpoint is 'last' (checkpoints/) or 'best' (best/), got "
                    f"{out['checkpoint']!r}")
  if not isinstance(out["flags"], dict):
    raise GridError(f"{where}: eval.flags must be an object {{flag: value}}")
  for name in out["flags"]:
    if name in EVAL_RESERVED:
      raise GridError(f"{where}: eval flag --{name} is set by the grid ({EVAL_RESERVED[name]})")
  out["flags"] = dict(out["flags"])
  return out


def _normalize_prepare(steps, where: str, cwd: str) -> list[dict]:
  if not isinstance(steps, list):
    raise GridError(f"{where}: 'prepare' must be a list of {{creates, command}}")
  out = []
  for step in steps:
    if not isinstance(step, dict) or set(step) != {"creates", "command"}:
      raise GridError(f"{where}: each prepare step is {{\"creates\": PATH, \"command\": [...]}}, "
                      f"got {step!r}")
    cmd = step["command"]
    if not (isinstance(cmd, str) and cmd.strip()) and not (
        isinstance(cmd, list) and cmd and all(isinstance(c, str) for c in cmd)):
      raise GridError(f"{where}: prepare command must be a list of strings or a shell string")
    out.append({"creates": os.path.abspath(os.path.join(cwd, step["creates"])), "command": cmd})
  return out


def _spec_key(spec: dict) -> str:
  """What makes two specs the same grid (the doc may change freely)."""
  return json.dumps({k: v for k, v in spec.items() if k != "doc"}, sort_keys=True)


# ============================================================================ expansion
@dataclasses.dataclass(frozen=True)
class Run:
  """One cell of the grid: its flag overrides, directories and the two commands of its task."""
  index: int
  name: str
  overrides: dict
  workdir: str
  eval_dir: str
  log: str
  num_steps: int
  train_cmd: tuple
  eval_cmd: tuple | None
  task: str = ""  # the task that trains it: its own name, or its vmapped group's

  def to_json(self) -> dict:
    return {"index": self.index, "name": self.name, "overrides": self.overrides,
            "workdir": self.workdir, "eval_dir": self.eval_dir, "log": self.log,
            "task": self.task or self.name,
            "num_steps": self.num_steps, "train_cmd": list(self.train_cmd),
            "eval_cmd": list(self.eval_cmd) if self.eval_cmd else None,
            "train_cmdline": shlex.join(self.train_cmd),
            "eval_cmdline": shlex.join(self.eval_cmd) if self.eval_cmd else None}


def combinations(spec: dict) -> list[dict]:
  """The override dicts of the grid: coupled groups zip, everything else multiplies.

  Keys keep the spec's axis order; the last axis varies fastest.
  """
  axes, groups = spec["axes"], spec["coupled"]
  factors, seen = [], set()
  for axis in axes:
    if axis in seen:
      continue
    group = next((g for g in groups if axis in g), [axis])
    seen |= set(group)
    factors.append([dict(zip(group, vals)) for vals in zip(*(axes[a] for a in group))])
  out = []
  for combo in itertools.product(*factors):
    merged = {}
    for part in combo:
      merged.update(part)
    out.append({a: merged[a] for a in axes})
  return out


def default_grid_dir(spec: dict) -> str:
  return os.path.abspath(os.path.join("grids", spec["name"]))


def expand(spec, grid_dir: str | None = None, python: str | None = None) -> list[Run]:
  """The runs of a spec (a dict or anything `load_spec` takes), in a stable order.

  Names, workdirs and commands only: nothing is parsed by the trainer yet (see `check_runs`).
  """
  spec = load_spec(spec)
  grid_dir = os.path.abspath(grid_dir or default_grid_dir(spec))
  python = python or sys.executable
  base = [f"--flagfile={spec['base_flagfile']}"] if spec.get("base_flagfile") else []
  fixed = [flag_arg(k, v) for k, v in spec["flags"].items()]
  num_steps_default = None
  vmapped = vmapped_axes(spec)
  runs, names = [], {}
  for i, overrides in enumerate(combinations(spec)):
    name = run_name(overrides)
    if name in names:
      raise GridError(f"runs {names[name]} and {overrides} get the same name {name!r}")
    names[name] = overrides
    if vmapped:
      # The seeds (and/or learning rates) of one setting are one task: `dpjax.train --seeds=...
      # --lrs=...` into the group's directory, where each run lands in its own workdir
      # (dpjax/seeds.py), and one log.
      from dpjax.seeds import run_dir
      train_flags = {k: v for k, v in overrides.items() if k not in vmapped}
      train_flags.update({VMAP_FLAGS[a]: spec["axes"][a] for a in vmapped})
      task = run_name(train_flags)
      train_dir = os.path.join(grid_dir, "runs", task)
      workdir = run_dir(train_dir, overrides.get("seed") if "seed" in vmapped else None,
                        overrides.get("lr") if "lr" in vmapped else None)
    else:
      task, train_flags = name, overrides
      train_dir = workdir = os.path.join(grid_dir, "runs", name)
    log = os.path.join(grid_dir, "logs", f"{task}.log")
    train_cmd = (python, "-m", "dpjax.train", *base, *fixed,
                 *(flag_arg(k, v) for k, v in train_flags.items()), f"--workdir={train_dir}")
    eval_dir = os.path.join(workdir, "eval")
    eval_cmd = None
    if spec["eval"] is not None:
      ev = spec["eval"]
      ckpt = os.path.join(workdir, "checkpoints") if ev["checkpoint"] == "last" else workdir
      eval_cmd = (python, "-m", "dpjax.eval", f"--checkpoint={ckpt}",
                  f"--episodes={ev['episodes']}", f"--out={eval_dir}",
                  *(flag_arg(k, v) for k, v in ev["flags"].items()))
    if "num_steps" in overrides or "num_steps" in spec["flags"]:
      num_steps = overrides.get("num_steps", spec["flags"].get("num_steps"))
    else:
      if num_steps_default is None:
        num_steps_default = _base_config(spec).num_steps
      num_steps = num_steps_default
    runs.append(Run(i, name, overrides, workdir, eval_dir, log, int(num_steps), train_cmd,
                    eval_cmd, task))
  return runs


def tasks(manifest: dict) -> list[dict]:
  """The grid's tasks, in run order: {'index', 'name', 'runs'}. A task is one run, or with
  vmap_seeds / vmap_lrs the runs of one setting (one per seed and/or learning rate), trained by
  one program. Without them task i is run i, so `run-task GRID_DIR I` and old manifests keep their meaning."""
  out, by_name = [], {}
  for run in manifest["runs"]:
    name = run.get("task") or run["name"]
    if name not in by_name:
      by_name[name] = {"index": len(out), "name": name, "runs": []}
      out.append(by_name[name])
    by_name[name]["runs"].append(run)
  return out


def _train_flag_values(argv: list[str], where: str):
  """Parse dpjax.train arguments with the trainer's own flags (flagfiles included)."""
  from absl import flags as absl_flags
  from dpjax import config as config_lib
  fv = absl_flags.FlagValues()
  config_lib.define_flags(fv)
  try:
    fv(["dpjax.train", *argv])
  except absl_flags.UnrecognizedFlagError as e:
    raise GridError(f"{where}: {e} (not a dpjax.train flag; a base_flagfile must be a "
                    f"dpjax.train flagfile, not e.g. a dpjax.main one)") from None
  except absl_flags.Error as e:
    raise GridError(f"{where}: {e}") from None
  try:
    return config_lib.config_from_flags(fv)
  except ValueError as e:
    raise GridError(f"{where}: {e}") from None


def _base_config(spec: dict):
  base = [f"--flagfile={spec['base_flagfile']}"] if spec.get("base_flagfile") else []
  return _train_flag_values(base + [flag_arg(k, v) for k, v in spec["flags"].items()],
                            f"{spec['name']}: base_flagfile + flags")


def _eval_flag_values():
  """dpjax.eval's flags in a private FlagValues (its define_flags writes to absl's global one,
  where they would collide with the trainer's); None if that module changes shape."""
  try:
    import functools
    import types
    from absl import flags as absl_flags
    from dpjax import eval as eval_lib
    fv = absl_flags.FlagValues()
    shim = types.SimpleNamespace(**{n: functools.partial(getattr(absl_flags, n), flag_values=fv)
                                    for n in dir(absl_flags) if n.startswith("DEFINE")})
    types.FunctionType(eval_lib.define_flags.__code__, {**vars(eval_lib), "flags": shim})()
    return fv
  except Exception:  # validation is a convenience; the eval CLI still checks its own flags
    return None


def _check_eval(spec: dict) -> None:
  ev = spec["eval"]
  if ev is None:
    return
  fv = _eval_flag_values()
  if fv is None:
    return
  from absl import flags as absl_flags
  for name in ev["flags"]:
    if name not in fv:
      raise _unknown_flag(name, [n for n in fv if len(n) > 1], f"{spec['name']} eval.flags",
                          "eval flags are dpjax.eval flags")
  try:
    fv(["dpjax.eval", "--checkpoint=x", *(flag_arg(k, v) for k, v in ev["flags"].items())])
  except absl_flags.Error as e:
    raise GridError(f"{spec['name']} eval.flags: {e}") from None


def _trainer_rejects(cfg) -> str | None:
  """Why the trainer would refuse `cfg` before touching data or devices, or None.

  Builds the policy (network module, schedule, chunking) the way dpjax.train does, without
  initialising parameters: the checks are the trainer's own, so they cannot drift from it.
  """
  if not cfg.dataset:
    return "--dataset is required (set it in the base flagfile, flags, or as an axis)"
  import numpy as np
  from dpjax import policy as policy_lib
  from dpjax.data.normalize import Normalizer
  zeros = np.zeros((2, 1), np.float32)
  try:
    normalizer = Normalizer.fit({"obs": zeros, "action": zeros},
                                {"obs": cfg.obs_norm, "action": "limits"})
    cfg.check()
    policy_lib.make_policy(cfg, normalizer, 1, 1)
  except ValueError as e:
    return str(e)
  return None


def check_runs(spec, runs: list[Run]) -> dict[str, str]:
  """{run name: why it cannot start} for the combinations the trainer would reject.

  Problems shared by every run (a bad base flagfile, eval flag) raise GridError right away.
  Building the policies touches JAX's default backend in this process; the CLI pins it to the
  CPU first (`_jax_on_cpu`), a library caller on a GPU host may want to do the same.
  """
  spec = load_spec(spec)
  base_cfg = _base_config(spec)
  for key, (axis, flag) in VMAP_KEYS.items():
    if getattr(base_cfg, flag):
      values = ",".join(map(str, getattr(base_cfg, flag)))
      raise GridError(f"{spec['name']}: the base flagfile sets --{flag}={values}; in a grid, "
                      f"make {axis} an axis (\"{key}\": true trains its values as one program)")
  _check_eval(spec)
  creates = [p["creates"] for p in spec["prepare"]]
  bad = {}
  for run in runs:
    cfg = base_cfg.replace(**{k: tuple(v) if isinstance(v, list) else v
                              for k, v in run.overrides.items()})
    reason = _trainer_rejects(cfg)
    if reason is None and vmapped_axes(spec):
      from dpjax import seeds
      reason = seeds.unsupported(cfg)
    if reason is None and not os.path.exists(cfg.dataset):
      target = os.path.abspath(cfg.dataset)
      if not any(c == target or c.startswith(target + os.sep) for c in creates):
        reason = (f"dataset {cfg.dataset} does not exist (relative to {os.getcwd()}) and no "
                  f"prepare step creates it")
    if reason:
      bad[run.name] = reason
  return bad


def _format_problems(bad: dict[str, str]) -> str:
  by_reason: dict[str, list[str]] = {}
  for name, reason in bad.items():
    by_reason.setdefault(reason, []).append(name)
  lines = []
  for reason, names in by_reason.items():
    shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
    lines.append(f"  {len(names)} run(s) ({shown}): {reason}")
  return "\n".join(lines)


# ============================================================================ status
def latest_step(workdir: str) -> int | None:
  """The newest finished checkpoint's step, from the listing (needs no JAX)."""
  from dpjax.seeds import saved_step
  return saved_step(workdir)


def _eval_summary(run: dict) -> dict | None:
  if not run.get("eval_cmd"):
    return None
  data = _read_json_quiet(os.path.join(run["eval_dir"], "eval.json"))
  return data.get("summary", {}) if isinstance(data, dict) else None


def _read_json_quiet(path: str):
  from dpjax.report import read_json_quiet
  return read_json_quiet(path)


def read_record(run: dict) -> dict:
  return _read_json_quiet(os.path.join(run["workdir"], STATUS_FILE)) or {}


def _process_alive(pid, host, needle: bytes) -> bool | None:
  """Whether a recorded process still runs (None: it ran on another host, cannot tell)."""
  if host != socket.gethostname():
    return None
  try:
    with open(f"/proc/{int(pid)}/cmdline", "rb") as f:
      return needle in f.read()
  except (OSError, ValueError, TypeError):
    return False


def run_status(run: dict, slurm: dict | None = None) -> dict:
  """{'status', 'step', 'detail', ...} of one manifest run, from its directory (+ squeue)."""
  step = latest_step(run["workdir"])
  rec = read_record(run)
  summary = _eval_summary(run)
  pruned = (step is None and summary is not None and rec.get("state") == "finished"
            and rec.get("eval_step") == run["num_steps"])
  if pruned:  # finished, then its checkpoints were deleted to free disk: the results stand
    step = rec["eval_step"]
  trained = step is not None and step >= run["num_steps"]
  from dpjax.report import eval_is_current
  current = eval_is_current(run, rec)
  evaluated = run.get("eval_cmd") is None or (
      summary is not None and rec.get("eval_step", step) == step and current)
  status = ("finished" if trained and evaluated else "trained" if trained
            else "partial" if step is not None else "pending")
  detail = ("evaluated with other eval settings; launch again to re-evaluate"
            if trained and summary is not None and not current else "")
  queued = (slurm or {}).get(run["name"])
  if queued is not None and queued[0] in ("RUNNING", "COMPLETING") and status != "finished":
    return _row(run, "running", step, f"slurm task {queued[1]}", None)
  if rec.get("state") == "running":
    if rec.get("slurm_job"):
      alive = None if slurm is None else (queued is not None and queued[0] == "RUNNING"
                                          and queued[1] == rec["slurm_job"])
    else:
      alive = _process_alive(rec.get("pid"), rec.get("host"), b"run-task")
    if alive is not False:
      status, detail = "running", f"{rec.get('stage', '')} (attempt {rec.get('attempt')}, " \
                                  f"{rec.get('slurm_job') or 'pid ' + str(rec.get('pid'))})"
    elif status != "finished":
      status, detail = "failed", (f"attempt {rec.get('attempt')} ({rec.get('stage')}) ended "
                                  f"without an exit record: killed?")
  elif rec.get("state") == "failed" and status != "finished":
    status = "failed"
    detail = f"{rec.get('stage')} exited {rec.get('exit_code')}: {rec.get('error', '')}".strip()
  elif rec.get("state") == "stopped" and status != "finished":
    detail = f"stopped ({rec.get('reason', '')}); launch again to resume"
  if queued is not None and status not in ("finished", "running"):
    status, detail = "queued", f"slurm task {queued[1]} {queued[0].lower()}"
  if pruned and status == "finished":
    detail = "checkpoints removed; results kept"
  return _row(run, status, step, detail, summary if evaluated else None)


def _row(run: dict, status: str, step, detail: str, summary: dict | None) -> dict:
  out = {"name": run["name"], "status": status, "step": step, "num_steps": run["num_steps"],
         "detail": detail, "log": run["log"]}
  if summary:
    out.update({k: summary[k] for k in ("success_rate", "mean_max_coverage") if k in summary})
  return out


def _slurm_tasks(manifest: dict) -> dict[str, tuple[str, str]] | None:
  """{run name: (squeue state, 'JOB_TASK')} of the grid's live SLURM array tasks.

  None when squeue cannot be asked (not installed, controller down): statuses then trust the
  runs' own records.
  """
  jobs = manifest.get("slurm_jobs") or []
  if not jobs:
    return {}
  if not shutil.which("squeue"):
    return None
  out = {}
  for job in jobs:
    try:
      r = subprocess.run(["squeue", "-h", "-r", "-j", str(job["job_id"]), "-o", "%i|%T"],
                         capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
      return None
    if r.returncode != 0:
      if "Invalid job id" in r.stderr:
        continue  # finished long ago and purged by the controller
      return None
    names = _job_task_runs(job)
    for line in r.stdout.split():
      task, _, state = line.partition("|")
      jid, _, idx = task.partition("_")
      if idx.isdigit() and int(idx) < len(names):
        out.update({name: (state, task) for name in names[int(idx)]})
  return out


def _job_task_runs(job: dict) -> list[list[str]]:
  """The run names of each array task of a submitted job (jobs from before vmap_seeds list one
  run per array task)."""
  return job.get("tasks") or [[name] for name in job["runs"]]


def _sacct_states(manifest: dict) -> dict[str, str]:
  """{run name: final SLURM state} where accounting is enabled (else empty)."""
  jobs = manifest.get("slurm_jobs") or []
  if not jobs or not shutil.which("sacct"):
    return {}
  out = {}
  for job in jobs:
    try:
      r = subprocess.run(["sacct", "-n", "-P", "-X", "-j", str(job["job_id"]), "-o",
                          "JobID,State"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
      return out
    if r.returncode != 0:
      return out
    names = _job_task_runs(job)
    for line in r.stdout.split("\n"):
      task, _, state = line.partition("|")
      idx = task.partition("_")[2]
      if idx.isdigit() and int(idx) < len(names):
        out.update({name: state.split()[0] if state else "" for name in names[int(idx)]})
  return out


def rerooted(run: dict, recorded_grid_dir: str | None, grid_dir: str) -> dict:
  """`run` with its paths moved from the grid directory its manifest was written in to
  `grid_dir`, for the paths that are not there any more: a grid copied off the machine that ran
  it (a cluster, a GPU box) still shows its status. dpjax.report reads moved grids the same way."""
  from dpjax.report import reroot
  if not recorded_grid_dir or os.path.realpath(recorded_grid_dir) == os.path.realpath(grid_dir):
    return run
  return dict(run, **{k: reroot(run[k], recorded_grid_dir, grid_dir)
                      for k in ("workdir", "eval_dir", "log") if run.get(k)})


def grid_status(grid_dir: str, manifest: dict | None = None) -> list[dict]:
  manifest = manifest or load_manifest(grid_dir)
  slurm = _slurm_tasks(manifest)
  final = _sacct_states(manifest) if manifest.get("slurm_jobs") else {}
  rows = []
  for run in manifest["runs"]:
    run = rerooted(run, manifest.get("grid_dir"), grid_dir)
    row = run_status(run, slurm)
    state = final.get(run["name"])
    if state and row["status"] not in ("finished", "running", "queued"):
      row["slurm"] = state
      if state in ("OUT_OF_MEMORY", "NODE_FAIL", "TIMEOUT", "FAILED") and not row["detail"]:
        row["detail"] = f"slurm {state}"
    rows.append(row)
  return rows


def _counts(rows: list[dict]) -> str:
  order = ("finished", "trained", "partial", "pending", "failed", "running", "queued")
  n = {s: sum(r["status"] == s for r in rows) for s in order}
  return ", ".join(f"{n[s]} {s}" for s in order if n[s] or s in order[:5])


def format_status(manifest: dict, rows: list[dict], grid_dir: str | None = None) -> str:
  where = grid_dir or manifest["grid_dir"]
  if grid_dir and manifest.get("grid_dir") and (os.path.realpath(manifest["grid_dir"])
                                                != os.path.realpath(grid_dir)):
    where += f", launched in {manifest['grid_dir']}"
  cols = [("name", "run"), ("status", "status"), ("steps", "step"),
          ("success_rate", "success"), ("mean_max_coverage", "coverage"), ("detail", "detail")]
  lines = [f"grid {manifest['name']} ({where}): {len(rows)} runs: {_counts(rows)}",
           "| " + " | ".join(h for _, h in cols) + " |", "|" + "---|" * len(cols)]
  for r in rows:
    r = dict(r, steps=f"{r['step'] if r['step'] is not None else '-'}/{r['num_steps']}")
    cells = [f"{r[k]:.3f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k, _ in cols]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


# ============================================================================ manifest
def load_manifest(grid_dir: str) -> dict:
  manifest = read_manifest(grid_dir)
  if manifest is None:
    raise GridError(f"no {MANIFEST} in {grid_dir}: not a grid directory (launch a spec into it "
                    f"first)")
  return manifest


def read_manifest(grid_dir: str) -> dict | None:
  """GRID_DIR's manifest, or None where there is none yet. A damaged or foreign one is an error
  naming it, not a KeyError deep in status or launch."""
  if os.path.exists(grid_dir) and not os.path.isdir(grid_dir):
    raise GridError(f"{grid_dir} is a file, not a grid directory")
  path = os.path.join(grid_dir, MANIFEST)
  manifest = _read_json(path)
  if manifest is None:
    return None
  if not isinstance(manifest, dict):
    raise GridError(f"{path} is not a grid manifest (a JSON {type(manifest).__name__}, not an "
                    f"object)")
  missing = [k for k in ("name", "spec", "runs") if k not in manifest]
  if missing:
    raise GridError(f"{path} is not a grid manifest (no {', '.join(missing)}); it was not written "
                    f"by launch/grid.py, or is damaged: move it away and launch again")
  if not isinstance(manifest["spec"], dict) or not isinstance(manifest["runs"], list) or not all(
      isinstance(r, dict) and "name" in r for r in manifest["runs"]):
    raise GridError(f"{path} is damaged ('spec' must be an object and 'runs' a list of runs)")
  return manifest


def update_manifest(grid_dir: str, change: Callable[[dict], None]) -> dict:
  """Read-modify-write under a lock, so a `status` and a launcher cannot lose each other's edits."""
  with _locked(os.path.join(grid_dir, ".manifest.lock")):
    manifest = load_manifest(grid_dir)
    change(manifest)
    manifest["updated"] = _now()
    write_json_atomic(os.path.join(grid_dir, MANIFEST), manifest)
  return manifest


def _snapshot_statuses(manifest: dict, rows: list[dict]) -> None:
  by_name = {r["name"]: r for r in rows}
  for run in manifest["runs"]:
    if run["name"] in by_name:
      run["status"] = by_name[run["name"]]["status"]


def write_manifest(grid_dir: str, spec: dict, runs: list[Run], skipped: dict[str, str],
                   force: bool, python: str, env: dict, log=print) -> dict:
  """Create GRID_DIR/manifest.json, or check that the existing one is of the same spec."""
  path = os.path.join(grid_dir, MANIFEST)
  old = read_manifest(grid_dir)
  if old is not None and _spec_key(old["spec"]) != _spec_key(spec):
    diff = [k for k in SPEC_KEYS if k != "doc" and old["spec"].get(k) != spec.get(k)]
    if not force:
      raise GridError(f"{grid_dir} holds grid {old['name']!r} with another spec (differs in "
                      f"{', '.join(diff)}); use another --grid_dir, or --force to adopt the new "
                      f"spec (runs of the same name are kept and resumed)")
    workdirs = {r["name"]: r.get("workdir") for r in old["runs"]}
    kept = sum(workdirs.get(r.name) == r.workdir for r in runs)
    gone = len(set(workdirs) - {r.name for r in runs})
    moved = sum(r.name in workdirs and workdirs[r.name] != r.workdir for r in runs)
    log(f"--force: adopting the new spec (differs in {', '.join(diff)}); {kept} runs kept, "
        f"{len(runs) - kept - moved} new, {gone} no longer in the grid (left on disk)"
        + (f", {moved} in new directories that start over (vmap_seeds and vmap_lrs group a "
           f"setting's runs in one directory; the old ones are left on disk)" if moved else ""))
  for sub in ("runs", "logs"):
    os.makedirs(os.path.join(grid_dir, sub), exist_ok=True)
  manifest = {
      "version": 1, "name": spec["name"], "spec": spec, "axes": spec["axes"],
      "coupled": spec["coupled"], "grid_dir": grid_dir, "cwd": os.getcwd(), "python": python,
      "env": env, "created": (old or {}).get("created", _now()), "updated": _now(),
      "runs": [r.to_json() for r in runs],
      "skipped": [{"name": n, "reason": why} for n, why in skipped.items()],
      "slurm_jobs": (old or {}).get("slurm_jobs", []),
  }
  with _locked(os.path.join(grid_dir, ".manifest.lock")):
    write_json_atomic(path, manifest)
  return manifest


# ============================================================================ one task
class _Forward:
  """SIGTERM/SIGINT to a task go to its current child as SIGTERM: the trainer then checkpoints and
  stops (scancel, SLURM's time limit, the local launcher's Ctrl-C all end up here)."""

  def __init__(self):
    self.child, self.signum = None, None
    for s in (signal.SIGTERM, signal.SIGINT):
      signal.signal(s, self._on_signal)

  def _on_signal(self, signum, frame):
    self.signum = signum
    if self.child is not None and self.child.poll() is None:
      self.child.send_signal(signal.SIGTERM)

  def run(self, cmd, cwd, env, logf) -> int:
    self.child = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=logf, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL)
    if self.signum is not None:  # the signal came while it started
      self.child.send_signal(signal.SIGTERM)
    rc = self.child.wait()
    self.child = None
    return rc


def _task_env(manifest: dict) -> dict:
  env = dict(os.environ)
  for k, v in (manifest.get("env") or {}).items():
    env.setdefault(k, v)  # the caller's own settings win (e.g. its own JAX cache)
  env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
  env["PYTHONUNBUFFERED"] = "1"
  return env


def _attempt_log(log_path: str, start: int) -> str:
  """The (last 64 KiB of the) log of the attempt that began at byte `start`; '' if unreadable."""
  try:
    with open(log_path, "rb") as f:
      f.seek(max(start, os.path.getsize(log_path) - 65536))
      return f.read().decode(errors="replace")
  except OSError:
    return ""


def _last_error(log_path: str, start: int) -> str:
  """The error line of the attempt that began at byte `start` of the log (what status shows)."""
  lines = [l.strip() for l in _attempt_log(log_path, start).splitlines()
           if l.strip() and not l.startswith("[grid ")]  # not the task's own "exit N" line
  for line in reversed(lines):
    if line.startswith(("error:", "Error", "FATAL")) or re.match(r"[\w.]+(Error|Exception): ",
                                                                 line):
      return line[:300]
  return lines[-1][:300] if lines else ""


def _stopping_signal(rc: int) -> int | None:
  """SIGTERM/SIGINT if a stage died of one (directly, or as a shell's 128 + n), else None.

  scancel and a job's end signal every process of the job, in no set order: the stage can die of
  its own SIGTERM before this task's handler has run, and it was stopped, not failed. This task
  never signals a stage except to forward a stop, and a crash or the OOM killer is another signal
  (SIGSEGV, SIGABRT, SIGKILL): those stay failures."""
  for s in (signal.SIGTERM, signal.SIGINT):
    if rc in (-s, 128 + s):
      return int(s)
  return None


def _trainer_stop_reason(log_path: str, start: int) -> str | None:
  """Why the trainer of the attempt that began at byte `start` stopped early ('SIGTERM',
  '--time_limit reached'), from its last line; None if it logged none. A SIGTERM from scancel can
  reach the trainer before this task, which then never saw the signal itself."""
  from dpjax.train import STOPPED_REASON
  found = STOPPED_REASON.findall(_attempt_log(log_path, start))
  return found[-1] if found else None


def _prepare_cmd(cmd, python):
  if isinstance(cmd, str):
    return ["bash", "-c", cmd]
  return [python if i == 0 and c == "python" else c for i, c in enumerate(cmd)]


def _train_batches(need: list[dict], before: dict, vmapped: list[str]) -> list[tuple[list, list]]:
  """(runs, command) of each train stage: one per run, or for a vmapped task one per group of
  its runs that are at the same step (all of them, unless some were lost or finished apart:
  `--seeds`/`--lrs` resume only runs that are at one step). A group that is not a whole
  seeds x learning-rates product is trained one learning rate at a time."""
  if not vmapped:
    return [([r], list(r["train_cmd"])) for r in need]
  by_step: dict = {}
  for r in need:
    by_step.setdefault(before[r["name"]]["step"], []).append(r)
  def values(members, axis):  # the axis's values among `members`, in order
    return list(dict.fromkeys(r["overrides"][axis] for r in members))

  groups = []
  for members in by_step.values():
    whole = len(members) == math.prod(len(values(members, a)) for a in vmapped)
    if whole or "lr" not in vmapped:
      groups.append(members)
    else:
      groups += [[r for r in members if r["overrides"]["lr"] == lr]
                 for lr in values(members, "lr")]
  drop = tuple(f"--{flag}=" for flag in VMAP_FLAGS.values())
  out = []
  for members in groups:
    cmd = [a for a in members[0]["train_cmd"] if not a.startswith(drop)]
    flags = [flag_arg(VMAP_FLAGS[a], values(members, a)) for a in vmapped]
    out.append((members, cmd[:-1] + flags + [cmd[-1]]))
  return out


def run_task(grid_dir: str, index: int) -> int:
  """Train (unless done) then evaluate (unless fresh) the runs of task `index`: one run, or with
  vmap_seeds / vmap_lrs one setting's runs, trained as one program and evaluated one by one. Returns the
  exit code: 0, the first failed stage's, or 128 + the signal that stopped it."""
  grid_dir = os.path.abspath(grid_dir)
  manifest = load_manifest(grid_dir)
  all_tasks = tasks(manifest)
  if not 0 <= index < len(all_tasks):
    raise GridError(f"task index {index} out of range: the grid has {len(all_tasks)} tasks")
  task = all_tasks[index]
  runs, label = task["runs"], task["name"]
  vmapped = vmapped_axes(manifest["spec"])
  forward = _Forward()
  for run in runs:
    os.makedirs(run["workdir"], exist_ok=True)
  log_path = runs[0]["log"]  # a task's runs share its log
  os.makedirs(os.path.dirname(log_path), exist_ok=True)
  cwd, env, python = manifest["cwd"], _task_env(manifest), manifest["python"]
  before = {r["name"]: run_status(r) for r in runs}
  todo = [r for r in runs if before[r["name"]]["status"] != "finished"]
  if not todo:
    print(f"{label}: already finished")
    return 0
  slurm_job = None
  if os.environ.get("SLURM_ARRAY_JOB_ID"):
    slurm_job = f"{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ.get('SLURM_ARRAY_TASK_ID')}"
  recs = {}
  for r in todo:
    prev = read_record(r)
    recs[r["name"]] = {"attempt": int(prev.get("attempt", 0)) + 1, "log": log_path,
                       "started": _now(), "host": socket.gethostname(), "pid": os.getpid(),
                       "slurm_job": slurm_job, "devices": os.environ.get("CUDA_VISIBLE_DEVICES")}
    for k in ("eval_step", "eval_settings"):
      if k in prev:
        recs[r["name"]][k] = prev[k]
  final = set()  # runs whose outcome this attempt has recorded

  def record(members, state, **kw):
    for r in members:
      rec = recs[r["name"]]
      rec.update(kw, state=state)
      if state != "running":
        rec["ended"] = _now()
        final.add(r["name"])
      write_json_atomic(os.path.join(r["workdir"], STATUS_FILE), rec)

  def rest():
    return [r for r in todo if r["name"] not in final]

  rec0 = recs[todo[0]["name"]]
  with open(log_path, "a", buffering=1) as logf:
    start = logf.tell()

    def say(msg):
      line = f"[grid {_now()}] {msg}"
      logf.write(line + "\n")
      print(f"{label}: {msg}", flush=True)

    was = "; ".join((f"{r['name']} " if vmapped else "") + f"{before[r['name']]['status']} at "
                    f"step {before[r['name']]['step']}/{r['num_steps']}" for r in runs)
    logf.write(f"===== attempt {max(r['attempt'] for r in recs.values())} of {label} at "
               f"{rec0['started']} on {rec0['host']} (pid {rec0['pid']}"
               f"{', slurm job ' + slurm_job if slurm_job else ''}"
               f"{', CUDA_VISIBLE_DEVICES=' + rec0['devices'] if rec0['devices'] else ''}); was "
               f"{was} =====\n")

    def stage(name, cmd, members) -> int | None:
      """Run one stage for `members`; None if it succeeded, else its exit code (recorded: a stop
      is recorded for every run of the task still open, a failure for the members)."""
      if forward.signum is not None:
        record(rest(), "stopped", stage=name, reason=signal.Signals(forward.signum).name)
        return 128 + forward.signum
      record(members, "running", stage=name)
      say(f"{name}: {shlex.join(cmd)}")
      t0, at = time.time(), logf.tell()
      rc = forward.run(cmd, cwd, env, logf)
      say(f"{name}: exit {rc} after {time.time() - t0:.0f} s")
      signum = forward.signum or _stopping_signal(rc)
      if signum is not None:
        record(rest(), "stopped", stage=name, exit_code=rc, reason=signal.Signals(signum).name)
        return 128 + signum
      if rc != 0:
        record(members, "failed", stage=name, exit_code=rc, error=_last_error(log_path, at))
        return rc if rc > 0 else 128 - rc
      return None

    def halt(rc) -> int | None:
      """The task's exit code if a failed stage ends it (a stop, or no run left), else None."""
      if forward.signum is not None or _stopping_signal(rc) is not None:
        return rc  # a stop closed every open run
      return (result or rc) if not rest() else None

    record(todo, "running", stage="waiting")  # all of them: none looks dead while others train

    for step in manifest["spec"].get("prepare") or []:
      if os.path.exists(step["creates"]):
        continue
      with _locked(os.path.join(grid_dir, ".prepare.lock")):
        if os.path.exists(step["creates"]):  # another task made it while this one waited
          continue
        rc = stage("prepare", _prepare_cmd(step["command"], python), todo)
        if rc is not None:  # recorded for every run of the task
          return rc
        if not os.path.exists(step["creates"]):
          record(todo, "failed", stage="prepare", exit_code=0,
                 error=f"the prepare step did not create {step['creates']}")
          say(rec0["error"])
          return 1

    result, trained_now = 0, set()
    need = [r for r in todo if before[r["name"]]["step"] is None
            or before[r["name"]]["step"] < r["num_steps"]]
    for members, cmd in _train_batches(need, before, vmapped):
      rc = stage("train", cmd, members)
      if rc is None:
        trained_now |= {r["name"] for r in members}
        continue
      code = halt(rc)
      if code is not None:
        return code
      result = result or rc
    who = (lambda r: f"{r['name']}: ") if vmapped else (lambda r: "")
    for r in rest():
      rec = recs[r["name"]]
      step = latest_step(r["workdir"])
      if step is None or step < r["num_steps"]:
        why = _trainer_stop_reason(log_path, start) or "no reason logged"
        record([r], "stopped", stage="train", exit_code=0,
               reason=f"training stopped at step {step}/{r['num_steps']}: {why}")
        say(who(r) + rec["reason"] + "; launch again to resume")
        continue
      if r.get("eval_cmd"):
        summary = os.path.join(r["eval_dir"], "eval.json")
        from dpjax.report import eval_is_current
        if (r["name"] in trained_now or rec.get("eval_step") != step
            or not eval_is_current(r, rec)
            or not os.path.exists(summary)):
          with contextlib.suppress(FileNotFoundError):
            os.remove(summary)  # a stale result must not outlive a failed re-evaluation
          rc = stage("eval", r["eval_cmd"], [r])
          if rc is not None:
            code = halt(rc)
            if code is not None:
              return code
            result = result or rc
            continue  # the task's other runs are evaluated all the same
          if not os.path.exists(summary):
            record([r], "failed", stage="eval", exit_code=0, error=f"eval wrote no {summary}")
            say(who(r) + rec["error"])
            result = result or 1
            continue
      from dpjax.report import eval_settings
      record([r], "finished", stage="done", eval_step=step, eval_settings=eval_settings(r),
             exit_code=0)
      say(f"{who(r)}finished at step {step}")
  return result


# ============================================================================ executors
def _todo(rows: list[dict]) -> list[str]:
  return [r["name"] for r in rows if r["status"] not in ("finished", "running", "queued")]


def compile_order(todo: list[dict]) -> list[dict]:
  """The runs (or tasks: by their first run) with every setting's first seed first, then the
  second seeds, and so on. (Vmapped seeds are one task per setting: the order stays.)

  Runs that differ only in the seed compile the same programs, so once the first of them has
  compiled, the others load them from the grid's persistent compilation cache; started side by
  side, they would all compile at once. (In the H100 grid of 2026-12-14 about 120 s of a 320 s run
  went to compiling, with six runs compiling together.)"""
  rank, seen = {}, {}
  for r in todo:
    first = r["runs"][0] if "runs" in r else r
    key = json.dumps({k: v for k, v in first["overrides"].items() if k != "seed"}, sort_keys=True)
    rank[r["name"]] = seen[key] = seen.get(key, -1) + 1
  return sorted(todo, key=lambda r: rank[r["name"]])  # stable: spec order within a rank


def todo_tasks(manifest: dict, rows: list[dict]) -> list[dict]:
  """The tasks with a run still to do (not finished, running or queued)."""
  names = set(_todo(rows))
  return [t for t in tasks(manifest) if any(r["name"] in names for r in t["runs"])]


def run_local(grid_dir: str, manifest: dict, todo: list[dict], parallel: int,
              devices: list[str], log=print) -> int:
  """Run the tasks (`todo_tasks`) as `parallel` processes at a time; Ctrl-C/SIGTERM stops them
  cleanly."""
  stop = {"signum": None}

  def on_signal(signum, frame):
    stop["signum"] = signum
  old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
  update_manifest(grid_dir, lambda m: m.update(
      local={"pid": os.getpid(), "host": socket.gethostname(), "started": _now()}))
  queue, running, free, signalled = list(todo), {}, list(range(parallel)), set()
  done, t_start = 0, time.time()
  try:
    while running or (queue and stop["signum"] is None):
      while queue and free and stop["signum"] is None:
        task, slot = queue.pop(0), free.pop(0)
        env = _task_env(manifest)
        where = ""
        if devices:
          env["CUDA_VISIBLE_DEVICES"] = devices[slot % len(devices)]
          where = f" [CUDA_VISIBLE_DEVICES={env['CUDA_VISIBLE_DEVICES']}]"
        errf = open(task["runs"][0]["log"], "a")
        proc = subprocess.Popen([sys.executable, "-m", "launch.grid", "run-task", grid_dir,
                                 str(task["index"])], cwd=manifest["cwd"], env=env,
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=errf,
                                start_new_session=True)  # Ctrl-C reaches it only through us
        errf.close()
        running[proc] = (task, slot, time.time())
        log(f"[{done + len(running)}/{len(todo)}] start {task['name']}{where}")
      if stop["signum"] is not None:
        for proc in running:
          if proc.poll() is None and proc.pid not in signalled:
            proc.send_signal(signal.SIGTERM)  # run-task passes it on; the trainer checkpoints
            signalled.add(proc.pid)
      time.sleep(0.2)
      for proc in [p for p in running if p.poll() is not None]:
        task, slot, t0 = running.pop(proc)
        free.append(slot)
        free.sort()
        done += 1
        for run in task["runs"]:
          st = run_status(run)
          how = st["status"] + (f": {st['detail']}" if st["detail"] else "")
          extra = f" (log {run['log']})" if st["status"] == "failed" else ""
          log(f"[{done}/{len(todo)}] {run['name']}: {how} after {time.time() - t0:.0f} s{extra}")
  finally:
    for s, h in old.items():
      signal.signal(s, h)
    rows = grid_status(grid_dir)

    def finish(m):
      m.pop("local", None)
      _snapshot_statuses(m, rows)
    update_manifest(grid_dir, finish)
  log(f"grid {manifest['name']}: {_counts(rows)} ({time.time() - t_start:.0f} s)")
  if stop["signum"] is not None:
    log("stopped; launch the same grid again to resume")
    return 1
  failed = [r for r in rows if r["status"] != "finished"]
  if failed:
    log(f"{len(failed)} run(s) not finished; see `python -m launch.grid status {grid_dir}`; "
        f"launching again retries them")
    return 1
  log(f"all {len(rows)} runs finished; results in {grid_dir}/runs/*/eval/eval.json")
  return 0


@dataclasses.dataclass
class SlurmOptions:
  partition: str = ""
  time: str = ""
  gres: str = ""
  cpus_per_task: int = 0
  mem: str = ""
  sbatch_args: str = ""
  max_running: int = 0  # the %M of --array (0: no limit)


def slurm_script(manifest: dict, todo: list[dict], opts: SlurmOptions) -> str:
  """A batch script whose array task i runs the i-th grid task still to do (`todo_tasks`; the
  map is in the script, so a task that starts before the manifest records the job id still finds
  its runs)."""
  grid_dir, k = manifest["grid_dir"], len(todo)
  array = f"0-{k - 1}" + (f"%{opts.max_running}" if opts.max_running else "")
  lines = ["#!/bin/bash", f"#SBATCH --job-name=grid-{manifest['name']}", f"#SBATCH --array={array}",
           f"#SBATCH --output={grid_dir}/logs/slurm-%A_%a.out", f"#SBATCH --chdir={manifest['cwd']}"]
  for key, value in (("partition", opts.partition), ("time", opts.time), ("gres", opts.gres),
                     ("cpus-per-task", opts.cpus_per_task), ("mem", opts.mem)):
    if value:
      lines.append(f"#SBATCH --{key}={value}")
  if opts.time:
    # SIGTERM to this shell (the task, after exec) 90 s before the limit: the trainer checkpoints.
    lines.append("#SBATCH --signal=B:TERM@90")
  lines += [f"# grid {manifest['name']}: {k} tasks, array task -> grid task index in "
            f"{grid_dir}/{MANIFEST}"]
  lines += [f"#   {i}: task {t['index']} {t['name']}" for i, t in enumerate(todo)]
  lines += [f"RUNS=({' '.join(str(t['index']) for t in todo)})",
            f"export PYTHONPATH={shlex.quote(ROOT)}${{PYTHONPATH:+:$PYTHONPATH}}",
            f"exec {shlex.quote(sys.executable)} -m launch.grid run-task {shlex.quote(grid_dir)} "
            f"\"${{RUNS[$SLURM_ARRAY_TASK_ID]}}\"", ""]
  return "\n".join(lines)


def submit_slurm(grid_dir: str, manifest: dict, todo: list[dict], opts: SlurmOptions,
                 dry_run: bool = False, log=print) -> int:
  sbatch = shutil.which("sbatch")
  if not sbatch and not dry_run:
    raise GridError("sbatch not found on PATH: the slurm executor needs SLURM's client tools "
                    "(a one-node test cluster: bash launch/slurm_local.sh)")
  script = slurm_script(manifest, todo, opts)
  n = len(manifest.get("slurm_jobs") or [])
  path = os.path.join(grid_dir, "slurm", f"submit-{n}.sbatch")
  cmd = [sbatch or "sbatch", "--parsable", *shlex.split(opts.sbatch_args), path]
  if dry_run:
    log(f"would write {path}:\n{script}")
    log(f"would run: {shlex.join(cmd)}")
    return 0
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    f.write(script)
  r = subprocess.run(cmd, capture_output=True, text=True)
  if r.returncode != 0:
    raise GridError(f"sbatch failed (exit {r.returncode}): {(r.stderr or r.stdout).strip()}")
  job_id = r.stdout.strip().split(";")[0]
  job = {"job_id": job_id, "script": path, "runs": [r["name"] for t in todo for r in t["runs"]],
         "tasks": [[r["name"] for r in t["runs"]] for t in todo],
         "indexes": [t["index"] for t in todo], "submitted": _now(), "sbatch": cmd}
  update_manifest(grid_dir, lambda m: m.setdefault("slurm_jobs", []).append(job))
  log(f"submitted SLURM job {job_id}: {len(todo)} array tasks (script {path}, logs "
      f"{grid_dir}/logs/slurm-{job_id}_*.out)")
  log(f"follow with: python -m launch.grid status {grid_dir}")
  return 0


def _active_jobs(manifest: dict) -> list[str]:
  tasks = _slurm_tasks(manifest)
  return sorted({t[1].partition("_")[0] for t in (tasks or {}).values()})


def _local_launcher_alive(manifest: dict) -> bool:
  loc = manifest.get("local")
  return bool(loc) and bool(_process_alive(loc.get("pid"), loc.get("host"), b"launch.grid")) \
      and loc.get("pid") != os.getpid()


def launch(source: str, grid_dir: str | None = None, axes: str | None = None,
           executor: str = "local", parallel: int = 0, devices: list[str] | None = None,
           dry_run: bool = False, force: bool = False, skip_invalid: bool = False,
           compile_cache: str = "", python: str | None = None,
           slurm: SlurmOptions | None = None, vmap_seeds: bool = False, vmap_lrs: bool = False,
           log=print) -> int:
  """Validate, write the manifest, and run (local) or submit (slurm) every run not finished.

  `vmap_seeds` / `vmap_lrs` turn the spec's keys of that name on (they are part of the spec: a
  grid directory keeps them)."""
  if executor not in ("local", "slurm"):
    raise GridError(f"unknown executor {executor!r}; use local or slurm")
  cwd = os.getcwd()
  if os.path.isdir(source):
    source_dir = os.path.abspath(source)
    old = load_manifest(source_dir)
    if grid_dir and os.path.abspath(grid_dir) != source_dir:
      raise GridError(f"launching grid dir {source_dir} into another --grid_dir={grid_dir}")
    grid_dir, cwd = source_dir, old["cwd"]
    python = python or old.get("python")
    spec_source = old["spec"]
  else:
    spec_source = source
  with _chdir(cwd):
    spec = load_spec(spec_source, axes)
    turn_on = {k: True for k, on in (("vmap_seeds", vmap_seeds), ("vmap_lrs", vmap_lrs))
               if on and not spec.get(k)}
    if turn_on:
      spec = load_spec(dict(spec, **turn_on))
    grid_dir = os.path.abspath(grid_dir or default_grid_dir(spec))
    python = python or sys.executable
    runs = expand(spec, grid_dir, python)
    bad = check_runs(spec, runs)
    if bad and not skip_invalid:
      hint = (" (e.g. couple horizon with n_action via 'coupled')"
              if any("horizon" in why for why in bad.values()) else "")
      raise GridError(f"{len(bad)} of {len(runs)} runs would be rejected by the trainer:\n"
                      f"{_format_problems(bad)}\nfix the spec{hint}, or pass --skip_invalid to "
                      f"leave them out")
    if bad and len(bad) == len(runs):
      raise GridError(f"every run would be rejected by the trainer:\n{_format_problems(bad)}")
    if bad:
      log(f"leaving out {len(bad)} invalid runs:\n{_format_problems(bad)}")
      runs = [dataclasses.replace(r, index=i) for i, r in
              enumerate(r for r in runs if r.name not in bad)]
    env = {}
    if compile_cache != "none":
      env["JAX_COMPILATION_CACHE_DIR"] = os.path.abspath(
          compile_cache or os.path.join(grid_dir, "jax_cache"))
    old = read_manifest(grid_dir)
    if old is not None:
      if _local_launcher_alive(old):
        raise GridError(f"a local launcher (pid {old['local']['pid']}) is still running this "
                        f"grid; wait for it or stop it with `python -m launch.grid cancel "
                        f"{grid_dir}`")
      active = _active_jobs(old)
      if active:
        raise GridError(f"SLURM job(s) {', '.join(active)} of this grid are still queued or "
                        f"running; wait, or `python -m launch.grid cancel {grid_dir}`")
    if dry_run:
      manifest = {"name": spec["name"], "grid_dir": grid_dir, "cwd": cwd, "env": env,
                  "runs": [r.to_json() for r in runs], "slurm_jobs": (old or {}).get(
                      "slurm_jobs", [])}
      if old is not None and _spec_key(old["spec"]) != _spec_key(spec) and not force:
        log(f"note: {grid_dir} holds another spec; launching would need --force")
    else:
      manifest = write_manifest(grid_dir, spec, runs, {n: bad[n] for n in bad}, force, python,
                                env, log)
    rows = grid_status(grid_dir, manifest)
    if not dry_run:
      update_manifest(grid_dir, lambda m: _snapshot_statuses(m, rows))
    names = set(_todo(rows))
    todo = todo_tasks(manifest, rows)
    n_todo = sum(len(t["runs"]) for t in todo)
    what = " x ".join({"seed": "seed", "lr": "learning-rate"}[a] for a in vmapped_axes(spec))
    grouped = f" in {len(todo)} vmapped {what} groups" if what else ""
    log(f"grid {spec['name']}: {len(rows)} runs ({_counts(rows)}) -> {n_todo} to do{grouped} "
        f"[{executor}] in {grid_dir}")
    if dry_run:
      for r in manifest["runs"]:
        st = next(x for x in rows if x["name"] == r["name"])["status"]
        log(f"  {r['name']} [{st}]{'' if r['name'] in names else ' (skip)'}\n"
            f"    train: {r['train_cmdline']}\n    eval:  {r['eval_cmdline']}")
    if not todo:
      log(f"nothing to do: all {len(rows)} runs finished" if all(
          r["status"] == "finished" for r in rows) else "nothing to start now")
      return 0
    if executor == "slurm":
      opts = dataclasses.replace(slurm or SlurmOptions(),
                                 max_running=parallel or (slurm.max_running if slurm else 0))
      return submit_slurm(grid_dir, manifest, todo, opts, dry_run, log)
    if dry_run:
      return 0
    parallel = parallel or (len(devices) if devices else 1)
    return run_local(grid_dir, manifest, compile_order(todo), parallel, devices or [], log)


@contextlib.contextmanager
def _chdir(path: str):
  old = os.getcwd()
  os.chdir(path)
  try:
    yield
  finally:
    os.chdir(old)


def status(grid_dir: str, as_json: bool = False, log=print) -> int:
  grid_dir = os.path.abspath(grid_dir)
  manifest = load_manifest(grid_dir)
  rows = grid_status(grid_dir, manifest)
  with contextlib.suppress(OSError):  # a read-only grid dir (someone else's) still has a status
    update_manifest(grid_dir, lambda m: _snapshot_statuses(m, rows))
  if as_json:
    log(json.dumps(rows, indent=1))
  else:
    log(format_status(manifest, rows, grid_dir))
    jobs = manifest.get("slurm_jobs") or []
    if jobs:
      active = _active_jobs(manifest)
      log("SLURM jobs: " + ", ".join(f"{j['job_id']}{' (active)' if j['job_id'] in active else ''}"
                                      for j in jobs))
  return 0


def cancel(grid_dir: str, log=print) -> int:
  """scancel the grid's queued/running SLURM jobs; SIGTERM a local launcher of this grid."""
  grid_dir = os.path.abspath(grid_dir)
  manifest = load_manifest(grid_dir)
  did = False
  if manifest.get("slurm_jobs"):
    if not shutil.which("scancel"):
      raise GridError("scancel not found on PATH (this grid has SLURM jobs; cancel them where "
                      "SLURM's client tools are installed)")
    if _slurm_tasks(manifest) is None:
      jobs = " ".join(str(j["job_id"]) for j in manifest["slurm_jobs"])
      raise GridError(f"squeue does not answer, so which of this grid's jobs still run is "
                      f"unknown; cancel them by hand: scancel {jobs}")
    active = _active_jobs(manifest)
    for job_id in active:
      r = subprocess.run(["scancel", job_id], capture_output=True, text=True)
      if r.returncode != 0:
        raise GridError(f"scancel {job_id} failed: {(r.stderr or r.stdout).strip()}")
      log(f"cancelled SLURM job {job_id} (running tasks get SIGTERM: they checkpoint and stop)")
      did = True

    def mark(m):
      for job in m.get("slurm_jobs", []):
        if job["job_id"] in active:
          job["cancelled"] = _now()
    if active:
      update_manifest(grid_dir, mark)
  if _local_launcher_alive(manifest):
    os.kill(manifest["local"]["pid"], signal.SIGTERM)
    log(f"stopping the local launcher (pid {manifest['local']['pid']}); its runs checkpoint and "
        f"stop")
    did = True
  if not did:
    log(f"nothing to cancel in {grid_dir}")
  return 0


# ============================================================================ CLI
class _Parser(argparse.ArgumentParser):
  def error(self, message):  # bad usage is a user error: exit 1, like every other one here
    self.print_usage(sys.stderr)
    print(f"error: {message}", file=sys.stderr)
    sys.exit(1)


def _parser() -> argparse.ArgumentParser:
  p = _Parser(prog="python -m launch.grid", description=__doc__.split("\n")[0])
  sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
  lp = sub.add_parser("launch", help="validate, write the manifest, run or submit what is left")
  lp.add_argument("source", help="a grid spec (.json), a dpjax.train flagfile (with --axes), or "
                                 "an existing GRID_DIR")
  lp.add_argument("--grid_dir", default="", help="default: grids/<spec name>")
  lp.add_argument("--axes", default=None, help="'n_obs=1,2 x n_action=4,8 + horizon=8,16'")
  lp.add_argument("--executor", default="local", choices=["local", "slurm"])
  lp.add_argument("--parallel", type=int, default=0,
                  help="local: tasks at once (default 1, or one per --devices); slurm: the %%M "
                       "of --array (tasks running at once)")
  lp.add_argument("--devices", default="", help="local: GPU ids to assign round-robin, e.g. 0,1")
  lp.add_argument("--dry_run", action="store_true", help="validate and print; write nothing")
  lp.add_argument("--force", action="store_true", help="adopt a changed spec in an existing dir")
  lp.add_argument("--skip_invalid", action="store_true",
                  help="leave out combinations the trainer would reject instead of stopping")
  lp.add_argument("--compile_cache", default="",
                  help="JAX compilation cache dir (default GRID_DIR/jax_cache; 'none': off)")
  lp.add_argument("--python", default="", help="interpreter for the tasks (default: this one)")
  lp.add_argument("--vmap_seeds", action="store_true",
                  help="train each setting's seeds as one vmapped program (the spec's "
                       "vmap_seeds; needs a seed axis)")
  lp.add_argument("--vmap_lrs", action="store_true",
                  help="train each setting's learning rates as one vmapped program (the spec's "
                       "vmap_lrs; needs an lr axis)")
  for name, kind in (("partition", str), ("time", str), ("gres", str), ("cpus_per_task", int),
                     ("mem", str), ("sbatch_args", str)):
    lp.add_argument(f"--{name}", type=kind, default=kind(), help=f"slurm: sbatch --{name}")
  sp = sub.add_parser("status", help="a table of the runs and their status")
  sp.add_argument("grid_dir")
  sp.add_argument("--json", action="store_true", help="print the rows as JSON")
  cp = sub.add_parser("cancel", help="scancel the grid's SLURM jobs / stop its local launcher")
  cp.add_argument("grid_dir")
  tp = sub.add_parser("run-task", help="(executors) train + evaluate one run")
  tp.add_argument("grid_dir")
  tp.add_argument("index", type=int)
  return p


def _jax_on_cpu():
  """The launcher builds policies only to validate them: its JAX must not take the GPUs (and
  their memory) that its tasks are about to use."""
  try:
    import jax
    jax.config.update("jax_platforms", "cpu")
  except Exception:  # no JAX here: the checks will say so
    pass


def main(argv: list[str] | None = None) -> int:
  args = _parser().parse_args(argv)
  try:
    if args.command == "launch":
      _jax_on_cpu()
      if args.parallel < 0:
        raise GridError("--parallel must be >= 0")
      devices = [d.strip() for d in args.devices.split(",") if d.strip()]
      opts = SlurmOptions(partition=args.partition, time=args.time, gres=args.gres,
                          cpus_per_task=args.cpus_per_task, mem=args.mem,
                          sbatch_args=args.sbatch_args)
      return launch(args.source, args.grid_dir or None, args.axes, args.executor, args.parallel,
                    devices, args.dry_run, args.force, args.skip_invalid, args.compile_cache,
                    args.python or None, opts, args.vmap_seeds, args.vmap_lrs)
    if args.command == "status":
      return status(args.grid_dir, args.json)
    if args.command == "cancel":
      return cancel(args.grid_dir)
    return run_task(args.grid_dir, args.index)
  except GridError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1


if __name__ == "__main__":
  sys.exit(main())
