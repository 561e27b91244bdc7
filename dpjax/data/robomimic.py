"""robomimic HDF5 datasets <-> EpisodeStore.

robomimic's datasets (Lift, Can, Square, Transport, Tool Hang; the ``low_dim.hdf5`` and
``image.hdf5`` files diffusion_policy trains its robomimic tasks on) keep one group per
demonstration::

    data/                      attrs: total (frames), env_args (JSON string)
      demo_0/                  attrs: num_samples (frames), model_file (MJCF)
        actions    [T, A]      the demonstrator's actions
        obs/<key>  [T, ...]    e.g. object, robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos,
                               agentview_image (uint8 [T, 84, 84, 3])
        next_obs/<key>         obs shifted by one step (not read by default)
        states     [T, S]      flattened MuJoCo states; rewards [T], dones [T]
    mask/<filter key>          names of the demos in a subset (train, valid, 20_percent, ...)

Demos are ordered by their number (demo_2 before demo_10), as robomimic orders them.

Key naming: ``actions`` -> ``action``; ``obs/<key>`` -> ``obs/<key>``, except robomimic's camera
frames ``obs/<camera>_image`` -> ``obs/image_<camera>`` (the names dpjax's image encoder takes:
``--obs_keys=image_agentview``); ``states`` -> ``sim_state`` (robosuite's simulator state, not a
dpjax env's ``state``); ``rewards`` -> ``reward``, ``dones`` -> ``done``; any other dataset of a
demo keeps its path. ``key_map`` (robomimic path -> dpjax key, e.g. ``obs/object=obs/object``)
selects and renames instead. Low-dimensional keys listed together in ``--obs_keys`` are
concatenated in that order, as diffusion_policy concatenates robomimic's
``[object, robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos]``.

``filter_key`` reads only the demos of ``mask/<filter_key>`` (robomimic's ``--filter_key``, e.g.
``better`` of the multi-human datasets). The file's filter keys, ``env_args`` and demo names go
into the store's meta (``meta['robomimic']``, ``meta['per_episode']['demo']``), and robosuite's
``control_freq`` into ``meta['fps']``.

``save_robomimic`` writes the same layout (one group per episode, dpjax keys mapped the inverse
way), so dpjax's MJX demonstrations can be read by robomimic-format tools; each dataset keeps its
dpjax key in an attribute and the store's meta is kept in ``data``'s attributes, so reading the
file back gives the same store bit for bit. h5py is an optional extra:
``pip install 'dpjax[robomimic]'``.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from typing import Any, Mapping

import numpy as np

from dpjax.data.episodes import PER_EPISODE_KEY, DatasetError, EpisodeStore, validate
from dpjax.media import MissingDependencyError

META_ATTR = "dpjax_meta"     # the store's meta, JSON, on data/ (files dpjax wrote)
KEY_ATTR = "dpjax_key"       # a dataset's dpjax key (files dpjax wrote)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
SUFFIXES = (".hdf5", ".h5")
_DEMO = re.compile(r"demo_(\d+)$")
# robomimic dataset name <-> dpjax key, for the per-frame arrays of a demo outside obs/
_RENAMES = {"actions": "action", "states": "sim_state", "rewards": "reward", "dones": "done"}
_UNRENAMES = {v: k for k, v in _RENAMES.items()}
_IMAGE_SUFFIX = "_image"
_SKIPPED_GROUPS = ("next_obs",)  # read only when key_map names them


def _h5py():
    try:
        import h5py
    except ImportError as e:
        raise MissingDependencyError("reading or writing robomimic HDF5 datasets needs h5py: "
                                     "pip install 'dpjax[robomimic]'") from e
    return h5py


def is_robomimic(path: str | os.PathLike) -> bool:
    """An HDF5 file (by its signature, or a .hdf5/.h5 name): the format robomimic keeps."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        return False
    if path.lower().endswith(SUFFIXES):
        return True
    try:
        with open(path, "rb") as f:
            return f.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE
    except OSError:
        return False


def path_to_key(path: str) -> str:
    """The default dpjax key of a dataset at ``path`` inside a demo group (module doc)."""
    if path in _RENAMES:
        return _RENAMES[path]
    if path.startswith("obs/") and path.endswith(_IMAGE_SUFFIX) and len(path) > 4 + len(_IMAGE_SUFFIX):
        return "obs/image_" + path[4:-len(_IMAGE_SUFFIX)]
    return path


