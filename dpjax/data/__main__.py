"""Dataset tools: inspect, filter and convert demonstration datasets.

  python -m dpjax.data inspect DATASET [--plots=DIR] [--json=FILE] [--ref=DATASET]
  python -m dpjax.data filter DATASET --out=DIR [--max_jerk_percentile=90] [--drop_outliers]
  python -m dpjax.data convert SRC DST --to=FORMAT [--keys=SRC=DST,...] [--action_rotation_6d=3]

FORMAT is dpjax, lerobot, zarr or robomimic.

DATASET may be a dpjax episode store, a LeRobot dataset (v3.0 or v2.1), a diffusion_policy
zarr replay buffer or a robomimic HDF5 file; ``--keys`` renames the source's keys (LeRobot
features, zarr arrays, robomimic datasets) to dpjax keys, e.g.
``--keys=observation.environment_state=obs/keypoints,action=action``; ``--filter_key`` reads a
robomimic subset (``mask/<name>``, e.g. ``--filter_key=better``); ``--action_rotation_6d``
turns axis-angle rotations in the actions into 6-D ones (dpjax/data/rotation.py).
Nothing is ever written over an existing dataset unless ``--overwrite`` is given.
"""

from __future__ import annotations

import json
import os

from absl import app, flags

COMMANDS = ("inspect", "filter", "convert")

if __name__ == "__main__":
  flags.DEFINE_string("keys", "", "rename/select source keys: SRC=DPJAX_KEY,...")
  flags.DEFINE_string("filter_key", "", "robomimic HDF5: read the demos of mask/<filter_key>")
  flags.DEFINE_string("action_key", "action",
                      "the action key (inspect, filter, convert --action_rotation_6d)")
  flags.DEFINE_string("ref", "", "inspect: take normalisation limits from this dataset instead")
  flags.DEFINE_string("plots", "", "inspect: write PNG plots into this directory")
  flags.DEFINE_string("json", "", "inspect: also write the report as JSON here")
  flags.DEFINE_integer("max_modes", 0, "inspect: most strategy modes to consider (0 = default)")
  flags.DEFINE_float("max_jerk_percentile", 90.0,
                     "filter: drop episodes whose jerk is above this percentile")
  flags.DEFINE_bool("drop_outliers", False, "filter: also drop outlier episodes")
  flags.DEFINE_bool("drop_inconsistent", False, "filter: also drop unit/frame mix-ups")
  flags.DEFINE_string("out", "", "filter: output dataset directory")
  flags.DEFINE_enum("to", "dpjax", ["dpjax", "lerobot", "zarr", "robomimic"],
                    "convert: output format")
  flags.DEFINE_float("fps", 0.0, "convert to lerobot: frame rate (default: the dataset's)")
  flags.DEFINE_string("task", "", "convert to lerobot: the task string of every episode")
  flags.DEFINE_string("robot_type", "unknown", "convert to lerobot: robot_type in info.json")
  flags.DEFINE_list("action_rotation_6d", [], "convert: replace the axis-angle triples of the "
                    "action starting at these dims with 6-D rotations (robomimic abs actions: 3)")
  flags.DEFINE_bool("overwrite", False, "replace an existing output dataset (or inspect's --json)")

FLAGS = flags.FLAGS


def _usage(msg: str):
  """The command lines, then the error on the last line; exit status 1 (no flag dump)."""
  import sys
  lines = [l for l in __doc__.splitlines() if l.strip().startswith("python -m dpjax.data")]
  sys.stderr.write("usage:\n" + "\n".join(lines) + f"\nerror: {msg}\n")
  sys.exit(1)


def _inside(path: str, directory: str) -> bool:
  path, directory = os.path.realpath(path), os.path.realpath(directory)
  return os.path.commonpath([path, directory]) == directory


def _check_report_paths(datasets: list[str]):
  """inspect's --json and --plots, checked before the inspection: never inside a dataset it
  reads, and the JSON never over an existing file unless --overwrite."""
  from dpjax import cli
  for flag, path in (("--json", FLAGS.json), ("--plots", FLAGS.plots)):
    for d in datasets:
      if path and _inside(path, d):
        raise ValueError(f"{flag}={path} is inside the dataset {d}; write reports elsewhere")
  if FLAGS.json:
    if os.path.isdir(FLAGS.json):
      raise ValueError(f"--json={FLAGS.json} is a directory; name a file")
    if os.path.exists(FLAGS.json) and not FLAGS.overwrite:
      raise ValueError(f"--json={FLAGS.json} exists; pass --overwrite to replace it")
  if FLAGS.plots:
    cli.ensure_dir(FLAGS.plots, "--plots")


