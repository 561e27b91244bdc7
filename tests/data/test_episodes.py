"""Tests for the episode store: construction, selection, save/load and validation."""

import json
import os
import zipfile

import numpy as np
import pytest

from dpjax.data.episodes import (
    DATA_FILE,
    META_FILE,
    DatasetError,
    EpisodeStore,
    load,
    validate,
)


def make_episodes(lengths, seed=0):
    rng = np.random.default_rng(seed)
    eps = []
    for t in lengths:
        eps.append({
            "obs/state": rng.normal(size=(t, 5)).astype(np.float32),
            "obs/keypoints": rng.normal(size=(t, 9, 2)).astype(np.float32),
            "action": rng.normal(size=(t, 2)).astype(np.float64),
            "step": np.arange(t, dtype=np.int32),
        })
    return eps


META = {"env": "pusht", "seed": 3, "fps": 10, "per_episode": {"success": [True, False, True]}}


@pytest.fixture
def store():
    return EpisodeStore.from_episodes(make_episodes([4, 7, 1]), META)


def test_from_episodes_layout(store):
    eps = make_episodes([4, 7, 1])
    assert store.n_episodes == 3
    assert store.n_frames == 12
    np.testing.assert_array_equal(store.episode_ends, [4, 11, 12])
    assert store.episode_ends.dtype == np.int64
    np.testing.assert_array_equal(store.episode_lengths(), [4, 7, 1])
    np.testing.assert_array_equal(store.episode_starts(), [0, 4, 11])
    for i, ep in enumerate(eps):
        got = store.episode(i)
        assert sorted(got) == sorted(ep)
        for k in ep:
            np.testing.assert_array_equal(got[k], ep[k])
            assert got[k].dtype == ep[k].dtype
    np.testing.assert_array_equal(store.episode(-1)["step"], [0])
    with pytest.raises(IndexError):
        store.episode(3)


def test_select_reorders_and_subsets_per_episode_meta(store):
    eps = make_episodes([4, 7, 1])
    sub = store.select([2, 0])
    np.testing.assert_array_equal(sub.episode_ends, [1, 5])
    for j, i in enumerate([2, 0]):
        for k in eps[i]:
            np.testing.assert_array_equal(sub.episode(j)[k], eps[i][k])
    assert sub.meta["per_episode"]["success"] == [True, True]
    assert sub.meta["env"] == "pusht"
    # The original is untouched.
    assert store.meta["per_episode"]["success"] == [True, False, True]
    with pytest.raises(DatasetError, match="duplicate"):
        store.select([1, 1])
    with pytest.raises(IndexError):
        store.select([5])


@pytest.mark.parametrize(
    "episodes, match",
    [
        ([], "no episodes"),
        ([{"a": np.zeros((2, 1))}, {"b": np.zeros((2, 1))}], "episode 1 has keys"),
        ([{"a": np.zeros((2, 1)), "b": np.zeros((3,))}], "has 3 frames"),
        ([{"a": np.zeros((2, 1))}, {"a": np.zeros((2, 2))}], "episode 1 key 'a'"),
        ([{"a": np.zeros((2, 1), np.float32)}, {"a": np.zeros((2, 1), np.float64)}], "episode 1 key 'a'"),
        ([{"a": np.zeros((2, 1))}, {"a": np.zeros((0, 1))}], "episode 1 is empty"),
    ],
)
def test_from_episodes_rejects_inconsistent_input(episodes, match):
    with pytest.raises(DatasetError, match=match):
        EpisodeStore.from_episodes(episodes, {})


def test_nan_reports_key_episode_and_frame():
    eps = make_episodes([4, 7, 1])
    eps[1]["obs/keypoints"][5, 3, 1] = np.inf
    with pytest.raises(DatasetError, match=r"'obs/keypoints'.*episode 1 at frame 5"):
        EpisodeStore.from_episodes(eps, {})
    eps = make_episodes([4, 7, 1])
    eps[2]["action"][0, 0] = np.nan
    with pytest.raises(DatasetError, match=r"'action'.*episode 2 at frame 0"):
        EpisodeStore.from_episodes(eps, {})


def test_validate_rejects_bad_stores(store):
    d = dict(store.data)
    with pytest.raises(DatasetError, match="strictly increasing"):
        validate(EpisodeStore(d, np.array([4, 4, 12]), {}))
    with pytest.raises(DatasetError, match="length 0"):
        validate(EpisodeStore(d, np.array([0, 4, 12]), {}))
    with pytest.raises(DatasetError, match="leading axis 13"):
        validate(EpisodeStore(d, np.array([4, 11, 13]), {}))
    with pytest.raises(DatasetError, match="JSON"):
        validate(EpisodeStore(d, store.episode_ends, {"x": object()}))
    with pytest.raises(DatasetError, match="one entry per episode"):
        validate(EpisodeStore(d, store.episode_ends, {"per_episode": {"success": [True]}}))
    with pytest.raises(DatasetError, match="object dtype"):
        validate(EpisodeStore({"a": np.empty(12, dtype=object)}, store.episode_ends, {}))