def key_to_path(key: str) -> str:
    """The robomimic path of dpjax key ``key``; the inverse of ``path_to_key`` for dpjax's keys."""
    if key in _UNRENAMES:
        return _UNRENAMES[key]
    if key.startswith("obs/image_") and len(key) > len("obs/image_"):
        return "obs/" + key[len("obs/image_"):] + _IMAGE_SUFFIX
    return key


def _demo_names(group, where: str) -> list[str]:
    numbered = []
    for name in group.keys():
        m = _DEMO.match(name)
        if m:
            numbered.append((int(m.group(1)), name))
    if not numbered:
        raise DatasetError(f"{where}: data/ holds no demo_<n> groups (found {sorted(group.keys())[:8]})")
    return [name for _, name in sorted(numbered)]


def _datasets(h5py, group, prefix: str = "") -> dict[str, Any]:
    """path -> h5py.Dataset of everything under ``group`` (nested groups joined by '/')."""
    out = {}
    for name, item in group.items():
        if isinstance(item, h5py.Dataset):
            out[prefix + name] = item
        elif isinstance(item, h5py.Group):
            out.update(_datasets(h5py, item, prefix + name + "/"))
    return out


def _filter_keys(h5py, f) -> dict[str, list[str]]:
    """mask/<name> -> the demo names it lists (robomimic stores them as byte strings)."""
    if "mask" not in f or not isinstance(f["mask"], h5py.Group):
        return {}
    out = {}
    for name, ds in f["mask"].items():
        if isinstance(ds, h5py.Dataset):
            out[name] = [n.decode() if isinstance(n, bytes) else str(n)
                         for n in np.asarray(ds[()]).ravel()]
    return out


def _json_attr(value: Any, where: str) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if isinstance(value, str):
        try:
            return json.loads(value)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{where} is not valid JSON ({e})") from e
    return value


