"""Tests for window enumeration/gathering against a brute-force padding model."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.data.episodes import DatasetError, EpisodeStore
from dpjax.data.windows import (
    WindowDataset,
    gather_windows,
    make_windows,
    policy_windows,
    sample_rows,
    sequential_rows,
    split_episodes,
)


def brute_force_windows(frames_per_episode, horizon, pad_before, pad_after):
    """Reference rule written out literally: pad each episode by repeating its
    first/last frame, then take every contiguous slice of ``horizon`` frames."""
    out = []
    for frames in frames_per_episode:
        padded = [frames[0]] * pad_before + list(frames) + [frames[-1]] * pad_after
        for j in range(len(padded) - horizon + 1):
            out.append(padded[j : j + horizon])
    return out


def random_case(rng):
    horizon = int(rng.integers(1, 10))
    pad_before = int(rng.integers(0, horizon))
    pad_after = int(rng.integers(0, horizon))
    lengths = rng.integers(1, 2 * horizon + 3, size=int(rng.integers(1, 8)))
    return horizon, pad_before, pad_after, [int(x) for x in lengths]


def flat_frames(lengths):
    """Per-episode lists of global frame ids for back-to-back episodes."""
    out, start = [], 0
    for n in lengths:
        out.append(list(range(start, start + n)))
        start += n
    return out


@pytest.mark.parametrize("seed", range(40))
def test_windows_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    horizon, pb, pa, lengths = random_case(rng)
    ends = np.cumsum(lengths)
    windows, n_short = make_windows(ends, horizon, pb, pa)
    assert windows.dtype == np.int32 and windows.shape[1] == 3

    expected = brute_force_windows(flat_frames(lengths), horizon, pb, pa)
    assert windows.shape[0] == len(expected)
    assert n_short == sum(1 for n in lengths if n + pb + pa < horizon)

    # The table's gather rule, as documented (clip to the window's own
    # episode), reproduces the brute-force windows frame for frame.
    idx = np.clip(windows[:, 2:3] + np.arange(horizon), windows[:, 0:1], windows[:, 1:2] - 1)
    np.testing.assert_array_equal(idx.reshape(-1, horizon), np.array(expected).reshape(-1, horizon))
    # gather_windows itself (one eager compile per shape, so only some seeds).
    if seed % 8 == 0:
        rows = jnp.arange(windows.shape[0])
        got = gather_windows({"id": jnp.arange(int(ends[-1]))}, windows, rows, horizon)["id"]
        np.testing.assert_array_equal(np.asarray(got).reshape(-1, horizon), idx.reshape(-1, horizon))

    # Padding lies only within the stated bounds.
    assert np.all(windows[:, 2] >= windows[:, 0] - pb)
    assert np.all(windows[:, 2] + horizon <= windows[:, 1] + pa)


def test_gather_real_data_with_trailing_dims_under_jit():
    rng = np.random.default_rng(1)
    lengths = [3, 9, 1, 5]
    horizon, pb, pa = 6, 1, 3
    ends = np.cumsum(lengths)
    data = {
        "obs/keypoints": rng.normal(size=(ends[-1], 4, 2)).astype(np.float32),
        "action": rng.normal(size=(ends[-1], 2)).astype(np.float32),
    }
    windows, n_short = make_windows(ends, horizon, pb, pa)
    assert n_short == 1  # only the length-1 episode: 1 + 1 + 3 < 6
    rows = jnp.array(rng.integers(0, windows.shape[0], size=16), dtype=jnp.int32)
    f = jax.jit(gather_windows, static_argnums=3)
    got = f({k: jnp.asarray(v) for k, v in data.items()}, jnp.asarray(windows), rows, horizon)
    for k, v in data.items():
        per_ep = np.split(v, ends[:-1])
        expected = np.stack(brute_force_windows(per_ep, horizon, pb, pa))
        assert got[k].shape == (16, horizon, *v.shape[1:])
        np.testing.assert_array_equal(np.asarray(got[k]), expected[np.asarray(rows)])


def test_episode_indices_subset_and_short_count():
    lengths = [2, 8, 3, 10]
    ends = np.cumsum(lengths)
    horizon, pb, pa = 8, 1, 2  # episodes need >= 5 frames
    windows, n_short = make_windows(ends, horizon, pb, pa, episode_indices=[3, 0, 1])
    assert n_short == 1
    frames = flat_frames(lengths)
    expected = brute_force_windows([frames[3], frames[1]], horizon, pb, pa)
    got = gather_windows({"id": jnp.arange(ends[-1])}, windows, jnp.arange(len(windows)), horizon)
    np.testing.assert_array_equal(np.asarray(got["id"]), np.array(expected))

    none, n_short = make_windows(ends, horizon, pb, pa, episode_indices=[0, 2])
    assert none.shape == (0, 3) and n_short == 2


def test_invalid_window_args():
    ends = np.array([5, 9])
    with pytest.raises(ValueError, match="pad_before"):
        make_windows(ends, 4, 4, 0)
    with pytest.raises(ValueError, match="pad_after"):
        make_windows(ends, 4, 0, -1)
    with pytest.raises(ValueError, match="horizon"):
        make_windows(ends, 0, 0, 0)
    with pytest.raises(DatasetError, match="strictly increasing"):
        make_windows(np.array([5, 5]), 4, 0, 0)
    with pytest.raises(IndexError):
        make_windows(ends, 4, 0, 0, episode_indices=[2])


def test_policy_windows_warns_and_raises():
    ends = np.cumsum([2, 10, 3])
    # horizon 8, n_obs 2, n_action 4 -> pads 1 and 3 -> need 4 frames.
    with pytest.warns(UserWarning, match=r"2 of 3 episodes.*\[0, 2\]"):
        w = policy_windows(ends, 8, 2, 4)
    assert w.shape[0] == 10 + 1 + 3 - 8 + 1
    with pytest.raises(DatasetError, match="no windows left"):
        policy_windows(ends, 8, 2, 4, episode_indices=[0, 2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy_windows(ends, 8, 2, 4, episode_indices=[1])
    with pytest.raises(ValueError, match="n_obs_steps"):
        policy_windows(ends, 8, 9, 4)


def test_sample_rows_uniform_in_range_and_jittable():
    n, b = 7, 4000
    rows = jax.jit(sample_rows, static_argnums=2)(jax.random.key(0), n, b)
    rows = np.asarray(rows)
    assert rows.shape == (b,) and rows.dtype == np.int32
    assert rows.min() >= 0 and rows.max() < n
    counts = np.bincount(rows, minlength=n)
    # Each count ~ Binomial(4000, 1/7): mean 571, sd ~22; 6 sd is a loose bound.
    assert np.all(np.abs(counts - b / n) < 6 * np.sqrt(b / n * (1 - 1 / n)))
    again = np.asarray(sample_rows(jax.random.key(0), n, b))
    np.testing.assert_array_equal(rows, again)


def test_sequential_rows_cover_each_window_once():
    rows, mask = sequential_rows(10, 4)
    assert rows.shape == mask.shape == (3, 4)
    np.testing.assert_array_equal(np.sort(rows[mask]), np.arange(10))
    assert mask.sum() == 10 and not mask[-1, 2:].any()


@pytest.mark.parametrize("n, ratio", [(1, 0.5), (2, 0.5), (10, 0.0), (10, 0.2), (37, 0.33), (5, 0.99)])
def test_split_is_deterministic_disjoint_partition(n, ratio):
    train, val = split_episodes(n, ratio, seed=4)
    assert len(train) >= 1
    assert len(np.intersect1d(train, val)) == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(n))
    expected_val = 0 if ratio == 0 else min(max(1, round(n * ratio)), n - 1)
    assert len(val) == expected_val
    t2, v2 = split_episodes(n, ratio, seed=4)
    np.testing.assert_array_equal(train, t2)
    np.testing.assert_array_equal(val, v2)


def test_split_depends_on_seed_and_max_n_train():
    splits = {tuple(split_episodes(50, 0.2, seed=s)[1]) for s in range(5)}
    assert len(splits) > 1
    train, val = split_episodes(50, 0.2, seed=0, max_n_train=7)
    full_train, full_val = split_episodes(50, 0.2, seed=0)
    assert len(train) == 7
    np.testing.assert_array_equal(val, full_val)
    assert set(train) <= set(full_train)
    with pytest.raises(ValueError):
        split_episodes(10, 1.0, seed=0)


def test_window_dataset_sample_inside_jit():
    rng = np.random.default_rng(2)
    lengths = [6, 3, 12]
    eps = [{"obs": rng.normal(size=(n, 3)).astype(np.float32),
            "action": rng.normal(size=(n, 2)).astype(np.float32)} for n in lengths]
    store = EpisodeStore.from_episodes(eps, {})
    horizon, n_obs, n_act = 5, 2, 3
    ds = WindowDataset.create(store, horizon, n_obs, n_act, keys=["action"])
    assert set(ds.data) == {"action"}

    @jax.jit
    def step(ds, key):
        return ds.sample(key, 32)

    batch = step(ds, jax.random.key(3))
    assert batch["action"].shape == (32, horizon, 2)
    expected = np.stack(brute_force_windows([e["action"] for e in eps], horizon, n_obs - 1, n_act - 1))
    # Every sampled window is one of the brute-force windows.
    for w in np.asarray(batch["action"]):
        assert np.any(np.all(expected == w[None], axis=(1, 2)))
    assert ds.n_windows == len(expected)
    with pytest.raises(DatasetError, match="not in dataset"):
        WindowDataset.create(store, horizon, n_obs, n_act, keys=["nope"])
