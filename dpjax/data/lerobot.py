"""LeRobot dataset interop: read LeRobot v3.0 / v2.x into an EpisodeStore, write v3.0.

LeRobot is the Hugging Face robot-learning library; its on-disk dataset format
is the de-facto exchange format for demonstrations. This module speaks that
format directly with pyarrow (and PyAV for video), without importing the
``lerobot`` package, so dpjax datasets can be published to / taken from the
LeRobot ecosystem without pulling in torch.

Layout of a v3.0 dataset (paths relative to the dataset root)::

    meta/info.json                 codebase_version, fps, features, path templates
    meta/stats.json                per-feature {min, max, mean, std, count}
    meta/tasks.parquet             task strings (pandas index "task") + task_index
    meta/episodes/chunk-000/file-000.parquet
                                   one row per episode: episode_index, tasks, length,
                                   data/chunk_index, data/file_index,
                                   dataset_from_index, dataset_to_index,
                                   videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp},
                                   stats/<feature>/<stat>, meta/episodes/{chunk_index,file_index}
    data/chunk-XXX/file-YYY.parquet
                                   one row per frame, many whole episodes per file; one
                                   column per non-video feature plus the bookkeeping
                                   columns timestamp, frame_index, episode_index, index,
                                   task_index
    videos/<key>/chunk-XXX/file-YYY.mp4
                                   several episodes back to back; an episode starts at
                                   its ``from_timestamp`` inside the file

v2.x differs in using one parquet / mp4 per episode
(``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet``) and
JSON-lines metadata (``meta/episodes.jsonl``, ``meta/tasks.jsonl``); it is
read, never written.

Key naming: LeRobot feature ``observation.X.Y`` becomes dpjax key ``obs/X/Y``,
``action`` stays ``action``, any other feature keeps its name with dots turned
into ``/``; writing applies the inverse. ``save_lerobot`` also writes
``meta/dpjax.json`` (LeRobot ignores unknown files) holding the exact dpjax
key names, dtypes, shapes and meta, so ``load_lerobot`` of its output gives
back the same store bit for bit -- except video keys, whose pixels pass
through a video codec (see ``save_lerobot``).

pyarrow is an optional dependency (``pip install 'dpjax[lerobot]'``), as is
PyAV for video and image features (``pip install 'dpjax[video]'``); both are
imported only inside the functions that need them.
"""

from __future__ import annotations

import glob
import json
import math
import os
import shutil
import tempfile
import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from dpjax.data.episodes import (PER_EPISODE_KEY, DatasetError, EpisodeStore, fsync_tree,
                                 install_dir, validate)
from dpjax.media import MissingDependencyError, encode_video, require_av

CODEBASE_VERSION = "v3.0"
LEGACY_VERSIONS = ("v2.0", "v2.1")
READABLE_VERSIONS = (*LEGACY_VERSIONS, CODEBASE_VERSION)

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
EPISODES_PATH = EPISODES_DIR + "/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
LEGACY_DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
LEGACY_VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"
LEGACY_TASKS_PATH = "meta/tasks.jsonl"
# Our sidecar: exact dpjax key names/dtypes/shapes/meta for a lossless round trip.
DPJAX_META_PATH = "meta/dpjax.json"
DPJAX_META_FORMAT = "dpjax.lerobot"
DPJAX_META_VERSION = 1

DEFAULT_CHUNKS_SIZE = 1000  # max files per chunk-XXX directory
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 500

# Per-frame columns LeRobot adds to every dataset; validated, never data keys.
BOOKKEEPING_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_STAT_NAMES = ("min", "max", "mean", "std", "count")
_OBS_FEATURE_PREFIX = "observation."
_OBS_KEY_PREFIX = "obs/"
_MB = 1024**2




def _require_pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq
    except ImportError as e:
        raise MissingDependencyError(
            "reading/writing LeRobot datasets needs pyarrow: pip install 'dpjax[lerobot]'"
        ) from e
    return pa, pc, pq




class _PathExistsError(DatasetError, FileExistsError):
    """Refusal to overwrite; both a DatasetError and a FileExistsError like ``episodes.save``."""


# ----------------------------------------------------------------------------
# Key naming
# ----------------------------------------------------------------------------


def feature_to_key(feature: str) -> str:
    """Default dpjax key for a LeRobot feature name (see module doc)."""
    if feature.startswith(_OBS_FEATURE_PREFIX):
        return _OBS_KEY_PREFIX + feature[len(_OBS_FEATURE_PREFIX):].replace(".", "/")
    return feature.replace(".", "/")


def key_to_feature(key: str) -> str:
    """Default LeRobot feature name for a dpjax key; inverse of ``feature_to_key``.

    Exact inverse for keys without dots; LeRobot forbids ``/`` in feature names,
    which is why slashes become dots.
    """
    if key.startswith(_OBS_KEY_PREFIX):
        return _OBS_FEATURE_PREFIX + key[len(_OBS_KEY_PREFIX):].replace("/", ".")
    return key.replace("/", ".")


# ----------------------------------------------------------------------------
# Small helpers
# ----------------------------------------------------------------------------


def is_lerobot(path: str | os.PathLike) -> bool:
    """True if ``path`` is a directory holding ``meta/info.json`` (any LeRobot version)."""
    path = os.fspath(path)
    return os.path.isdir(path) and os.path.isfile(os.path.join(path, INFO_PATH))


def _read_json(path: str) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: cannot parse JSON: {e}") from e


def _read_jsonl(path: str) -> list[dict]:
    if not os.path.isfile(path):
        raise DatasetError(f"missing {os.path.basename(path)}: {path}")
    rows = []
    try:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if line.strip():
                    row = json.loads(line)
                    if not isinstance(row, dict):
                        raise DatasetError(f"{path}:{n}: line is not a JSON object")
                    rows.append(row)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: cannot parse JSON lines: {e}") from e
    return rows


def _write_json(path: str, obj: Any) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False, allow_nan=False)


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """Advances (chunk_index, file_index) the way LeRobot does: at most chunks_size files a chunk."""
    if file >= chunks_size - 1:
        return chunk + 1, 0
    return chunk, file + 1


def _format_template(template: Any, where: str, **fields: Any) -> str:
    if not isinstance(template, str):
        raise DatasetError(f"{where}: path template must be a string, got {template!r}")
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as e:
        raise DatasetError(
            f"{where}: cannot fill path template {template!r} with {sorted(fields)}: {e}"
        ) from e


def _fps_for_json(fps: float) -> int | float:
    return int(fps) if float(fps).is_integer() else float(fps)