def test_save_load_round_trip(store, tmp_path):
    path = tmp_path / "ds"
    store.save(path)
    assert sorted(os.listdir(path)) == sorted([META_FILE, DATA_FILE])
    # Nothing but the dataset itself is left in the parent (no temp dirs).
    assert os.listdir(tmp_path) == ["ds"]
    header = json.loads((path / META_FILE).read_text())
    assert header["n_frames"] == 12 and header["n_episodes"] == 3
    assert header["keys"]["obs/keypoints"]["shape"] == [9, 2]
    assert header["meta"] == META
    back = load(path)
    assert back.meta == META
    np.testing.assert_array_equal(back.episode_ends, store.episode_ends)
    assert sorted(back.data) == sorted(store.data)
    for k, v in store.data.items():
        assert back.data[k].dtype == v.dtype
        np.testing.assert_array_equal(back.data[k], v)
    # The npz holds no pickled objects.
    with np.load(path / DATA_FILE, allow_pickle=False) as z:
        assert set(z.files) == {"episode_ends"} | {"data/" + k for k in store.data}


def test_save_refuses_to_clobber_and_overwrite_replaces(store, tmp_path):
    path = tmp_path / "ds"
    store.save(path)
    other = store.select([1])
    with pytest.raises(FileExistsError):
        other.save(path)
    assert load(path).n_episodes == 3
    other.save(path, overwrite=True)
    assert load(path).n_episodes == 1
    assert os.listdir(tmp_path) == ["ds"]


def test_failed_save_keeps_existing_dataset(store, tmp_path):
    path = tmp_path / "ds"
    store.save(path)
    bad = EpisodeStore(dict(store.data), store.episode_ends, {"x": object()})
    with pytest.raises(DatasetError):
        bad.save(path, overwrite=True)
    assert load(path).n_episodes == 3
    assert os.listdir(tmp_path) == ["ds"]


def rewrite_npz(path, arrays):
    with open(path / DATA_FILE, "wb") as f:
        np.savez(f, **arrays)


def read_npz(path):
    with np.load(path / DATA_FILE) as z:
        return {k: z[k] for k in z.files}


def test_load_errors(store, tmp_path):
    with pytest.raises(DatasetError, match="no dataset directory"):
        load(tmp_path / "missing")

    def fresh(name):
        p = tmp_path / name
        store.save(p)
        return p

    p = fresh("no_meta")
    os.remove(p / META_FILE)
    with pytest.raises(DatasetError, match="missing meta.json"):
        load(p)

    p = fresh("bad_json")
    (p / META_FILE).write_text("{not json")
    with pytest.raises(DatasetError, match="cannot parse JSON"):
        load(p)

    p = fresh("bad_version")
    h = json.loads((p / META_FILE).read_text())
    h["version"] = 99
    (p / META_FILE).write_text(json.dumps(h))
    with pytest.raises(DatasetError, match="unknown format version 99"):
        load(p)

    p = fresh("missing_key")
    arrays = read_npz(p)
    del arrays["data/action"]
    rewrite_npz(p, arrays)
    with pytest.raises(DatasetError, match=r"missing arrays \['data/action'\]"):
        load(p)

    p = fresh("wrong_dtype")
    arrays = read_npz(p)
    arrays["data/action"] = arrays["data/action"].astype(np.float32)
    rewrite_npz(p, arrays)
    with pytest.raises(DatasetError, match="'action' has dtype float32"):
        load(p)

    p = fresh("wrong_shape")
    arrays = read_npz(p)
    arrays["data/obs/state"] = arrays["data/obs/state"][:, :4]
    rewrite_npz(p, arrays)
    with pytest.raises(DatasetError, match="'obs/state' has shape"):
        load(p)

    p = fresh("bad_ends")
    arrays = read_npz(p)
    arrays["episode_ends"] = np.array([4, 3, 12])
    rewrite_npz(p, arrays)
    with pytest.raises(DatasetError, match="strictly increasing"):
        load(p)

    p = fresh("nan")
    arrays = read_npz(p)
    arrays["data/obs/state"][6, 2] = np.nan
    rewrite_npz(p, arrays)
    with pytest.raises(DatasetError, match=r"'obs/state'.*episode 1 at frame 2"):
        load(p)

    p = fresh("pickled")
    arrays = read_npz(p)
    arrays["data/step"] = np.array([None] * 12, dtype=object)
    rewrite_npz(p, arrays)
    with pytest.raises(DatasetError, match="data/step"):
        load(p)

    p = fresh("truncated")
    raw = (p / DATA_FILE).read_bytes()
    (p / DATA_FILE).write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match=DATA_FILE):
        load(p)

    p = fresh("not_zip")
    (p / DATA_FILE).write_bytes(b"garbage" * 10)
    with pytest.raises(DatasetError, match="cannot open"):
        load(p)


def test_corrupted_member_is_reported(store, tmp_path):
    # Flip bytes inside one stored member so the zip CRC check fails on read.
    p = tmp_path / "crc"
    store.save(p)
    with zipfile.ZipFile(p / DATA_FILE) as z:
        info = z.getinfo("data/action.npy")
    raw = bytearray((p / DATA_FILE).read_bytes())
    # The local header's name/extra lengths can differ from the central directory's.
    h = info.header_offset
    name_len = int.from_bytes(raw[h + 26 : h + 28], "little")
    extra_len = int.from_bytes(raw[h + 28 : h + 30], "little")
    data_start = h + 30 + name_len + extra_len
    pos = data_start + info.compress_size - 8  # inside the array payload
    raw[pos : pos + 8] = b"\x00\x01\x02\x03\x04\x05\x06\x07"
    (p / DATA_FILE).write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="data/action"):
        load(p)