def _inspect(dataset: str):
  from dpjax.data import formats, quality
  _check_report_paths([dataset] + ([FLAGS.ref] if FLAGS.ref else []))
  store = formats.open_dataset(dataset, key_map=FLAGS.keys or None,
                                 filter_key=FLAGS.filter_key or None)
  ref = formats.open_dataset(FLAGS.ref) if FLAGS.ref else None
  report = quality.inspect(store, action_key=FLAGS.action_key, ref_store=ref,
                           max_jerk_percentile=FLAGS.max_jerk_percentile,
                           n_modes=FLAGS.max_modes or None)
  print(report.to_markdown())
  if FLAGS.json:
    with open(FLAGS.json, "w") as f:
      json.dump(report.to_json(), f, indent=1)
    print(f"wrote {FLAGS.json}")
  if FLAGS.plots:
    for p in quality.plot_report(store, report, FLAGS.plots):
      print(f"wrote {p}")


def _filter(dataset: str):
  from dpjax.data import formats, quality
  if not FLAGS.out:
    _usage("filter needs --out=DIR")
  if os.path.exists(FLAGS.out) and not FLAGS.overwrite:
    raise FileExistsError(f"{FLAGS.out} exists; pass --overwrite to replace it")
  store = formats.open_dataset(dataset, key_map=FLAGS.keys or None,
                                 filter_key=FLAGS.filter_key or None)
  kept, summary = quality.filter_episodes(store, max_jerk_percentile=FLAGS.max_jerk_percentile,
                                          drop_outliers=FLAGS.drop_outliers,
                                          drop_inconsistent=FLAGS.drop_inconsistent)
  formats.save_dataset(kept, FLAGS.out, overwrite=FLAGS.overwrite)
  print(json.dumps(summary, indent=1))
  print(f"kept {kept.n_episodes} of {store.n_episodes} episodes -> {FLAGS.out}")


def _convert(src: str, dst: str):
  from dpjax.data import formats
  starts = []
  for s in FLAGS.action_rotation_6d:
    try:
      starts.append(int(s))
    except ValueError:
      raise ValueError(f"--action_rotation_6d={','.join(FLAGS.action_rotation_6d)}: {s!r} is not "
                       f"an action dimension") from None
  store = formats.open_dataset(src, key_map=FLAGS.keys or None,
                               filter_key=FLAGS.filter_key or None)
  if starts:
    from dpjax.data import rotation
    store = rotation.convert_store(store, starts, FLAGS.action_key)
  kw = {}
  if FLAGS.to == "lerobot":
    kw = dict(fps=FLAGS.fps or None, task=FLAGS.task, robot_type=FLAGS.robot_type)
  formats.save_dataset(store, dst, fmt=FLAGS.to, overwrite=FLAGS.overwrite, **kw)
  print(f"wrote {store.n_episodes} episodes ({store.n_frames} frames, keys "
        f"{sorted(store.data)}) as {FLAGS.to} to {dst}")


def main(argv):
  args = argv[1:]
  if not args:
    _usage(f"give a command: {', '.join(COMMANDS)}")
  if args[0] not in COMMANDS:
    _usage(f"unknown command {args[0]!r}; the commands are {', '.join(COMMANDS)}")
  cmd, rest = args[0], args[1:]
  want = ["SRC", "DST"] if cmd == "convert" else ["DATASET"]
  if len(rest) != len(want):
    _usage(f"{cmd} takes {' '.join(want)}, got {len(rest)} path argument(s)"
           + (f": {' '.join(rest)}" if rest else ""))
  from dpjax import cli
  from dpjax.config import quiet_libraries
  quiet_libraries()
  cli.exit_on_user_error({"inspect": _inspect, "filter": _filter, "convert": _convert}[cmd], *rest)


if __name__ == "__main__":
  from dpjax import cli as _cli
  _cli.run(main)
