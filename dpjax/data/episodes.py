"""Episode store: flat per-frame arrays plus exclusive cumulative episode ends.

The layout follows the reference ReplayBuffer: every key holds one array whose
leading axis runs over all frames of all episodes back to back, and
``episode_ends[i]`` is the (exclusive) end frame of episode ``i``. Keeping the
data flat lets the whole dataset be moved to the accelerator as a handful of
arrays and windows be gathered by integer indexing inside jitted code.

On disk a dataset is a directory holding ``meta.json`` (format, version, key
dtypes/shapes, counts, user meta) and ``data.npz`` (plain ``np.savez``, never
pickled). Saving goes through a temporary sibling directory that is renamed
into place, so a crash never leaves a half-written dataset behind.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import zipfile
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

FORMAT_NAME = "dpjax.episodes"
FORMAT_VERSION = 1
KNOWN_VERSIONS = (1,)
META_FILE = "meta.json"
DATA_FILE = "data.npz"
# Reserved user-meta key: dict of per-episode lists, kept in step by select().
PER_EPISODE_KEY = "per_episode"

# Names inside data.npz; the prefix keeps user keys from colliding with ours.
_ENDS_NAME = "episode_ends"
_DATA_PREFIX = "data/"


class DatasetError(ValueError):
    """Raised for malformed, inconsistent or corrupt demonstration data."""


def _episode_of_frame(episode_ends: np.ndarray, frame: int) -> tuple[int, int]:
    """Maps a flat frame index to (episode index, frame within episode)."""
    ep = int(np.searchsorted(episode_ends, frame, side="right"))
    start = 0 if ep == 0 else int(episode_ends[ep - 1])
    return ep, frame - start


def check_episode_ends(episode_ends: Any, where: str = "episode_ends") -> np.ndarray:
    """Returns ``episode_ends`` as int64 after checking it is a valid layout.

    Valid means: 1-D, integer, non-empty, every entry positive and strictly
    increasing (so every episode has at least one frame).
    """
    ends = np.asarray(episode_ends)
    if ends.ndim != 1:
        raise DatasetError(f"{where}: must be 1-D, got shape {ends.shape}")
    if ends.size == 0:
        raise DatasetError(f"{where}: no episodes (empty episode_ends)")
    if not np.issubdtype(ends.dtype, np.integer):
        raise DatasetError(f"{where}: must be integer, got dtype {ends.dtype}")
    ends = ends.astype(np.int64)
    if ends[0] <= 0:
        raise DatasetError(f"{where}: episode 0 has length {ends[0]} (must be > 0)")
    lengths = np.diff(ends)
    bad = np.nonzero(lengths <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise DatasetError(
            f"{where}: not strictly increasing; episode {i} has length "
            f"{int(lengths[i - 1])} (ends {int(ends[i - 1])} -> {int(ends[i])})"
        )
    return ends


def _check_json_meta(meta: Any, n_episodes: int, where: str) -> None:
    if not isinstance(meta, dict):
        raise DatasetError(f"{where}: meta must be a dict, got {type(meta).__name__}")
    try:
        json.dumps(meta, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{where}: meta is not JSON-serialisable: {e}") from e
    per_ep = meta.get(PER_EPISODE_KEY)
    if per_ep is None:
        return
    if not isinstance(per_ep, dict):
        raise DatasetError(f"{where}: meta['{PER_EPISODE_KEY}'] must be a dict of lists")
    for name, values in per_ep.items():
        if not isinstance(values, list) or len(values) != n_episodes:
            got = len(values) if isinstance(values, list) else type(values).__name__
            raise DatasetError(
                f"{where}: meta['{PER_EPISODE_KEY}']['{name}'] must be a list with "
                f"one entry per episode ({n_episodes}), got {got}"
            )


def _check_finite(key: str, arr: np.ndarray, episode_ends: np.ndarray, where: str) -> None:
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.complexfloating)):
        return
    ok = np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    if ok.all():
        return
    frame = int(np.argmin(ok))
    ep, t = _episode_of_frame(episode_ends, frame)
    bad = arr[frame].reshape(-1)
    value = bad[~np.isfinite(bad)][0]
    raise DatasetError(
        f"{where}: key '{key}' has non-finite value {value} in episode {ep} at "
        f"frame {t} (flat frame {frame})"
    )


@dataclasses.dataclass
class EpisodeStore:
    """Host-side (numpy) demonstration dataset.

    Attributes:
      data: key -> array with leading axis over all frames, ``N`` rows.
      episode_ends: int64 ``[E]`` exclusive cumulative ends; ``episode_ends[-1] == N``.
      meta: JSON-serialisable metadata. ``meta['per_episode']``, if present,
        is a dict of lists with one entry per episode (e.g. ``success``);
        ``select`` subsets those lists along with the episodes.
    """

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def from_episodes(
        cls, episodes: Sequence[Mapping[str, Any]], meta: dict | None = None
    ) -> "EpisodeStore":
        """Builds a store from a list of per-episode dicts of ``[T_i, ...]`` arrays.

        All episodes must have the same keys, and each key the same dtype and
        trailing shape across episodes (mixing would silently upcast).
        """
        meta = {} if meta is None else meta
        if len(episodes) == 0:
            raise DatasetError("from_episodes: no episodes given")
        keys = sorted(episodes[0].keys())
        if not keys:
            raise DatasetError("from_episodes: episode 0 has no keys")
        lengths = []
        for i, ep in enumerate(episodes):
            if sorted(ep.keys()) != keys:
                raise DatasetError(
                    f"from_episodes: episode {i} has keys {sorted(ep.keys())}, "
                    f"episode 0 has {keys}"
                )
            ep_len = None
            for k in keys:
                a = np.asarray(ep[k])
                if a.ndim == 0:
                    raise DatasetError(f"from_episodes: episode {i} key '{k}' is a scalar")
                if ep_len is None:
                    ep_len = a.shape[0]
                elif a.shape[0] != ep_len:
                    raise DatasetError(
                        f"from_episodes: episode {i} key '{k}' has {a.shape[0]} frames, "
                        f"other keys have {ep_len}"
                    )
                first = np.asarray(episodes[0][k])
                if a.dtype != first.dtype or a.shape[1:] != first.shape[1:]:
                    raise DatasetError(
                        f"from_episodes: episode {i} key '{k}' is {a.dtype}{list(a.shape[1:])} "
                        f"per frame, episode 0 is {first.dtype}{list(first.shape[1:])}"
                    )
            if ep_len == 0:
                raise DatasetError(f"from_episodes: episode {i} is empty")
            lengths.append(ep_len)
        data = {k: np.concatenate([np.asarray(ep[k]) for ep in episodes], axis=0) for k in keys}
        store = cls(data=data, episode_ends=np.cumsum(lengths, dtype=np.int64), meta=dict(meta))
        validate(store, where="from_episodes")
        return store

    @property
    def n_episodes(self) -> int:
        return int(self.episode_ends.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.episode_ends[-1]) if self.episode_ends.size else 0

    def episode_starts(self) -> np.ndarray:
        """Inclusive start frame of every episode, int64 ``[E]``."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    def episode_lengths(self) -> np.ndarray:
        """Frames per episode, int64 ``[E]``."""
        return np.diff(self.episode_ends, prepend=0).astype(np.int64)

    def _check_index(self, i: int) -> int:
        n = self.n_episodes
        if not -n <= int(i) < n:
            raise IndexError(f"episode index {i} out of range for {n} episodes")
        return int(i) % n

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Arrays of episode ``i`` (views into ``data``; negative indices allowed)."""
        i = self._check_index(i)
        start = 0 if i == 0 else int(self.episode_ends[i - 1])
        end = int(self.episode_ends[i])
        return {k: v[start:end] for k, v in self.data.items()}

    def select(self, episode_indices: Iterable[int]) -> "EpisodeStore":
        """New store holding the given episodes in the given order (copies).

        Per-episode meta lists are subset to match; other meta is copied.
        """
        idx = [self._check_index(i) for i in episode_indices]
        if not idx:
            raise DatasetError("select: no episode indices given")
        if len(set(idx)) != len(idx):
            raise DatasetError(f"select: duplicate episode indices in {list(idx)}")
        starts = self.episode_starts()
        frames = np.concatenate(
            [np.arange(starts[i], self.episode_ends[i]) for i in idx]
        )
        data = {k: v[frames] for k, v in self.data.items()}
        ends = np.cumsum(self.episode_lengths()[idx], dtype=np.int64)
        meta = json.loads(json.dumps(self.meta))  # deep copy, stays JSON-clean
        if PER_EPISODE_KEY in meta:
            meta[PER_EPISODE_KEY] = {
                name: [values[i] for i in idx] for name, values in meta[PER_EPISODE_KEY].items()
            }
        return EpisodeStore(data=data, episode_ends=ends, meta=meta)

    def save(self, path: str | os.PathLike, overwrite: bool = False) -> None:
        """Writes the store to directory ``path`` atomically; see module doc."""
        save(self, path, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "EpisodeStore":
        """Reads and validates a store written by ``save``."""
        return load(path)


def validate(store: EpisodeStore, where: str = "dataset") -> None:
    """Raises DatasetError if ``store`` is inconsistent; returns None if valid.

    Checks episode_ends, that every key is a non-pickled array with leading
    axis N == episode_ends[-1], that floats are finite (reporting key,
    episode and frame of the first bad value), and that meta is JSON-clean.
    """
    ends = check_episode_ends(store.episode_ends, where=f"{where}: episode_ends")
    n = int(ends[-1])
    if not isinstance(store.data, dict) or not store.data:
        raise DatasetError(f"{where}: data must be a non-empty dict of arrays")
    for key, arr in store.data.items():
        if not isinstance(key, str) or not key:
            raise DatasetError(f"{where}: data key {key!r} must be a non-empty string")
        if not isinstance(arr, np.ndarray):
            raise DatasetError(f"{where}: key '{key}' is {type(arr).__name__}, expected np.ndarray")
        if arr.dtype.hasobject:
            raise DatasetError(f"{where}: key '{key}' has object dtype (would need pickling)")
        if arr.ndim == 0 or arr.shape[0] != n:
            raise DatasetError(
                f"{where}: key '{key}' has shape {arr.shape}, expected leading axis "
                f"{n} (= episode_ends[-1])"
            )
        _check_finite(key, arr, ends, where)
    _check_json_meta(store.meta, len(ends), where)


def _fsync_dir(path: str) -> None:
    # Directory fsync makes the rename durable; not available everywhere.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(root: str) -> None:
    """Flushes every file and directory under ``root`` before it is renamed into place."""
    for dirpath, _, files in os.walk(root):
        for name in files:
            _fsync_dir(os.path.join(dirpath, name))  # os.open + fsync works on files too
        _fsync_dir(dirpath)


def install_dir(tmp: str, path: str) -> None:
    """Moves the finished directory ``tmp`` to ``path`` (a sibling), replacing what is there.

    Every dataset writer builds its output in a temporary sibling and ends here, so a crash at
    any point leaves either the old dataset or the new one, never a mix. An existing ``path``
    is renamed aside first and deleted only once the new one is in place.
    """
    parent, name = os.path.split(os.path.abspath(path))
    old = None
    if os.path.exists(path):
        old = tempfile.mkdtemp(prefix=f".{name}.old-", dir=parent)
        os.rmdir(old)  # only reserve a unique name; rename needs it absent
        os.rename(path, old)
    try:
        os.rename(tmp, path)
    except BaseException:
        if old is not None:
            os.rename(old, path)
        raise
    _fsync_dir(parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def save(store: EpisodeStore, path: str | os.PathLike, overwrite: bool = False) -> None:
    """Validates and writes ``store`` to directory ``path``.

    The dataset is written into a temporary sibling directory and renamed into
    place. With ``overwrite=True`` an existing dataset is first renamed aside
    and deleted only after the new one is in place; if the process dies
    between the two renames the old data survives in the ``.old`` sibling.
    """
    validate(store, where=f"save {os.fspath(path)}")
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"dataset path {path} exists (--overwrite, or overwrite=True, replaces it)")
    parent, name = os.path.split(path)
    os.makedirs(parent, exist_ok=True)
    header = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n_frames": store.n_frames,
        "n_episodes": store.n_episodes,
        "keys": {
            k: {"dtype": v.dtype.str, "shape": list(v.shape[1:])}
            for k, v in sorted(store.data.items())
        },
        "meta": store.meta,
    }
    tmp = tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=parent)
    try:
        arrays = {_DATA_PREFIX + k: v for k, v in store.data.items()}
        arrays[_ENDS_NAME] = np.asarray(store.episode_ends, dtype=np.int64)
        with open(os.path.join(tmp, DATA_FILE), "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        with open(os.path.join(tmp, META_FILE), "w") as f:
            json.dump(header, f, indent=1, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        install_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load(path: str | os.PathLike) -> EpisodeStore:
    """Reads a dataset directory written by ``save`` and validates it fully."""
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise DatasetError(f"no dataset directory at {path}")
    meta_path = os.path.join(path, META_FILE)
    data_path = os.path.join(path, DATA_FILE)
    for p in (meta_path, data_path):
        if not os.path.isfile(p):
            raise DatasetError(f"dataset {path} is missing {os.path.basename(p)}")
    try:
        with open(meta_path) as f:
            header = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{meta_path}: cannot parse JSON: {e}") from e
    if not isinstance(header, dict):
        raise DatasetError(f"{meta_path}: top level must be an object")
    if header.get("format") != FORMAT_NAME:
        raise DatasetError(f"{meta_path}: format is {header.get('format')!r}, expected {FORMAT_NAME!r}")
    if header.get("version") not in KNOWN_VERSIONS:
        raise DatasetError(
            f"{meta_path}: unknown format version {header.get('version')!r} "
            f"(known: {list(KNOWN_VERSIONS)})"
        )
    for field in ("keys", "n_frames", "n_episodes", "meta"):
        if field not in header:
            raise DatasetError(f"{meta_path}: missing field '{field}'")
    keys = header["keys"]
    if not isinstance(keys, dict) or not keys:
        raise DatasetError(f"{meta_path}: 'keys' must be a non-empty object")
    n_frames, n_episodes = header["n_frames"], header["n_episodes"]

    try:
        npz = np.load(data_path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{data_path}: cannot open: {e}") from e
    with npz:
        names = set(npz.files)
        expected = {_DATA_PREFIX + k for k in keys} | {_ENDS_NAME}
        missing = sorted(expected - names)
        extra = sorted(names - expected)
        if missing:
            raise DatasetError(f"{data_path}: missing arrays {missing} declared in {META_FILE}")
        if extra:
            raise DatasetError(f"{data_path}: arrays {extra} not declared in {META_FILE}")

        def read(name: str) -> np.ndarray:
            try:
                return npz[name]
            except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
                raise DatasetError(f"{data_path}: cannot read array '{name}': {e}") from e

        ends = check_episode_ends(read(_ENDS_NAME), where=f"{data_path}: episode_ends")
        if len(ends) != n_episodes or int(ends[-1]) != n_frames:
            raise DatasetError(
                f"{path}: {META_FILE} declares {n_episodes} episodes / {n_frames} frames, "
                f"episode_ends gives {len(ends)} / {int(ends[-1])}"
            )
        data = {}
        for k, spec in keys.items():
            arr = read(_DATA_PREFIX + k)
            try:
                dtype = np.dtype(spec["dtype"])
                shape = (n_frames, *[int(s) for s in spec["shape"]])
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{meta_path}: bad spec for key '{k}': {spec!r}") from e
            if arr.dtype != dtype:
                raise DatasetError(f"{data_path}: key '{k}' has dtype {arr.dtype}, declared {dtype}")
            if arr.shape != shape:
                raise DatasetError(f"{data_path}: key '{k}' has shape {arr.shape}, declared {shape}")
            data[k] = arr
    store = EpisodeStore(data=data, episode_ends=ends, meta=header["meta"])
    validate(store, where=path)
    return store
