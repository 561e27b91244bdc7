"""diffusion_policy replay buffers (zarr) <-> EpisodeStore.

The reference ``ReplayBuffer`` keeps one zarr group ``data/`` with an array per key, whose leading
axis runs over all frames of all episodes, and ``meta/episode_ends`` (exclusive cumulative ends):
the same flat layout as :class:`EpisodeStore`, so conversion is a copy. Both directory stores
(``*.zarr``) and zip stores (``*.zarr.zip``, as the reference datasets are downloaded) are read.

Writing uses the zarr v2 on-disk format, which zarr-python 2 (the reference's dependency) and 3
both read. dpjax keys with ``/`` (``obs/state``) become nested groups (``data/obs/state``), and
the dataset's meta is kept in the root attributes under ``dpjax_meta`` so that a round trip is
exact. zarr is an optional extra: ``pip install 'dpjax[zarr]'``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from typing import Any, Mapping

import numpy as np

from dpjax.data.episodes import (DatasetError, EpisodeStore, check_episode_ends, fsync_tree,
                                 install_dir, validate)

META_ATTR = "dpjax_meta"


def _zarr():
    try:
        import zarr
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError("reading or writing zarr replay buffers needs zarr: "
                          "pip install 'dpjax[zarr]'") from e
    return zarr


def is_zarr(path: str | os.PathLike) -> bool:
    """A replay buffer: a ``.zarr.zip`` file, or a directory holding a zarr group."""
    path = os.fspath(path)
    if os.path.isfile(path):
        return path.endswith(".zip")
    return any(os.path.exists(os.path.join(path, f)) for f in (".zgroup", "zarr.json"))


def _open(path: str):
    zarr = _zarr()
    if os.path.isfile(path):
        store = zarr.storage.ZipStore(path, mode="r")
        return zarr.open_group(store, mode="r"), store
    return zarr.open_group(path, mode="r"), None


def _arrays(group, prefix: str = "") -> dict[str, Any]:
    out = {}
    for name, arr in group.arrays():
        out[prefix + name] = arr
    for name, sub in group.groups():
        out.update(_arrays(sub, prefix + name + "/"))
    return out


def load_zarr(path: str | os.PathLike, key_map: Mapping[str, str] | None = None) -> EpisodeStore:
    """Reads a replay buffer; ``key_map`` (zarr key -> dpjax key) renames and selects keys.

    Without ``key_map`` every array under ``data/`` keeps its name (nested groups joined by
    ``/``). The reference Push-T buffer, for instance, holds ``action``, ``state``, ``keypoint``,
    ``img`` and ``n_contacts``.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no replay buffer at {path}")
    try:
        root, store = _open(path)
    except Exception as e:  # zarr raises several types for unreadable stores
        raise DatasetError(f"{path}: not a readable zarr replay buffer ({e})") from e
    try:
        if "data" not in root or "meta" not in root:
            raise DatasetError(f"{path}: a replay buffer needs groups data/ and meta/, found "
                               f"{sorted(root.keys())}")
        meta_group = root["meta"]
        if "episode_ends" not in meta_group:
            raise DatasetError(f"{path}: meta/episode_ends is missing")
        ends = check_episode_ends(np.asarray(meta_group["episode_ends"][:]),
                                  where=f"{path}: meta/episode_ends")
        arrays = _arrays(root["data"])
        if not arrays:
            raise DatasetError(f"{path}: data/ holds no arrays")
        attrs = dict(root.attrs)
        saved = attrs.get(META_ATTR)
        if key_map:
            missing = sorted(set(key_map) - set(arrays))
            if missing:
                raise DatasetError(f"{path}: keys {missing} not in data/; it has {sorted(arrays)}")
            arrays = {key_map[k]: arrays[k] for k in key_map}
        data = {}
        for key, arr in arrays.items():
            if arr.shape[0] < ends[-1]:
                raise DatasetError(f"{path}: data/{key} has {arr.shape[0]} frames but "
                                   f"meta/episode_ends ends at {int(ends[-1])}")
            # The reference buffer may hold frames past the last episode end (a preallocated
            # tail); they belong to no episode.
            data[key] = np.asarray(arr[: int(ends[-1])])
        if saved is not None and not key_map:
            meta = dict(saved)
        else:
            meta = {k: v for k, v in attrs.items() if k != META_ATTR}
            meta["source"] = {"format": "zarr", "path": os.path.abspath(path)}
    finally:
        if store is not None:
            store.close()
    out = EpisodeStore(data=data, episode_ends=ends, meta=meta)
    validate(out, where=path)
    return out


def save_zarr(store: EpisodeStore, path: str | os.PathLike, overwrite: bool = False,
              chunk_frames: int = 10_000) -> None:
    """Writes ``store`` as a replay-buffer directory (zarr v2 format), atomically."""
    zarr = _zarr()
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists (--overwrite, or overwrite=True, replaces it)")
    validate(store, where="save_zarr")
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-", dir=parent)
    try:
        root = zarr.open_group(os.path.join(tmp, "buffer"), mode="w", zarr_format=2)
        data = root.require_group("data")
        for key, arr in store.data.items():
            *groups, name = key.split("/")
            g = data
            for part in groups:
                g = g.require_group(part)
            chunks = (min(chunk_frames, arr.shape[0]),) + arr.shape[1:]
            g.create_array(name, shape=arr.shape, dtype=arr.dtype, chunks=chunks)[...] = arr
        root.require_group("meta").create_array(
            "episode_ends", data=np.asarray(store.episode_ends, np.int64))
        root.attrs[META_ATTR] = store.meta
        fsync_tree(os.path.join(tmp, "buffer"))
        install_dir(os.path.join(tmp, "buffer"), path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
