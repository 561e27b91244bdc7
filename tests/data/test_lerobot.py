"""Tests for LeRobot interop: v3.0 round trip, reading published v3.0/v2.1 layouts, errors.

The v3.0 and v2.1 fixtures are built here with pyarrow straight from the
published layout (huggingface/lerobot src/lerobot/datasets/utils.py path
templates, dataset_metadata.py episodes table), not through save_lerobot, so
the reader is checked against the format rather than against our writer.
"""

import glob
import json
import os
import sys

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from dpjax.data.episodes import DatasetError, EpisodeStore  # noqa: E402
from dpjax.data.lerobot import (  # noqa: E402
    DPJAX_META_PATH,
    MissingDependencyError,
    feature_to_key,
    is_lerobot,
    key_to_feature,
    load_lerobot,
    save_lerobot,
)

LENGTHS = [5, 9, 3, 7]
META = {
    "env": "pusht",
    "fps": 10.0,
    "seed": 3,
    "per_episode": {"success": [True, False, True, True], "strategy": ["a", "b", "a", "c"]},
}


def make_store(lengths=LENGTHS, seed=0, images=False):
    rng = np.random.default_rng(seed)
    eps = []
    for t in lengths:
        ep = {
            "obs/state": rng.normal(size=(t, 5)).astype(np.float32),
            "obs/keypoints": rng.normal(size=(t, 9, 2)).astype(np.float32),
            "action": rng.normal(size=(t, 2)).astype(np.float32),
            "state": rng.normal(size=(t, 5)).astype(np.float32),
            "reward": rng.normal(size=(t,)).astype(np.float64),
            "obs/flag": rng.random(size=(t, 1)) > 0.5,
            "step": np.arange(t, dtype=np.int32),
        }
        if images:
            yy, xx = np.mgrid[0:8, 0:10]
            base = np.stack([yy * 20, xx * 20, (yy + xx) * 10], axis=-1)
            ep["obs/images/top"] = np.stack(
                [(base + 7 * i + rng.integers(0, 4)) % 256 for i in range(t)]
            ).astype(np.uint8)
        eps.append(ep)
    meta = json.loads(json.dumps(META))
    if len(lengths) != len(LENGTHS):
        meta["per_episode"] = {"success": [True] * len(lengths)}
    return EpisodeStore.from_episodes(eps, meta)


def assert_same_store(got, want):
    assert sorted(got.data) == sorted(want.data)
    for k in want.data:
        assert got.data[k].dtype == want.data[k].dtype, k
        assert got.data[k].shape == want.data[k].shape, k
        assert got.data[k].tobytes() == want.data[k].tobytes(), k
    assert got.episode_ends.dtype == np.int64
    np.testing.assert_array_equal(got.episode_ends, want.episode_ends)
    assert got.meta == want.meta


# ----------------------------------------------------------------------------
# Round trip dpjax -> LeRobot v3.0 -> dpjax
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("tiny_files", [False, True])
def test_round_trip_exact(tmp_path, tiny_files):
    store = make_store()
    out = tmp_path / "ds"
    kw = dict(data_files_size_in_mb=0.0005, chunks_size=2) if tiny_files else {}
    save_lerobot(store, out, robot_type="pusht", task="push the T", **kw)
    files = sorted(glob.glob(str(out / "data" / "chunk-*" / "file-*.parquet")))
    if tiny_files:
        # ~150 bytes a frame, 524-byte limit: every episode in its own file, 2 files a chunk.
        assert len(files) == len(LENGTHS)
        assert os.path.isfile(out / "data" / "chunk-001" / "file-001.parquet")
    else:
        assert len(files) == 1
    assert is_lerobot(out)
    got = load_lerobot(out)
    assert_same_store(got, store)


def test_round_trip_episode_subset_keeps_per_episode_meta(tmp_path):
    store = make_store()
    save_lerobot(store, tmp_path / "ds", data_files_size_in_mb=0.0005)
    got = load_lerobot(tmp_path / "ds", episodes=[3, 1])
    assert_same_store(got, store.select([3, 1]))


