"""diffusion_policy zarr replay buffers: reference layout read, exact round trip, bad input."""
from __future__ import annotations

import os
import zipfile

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")

from dpjax.data import EpisodeStore, DatasetError  # noqa: E402
from dpjax.data import zarr_io  # noqa: E402


def _store(seed=0):
    rng = np.random.default_rng(seed)
    lengths = [5, 9, 3, 12]
    eps = [{"obs/state": rng.normal(size=(n, 5)).astype(np.float32),
            "obs/keypoints": rng.normal(size=(n, 18)).astype(np.float32),
            "action": rng.uniform(0, 512, size=(n, 2)).astype(np.float32),
            "state": rng.normal(size=(n, 5)).astype(np.float64)} for n in lengths]
    meta = {"env": "pusht", "fps": 10.0,
            "per_episode": {"success": [True, False, True, True], "strategy": [0, 1, 1, 0]}}
    return EpisodeStore.from_episodes(eps, meta)


def _reference_buffer(path, ends, n_total=None, compressor=True):
    """The layout diffusion_policy's ReplayBuffer writes (zarr v2, Blosc-compressed arrays)."""
    rng = np.random.default_rng(1)
    n = int(n_total or ends[-1])
    root = zarr.open_group(path, mode="w", zarr_format=2)
    data = root.require_group("data")
    arrays = {"action": rng.uniform(0, 512, (n, 2)).astype(np.float32),
              "state": rng.uniform(0, 512, (n, 5)).astype(np.float32),
              "keypoint": rng.uniform(0, 512, (n, 9, 2)).astype(np.float32)}
    kw = {}
    if compressor:
        from numcodecs import Blosc
        kw = {"compressors": Blosc(cname="zstd", clevel=5, shuffle=Blosc.NOSHUFFLE)}
    for k, a in arrays.items():
        data.create_array(k, shape=a.shape, dtype=a.dtype, chunks=(4,) + a.shape[1:], **kw)[...] = a
    root.require_group("meta").create_array("episode_ends", data=np.asarray(ends, np.int64))
    return arrays


def test_round_trip_is_exact(tmp_path):
    store = _store()
    zarr_io.save_zarr(store, tmp_path / "buf.zarr", chunk_frames=4)
    assert zarr_io.is_zarr(tmp_path / "buf.zarr")
    back = zarr_io.load_zarr(tmp_path / "buf.zarr")
    assert sorted(back.data) == sorted(store.data)
    for k in store.data:
        assert back.data[k].dtype == store.data[k].dtype
        np.testing.assert_array_equal(back.data[k], store.data[k])
    np.testing.assert_array_equal(back.episode_ends, store.episode_ends)
    assert back.meta == store.meta


def test_reads_reference_layout_directory_and_zip(tmp_path):
    ends = [4, 10, 17]
    arrays = _reference_buffer(str(tmp_path / "ref.zarr"), ends)
    store = zarr_io.load_zarr(tmp_path / "ref.zarr")
    assert sorted(store.data) == ["action", "keypoint", "state"]
    np.testing.assert_array_equal(store.episode_ends, ends)
    np.testing.assert_array_equal(store.episode(1)["keypoint"], arrays["keypoint"][4:10])
    assert store.meta["source"]["format"] == "zarr"

    # The reference datasets are shipped as zip stores of the same tree.
    zpath = tmp_path / "ref.zarr.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        for dirpath, _, files in os.walk(tmp_path / "ref.zarr"):
            for f in files:
                full = os.path.join(dirpath, f)
                zf.write(full, os.path.relpath(full, tmp_path / "ref.zarr"))
    assert zarr_io.is_zarr(zpath)
    z = zarr_io.load_zarr(zpath)
    np.testing.assert_array_equal(z.data["action"], arrays["action"])


def test_key_map_renames_and_selects(tmp_path):
    arrays = _reference_buffer(str(tmp_path / "ref.zarr"), [6, 12], compressor=False)
    store = zarr_io.load_zarr(tmp_path / "ref.zarr",
                              key_map={"keypoint": "obs/keypoints", "action": "action"})
    assert sorted(store.data) == ["action", "obs/keypoints"]
    np.testing.assert_array_equal(store.data["obs/keypoints"], arrays["keypoint"])
    with pytest.raises(DatasetError, match=r"\['img'\] not in data/"):
        zarr_io.load_zarr(tmp_path / "ref.zarr", key_map={"img": "obs/image"})


def test_preallocated_tail_past_last_episode_is_dropped(tmp_path):
    arrays = _reference_buffer(str(tmp_path / "ref.zarr"), [3, 8], n_total=12)
    store = zarr_io.load_zarr(tmp_path / "ref.zarr")
    assert store.n_frames == 8
    np.testing.assert_array_equal(store.data["state"], arrays["state"][:8])


def test_bad_buffers_are_named(tmp_path):
    _reference_buffer(str(tmp_path / "short.zarr"), [3, 30], n_total=20)   # ends past the data
    with pytest.raises(DatasetError, match="has 20 frames but meta/episode_ends ends at 30"):
        zarr_io.load_zarr(tmp_path / "short.zarr")
    root = zarr.open_group(str(tmp_path / "nan.zarr"), mode="w", zarr_format=2)
    a = np.zeros((6, 2), np.float32)
    a[4, 1] = np.nan
    root.require_group("data").create_array("action", data=a)
    root.require_group("meta").create_array("episode_ends", data=np.array([2, 6]))
    with pytest.raises(DatasetError, match="non-finite|NaN"):
        zarr_io.load_zarr(tmp_path / "nan.zarr")
    root = zarr.open_group(str(tmp_path / "noends.zarr"), mode="w", zarr_format=2)
    root.require_group("data").create_array("action", data=a)
    root.require_group("meta")
    with pytest.raises(DatasetError, match="episode_ends is missing"):
        zarr_io.load_zarr(tmp_path / "noends.zarr")
    with pytest.raises(FileNotFoundError):
        zarr_io.load_zarr(tmp_path / "absent.zarr")


def test_save_refuses_to_overwrite_and_keeps_the_old_buffer(tmp_path):
    store = _store()
    zarr_io.save_zarr(store, tmp_path / "buf.zarr")
    with pytest.raises(FileExistsError):
        zarr_io.save_zarr(_store(seed=3), tmp_path / "buf.zarr")
    np.testing.assert_array_equal(zarr_io.load_zarr(tmp_path / "buf.zarr").data["action"],
                                  store.data["action"])
    zarr_io.save_zarr(_store(seed=3), tmp_path / "buf.zarr", overwrite=True)
    np.testing.assert_array_equal(zarr_io.load_zarr(tmp_path / "buf.zarr").data["action"],
                                  _store(seed=3).data["action"])
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []
