"""One entry point for every dataset format dpjax reads and writes.

``open_dataset`` is what training, evaluation and the data tools call: it recognises a dpjax
episode store (``meta.json`` + ``data.npz``), a LeRobot dataset (``meta/info.json``; v3.0 and
v2.1), a diffusion_policy zarr replay buffer (``*.zarr`` directory or ``*.zarr.zip``) and a
robomimic HDF5 file (``low_dim.hdf5``, ``image.hdf5``), so a user points ``--dataset`` at
whatever they have. The readers of the other formats import their optional packages (pyarrow,
PyAV, zarr, h5py) only when used.
"""

from __future__ import annotations

import os
from typing import Mapping

from dpjax.data.episodes import META_FILE, DatasetError, EpisodeStore
from dpjax.data.episodes import load as load_native
from dpjax.data.episodes import save as save_native

FORMATS = ("dpjax", "lerobot", "zarr", "robomimic")


def detect_format(path: str | os.PathLike) -> str:
    """The format of the dataset at ``path``; a clear error when it is none of FORMATS."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no dataset at {path}")
    if os.path.isdir(path) and os.path.exists(os.path.join(path, META_FILE)):
        return "dpjax"
    if os.path.isdir(path) and os.path.exists(os.path.join(path, "meta", "info.json")):
        return "lerobot"
    from dpjax.data import robomimic, zarr_io
    if zarr_io.is_zarr(path):
        return "zarr"
    if robomimic.is_robomimic(path):
        return "robomimic"
    raise DatasetError(f"{path} is not a dataset dpjax can read: expected a dpjax episode store "
                       f"({META_FILE}), a LeRobot dataset (meta/info.json), a zarr replay "
                       f"buffer (.zgroup, or a .zarr.zip file) or a robomimic HDF5 file")


def parse_key_map(spec: str | Mapping[str, str] | None) -> dict[str, str] | None:
    """``"observation.state=obs/agent_pos,action=action"`` -> dict (source key -> dpjax key)."""
    if spec is None or isinstance(spec, Mapping):
        return dict(spec) if spec else None
    out = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        src, sep, dst = item.partition("=")
        if not sep or not src or not dst:
            raise ValueError(f"bad key mapping {item!r}: use SOURCE=DPJAX_KEY, e.g. "
                             f"observation.environment_state=obs/keypoints")
        if src in out:
            raise ValueError(f"key mapping names {src!r} twice")
        out[src] = dst
    if len(set(out.values())) != len(out):
        raise ValueError(f"key mapping {spec!r} maps two sources to one dpjax key")
    return out or None


def open_dataset(path: str | os.PathLike, key_map: str | Mapping[str, str] | None = None,
                 fmt: str = "auto", filter_key: str | None = None) -> EpisodeStore:
    """Reads a dataset of any supported format into an :class:`EpisodeStore`.

    ``key_map`` renames and selects the source's keys (LeRobot features, zarr arrays, robomimic
    datasets); a dpjax store already uses dpjax keys, so it applies a rename only.
    ``filter_key`` reads a robomimic file's subset ``mask/<filter_key>``; the other formats have
    no filter keys and refuse one.
    """
    fmt = detect_format(path) if fmt == "auto" else fmt
    key_map = parse_key_map(key_map)
    if filter_key and fmt != "robomimic":
        raise DatasetError(f"{path} is a {fmt} dataset; filter keys (mask/<name>) are robomimic "
                           f"HDF5's, so the filter key {filter_key!r} does not apply")
    if fmt == "robomimic":
        from dpjax.data import robomimic
        return robomimic.load_robomimic(path, key_map=key_map, filter_key=filter_key or None)
    if fmt == "dpjax":
        store = load_native(path)
        if key_map:
            missing = sorted(set(key_map) - set(store.data))
            if missing:
                raise DatasetError(f"{path}: keys {missing} not in the dataset; it has "
                                   f"{sorted(store.data)}")
            store = EpisodeStore(data={key_map.get(k, k): v for k, v in store.data.items()},
                                 episode_ends=store.episode_ends, meta=store.meta)
        return store
    if fmt == "lerobot":
        from dpjax.data import lerobot
        return lerobot.load_lerobot(path, key_map=key_map)
    if fmt == "zarr":
        from dpjax.data import zarr_io
        return zarr_io.load_zarr(path, key_map=key_map)
    raise ValueError(f"unknown dataset format {fmt!r}; choose one of {FORMATS}")


def save_dataset(store: EpisodeStore, path: str | os.PathLike, fmt: str = "dpjax",
                 overwrite: bool = False, **kw) -> None:
    """Writes ``store`` in ``fmt``; every writer is atomic and refuses to overwrite by default."""
    if fmt == "dpjax":
        save_native(store, path, overwrite=overwrite)
    elif fmt == "lerobot":
        from dpjax.data import lerobot
        lerobot.save_lerobot(store, path, overwrite=overwrite, **kw)
    elif fmt == "zarr":
        from dpjax.data import zarr_io
        zarr_io.save_zarr(store, path, overwrite=overwrite, **kw)
    elif fmt == "robomimic":
        from dpjax.data import robomimic
        robomimic.save_robomimic(store, path, overwrite=overwrite, **kw)
    else:
        raise ValueError(f"unknown dataset format {fmt!r}; choose one of {FORMATS}")