def test_written_layout_matches_published_format(tmp_path):
    store = make_store()
    out = tmp_path / "ds"
    save_lerobot(store, out, robot_type="pusht", task="push the T",
                 data_files_size_in_mb=0.0005, chunks_size=3)
    info = json.loads((out / "meta" / "info.json").read_text())
    for key in ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
                "data_path", "video_path", "features"):
        assert key in info, key
    assert info["codebase_version"] == "v3.0"
    assert info["total_frames"] == sum(LENGTHS) and info["total_episodes"] == len(LENGTHS)
    assert info["total_tasks"] == 1 and info["fps"] == 10 and info["robot_type"] == "pusht"
    assert info["splits"] == {"train": f"0:{len(LENGTHS)}"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert feats["observation.state"]["dtype"] == "float32" and feats["observation.state"]["shape"] == [5]
    assert feats["observation.keypoints"]["shape"] == [9, 2]
    assert feats["action"]["shape"] == [2] and feats["state"]["shape"] == [5]
    assert feats["reward"] == {"dtype": "float64", "shape": [1], "names": None, "fps": 10}
    assert feats["obs.flag" if "obs.flag" in feats else "observation.flag"]["dtype"] == "bool"
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):
        assert feats[name]["dtype"] == dtype and feats[name]["shape"] == [1]
    assert not any("/" in f for f in feats)

    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(len(LENGTHS)))
    assert [e["length"] for e in eps] == LENGTHS
    assert all(e["tasks"] == ["push the T"] for e in eps)
    seen_files = set()
    total_rows = 0
    for e in eps:
        assert e["dataset_to_index"] - e["dataset_from_index"] == e["length"]
        rel = info["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
        assert os.path.isfile(out / rel), rel
        table = pq.read_table(out / rel)
        if rel not in seen_files:
            total_rows += table.num_rows
            seen_files.add(rel)
        rows = table.filter(pa.compute.equal(table["episode_index"], e["episode_index"]))
        assert rows["frame_index"].to_pylist() == list(range(e["length"]))
        assert rows["index"].to_pylist() == list(range(e["dataset_from_index"], e["dataset_to_index"]))
        np.testing.assert_allclose(rows["timestamp"].to_numpy(), np.arange(e["length"]) / 10, rtol=1e-6)
        assert set(rows.column_names) >= {"observation.state", "action", "timestamp", "frame_index",
                                          "episode_index", "index", "task_index"}
        assert rows.schema.field("observation.state").type == pa.list_(pa.float32(), 5)
        for stat in ("min", "max", "mean", "std", "count"):
            assert f"stats/observation.state/{stat}" in e
    assert total_rows == info["total_frames"]
    assert len(seen_files) > 1 and os.path.isdir(out / "data" / "chunk-001")  # 3 files a chunk

    stats = json.loads((out / "meta" / "stats.json").read_text())
    s = store.data["obs/state"].astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], s.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["std"], s.std(0), rtol=1e-10)
    np.testing.assert_array_equal(stats["observation.state"]["min"], s.min(0))
    assert stats["observation.state"]["count"] == [sum(LENGTHS)]
    assert stats["index"]["max"] == [sum(LENGTHS) - 1]

    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks["task"].to_pylist() == ["push the T"] and tasks["task_index"].to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert (out / DPJAX_META_PATH).is_file()
    assert not [p for p in os.listdir(tmp_path) if p != "ds"]  # no temp leftovers


def test_generic_read_of_our_output_without_sidecar(tmp_path):
    store = make_store()
    save_lerobot(store, tmp_path / "ds", task="push the T")
    os.remove(tmp_path / "ds" / DPJAX_META_PATH)
    got = load_lerobot(tmp_path / "ds")
    assert sorted(got.data) == sorted(store.data)  # default naming inverts key_to_feature
    np.testing.assert_array_equal(got.data["obs/state"], store.data["obs/state"])
    np.testing.assert_array_equal(got.data["reward"], store.data["reward"][:, None])  # shape [1]
    assert got.meta["fps"] == 10.0
    assert got.meta["per_episode"]["task"] == ["push the T"] * len(LENGTHS)
    assert got.meta["source"]["format"] == "lerobot" and got.meta["source"]["version"] == "v3.0"


def test_key_naming_rule():
    assert feature_to_key("observation.images.top") == "obs/images/top"
    assert feature_to_key("observation.environment_state") == "obs/environment_state"
    assert feature_to_key("action") == "action"
    assert feature_to_key("next.reward") == "next/reward"
    for key in ("obs/images/top", "obs/state", "action", "state", "next/reward"):
        assert feature_to_key(key_to_feature(key)) == key