def _image_hwc(spec: Mapping[str, Any], feature: str, where: str) -> tuple[int, int, int]:
    """(height, width, channels) of an image/video feature declared CHW or HWC.

    LeRobot writes ``shape`` as [H, W, C] with names [height, width, channels]
    but many published datasets use [C, H, W] with names [channel(s)|c, ...].
    """
    shape = [int(s) for s in spec["shape"]]
    if len(shape) != 3:
        raise DatasetError(
            f"{where}: feature '{feature}' is {spec['dtype']} with shape {shape}, expected 3-D"
        )
    names = spec.get("names") or []
    first = str(names[0]).lower() if isinstance(names, list) and names else ""
    channel_first = shape[0] in (1, 3, 4) and shape[2] not in (1, 3, 4)
    if first in ("channel", "channels", "c") or (not first and channel_first):
        return shape[1], shape[2], shape[0]
    return shape[0], shape[1], shape[2]


# ----------------------------------------------------------------------------
# Arrow <-> numpy
# ----------------------------------------------------------------------------


def _column_to_array(pa, pc, column, shape: Sequence[int], dtype: np.dtype, where: str) -> np.ndarray:
    """Numpy ``[n, *shape]`` from a scalar / (fixed-size) list / nested list column."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(arr.type, pa.ExtensionType):  # e.g. HF datasets' Array2D
        arr = arr.storage
    n = len(arr)
    if arr.null_count:
        raise DatasetError(f"{where}: column has {arr.null_count} null values")
    dims: list[int] = []
    values = arr
    while True:
        t = values.type
        if isinstance(t, pa.ExtensionType):
            values = values.storage
            continue
        if pa.types.is_fixed_size_list(t):
            size = t.list_size
        elif pa.types.is_list(t) or pa.types.is_large_list(t):
            lengths = pc.list_value_length(values).to_numpy(zero_copy_only=False)
            if len(lengths) and not (lengths == lengths[0]).all():
                raise DatasetError(
                    f"{where}: ragged list column (lengths {int(lengths.min())}..{int(lengths.max())})"
                )
            size = int(lengths[0]) if len(lengths) else 0
        else:
            break
        dims.append(size)
        values = values.flatten()
        if values.null_count:
            raise DatasetError(f"{where}: column has null values inside lists")
    if not (pa.types.is_integer(values.type) or pa.types.is_floating(values.type)
            or pa.types.is_boolean(values.type)):
        raise DatasetError(f"{where}: column type {column.type} is not numeric")
    flat = values.to_numpy(zero_copy_only=False)
    expected = int(np.prod(shape, dtype=np.int64))
    got = int(np.prod(dims, dtype=np.int64))
    if got != expected:
        raise DatasetError(
            f"{where}: column holds {dims or 'scalars'} per frame, info.json declares shape {list(shape)}"
        )
    return flat.reshape((n, *shape)).astype(dtype, copy=False)


def _array_to_column(pa, arr: np.ndarray):
    """Arrow column for ``arr`` [n, ...]: scalars for shape [1], nested fixed-size lists otherwise."""
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    n = arr.shape[0]
    trailing = arr.shape[1:]
    if len(trailing) <= 1 and int(np.prod(trailing, dtype=np.int64)) == 1:
        return pa.array(np.ascontiguousarray(arr).reshape(n))
    values = pa.array(np.ascontiguousarray(arr).reshape(-1))
    for size in reversed(trailing):
        values = pa.FixedSizeListArray.from_arrays(values, int(size))
    return values


def _feature_shape(arr: np.ndarray) -> list[int]:
    """LeRobot feature shape of a dpjax key: trailing dims, [1] for per-frame scalars."""
    trailing = [int(s) for s in arr.shape[1:]]
    return trailing if trailing else [1]


# ----------------------------------------------------------------------------
# Images and video (PyAV)
# ----------------------------------------------------------------------------


def _decode_image_column(column, hwc: tuple[int, int, int], root: str, where: str) -> np.ndarray:
    """Decodes an ``image`` feature column (struct {bytes, path}) to uint8 [n, H, W, C]."""
    av = require_av(f"decoding image feature ({where})")
    h, w, c = hwc
    fmt = {1: "gray", 3: "rgb24"}.get(c)
    if fmt is None:
        raise DatasetError(f"{where}: image features with {c} channels are not supported")
    rows = column.to_pylist()
    out = np.empty((len(rows), h, w, c), dtype=np.uint8)
    for i, item in enumerate(rows):
        data = None
        if isinstance(item, dict):
            data = item.get("bytes")
            if data is None and item.get("path"):
                p = item["path"] if os.path.isabs(item["path"]) else os.path.join(root, item["path"])
                try:
                    with open(p, "rb") as f:
                        data = f.read()
                except OSError as e:
                    raise DatasetError(f"{where}: row {i}: cannot read image file {p}: {e}") from e
        elif isinstance(item, (bytes, bytearray)):
            data = bytes(item)
        if not data:
            raise DatasetError(f"{where}: row {i} has no image bytes")
        if data.startswith(b"\x89PNG"):
            codec = "png"
        elif data.startswith(b"\xff\xd8"):
            codec = "mjpeg"
        else:
            raise DatasetError(f"{where}: row {i}: unsupported image encoding (not PNG or JPEG)")
        # A fresh decoder per image: a reused one may hand back frames late (frame threading).
        ctx = av.CodecContext.create(codec, "r")
        try:
            frames = ctx.decode(av.Packet(data)) + ctx.decode(None)
        except av.FFmpegError as e:
            raise DatasetError(f"{where}: row {i}: cannot decode {codec} image: {e}") from e
        if not frames:
            raise DatasetError(f"{where}: row {i}: {codec} decoder returned no image")
        img = frames[0].to_ndarray(format=fmt).reshape(frames[0].height, frames[0].width, c)
        if img.shape != (h, w, c):
            raise DatasetError(f"{where}: row {i}: image is {img.shape}, info.json declares {(h, w, c)}")
        out[i] = img
    return out


def _decode_video(path: str, queries: np.ndarray, fps: float, hwc: tuple[int, int, int],
                  where: str) -> np.ndarray:
    """Frames of ``path`` nearest to each query time (seconds), uint8 [len(queries), H, W, C].

    The whole file is decoded once; only frames some query needs are converted.
    A query without a decoded frame within half a frame period is an error, so
    missing or misaligned video is caught rather than silently repeated.
    """
    av = require_av(f"decoding video ({where})")
    h, w, c = hwc
    fmt = {1: "gray", 3: "rgb24"}.get(c)
    if fmt is None:
        raise DatasetError(f"{where}: video features with {c} channels are not supported")
    tol = 0.5 / fps
    order = np.argsort(queries, kind="stable")
    q = np.asarray(queries, dtype=np.float64)[order]
    out = np.zeros((len(q), h, w, c), dtype=np.uint8)
    best = np.full(len(q), np.inf)
    try:
        container = av.open(path)
    except (av.FFmpegError, OSError) as e:
        raise DatasetError(f"{where}: cannot open video {path}: {e}") from e
    try:
        if not container.streams.video:
            raise DatasetError(f"{where}: {path} has no video stream")
        stream = container.streams.video[0]
        for n, frame in enumerate(container.decode(stream)):
            t = frame.time if frame.time is not None else n / fps
            lo = int(np.searchsorted(q, t - tol, side="left"))
            hi = int(np.searchsorted(q, t + tol, side="right"))
            if lo == hi:
                if len(q) and t > q[-1] + tol:
                    break
                continue
            img = frame.to_ndarray(format=fmt).reshape(frame.height, frame.width, c)
            if img.shape != (h, w, c):
                raise DatasetError(f"{where}: {path} frames are {img.shape}, info.json declares {(h, w, c)}")
            dt = np.abs(q[lo:hi] - t)
            better = dt < best[lo:hi]
            idx = np.arange(lo, hi)[better]
            out[idx] = img
            best[idx] = dt[better]
    except av.FFmpegError as e:
        raise DatasetError(f"{where}: cannot decode video {path}: {e}") from e
    finally:
        container.close()
    if len(q) and not np.isfinite(best).all():
        j = int(np.argmin(np.isfinite(best)))
        raise DatasetError(
            f"{where}: {path} has no frame within {tol:.4g}s of timestamp {q[j]:.6f}s "
            f"(video too short or timestamps misaligned)"
        )
    result = np.empty_like(out)
    result[order] = out
    return result


# ----------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------


def _read_info(root: str) -> dict:
    info_path = os.path.join(root, INFO_PATH)
    if not os.path.isdir(root):
        raise DatasetError(f"no LeRobot dataset directory at {root}")
    if not os.path.isfile(info_path):
        raise DatasetError(f"not a LeRobot dataset: missing {INFO_PATH} in {root}")
    info = _read_json(info_path)
    if not isinstance(info, dict):
        raise DatasetError(f"{info_path}: top level must be an object")
    version = info.get("codebase_version")
    if version not in READABLE_VERSIONS:
        raise DatasetError(
            f"{info_path}: unsupported codebase_version {version!r} "
            f"(readable: {list(READABLE_VERSIONS)})"
        )
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise DatasetError(f"{info_path}: 'features' must be a non-empty object")
    for name, spec in features.items():
        if (not isinstance(spec, dict) or not isinstance(spec.get("dtype"), str)
                or not isinstance(spec.get("shape"), (list, tuple))
                or not all(isinstance(s, int) and s >= 0 for s in spec["shape"])):
            raise DatasetError(
                f"{info_path}: feature '{name}' needs a dtype string and an integer shape list"
            )
    fps = info.get("fps")
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not fps > 0:
        raise DatasetError(f"{info_path}: 'fps' must be a positive number, got {fps!r}")
    if "data_path" not in info:
        raise DatasetError(f"{info_path}: missing 'data_path'")
    return info


def _read_dpjax_meta(root: str, info: dict) -> dict | None:
    """Our sidecar if present and consistent with info.json, else None (with a warning if stale)."""
    path = os.path.join(root, DPJAX_META_PATH)
    if not os.path.isfile(path):
        return None
    side = _read_json(path)
    problem = None
    if not isinstance(side, dict) or side.get("format") != DPJAX_META_FORMAT:
        problem = "not a dpjax sidecar"
    elif side.get("version") != DPJAX_META_VERSION:
        problem = f"unknown sidecar version {side.get('version')!r}"
    elif (side.get("n_frames") != info.get("total_frames")
          or side.get("n_episodes") != info.get("total_episodes")):
        problem = "frame/episode counts differ from info.json (dataset edited since it was written)"
    elif not isinstance(side.get("keys"), dict) or not isinstance(side.get("meta"), dict):
        problem = "missing 'keys' or 'meta'"
    else:
        for key, spec in side["keys"].items():
            if not isinstance(spec, dict) or spec.get("feature") not in info["features"]:
                problem = f"key '{key}' names a feature absent from info.json"
                break
    if problem:
        warnings.warn(f"{path}: ignored ({problem}); using LeRobot metadata only", stacklevel=3)
        return None
    return side


def _plan_features(info: dict, key_map: Mapping[str, str] | None,
                   sidecar: dict | None, where: str) -> list[tuple[str, str, str]]:
    """[(feature, dpjax key, kind)] to load; kind is 'data', 'image' or 'video'."""
    features = info["features"]
    restored = {spec["feature"]: key for key, spec in sidecar["keys"].items()} if sidecar else {}

    def kind_of(name: str) -> str | None:
        dtype = features[name]["dtype"]
        if dtype in ("video", "image"):
            return dtype
        if dtype == "string":
            return None
        try:
            np.dtype(dtype)
        except TypeError as e:
            raise DatasetError(f"{where}: feature '{name}' has unsupported dtype {dtype!r}") from e
        return "data"

    if key_map is not None:
        unknown = [f for f in key_map if f not in features]
        if unknown:
            raise DatasetError(f"{where}: the key map (--dataset_keys, --keys) names features {unknown} absent from info.json "
                               f"(features: {sorted(features)})")
        booked = [f for f in key_map if f in BOOKKEEPING_FEATURES]
        if booked:
            raise DatasetError(f"{where}: the key map (--dataset_keys, --keys) names bookkeeping columns {booked}; they are not data keys")
        chosen = list(key_map)
        if "action" in features and "action" not in key_map:
            chosen.append("action")
        for f in chosen:
            if kind_of(f) is None:
                raise DatasetError(f"{where}: feature '{f}' has dtype 'string', which dpjax cannot store")
    else:
        chosen = [f for f in features if f not in BOOKKEEPING_FEATURES]
        skipped = [f for f in chosen if kind_of(f) is None]
        if skipped:
            warnings.warn(f"{where}: skipping string features {skipped}", stacklevel=3)
        chosen = [f for f in chosen if f not in skipped]
    if not chosen:
        raise DatasetError(f"{where}: no loadable features")
    plan, seen = [], {}
    for f in chosen:
        if key_map is not None and f in key_map:
            key = key_map[f]
        else:
            key = restored.get(f) or feature_to_key(f)
        if not isinstance(key, str) or not key:
            raise DatasetError(f"{where}: key for feature '{f}' must be a non-empty string, got {key!r}")
        if key in seen:
            raise DatasetError(f"{where}: features '{seen[key]}' and '{f}' both map to key '{key}'; "
                               f"pass key_map to rename one")
        seen[key] = f
        plan.append((f, key, kind_of(f)))
    return plan


def _read_parquet(pq, path: str, columns: list[str] | None = None):
    try:
        return pq.read_table(path, columns=columns)
    except Exception as e:  # pyarrow raises ArrowInvalid/OSError on corrupt files
        raise DatasetError(f"{path}: cannot read parquet: {e}") from e


def _read_schema(pq, path: str):
    try:
        return pq.read_schema(path)
    except Exception as e:
        raise DatasetError(f"{path}: cannot read parquet schema: {e}") from e


def _read_tasks_v3(pq, root: str) -> dict[int, str]:
    path = os.path.join(root, TASKS_PATH)
    if not os.path.isfile(path):
        raise DatasetError(f"missing {TASKS_PATH} in {root}")
    table = _read_parquet(pq, path)
    if "task_index" not in table.column_names:
        raise DatasetError(f"{path}: missing column 'task_index'")
    # The task strings are the pandas index: column "task" or, unnamed, __index_level_0__.
    name = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
    if name is None:
        raise DatasetError(f"{path}: no task string column ('task' or pandas index)")
    idx = table.column("task_index").to_pylist()
    return {int(i): str(t) for i, t in zip(idx, table.column(name).to_pylist())}


def _episodes_v3(pa, pq, root: str, info: dict, video_features: list[str]) -> list[dict]:
    files = sorted(glob.glob(os.path.join(root, EPISODES_DIR, "chunk-*", "file-*.parquet")))
    if not files:
        raise DatasetError(f"missing episodes table: no {EPISODES_DIR}/chunk-*/file-*.parquet in {root}")
    required = ["episode_index", "length", "data/chunk_index", "data/file_index",
                "dataset_from_index", "dataset_to_index"]
    for k in video_features:
        required += [f"videos/{k}/chunk_index", f"videos/{k}/file_index", f"videos/{k}/from_timestamp"]
    rows: list[dict] = []
    for path in files:
        schema = _read_schema(pq, path)
        missing = [c for c in required if c not in schema.names]
        if missing:
            raise DatasetError(f"{path}: episodes table is missing columns {missing}")
        cols = required + (["tasks"] if "tasks" in schema.names else [])
        table = _read_parquet(pq, path, cols)
        data = {c: table.column(c).to_pylist() for c in cols}
        for i in range(table.num_rows):
            row = {c: data[c][i] for c in cols}
            if any(row[c] is None for c in required):
                raise DatasetError(f"{path}: episode row {i} has null entries")
            ep = int(row["episode_index"])
            rel = _format_template(info["data_path"], INFO_PATH,
                                   chunk_index=int(row["data/chunk_index"]),
                                   file_index=int(row["data/file_index"]))
            videos = {}
            for k in video_features:
                vrel = _format_template(info.get("video_path"), INFO_PATH, video_key=k,
                                        chunk_index=int(row[f"videos/{k}/chunk_index"]),
                                        file_index=int(row[f"videos/{k}/file_index"]))
                videos[k] = (vrel, float(row[f"videos/{k}/from_timestamp"]))
            rows.append({
                "episode_index": ep,
                "length": int(row["length"]),
                "from": int(row["dataset_from_index"]),
                "to": int(row["dataset_to_index"]),
                "tasks": row.get("tasks"),
                "data_file": rel,
                "videos": videos,
                "table": path,
            })
    return rows


def _episodes_v2(root: str, info: dict, video_features: list[str]) -> list[dict]:
    path = os.path.join(root, LEGACY_EPISODES_PATH)
    raw = _read_jsonl(path)
    chunks_size = info.get("chunks_size", DEFAULT_CHUNKS_SIZE)
    if not isinstance(chunks_size, int) or chunks_size <= 0:
        raise DatasetError(f"{os.path.join(root, INFO_PATH)}: bad chunks_size {chunks_size!r}")
    rows = []
    for i, r in enumerate(raw):
        if not isinstance(r.get("episode_index"), int) or not isinstance(r.get("length"), int):
            raise DatasetError(f"{path}: line {i + 1} needs integer 'episode_index' and 'length'")
        ep = r["episode_index"]
        chunk = ep // chunks_size
        rel = _format_template(info["data_path"], INFO_PATH, episode_chunk=chunk, episode_index=ep)
        videos = {k: (_format_template(info.get("video_path"), INFO_PATH, episode_chunk=chunk,
                                       episode_index=ep, video_key=k), 0.0)
                  for k in video_features}
        rows.append({"episode_index": ep, "length": r["length"], "tasks": r.get("tasks"),
                     "data_file": rel, "videos": videos, "table": path})
    rows.sort(key=lambda r: r["episode_index"])
    start = 0
    for r in rows:  # v2 has no stored offsets: the global index runs over episodes in order
        r["from"], r["to"] = start, start + r["length"]
        start += r["length"]
    return rows


def _check_episode_rows(rows: list[dict], info: dict, root: str) -> None:
    if not rows:
        raise DatasetError(f"{root}: the episodes table lists no episodes")
    rows.sort(key=lambda r: r["episode_index"])
    idx = [r["episode_index"] for r in rows]
    if idx != list(range(len(rows))):
        dup = sorted({i for i in idx if idx.count(i) > 1})
        raise DatasetError(
            f"{rows[0]['table'] if rows else root}: episode_index values must be 0..{len(rows) - 1} "
            f"without gaps or duplicates" + (f" (duplicates {dup})" if dup else f", got {idx[:10]}...")
        )
    info_path = os.path.join(root, INFO_PATH)
    if "total_episodes" in info and info["total_episodes"] != len(rows):
        raise DatasetError(f"{info_path}: total_episodes is {info['total_episodes']}, "
                           f"episodes table has {len(rows)} episodes")
    expect_from = 0
    for r in rows:
        if r["length"] <= 0:
            raise DatasetError(f"{r['table']}: episode {r['episode_index']} has length {r['length']}")
        if r["to"] - r["from"] != r["length"]:
            raise DatasetError(
                f"{r['table']}: episode {r['episode_index']} length {r['length']} does not match "
                f"dataset_to_index - dataset_from_index = {r['to'] - r['from']}"
            )
        if r["from"] != expect_from:
            raise DatasetError(
                f"{r['table']}: episode {r['episode_index']} starts at global index {r['from']}, "
                f"expected {expect_from} (episodes must be contiguous and ordered)"
            )
        expect_from = r["to"]
    if "total_frames" in info and info["total_frames"] != expect_from:
        raise DatasetError(f"{info_path}: total_frames is {info['total_frames']}, "
                           f"episode lengths sum to {expect_from}")


def _read_episode_data(pa, pc, pq, root: str, info: dict, rows: list[dict], selected: list[int],
                       plan: list[tuple[str, str, str]], need_timestamps: bool) -> dict[int, dict]:
    """Per selected episode: {'data': {key: array}, 'timestamp': float64[L], 'task_index': int|None}."""
    features = info["features"]
    data_plan = [(f, k, kind) for f, k, kind in plan if kind in ("data", "image")]
    by_file: dict[str, list[int]] = {}
    for ep in selected:
        by_file.setdefault(rows[ep]["data_file"], []).append(ep)
    out: dict[int, dict] = {}
    for rel, eps in by_file.items():
        path = os.path.join(root, rel)
        if not os.path.isfile(path):
            raise DatasetError(
                f"missing data file {path} (named by info.json data_path for episode {eps[0]})"
            )
        names = _read_schema(pq, path).names
        needed = ["episode_index", "frame_index", "index"] + (["timestamp"] if need_timestamps else [])
        missing = [c for c in needed if c not in names]
        missing += [f for f, _, _ in data_plan if f not in names]
        if missing:
            raise DatasetError(f"{path}: missing columns {missing} declared in info.json features")
        cols = needed + (["task_index"] if "task_index" in names else []) + [f for f, _, _ in data_plan]
        table = _read_parquet(pq, path, list(dict.fromkeys(cols)))
        ep_col = _column_to_array(pa, pc, table.column("episode_index"), [], np.int64,
                                  f"{path}: column 'episode_index'")
        for ep in eps:
            r = rows[ep]
            hits = np.flatnonzero(ep_col == ep)
            if len(hits) != r["length"]:
                raise DatasetError(
                    f"{path}: episode {ep} has {len(hits)} data rows but the episodes table "
                    f"({r['table']}) gives length {r['length']}"
                )
            start = int(hits[0])
            if hits[-1] - start + 1 != len(hits):
                raise DatasetError(f"{path}: rows of episode {ep} are not contiguous")
            part = table.slice(start, len(hits))
            where = f"{path}: episode {ep}"
            frame_index = _column_to_array(pa, pc, part.column("frame_index"), [], np.int64,
                                           f"{where}: column 'frame_index'")
            bad = np.flatnonzero(frame_index != np.arange(len(hits)))
            if bad.size:
                raise DatasetError(f"{where}: frame_index must count 0..{len(hits) - 1}, "
                                   f"row {int(bad[0])} has {int(frame_index[bad[0]])}")
            index = _column_to_array(pa, pc, part.column("index"), [], np.int64, f"{where}: column 'index'")
            bad = np.flatnonzero(index != r["from"] + np.arange(len(hits)))
            if bad.size:
                raise DatasetError(
                    f"{where}: global 'index' must run {r['from']}..{r['to'] - 1} "
                    f"(contiguous over ordered episodes), frame {int(bad[0])} has {int(index[bad[0]])}"
                )
            arrays = {}
            for f, key, kind in data_plan:
                fwhere = f"{where}: column '{f}'"
                if kind == "image":
                    arrays[key] = _decode_image_column(part.column(f), _image_hwc(features[f], f, INFO_PATH),
                                                       root, fwhere)
                else:
                    arr = _column_to_array(pa, pc, part.column(f), features[f]["shape"],
                                           np.dtype(features[f]["dtype"]), fwhere)
                    _check_finite_rows(arr, fwhere)
                    arrays[key] = arr
            entry = {"data": arrays, "task_index": None}
            if need_timestamps:
                entry["timestamp"] = _column_to_array(pa, pc, part.column("timestamp"), [], np.float64,
                                                      f"{where}: column 'timestamp'")
            if "task_index" in names and len(hits):
                entry["task_index"] = int(part.column("task_index")[0].as_py())
            out[ep] = entry
    return out


def _check_finite_rows(arr: np.ndarray, where: str) -> None:
    """Names file, episode and frame of the first NaN/Inf (validate() only knows the dpjax key)."""
    if not np.issubdtype(arr.dtype, np.floating):
        return
    ok = np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    if not ok.all():
        frame = int(np.argmin(ok))
        row = arr[frame].reshape(-1)
        raise DatasetError(f"{where} has non-finite value {row[~np.isfinite(row)][0]} at frame {frame}")


def _read_videos(root: str, info: dict, rows: list[dict], selected: list[int],
                 plan: list[tuple[str, str, str]], episode_data: dict[int, dict]) -> None:
    fps = float(info["fps"])
    for f, key, kind in plan:
        if kind != "video":
            continue
        hwc = _image_hwc(info["features"][f], f, INFO_PATH)
        by_file: dict[str, list[int]] = {}
        for ep in selected:
            by_file.setdefault(rows[ep]["videos"][f][0], []).append(ep)
        for rel, eps in by_file.items():
            path = os.path.join(root, rel)
            if not os.path.isfile(path):
                raise DatasetError(
                    f"missing video file {path} (named by info.json video_path for feature '{f}', "
                    f"episode {eps[0]})"
                )
            queries = np.concatenate([rows[ep]["videos"][f][1] + episode_data[ep]["timestamp"] for ep in eps])
            frames = _decode_video(path, queries, fps, hwc, f"feature '{f}'")
            pos = 0
            for ep in eps:
                n = rows[ep]["length"]
                episode_data[ep]["data"][key] = frames[pos:pos + n]
                pos += n


def load_lerobot(
    path: str | os.PathLike,
    key_map: dict[str, str] | None = None,
    episodes: list[int] | None = None,
) -> EpisodeStore:
    """Reads a LeRobot dataset (v3.0, or v2.0/v2.1) into an EpisodeStore.

    Args:
      path: dataset root (the directory holding ``meta/info.json``).
      key_map: LeRobot feature -> dpjax key. When given, only the listed
        features plus ``action`` (under its default name unless listed) are
        loaded. Without it every feature except the bookkeeping columns
        (timestamp, frame_index, episode_index, index, task_index) and string
        features is loaded under its default name (see ``feature_to_key``).
      episodes: LeRobot episode indices to load, in this order (default all).

    Video features are decoded with PyAV to uint8 ``[N, H, W, C]``, each frame
    matched by time (``from_timestamp`` + the frame's ``timestamp``); parquet
    image features (PNG/JPEG bytes) likewise. Features of LeRobot shape
    ``[1]`` come back as ``[N, 1]``.

    Meta: for a dataset written by ``save_lerobot`` the original dpjax meta
    (and key names, dtypes, shapes) is restored from ``meta/dpjax.json``;
    otherwise meta holds ``fps``, ``robot_type``, ``source`` ({"format":
    "lerobot", "version", "path", "features": {key: feature}}) and
    ``per_episode`` {"task": [...], "episode_index": [...]}.

    Raises DatasetError naming the file for missing/inconsistent files,
    bookkeeping columns that do not count frames as LeRobot does, and
    non-finite values; MissingDependencyError (an ImportError) without
    pyarrow, or without PyAV when video/image features are loaded.
    """
    pa, pc, pq = _require_pyarrow()
    root = os.path.abspath(os.fspath(path))
    info = _read_info(root)
    version = info["codebase_version"]
    sidecar = _read_dpjax_meta(root, info)
    plan = _plan_features(info, key_map, sidecar, root)
    video_features = [f for f, _, kind in plan if kind == "video"]
    if video_features:
        if not info.get("video_path"):
            raise DatasetError(f"{os.path.join(root, INFO_PATH)}: video features {video_features} "
                               f"but no 'video_path' template")
        require_av(f"video features {video_features}")

    if version == CODEBASE_VERSION:
        rows = _episodes_v3(pa, pq, root, info, video_features)
        tasks = _read_tasks_v3(pq, root)
    else:
        rows = _episodes_v2(root, info, video_features)
        tasks = {}
        tasks_path = os.path.join(root, LEGACY_TASKS_PATH)
        if os.path.isfile(tasks_path):
            tasks = {int(t["task_index"]): str(t["task"]) for t in _read_jsonl(tasks_path)
                     if "task_index" in t and "task" in t}
    _check_episode_rows(rows, info, root)

    n_total = len(rows)
    if episodes is None:
        selected = list(range(n_total))
    else:
        selected = [int(e) for e in episodes]
        if not selected:
            raise DatasetError(f"{root}: no episodes requested")
        bad = [e for e in selected if not 0 <= e < n_total]
        if bad:
            raise DatasetError(f"{root}: episodes {bad} out of range for {n_total} episodes")
        if len(set(selected)) != len(selected):
            raise DatasetError(f"{root}: duplicate episode indices in {selected}")

    episode_data = _read_episode_data(pa, pc, pq, root, info, rows, selected, plan,
                                      need_timestamps=bool(video_features))
    _read_videos(root, info, rows, selected, plan, episode_data)

    data = {key: np.concatenate([episode_data[ep]["data"][key] for ep in selected], axis=0)
            for _, key, _ in plan}
    ends = np.cumsum([rows[ep]["length"] for ep in selected], dtype=np.int64)

    if sidecar is not None:
        specs = {spec["feature"]: spec for spec in sidecar["keys"].values()}
        for f, key, _ in plan:
            spec = specs.get(f)
            if spec is not None:
                try:
                    data[key] = data[key].astype(np.dtype(spec["dtype"]), copy=False).reshape(
                        (int(ends[-1]), *[int(s) for s in spec["shape"]]))
                except (TypeError, ValueError, KeyError) as e:
                    raise DatasetError(f"{os.path.join(root, DPJAX_META_PATH)}: bad spec for "
                                       f"'{key}': {spec!r}") from e
        meta = json.loads(json.dumps(sidecar["meta"]))
        if episodes is not None and isinstance(meta.get(PER_EPISODE_KEY), dict):
            meta[PER_EPISODE_KEY] = {name: [values[e] for e in selected]
                                     for name, values in meta[PER_EPISODE_KEY].items()}
    else:
        per_task = []
        for ep in selected:
            ts = rows[ep]["tasks"]
            if isinstance(ts, list) and ts:
                per_task.append(str(ts[0]))
            elif isinstance(ts, str):
                per_task.append(ts)
            else:
                per_task.append(tasks.get(episode_data[ep]["task_index"], ""))
        meta = {
            "fps": float(info["fps"]),
            "robot_type": info.get("robot_type"),
            "source": {"format": "lerobot", "version": version, "path": root,
                       "features": {key: f for f, key, _ in plan}},
            PER_EPISODE_KEY: {"task": per_task, "episode_index": list(selected)},
        }
        multi = [rows[ep]["tasks"] if isinstance(rows[ep]["tasks"], list) else [] for ep in selected]
        if any(len(t) > 1 for t in multi):
            meta[PER_EPISODE_KEY]["tasks"] = [[str(x) for x in t] for t in multi]
    store = EpisodeStore(data=data, episode_ends=ends, meta=meta)
    validate(store, where=root)
    return store


# ----------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------


class _Moments:
    """Mergeable float64 min/max/mean/M2 over the leading axis (Chan et al. merge)."""

    def __init__(self, x: np.ndarray):
        x = x.astype(np.float64)
        self.n = x.shape[0]
        self.min = x.min(axis=0)
        self.max = x.max(axis=0)
        self.mean = x.mean(axis=0)
        self.m2 = ((x - self.mean) ** 2).sum(axis=0)

    def merge(self, other: "_Moments") -> "_Moments":
        n = self.n + other.n
        delta = other.mean - self.mean
        self.m2 = self.m2 + other.m2 + delta**2 * (self.n * other.n / n)
        self.mean = self.mean + delta * (other.n / n)
        self.min = np.minimum(self.min, other.min)
        self.max = np.maximum(self.max, other.max)
        self.n = n
        return self

    def as_dict(self, shape: Sequence[int]) -> dict[str, list]:
        std = np.sqrt(self.m2 / self.n)
        return {
            "min": np.reshape(self.min, shape).tolist(),
            "max": np.reshape(self.max, shape).tolist(),
            "mean": np.reshape(self.mean, shape).tolist(),
            "std": np.reshape(std, shape).tolist(),
            "count": [int(self.n)],
        }


def _frame_stats(x: np.ndarray, video: bool) -> _Moments:
    """Per-episode moments; for video per channel over pixels scaled to [0, 1] like LeRobot."""
    if video:
        c = x.shape[-1]
        return _Moments(x.reshape(-1, c) / 255.0)
    return _Moments(x.reshape(x.shape[0], -1))


def _stats_shape(arr: np.ndarray, video: bool) -> list[int]:
    return [arr.shape[-1], 1, 1] if video else _feature_shape(arr)


def _concat_videos(av, inputs: list[str], offsets_s: list[float], out_path: str) -> None:
    """Remuxes same-settings video files back to back (no re-encoding), shifting timestamps.

    This is how LeRobot itself packs episode videos into one file; it is valid
    because every input comes from an identically configured encoder.
    """
    out = av.open(out_path, "w")
    try:
        out_stream = None
        for path, offset in zip(inputs, offsets_s):
            with av.open(path) as src:
                in_stream = src.streams.video[0]
                if out_stream is None:
                    out_stream = out.add_stream_from_template(in_stream)
                shift = round(offset / in_stream.time_base)
                for packet in src.demux(in_stream):
                    if packet.dts is None:  # demuxer flush packet
                        continue
                    packet.pts += shift
                    packet.dts += shift
                    packet.stream = out_stream
                    out.mux(packet)
    finally:
        out.close()


def _write_video_files(av, tmp: str, feature: str, arr: np.ndarray, starts: np.ndarray,
                       lengths: np.ndarray, fps: float, limit_bytes: float, chunks_size: int,
                       codec: str, pix_fmt: str, options: dict[str, str]) -> tuple[list[dict], dict]:
    """Encodes all episodes of one video key into size-limited video files.

    Each episode is encoded on its own first, so its size is known exactly;
    episodes are then packed back to back into files of at most
    ``limit_bytes`` (an episode larger than that gets a file of its own).
    Returns the per-episode episodes-table columns and the decoder-side stream
    info (codec name, pixel format).
    """
    scratch = os.path.join(tmp, ".episode-videos")
    os.makedirs(scratch, exist_ok=True)
    try:
        ep_files, sizes = [], []
        for ep, (s, n) in enumerate(zip(starts, lengths)):
            p = os.path.join(scratch, f"episode_{ep:06d}.mp4")
            encode_video(p, arr[int(s):int(s + n)], fps, codec, pix_fmt, options)
            ep_files.append(p)
            sizes.append(os.path.getsize(p))
        with av.open(ep_files[0]) as probe:
            ctx = probe.streams.video[0].codec_context
            stream_info = {"codec": ctx.name, "pix_fmt": ctx.pix_fmt}

        groups: list[list[int]] = []
        size = 0
        for ep, ep_size in enumerate(sizes):
            if groups and size + ep_size <= limit_bytes:
                groups[-1].append(ep)
                size += ep_size
            else:
                groups.append([ep])
                size = ep_size
        per_episode: list[dict] = [{} for _ in ep_files]
        chunk = file = 0
        for gi, group in enumerate(groups):
            if gi:
                chunk, file = _next_file(chunk, file, chunks_size)
            out = os.path.join(tmp, VIDEO_PATH.format(video_key=feature, chunk_index=chunk, file_index=file))
            os.makedirs(os.path.dirname(out), exist_ok=True)
            frames_before = np.concatenate([[0], np.cumsum(lengths[group])[:-1]])
            offsets = [int(f) / fps for f in frames_before]
            if len(group) == 1:
                os.replace(ep_files[group[0]], out)
            else:
                _concat_videos(av, [ep_files[ep] for ep in group], offsets, out)
            for ep, off in zip(group, offsets):
                per_episode[ep] = {
                    f"videos/{feature}/chunk_index": chunk,
                    f"videos/{feature}/file_index": file,
                    f"videos/{feature}/from_timestamp": off,
                    f"videos/{feature}/to_timestamp": off + int(lengths[ep]) / fps,
                }
    except av.FFmpegError as e:
        raise DatasetError(f"encoding video for '{feature}' with {codec}/{pix_fmt} failed: {e}") from e
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return per_episode, stream_info


def _tasks_table(pa, tasks: list[str]):
    """tasks.parquet as pandas writes it: task_index column, task strings as the index."""
    table = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)),
                      "task": pa.array(tasks, type=pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _is_video_candidate(arr: np.ndarray) -> bool:
    return arr.dtype == np.uint8 and arr.ndim == 4 and arr.shape[-1] == 3


def save_lerobot(
    store: EpisodeStore,
    path: str | os.PathLike,
    fps: float | None = None,
    robot_type: str = "unknown",
    task: str | Sequence[str] = "",
    overwrite: bool = False,
    video_keys: Sequence[str] | None = None,
    *,
    chunks_size: int = DEFAULT_CHUNKS_SIZE,
    data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
    video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    video_codec: str = "libx264",
    video_pix_fmt: str = "yuv444p",
    video_options: Mapping[str, str] | None = None,
) -> None:
    """Writes ``store`` to directory ``path`` as a LeRobot v3.0 dataset, atomically.

    Args:
      fps: frames per second; defaults to ``store.meta['fps']``.
      robot_type: info.json ``robot_type``.
      task: one task string for every episode, or a list with one per episode.
        With the default "" a string list ``meta['per_episode']['task']`` is used
        when present.
      overwrite: replace an existing directory (the old one survives until the
        new one is in place); otherwise an existing path is refused.
      video_keys: keys written as mp4 video. Default: every uint8 ``[N, H, W, 3]``
        key (needs PyAV). Pass ``[]`` to store such keys losslessly in parquet
        as plain uint8 features instead.
      chunks_size, data_files_size_in_mb, video_files_size_in_mb: LeRobot's
        limits: files per chunk directory and target size per file (a file
        holds whole episodes and is closed once it reaches the size).
      video_codec, video_pix_fmt, video_options: encoder settings. The default
        H.264 yuv444p at crf 0 is lossless in YUV, so decoded RGB differs from
        the input only by colour-conversion rounding (a few levels of 255);
        ``video_codec='libx264rgb', video_pix_fmt='rgb24'`` is bit-exact but
        less widely playable. LeRobot's own default (AV1 yuv420p crf 30) is
        far lossier.

    Keys are named by ``key_to_feature``; ``meta/dpjax.json`` keeps the exact
    keys, dtypes, shapes and meta so ``load_lerobot`` restores the store.
    stats.json holds float64 min/max/mean/std/count over all frames (video:
    per channel, pixels scaled to [0, 1], as LeRobot computes them).
    """
    where = f"save_lerobot {os.fspath(path)}"
    validate(store, where=where)
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not overwrite:
        raise _PathExistsError(f"{where}: path exists (--overwrite, or overwrite=True, replaces it)")
    if fps is None:
        fps = store.meta.get("fps")
        if fps is None:
            raise DatasetError(f"{where}: no fps given and store.meta has no 'fps'")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise DatasetError(f"{where}: fps must be a positive number, got {fps!r}")
    fps = float(fps)
    if not isinstance(chunks_size, int) or chunks_size <= 0:
        raise DatasetError(f"{where}: chunks_size must be a positive int, got {chunks_size!r}")
    for name, value in (("data_files_size_in_mb", data_files_size_in_mb),
                        ("video_files_size_in_mb", video_files_size_in_mb)):
        if not isinstance(value, (int, float)) or not value > 0:
            raise DatasetError(f"{where}: {name} must be positive, got {value!r}")

    n_eps, n_frames = store.n_episodes, store.n_frames
    starts, lengths = store.episode_starts(), store.episode_lengths()

    # Task strings per episode.
    if isinstance(task, str):
        per_ep = store.meta.get(PER_EPISODE_KEY, {}).get("task") if task == "" else None
        if isinstance(per_ep, list) and all(isinstance(t, str) for t in per_ep):
            episode_tasks = list(per_ep)
        else:
            episode_tasks = [task] * n_eps
    else:
        episode_tasks = list(task)
        if len(episode_tasks) != n_eps or not all(isinstance(t, str) for t in episode_tasks):
            raise DatasetError(f"{where}: task must be a string or {n_eps} strings (one per episode)")
    tasks = list(dict.fromkeys(episode_tasks))
    task_of = {t: i for i, t in enumerate(tasks)}

    # Which keys become video.
    if video_keys is None:
        videos = [k for k, v in sorted(store.data.items()) if _is_video_candidate(v)]
    else:
        videos = list(video_keys)
        for k in videos:
            if k not in store.data:
                raise DatasetError(f"{where}: video key '{k}' not in store (keys {sorted(store.data)})")
            if not _is_video_candidate(store.data[k]):
                raise DatasetError(f"{where}: video key '{k}' must be uint8 [N, H, W, 3], got "
                                   f"{store.data[k].dtype}{list(store.data[k].shape)}")
    pa, _, pq = _require_pyarrow()
    av = require_av(f"writing video keys {videos} (or pass video_keys=[] to store them in parquet)") \
        if videos else None

    # Feature names and specs.
    feature_of: dict[str, str] = {}
    owner: dict[str, str] = {}
    for key in sorted(store.data):
        f = key_to_feature(key)
        if f in BOOKKEEPING_FEATURES:
            raise DatasetError(f"{where}: key '{key}' maps to LeRobot bookkeeping column '{f}'; rename it")
        if f in owner:
            raise DatasetError(f"{where}: keys '{owner[f]}' and '{key}' both map to feature '{f}'")
        arr = store.data[key]
        if key not in videos and not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise DatasetError(f"{where}: key '{key}' has dtype {arr.dtype}; only numeric/bool arrays "
                               f"can be written")
        if np.issubdtype(arr.dtype, np.complexfloating):
            raise DatasetError(f"{where}: key '{key}' is complex; LeRobot has no complex dtype")
        owner[f] = key
        feature_of[key] = f
    features: dict[str, dict] = {}
    for key, f in feature_of.items():
        arr = store.data[key]
        if key in videos:
            features[f] = {"dtype": "video", "shape": [int(s) for s in arr.shape[1:]],
                           "names": ["height", "width", "channels"]}
        else:
            features[f] = {"dtype": arr.dtype.newbyteorder("=").name, "shape": _feature_shape(arr),
                           "names": None, "fps": _fps_for_json(fps)}
    for f, spec in BOOKKEEPING_FEATURES.items():
        features[f] = {**spec, "fps": _fps_for_json(fps)}

    parent, name = os.path.split(path)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=parent)
    try:
        # Bookkeeping columns over all frames.
        frame_index = np.concatenate([np.arange(n, dtype=np.int64) for n in lengths])
        book = {
            "timestamp": (frame_index / fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.repeat(np.arange(n_eps, dtype=np.int64), lengths),
            "index": np.arange(n_frames, dtype=np.int64),
            "task_index": np.repeat(np.array([task_of[t] for t in episode_tasks], dtype=np.int64), lengths),
        }

        # Data parquet files: whole episodes, a new file once the size limit is reached.
        parquet_keys = [k for k in feature_of if k not in videos]
        row_bytes = sum(store.data[k][0].nbytes for k in parquet_keys) + 8 * len(book)
        limit = data_files_size_in_mb * _MB
        groups: list[list[int]] = []
        size = 0.0
        for ep in range(n_eps):
            ep_bytes = row_bytes * int(lengths[ep])
            if groups and size + ep_bytes <= limit:
                groups[-1].append(ep)
                size += ep_bytes
            else:
                groups.append([ep])
                size = ep_bytes
        ep_rows: list[dict] = [{} for _ in range(n_eps)]
        chunk = file = 0
        for gi, group in enumerate(groups):
            if gi:
                chunk, file = _next_file(chunk, file, chunks_size)
            lo, hi = int(starts[group[0]]), int(starts[group[-1]] + lengths[group[-1]])
            columns = {feature_of[k]: _array_to_column(pa, store.data[k][lo:hi]) for k in parquet_keys}
            columns.update({c: pa.array(v[lo:hi]) for c, v in book.items()})
            out = os.path.join(tmp, DATA_PATH.format(chunk_index=chunk, file_index=file))
            os.makedirs(os.path.dirname(out), exist_ok=True)
            pq.write_table(pa.table(columns), out, compression="snappy")
            for ep in group:
                ep_rows[ep].update({"data/chunk_index": chunk, "data/file_index": file})

        # Videos.
        for k in videos:
            f = feature_of[k]
            per_ep, stream_info = _write_video_files(
                av, tmp, f, store.data[k], starts, lengths, fps, video_files_size_in_mb * _MB,
                chunks_size, video_codec, video_pix_fmt,
                {"crf": "0", "g": "2"} if video_options is None else dict(video_options))
            for ep, cols in enumerate(per_ep):
                ep_rows[ep].update(cols)
            h, w, c = (int(s) for s in store.data[k].shape[1:])
            features[f]["info"] = {
                "video.height": h, "video.width": w, "video.codec": stream_info["codec"],
                "video.pix_fmt": stream_info["pix_fmt"], "video.is_depth_map": False,
                "video.fps": _fps_for_json(fps), "video.channels": c, "has_audio": False,
            }

        # Stats: per episode (episodes table) and merged over all frames (stats.json).
        stat_sources = {feature_of[k]: (store.data[k], k in videos) for k in feature_of}
        stat_sources.update({c: (v, False) for c, v in book.items()})
        stats: dict[str, dict] = {}
        ep_stats_cols: dict[str, list] = {}
        for f, (arr, is_video) in stat_sources.items():
            shape = _stats_shape(arr, is_video)
            total = None
            for ep in range(n_eps):
                m = _frame_stats(arr[int(starts[ep]):int(starts[ep] + lengths[ep])], is_video)
                for stat, value in m.as_dict(shape).items():
                    ep_stats_cols.setdefault(f"stats/{f}/{stat}", []).append(value)
                total = m if total is None else total.merge(m)
            stats[f] = total.as_dict(shape)

        # Episodes table.
        ends = store.episode_ends
        table_cols: dict[str, Any] = {
            "episode_index": pa.array(np.arange(n_eps, dtype=np.int64)),
            "tasks": pa.array([[t] for t in episode_tasks], type=pa.list_(pa.string())),
            "length": pa.array(lengths.astype(np.int64)),
            "data/chunk_index": pa.array([r["data/chunk_index"] for r in ep_rows], type=pa.int64()),
            "data/file_index": pa.array([r["data/file_index"] for r in ep_rows], type=pa.int64()),
            "dataset_from_index": pa.array(starts.astype(np.int64)),
            "dataset_to_index": pa.array(ends.astype(np.int64)),
        }
        for k in videos:
            f = feature_of[k]
            for part, typ in (("chunk_index", pa.int64()), ("file_index", pa.int64()),
                              ("from_timestamp", pa.float64()), ("to_timestamp", pa.float64())):
                col = f"videos/{f}/{part}"
                table_cols[col] = pa.array([r[col] for r in ep_rows], type=typ)
        for col, values in ep_stats_cols.items():
            table_cols[col] = pa.array(values)
        table_cols["meta/episodes/chunk_index"] = pa.array(np.zeros(n_eps, dtype=np.int64))
        table_cols["meta/episodes/file_index"] = pa.array(np.zeros(n_eps, dtype=np.int64))
        ep_path = os.path.join(tmp, EPISODES_PATH.format(chunk_index=0, file_index=0))
        os.makedirs(os.path.dirname(ep_path), exist_ok=True)
        pq.write_table(pa.table(table_cols), ep_path, compression="snappy")

        pq.write_table(_tasks_table(pa, tasks), os.path.join(tmp, TASKS_PATH))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": n_eps,
            "total_frames": n_frames,
            "total_tasks": len(tasks),
            "chunks_size": chunks_size,
            "data_files_size_in_mb": data_files_size_in_mb,
            "video_files_size_in_mb": video_files_size_in_mb,
            "fps": _fps_for_json(fps),
            "splits": {"train": f"0:{n_eps}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if videos else None,
            "features": features,
        }
        _write_json(os.path.join(tmp, INFO_PATH), info)
        _write_json(os.path.join(tmp, STATS_PATH), stats)
        _write_json(os.path.join(tmp, DPJAX_META_PATH), {
            "format": DPJAX_META_FORMAT,
            "version": DPJAX_META_VERSION,
            "n_frames": n_frames,
            "n_episodes": n_eps,
            "keys": {k: {"feature": feature_of[k], "dtype": store.data[k].dtype.str,
                         "shape": [int(s) for s in store.data[k].shape[1:]], "video": k in videos}
                     for k in sorted(feature_of)},
            "meta": store.meta,
        })
        fsync_tree(tmp)

        install_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


__all__ = [
    "BOOKKEEPING_FEATURES",
    "CODEBASE_VERSION",
    "MissingDependencyError",
    "READABLE_VERSIONS",
    "feature_to_key",
    "is_lerobot",
    "key_to_feature",
    "load_lerobot",
    "save_lerobot",
]
