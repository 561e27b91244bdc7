"""Tests for the Normalizer against float64 numpy references."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpjax.data.episodes import DatasetError
from dpjax.data.normalize import Normalizer


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    action = rng.uniform(-3.0, 7.0, size=(500, 2))
    action[:, 1] *= 100.0
    keypoints = rng.normal(2.0, 5.0, size=(500, 9, 2)).astype(np.float32)
    state = rng.normal(size=(500, 4))
    state[:, 2] = 0.25  # constant dimension
    return {"action": action, "obs/keypoints": keypoints, "obs/state": state}


MODES = {"action": "limits", "obs/keypoints": "gaussian", "obs/state": "limits"}


def test_limits_maps_min_max_to_unit_interval(data):
    norm = Normalizer.fit(data, MODES)
    x = data["action"]
    y = np.asarray(norm.normalize("action", x.astype(np.float32)))
    lo, hi = x.min(axis=0), x.max(axis=0)
    ref = 2.0 * (x - lo) / (hi - lo) - 1.0  # float64 reference
    np.testing.assert_allclose(y, ref, atol=2e-6)
    np.testing.assert_allclose(y.min(axis=0), [-1.0, -1.0], atol=2e-6)
    np.testing.assert_allclose(y.max(axis=0), [1.0, 1.0], atol=2e-6)
    assert norm.params["action"]["scale"].dtype == jnp.float32


def test_gaussian_zero_mean_unit_std(data):
    norm = Normalizer.fit(data, MODES)
    x = data["obs/keypoints"]
    y = np.asarray(norm.normalize("obs/keypoints", x), dtype=np.float64)
    assert y.shape == x.shape
    np.testing.assert_allclose(y.mean(axis=0), 0.0, atol=1e-5)
    np.testing.assert_allclose(y.std(axis=0), 1.0, atol=1e-5)
    xd = x.astype(np.float64)
    np.testing.assert_allclose(y, (xd - xd.mean(0)) / xd.std(0), atol=1e-5)


def test_round_trip_over_leading_dims(data):
    norm = Normalizer.fit(data, MODES)
    for key in MODES:
        x = np.asarray(data[key], np.float32)
        # Reshape into [B, T, ...] windows to exercise arbitrary leading dims.
        xw = x[:480].reshape(24, 20, *x.shape[1:])
        back = np.asarray(norm.unnormalize(key, norm.normalize(key, xw)))
        assert back.shape == xw.shape
        np.testing.assert_allclose(back, xw, rtol=1e-5, atol=1e-5 * np.abs(xw).max())


def test_constant_dimension_finite_and_invertible(data):
    norm = Normalizer.fit(data, MODES)
    x = data["obs/state"].astype(np.float32)
    y = np.asarray(norm.normalize("obs/state", x))
    assert np.isfinite(y).all()
    np.testing.assert_allclose(y[:, 2], 0.0, atol=1e-7)  # centred, not divided
    np.testing.assert_allclose(np.asarray(norm.unnormalize("obs/state", y)), x, atol=1e-6)
    # The other dimensions are still mapped to [-1, 1].
    np.testing.assert_allclose(y[:, [0, 1, 3]].min(0), -1.0, atol=2e-6)
    np.testing.assert_allclose(y[:, [0, 1, 3]].max(0), 1.0, atol=2e-6)

    const = {"c": np.full((10, 3), 4.0)}
    g = Normalizer.fit(const, {"c": "gaussian"})
    yc = np.asarray(g.normalize("c", const["c"]))
    assert np.isfinite(yc).all()
    np.testing.assert_allclose(yc, 0.0)
    np.testing.assert_allclose(np.asarray(g.unnormalize("c", yc)), const["c"])


def test_stats_match_numpy(data):
    norm = Normalizer.fit(data, MODES)
    for key in MODES:
        x = np.asarray(data[key], np.float64)
        for name, ref in [("min", x.min(0)), ("max", x.max(0)), ("mean", x.mean(0)), ("std", x.std(0))]:
            np.testing.assert_allclose(np.asarray(norm.stats[key][name]), ref, rtol=1e-6, atol=1e-6)


def test_identity_mode(data):
    norm = Normalizer.fit(data, {"action": "identity"})
    x = data["action"].astype(np.float32)
    np.testing.assert_array_equal(np.asarray(norm.normalize("action", x)), x)


def test_to_dict_from_dict_round_trip(data):
    norm = Normalizer.fit(data, MODES)
    text = json.dumps(norm.to_dict(), allow_nan=False)
    back = Normalizer.from_dict(json.loads(text))
    assert back.modes == norm.modes
    for key in MODES:
        for group in ("params", "stats"):
            a, b = getattr(norm, group)[key], getattr(back, group)[key]
            assert a.keys() == b.keys()
            for name in a:
                assert b[name].dtype == jnp.float32 and b[name].shape == a[name].shape
                np.testing.assert_array_equal(np.asarray(b[name]), np.asarray(a[name]))
        x = np.asarray(data[key][:7], np.float32)
        np.testing.assert_array_equal(
            np.asarray(back.normalize(key, x)), np.asarray(norm.normalize(key, x))
        )


def test_from_dict_rejects_bad_input(data):
    d = Normalizer.fit(data, MODES).to_dict()
    with pytest.raises(DatasetError, match="format"):
        Normalizer.from_dict({**d, "format": "other"})
    with pytest.raises(DatasetError, match="version"):
        Normalizer.from_dict({**d, "version": 7})
    bad = json.loads(json.dumps(d))
    bad["keys"]["action"]["scale"] = [1.0]  # wrong shape
    with pytest.raises(DatasetError, match="'action'"):
        Normalizer.from_dict(bad)
    bad = json.loads(json.dumps(d))
    del bad["keys"]["action"]["offset"]
    with pytest.raises(DatasetError, match="'action'"):
        Normalizer.from_dict(bad)
    bad = json.loads(json.dumps(d))
    bad["keys"]["action"]["scale"] = [0.0, 1.0]
    with pytest.raises(DatasetError, match="zero-scale"):
        Normalizer.from_dict(bad)


def test_works_under_jit(data):
    norm = Normalizer.fit(data, MODES)

    @jax.jit
    def f(norm, batch):
        out = norm.normalize_batch(batch)
        return out, norm.unnormalize("action", out["action"])

    batch = {
        "action": jnp.asarray(data["action"][:8].reshape(2, 4, 2), jnp.float32),
        "other": jnp.ones(3),
    }
    out, back = f(norm, batch)
    np.testing.assert_allclose(
        np.asarray(out["action"]), np.asarray(norm.normalize("action", batch["action"])), atol=1e-6
    )
    np.testing.assert_array_equal(np.asarray(out["other"]), np.ones(3))
    np.testing.assert_allclose(np.asarray(back), np.asarray(batch["action"]), rtol=1e-5)


def test_fit_and_normalize_errors(data):
    with pytest.raises(DatasetError, match="'missing'"):
        Normalizer.fit(data, {"missing": "limits"})
    with pytest.raises(ValueError, match="mode"):
        Normalizer.fit(data, {"action": "minmax"})
    bad = {"a": np.array([[0.0], [np.nan]])}
    with pytest.raises(DatasetError, match="'a'.*frame 1"):
        Normalizer.fit(bad, {"a": "limits"})
    norm = Normalizer.fit(data, MODES)
    with pytest.raises(KeyError, match="nope"):
        norm.normalize("nope", jnp.zeros(2))
    with pytest.raises(ValueError, match="per-frame shape"):
        norm.normalize("action", jnp.zeros((4, 3)))