# ----------------------------------------------------------------------------
# Fixtures written directly in the published layouts
# ----------------------------------------------------------------------------

FIX_LENGTHS = [4, 6, 5]
FIX_TASKS = ["push the T", "push the T", "reach"]


def fixture_episodes(seed=1):
    rng = np.random.default_rng(seed)
    return [{
        "observation.state": rng.normal(size=(t, 3)).astype(np.float32),
        "observation.environment_state": rng.normal(size=(t, 4)).astype(np.float32),
        "action": rng.normal(size=(t, 2)).astype(np.float32),
        "next.reward": rng.normal(size=t).astype(np.float32),
    } for t in FIX_LENGTHS]


def fixture_features(version):
    feats = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "z"]},
        "observation.environment_state": {"dtype": "float32", "shape": [4], "names": None},
        "action": {"dtype": "float32", "shape": [2], "names": {"motors": ["a", "b"]}},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if version == "v3.0":
        for f in feats.values():
            f["fps"] = 10
    return feats


def data_table(eps, ids, offset, task_index):
    """Frames of episodes ``ids`` as LeRobot writes them (HF datasets Sequence = fixed-size list)."""
    cols = {k: [] for k in ("observation.state", "observation.environment_state", "action",
                            "next.reward", "timestamp", "frame_index", "episode_index", "index",
                            "task_index")}
    for i in ids:
        t = FIX_LENGTHS[i]
        for k in ("observation.state", "observation.environment_state", "action", "next.reward"):
            cols[k].append(eps[i][k])
        cols["timestamp"].append((np.arange(t) / 10).astype(np.float32))
        cols["frame_index"].append(np.arange(t, dtype=np.int64))
        cols["episode_index"].append(np.full(t, i, dtype=np.int64))
        cols["index"].append(offset[i] + np.arange(t, dtype=np.int64))
        cols["task_index"].append(np.full(t, task_index[i], dtype=np.int64))
    cols = {k: np.concatenate(v) for k, v in cols.items()}
    out = {}
    for k, v in cols.items():
        if v.ndim == 2:
            flat = pa.array(v.reshape(-1))
            # One fixed-size list column and one variable list column: both occur in the wild.
            out[k] = (pa.ListArray.from_arrays(pa.array(np.arange(0, v.size + 1, v.shape[1], dtype=np.int32)),
                                               flat)
                      if k == "observation.environment_state"
                      else pa.FixedSizeListArray.from_arrays(flat, v.shape[1]))
        else:
            out[k] = pa.array(v)
    return pa.table(out)