def load_robomimic(path: str | os.PathLike, key_map: Mapping[str, str] | None = None,
                   filter_key: str | None = None) -> EpisodeStore:
    """Reads a robomimic HDF5 file; ``key_map`` (robomimic path -> dpjax key) selects and renames
    the datasets read, ``filter_key`` the demos (``mask/<filter_key>``)."""
    h5py = _h5py()
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no robomimic dataset at {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file ({e})") from e
    with f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise DatasetError(f"{path}: a robomimic dataset needs a data/ group, found "
                               f"{sorted(f.keys())}")
        data_group = f["data"]
        names = all_names = _demo_names(data_group, path)
        masks = _filter_keys(h5py, f)
        if filter_key:
            if filter_key not in masks:
                raise DatasetError(f"{path}: no filter key {filter_key!r} (mask/{filter_key}); the "
                                   f"file has {sorted(masks) or 'none'}")
            wanted = set(masks[filter_key])
            unknown = sorted(wanted - set(names))
            if unknown:
                raise DatasetError(f"{path}: mask/{filter_key} names demos not in data/: {unknown[:5]}")
            names = [n for n in names if n in wanted]
            if not names:
                raise DatasetError(f"{path}: mask/{filter_key} is empty")
        saved = data_group.attrs.get(META_ATTR)
        written_by_dpjax = saved is not None and not key_map
        chunks: dict[str, list[np.ndarray]] = {}
        lengths = []
        expected = None  # the dpjax keys of the first demo: every demo must hold the same
        for name in names:
            where = f"{path}: data/{name}"
            found = _datasets(h5py, data_group[name])
            if key_map:
                missing = sorted(set(key_map) - set(found))
                if missing:
                    raise DatasetError(f"{where}: has no {missing}; it has {sorted(found)}")
                plan = dict(key_map)
            else:
                if "actions" not in found:
                    raise DatasetError(f"{where}: has no actions; it has {sorted(found)}")
                plan = {}
                for src, ds in found.items():
                    if src.split("/")[0] in _SKIPPED_GROUPS:
                        continue
                    plan[src] = (ds.attrs[KEY_ATTR] if written_by_dpjax and KEY_ATTR in ds.attrs
                                 else path_to_key(src))
            n = None
            for src, key in plan.items():
                arr = np.asarray(found[src][()])
                if arr.ndim == 0:
                    raise DatasetError(f"{where}/{src} is a scalar, not per-frame data")
                if n is None:
                    n = arr.shape[0]
                elif arr.shape[0] != n:
                    raise DatasetError(f"{where}: {src} has {arr.shape[0]} frames but "
                                       f"{next(iter(plan))} has {n}")
                chunks.setdefault(key, []).append(arr)
            keys = set(plan.values())
            if expected is None:
                expected = keys
            elif keys != expected:
                raise DatasetError(f"{where}: holds {sorted(keys ^ expected)} where the first demo "
                                   f"({names[0]}) does not, or lacks them where it does")
            if n == 0:
                raise DatasetError(f"{where}: has no frames")
            declared = data_group[name].attrs.get("num_samples")
            if declared is not None and int(declared) != n:
                raise DatasetError(f"{where}: num_samples is {int(declared)} but it holds {n} frames")
            lengths.append(n)
        data = {}
        for key, parts in chunks.items():
            shapes = {p.shape[1:] for p in parts}
            if len(shapes) > 1:
                raise DatasetError(f"{path}: {key} changes shape between demos: {sorted(shapes)}")
            data[key] = np.concatenate(parts, 0)
        if written_by_dpjax:
            meta = _json_attr(saved, f"{path}: data/ attribute {META_ATTR}")
            if filter_key and isinstance(meta.get(PER_EPISODE_KEY), dict):
                # dpjax writes episode i as demo_i: keep the per-episode lists of the subset
                kept = [all_names.index(n) for n in names]
                meta[PER_EPISODE_KEY] = {k: [v[i] for i in kept]
                                         for k, v in meta[PER_EPISODE_KEY].items()}
        else:
            env_args = data_group.attrs.get("env_args")
            meta = {
                "source": {"format": "robomimic", "path": os.path.abspath(path)},
                "robomimic": {
                    "env_args": (_json_attr(env_args, f"{path}: data/ attribute env_args")
                                 if env_args is not None else None),
                    "filter_keys": {k: len(v) for k, v in masks.items()},
                    "filter_key": filter_key or None,
                },
                PER_EPISODE_KEY: {"demo": names},
            }
            # robosuite's control rate, so that jerk and the LeRobot export are per second
            args = meta["robomimic"]["env_args"]
            kwargs = args.get("env_kwargs") if isinstance(args, dict) else None
            if isinstance(kwargs, dict) and isinstance(kwargs.get("control_freq"), (int, float)):
                meta["fps"] = float(kwargs["control_freq"])
    store = EpisodeStore(data=data, episode_ends=np.cumsum(lengths).astype(np.int64), meta=meta)
    validate(store, where=path)
    return store


def save_robomimic(store: EpisodeStore, path: str | os.PathLike, overwrite: bool = False) -> None:
    """Writes ``store`` as a robomimic HDF5 file (one ``data/demo_<i>`` per episode), atomically:
    into a temporary sibling that replaces ``path`` only once complete."""
    h5py = _h5py()
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists (--overwrite, or overwrite=True, replaces it)")
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a directory; a robomimic dataset is one .hdf5 file")
    validate(store, where="save_robomimic")
    paths = {key: key_to_path(key) for key in store.data}
    if len(set(paths.values())) != len(paths):
        raise DatasetError(f"save_robomimic: keys {sorted(paths)} map onto one robomimic path twice")
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".hdf5", dir=parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("data")
            starts = store.episode_starts()
            for i, (s, e) in enumerate(zip(starts, store.episode_ends)):
                demo = g.create_group(f"demo_{i}")
                demo.attrs["num_samples"] = int(e - s)
                for key, arr in store.data.items():
                    ds = demo.create_dataset(paths[key], data=arr[int(s):int(e)])
                    ds.attrs[KEY_ATTR] = key
            g.attrs["total"] = int(store.n_frames)
            # robomimic's env_args when the data came from robomimic; else what dpjax knows
            source = store.meta.get("robomimic")
            env_args = source.get("env_args") if isinstance(source, dict) else None
            if env_args is None:
                env_args = {"env_name": store.meta.get("env", ""), "type": "dpjax",
                            "env_kwargs": store.meta.get("env_config", {})}
            g.attrs["env_args"] = json.dumps(env_args)
            g.attrs[META_ATTR] = json.dumps(store.meta, allow_nan=False)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