def write_v30_fixture(root, eps=None, lengths_in_table=None):
    """3 episodes in 2 data files (chunk-000/file-000: ep 0-1, chunk-000/file-001: ep 2)."""
    eps = fixture_episodes() if eps is None else eps
    task_list = ["push the T", "reach"]
    task_index = [task_list.index(t) for t in FIX_TASKS]
    offset = np.concatenate([[0], np.cumsum(FIX_LENGTHS)[:-1]]).astype(int)
    files = {(0, 0): [0, 1], (0, 1): [2]}
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    for (c, f), ids in files.items():
        pq.write_table(data_table(eps, ids, offset, task_index),
                       root / "data" / f"chunk-{c:03d}" / f"file-{f:03d}.parquet")
    where = {i: cf for cf, ids in files.items() for i in ids}
    lengths = FIX_LENGTHS if lengths_in_table is None else lengths_in_table
    table_offset = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
    pq.write_table(pa.table({
        "episode_index": pa.array([0, 1, 2], type=pa.int64()),
        "tasks": pa.array([[t] for t in FIX_TASKS], type=pa.list_(pa.string())),
        "length": pa.array(lengths, type=pa.int64()),
        "data/chunk_index": pa.array([where[i][0] for i in range(3)], type=pa.int64()),
        "data/file_index": pa.array([where[i][1] for i in range(3)], type=pa.int64()),
        "dataset_from_index": pa.array(table_offset, type=pa.int64()),
        "dataset_to_index": pa.array(table_offset + np.array(lengths), type=pa.int64()),
        "meta/episodes/chunk_index": pa.array([0, 0, 0], type=pa.int64()),
        "meta/episodes/file_index": pa.array([0, 0, 0], type=pa.int64()),
    }), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table({"task_index": pa.array([0, 1], type=pa.int64()), "task": task_list}),
                   root / "meta" / "tasks.parquet")
    info = {
        "codebase_version": "v3.0", "robot_type": "so100", "total_episodes": 3,
        "total_frames": sum(FIX_LENGTHS), "total_tasks": 2, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": 10,
        "splits": {"train": "0:3"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None, "features": fixture_features("v3.0"),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return eps


def write_v21_fixture(root):
    eps = fixture_episodes(seed=2)
    task_list = ["push the T", "reach"]
    task_index = [task_list.index(t) for t in FIX_TASKS]
    offset = np.concatenate([[0], np.cumsum(FIX_LENGTHS)[:-1]]).astype(int)
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    for i in range(3):
        pq.write_table(data_table(eps, [i], offset, task_index),
                       root / "data" / "chunk-000" / f"episode_{i:06d}.parquet")
    with open(root / "meta" / "episodes.jsonl", "w") as f:
        for i in range(3):
            row = {"episode_index": i, "tasks": [FIX_TASKS[i]], "length": FIX_LENGTHS[i]}
            f.write(json.dumps(row) + "\n")
    with open(root / "meta" / "tasks.jsonl", "w") as f:
        for i, t in enumerate(task_list):
            f.write(json.dumps({"task_index": i, "task": t}) + "\n")
    with open(root / "meta" / "episodes_stats.jsonl", "w") as f:
        for i in range(3):
            f.write(json.dumps({"episode_index": i, "stats": {}}) + "\n")
    info = {
        "codebase_version": "v2.1", "robot_type": "aloha", "total_episodes": 3,
        "total_frames": sum(FIX_LENGTHS), "total_tasks": 2, "total_videos": 0, "total_chunks": 1,
        "chunks_size": 1000, "fps": 10, "splits": {"train": "0:3"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": fixture_features("v2.1"),
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return eps


def check_fixture_store(store, eps, root, version):
    assert sorted(store.data) == ["action", "next/reward", "obs/environment_state", "obs/state"]
    for src, key in (("observation.state", "obs/state"), ("observation.environment_state",
                     "obs/environment_state"), ("action", "action")):
        want = np.concatenate([e[src] for e in eps])
        assert store.data[key].dtype == np.float32
        np.testing.assert_array_equal(store.data[key], want)
    np.testing.assert_array_equal(store.data["next/reward"],
                                  np.concatenate([e["next.reward"] for e in eps])[:, None])
    np.testing.assert_array_equal(store.episode_ends, np.cumsum(FIX_LENGTHS))
    assert store.meta["fps"] == 10.0
    assert store.meta["per_episode"]["task"] == FIX_TASKS
    assert store.meta["per_episode"]["episode_index"] == [0, 1, 2]
    assert store.meta["source"] == {
        "format": "lerobot", "version": version, "path": str(root),
        "features": {"obs/state": "observation.state",
                     "obs/environment_state": "observation.environment_state",
                     "action": "action", "next/reward": "next.reward"},
    }


def test_reads_v30_fixture(tmp_path):
    root = tmp_path / "v3"
    eps = write_v30_fixture(root)
    assert is_lerobot(root) and not is_lerobot(tmp_path)
    store = load_lerobot(root)
    check_fixture_store(store, eps, root, "v3.0")
    assert store.meta["robot_type"] == "so100"

    sub = load_lerobot(root, episodes=[2, 0])
    np.testing.assert_array_equal(sub.episode_ends, [5, 9])
    np.testing.assert_array_equal(sub.data["obs/state"], np.concatenate([eps[2]["observation.state"],
                                                                         eps[0]["observation.state"]]))
    assert sub.meta["per_episode"] == {"task": ["reach", "push the T"], "episode_index": [2, 0]}


def test_reads_v21_fixture(tmp_path):
    root = tmp_path / "v21"
    eps = write_v21_fixture(root)
    store = load_lerobot(root)
    check_fixture_store(store, eps, root, "v2.1")
    assert store.meta["robot_type"] == "aloha"
    sub = load_lerobot(root, episodes=[1])
    np.testing.assert_array_equal(sub.data["action"], eps[1]["action"])


def test_key_map_restricts_and_renames(tmp_path):
    root = tmp_path / "v3"
    eps = write_v30_fixture(root)
    store = load_lerobot(root, key_map={"observation.environment_state": "obs/agent_pos"})
    assert sorted(store.data) == ["action", "obs/agent_pos"]  # action always kept
    np.testing.assert_array_equal(store.data["obs/agent_pos"],
                                  np.concatenate([e["observation.environment_state"] for e in eps]))
    store = load_lerobot(root, key_map={"action": "act", "observation.state": "obs/s"})
    assert sorted(store.data) == ["act", "obs/s"]
    with pytest.raises(DatasetError, match=r"key map \(--dataset_keys, --keys\) names features .*observation.nope"):
        load_lerobot(root, key_map={"observation.nope": "x"})
    with pytest.raises(DatasetError, match="both map to key 'a'"):
        load_lerobot(root, key_map={"observation.state": "a", "next.reward": "a"})


# ----------------------------------------------------------------------------
# Video and images
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("codec,pix_fmt,tol", [("libx264", "yuv444p", 3), ("libx264rgb", "rgb24", 0)])
def test_video_round_trip(tmp_path, codec, pix_fmt, tol):
    pytest.importorskip("av")
    store = make_store(images=True)
    out = tmp_path / "ds"
    # ~2-4 KB per episode of video: an 8 KB limit packs two or three episodes a file.
    save_lerobot(store, out, video_files_size_in_mb=0.008, video_codec=codec, video_pix_fmt=pix_fmt)
    info = json.loads((out / "meta" / "info.json").read_text())
    feat = info["features"]["observation.images.top"]
    assert feat["dtype"] == "video" and feat["shape"] == [8, 10, 3]
    assert feat["info"]["video.codec"] == "h264" and feat["info"]["video.fps"] == 10
    videos = sorted(glob.glob(str(out / "videos" / "observation.images.top" / "chunk-*" / "file-*.mp4")))
    assert len(videos) >= 2
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for e in eps:
        assert e["videos/observation.images.top/to_timestamp"] == pytest.approx(
            e["videos/observation.images.top/from_timestamp"] + e["length"] / 10)
    # Some file holds several episodes back to back: the later ones start at an offset.
    assert any(e["videos/observation.images.top/from_timestamp"] > 0 for e in eps)
    # Data parquet must not hold the video column.
    data_file = out / "data" / "chunk-000" / "file-000.parquet"
    assert "observation.images.top" not in pq.read_schema(data_file).names
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert np.array(stats["observation.images.top"]["mean"]).shape == (3, 1, 1)

    got = load_lerobot(out)
    img, want = got.data["obs/images/top"], store.data["obs/images/top"]
    assert img.dtype == np.uint8 and img.shape == want.shape
    err = np.abs(img.astype(int) - want.astype(int))
    assert err.max() <= tol, err.max()  # yuv444p crf 0: only RGB<->YUV rounding
    # Frames are matched to the right episode and time (frames differ by 7 levels a step).
    assert err.mean() < 1.0
    rest = {k: v for k, v in store.data.items() if k != "obs/images/top"}
    assert_same_store(EpisodeStore({k: got.data[k] for k in rest}, got.episode_ends, got.meta),
                      EpisodeStore(rest, store.episode_ends, store.meta))
    sub = load_lerobot(out, episodes=[2])
    np.testing.assert_array_equal(sub.data["obs/images/top"], img[14:17])


def test_image_video_keys_in_parquet_when_disabled(tmp_path):
    store = make_store(images=True)
    save_lerobot(store, tmp_path / "ds", video_keys=[])
    assert not os.path.exists(tmp_path / "ds" / "videos")
    assert_same_store(load_lerobot(tmp_path / "ds"), store)


def test_reads_png_image_feature(tmp_path):
    av = pytest.importorskip("av")
    root = tmp_path / "v3"
    write_v30_fixture(root)
    rng = np.random.default_rng(5)
    imgs = rng.integers(0, 256, size=(sum(FIX_LENGTHS), 6, 4, 3), dtype=np.uint8)

    def png(img):
        ctx = av.CodecContext.create("png", "w")
        ctx.width, ctx.height, ctx.pix_fmt = img.shape[1], img.shape[0], "rgb24"
        packets = ctx.encode(av.VideoFrame.from_ndarray(img, format="rgb24")) + ctx.encode()
        return b"".join(bytes(p) for p in packets)

    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    pos = 0
    for name in ("file-000.parquet", "file-001.parquet"):
        p = root / "data" / "chunk-000" / name
        t = pq.read_table(p)
        col = pa.array([{"bytes": png(imgs[pos + i]), "path": None} for i in range(t.num_rows)],
                       type=image_type)
        pos += t.num_rows
        pq.write_table(t.append_column("observation.image", col), p)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.image"] = {"dtype": "image", "shape": [3, 6, 4],
                                             "names": ["channels", "height", "width"]}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    store = load_lerobot(root)
    np.testing.assert_array_equal(store.data["obs/image"], imgs)


# ----------------------------------------------------------------------------
# Corrupt / incomplete datasets
# ----------------------------------------------------------------------------


def test_missing_info_and_unsupported_version(tmp_path):
    with pytest.raises(DatasetError, match="missing meta/info.json"):
        load_lerobot(tmp_path)
    root = tmp_path / "v3"
    write_v30_fixture(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["codebase_version"] = "v1.6"
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"info.json: unsupported codebase_version 'v1.6'"):
        load_lerobot(root)


def test_missing_parquet_named_by_layout(tmp_path):
    root = tmp_path / "v3"
    write_v30_fixture(root)
    os.remove(root / "data" / "chunk-000" / "file-001.parquet")
    load_lerobot(root, episodes=[0, 1])  # the other file is still readable
    with pytest.raises(DatasetError, match=r"missing data file .*chunk-000/file-001.parquet.*episode 2"):
        load_lerobot(root)

    root = tmp_path / "v21"
    write_v21_fixture(root)
    os.remove(root / "data" / "chunk-000" / "episode_000001.parquet")
    with pytest.raises(DatasetError, match=r"missing data file .*episode_000001.parquet"):
        load_lerobot(root)


def test_episode_length_mismatch(tmp_path):
    root = tmp_path / "v3"
    write_v30_fixture(root, lengths_in_table=[4, 7, 4])  # same total, episode 1 claims 7 of its 6 rows
    with pytest.raises(DatasetError, match=r"file-000.parquet: episode 1 has 6 data rows but the episodes "
                                           r"table .* gives length 7"):
        load_lerobot(root)
    # A length that disagrees with the table's own from/to indices.
    p = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(p)
    pq.write_table(t.set_column(t.schema.get_field_index("length"), "length",
                                pa.array([4, 6, 9], type=pa.int64())), p)
    with pytest.raises(DatasetError, match=r"episode 1 length 6 does not match dataset_to_index - "
                                           r"dataset_from_index = 7"):
        load_lerobot(root)

    root = tmp_path / "v21"
    write_v21_fixture(root)
    lines = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    lines[2] = json.dumps({"episode_index": 2, "tasks": ["reach"], "length": 4})
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match="total_frames is 15, episode lengths sum to 14"):
        load_lerobot(root)


def test_nan_in_column(tmp_path):
    eps = fixture_episodes()
    eps[1]["action"][3, 1] = np.nan
    root = tmp_path / "v3"
    write_v30_fixture(root, eps=eps)
    with pytest.raises(DatasetError, match=r"file-000.parquet: episode 1: column 'action' has non-finite "
                                           r"value nan at frame 3"):
        load_lerobot(root)
    # A dpjax store with NaN is refused on write by episodes.validate.
    store = make_store()
    store.data["obs/state"][6, 2] = np.inf
    with pytest.raises(DatasetError,
                       match=r"key 'obs/state' has non-finite value inf in episode 1 at frame 1"):
        save_lerobot(store, tmp_path / "out")
    assert not os.path.exists(tmp_path / "out")


def test_missing_column_for_declared_feature(tmp_path):
    root = tmp_path / "v3"
    write_v30_fixture(root)
    p = root / "data" / "chunk-000" / "file-001.parquet"
    t = pq.read_table(p)
    pq.write_table(t.drop_columns(["observation.state"]), p)
    with pytest.raises(DatasetError, match=r"file-001.parquet: missing columns \['observation.state'\] "
                                           r"declared in info.json"):
        load_lerobot(root)


def test_bad_bookkeeping_columns(tmp_path):
    root = tmp_path / "v3"
    write_v30_fixture(root)
    p = root / "data" / "chunk-000" / "file-001.parquet"
    t = pq.read_table(p)
    fi = t["frame_index"].to_numpy().copy()
    fi[2] = 7
    pq.write_table(t.set_column(t.schema.get_field_index("frame_index"), "frame_index", pa.array(fi)), p)
    with pytest.raises(DatasetError, match=r"episode 2: frame_index must count 0..4, row 2 has 7"):
        load_lerobot(root)


def test_overwrite_refused_and_replace(tmp_path):
    store = make_store()
    out = tmp_path / "ds"
    save_lerobot(store, out)
    with pytest.raises(DatasetError, match="path exists .*overwrite=True"):
        save_lerobot(make_store(seed=9), out)
    assert_same_store(load_lerobot(out), store)  # untouched
    other = make_store(seed=9)
    save_lerobot(other, out, overwrite=True)
    assert_same_store(load_lerobot(out), other)
    assert sorted(os.listdir(tmp_path)) == ["ds"]


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    import dpjax.data.lerobot as lr

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(lr, "_tasks_table", boom)  # fails after the data files are written
    with pytest.raises(RuntimeError, match="disk full"):
        save_lerobot(make_store(), tmp_path / "ds")
    assert os.listdir(tmp_path) == []


def test_save_rejects_bad_input(tmp_path):
    store = make_store()
    store.meta.pop("fps")
    with pytest.raises(DatasetError, match="no fps given"):
        save_lerobot(store, tmp_path / "a")
    bad = EpisodeStore({"timestamp": np.zeros((3, 1), np.float32)}, np.array([3]), {"fps": 10})
    with pytest.raises(DatasetError, match="bookkeeping column 'timestamp'"):
        save_lerobot(bad, tmp_path / "b")
    clash = EpisodeStore({"a/b": np.zeros((3, 1)), "a.b": np.zeros((3, 1))}, np.array([3]), {"fps": 10})
    with pytest.raises(DatasetError, match="both map to feature 'a.b'"):
        save_lerobot(clash, tmp_path / "c")
    assert os.listdir(tmp_path) == []


def test_missing_pyarrow_message(tmp_path, monkeypatch):
    for name in ("pyarrow", "pyarrow.parquet", "pyarrow.compute"):
        monkeypatch.setitem(sys.modules, name, None)  # makes `import pyarrow` raise ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'dpjax\[lerobot\]'"):
        load_lerobot(tmp_path)
    with pytest.raises(ImportError):
        save_lerobot(make_store(), tmp_path / "ds")


def test_stale_sidecar_is_ignored_with_warning(tmp_path):
    store = make_store()
    save_lerobot(store, tmp_path / "ds")
    side = json.loads((tmp_path / "ds" / DPJAX_META_PATH).read_text())
    side["n_frames"] += 1  # as if LeRobot tools had edited the dataset since
    (tmp_path / "ds" / DPJAX_META_PATH).write_text(json.dumps(side))
    with pytest.warns(UserWarning, match="dpjax.json: ignored"):
        got = load_lerobot(tmp_path / "ds")
    assert got.meta["source"]["format"] == "lerobot" and "env" not in got.meta
    assert got.data["reward"].shape == (sum(LENGTHS), 1)  # LeRobot shape, not the dpjax one


def test_missing_av_message(tmp_path, monkeypatch):
    pytest.importorskip("av")
    store = make_store(lengths=[3, 2], images=True)
    save_lerobot(store, tmp_path / "ds")
    monkeypatch.setitem(sys.modules, "av", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'dpjax\[video\]'"):
        load_lerobot(tmp_path / "ds")
    with pytest.raises(MissingDependencyError, match=r"video_keys=\[\]"):
        save_lerobot(store, tmp_path / "ds2")
    # Without the video key the rest still loads.
    got = load_lerobot(tmp_path / "ds", key_map={"observation.state": "obs/state"})
    np.testing.assert_array_equal(got.data["obs/state"], store.data["obs/state"])
