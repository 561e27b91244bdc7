"""Tests for the data-quality report: every check is run on synthetic stores with planted problems."""

import json
import os

import numpy as np
import pytest

from dpjax.data.episodes import EpisodeStore
from dpjax.data.quality import (
    Report,
    adjusted_rand_index,
    episode_jerk,
    filter_episodes,
    inspect,
    kmeans,
    plot_report,
    silhouette,
)

FPS = 10
# Control points of a quadratic Bezier from the start (top) to the goal (bottom):
# each strategy passes the obstacle on a different side.
STRATEGIES = {"left": (40.0, 256.0), "right": (472.0, 256.0), "centre": (256.0, 200.0)}


def push_path(rng, strategy, length):
    """Smooth 2-D pixel path (0..512) with a smooth start/stop and a per-episode wobble."""
    tau = np.linspace(0.0, 1.0, length)
    s = 3 * tau**2 - 2 * tau**3
    start = np.array([256.0, 460.0]) + rng.uniform(-20, 20, 2)
    goal = np.array([256.0, 60.0]) + rng.uniform(-20, 20, 2)
    ctrl = np.array(STRATEGIES[strategy]) + rng.uniform(-15, 15, 2)
    p = ((1 - s) ** 2)[:, None] * start + (2 * (1 - s) * s)[:, None] * ctrl + (s**2)[:, None] * goal
    wobble = rng.uniform(-10, 10, 2) * np.sin(np.pi * tau)[:, None]
    return p + wobble


def make_store(strategies, seed=0, transform=None, extra_meta=None):
    """One episode per entry of ``strategies``; ``transform(i, action) -> action`` plants problems."""
    rng = np.random.default_rng(seed)
    eps = []
    for i, strat in enumerate(strategies):
        length = int(rng.integers(40, 91))
        act = push_path(rng, strat, length)
        if transform is not None:
            act = transform(i, act)
        state = np.c_[act, np.full(length, 7.0), 1000.0 + rng.uniform(0, 1e-2, length)]
        eps.append({"action": act.astype(np.float64), "obs/state": state.astype(np.float32)})
    meta = {"env": "synthetic_pusht", "fps": FPS,
            "per_episode": {"strategy": list(strategies),
                            "success": [bool(i % 3) for i in range(len(strategies))]}}
    meta.update(extra_meta or {})
    return EpisodeStore.from_episodes(eps, meta)


def two_strategies(n=40):
    return ["left" if i % 2 == 0 else "right" for i in range(n)]


@pytest.fixture(scope="module")
def clean():
    return make_store(two_strategies())


@pytest.fixture(scope="module")
def clean_report(clean):
    return inspect(clean)


def test_clean_store_has_no_flagged_episodes(clean, clean_report):
    r = clean_report
    assert r.summary["n_episodes"] == 40 and r.summary["fps"] == 10
    lengths = clean.episode_lengths()
    assert (r.summary["length_min"], r.summary["length_max"]) == (lengths.min(), lengths.max())
    assert r.outliers == []
    assert r.consistency.flagged == []
    assert r.jerk.above == []  # no percentile asked for


def test_planted_offset_episode_is_the_only_outlier():
    bad = 17
    store = make_store(two_strategies(), transform=lambda i, a: a + [1500.0, 0.0] if i == bad else a)
    r = inspect(store)
    assert r.outlier_episodes == [bad]
    assert any("mean action[0]" in s for s in r.outliers[0].reasons)
    assert r.outliers[0].max_abs_z > 5
    offsets = [c for c in r.consistency.flagged if c.kind == "offset"]
    assert [c.episode for c in offsets] == [bad] and offsets[0].dims == [0]
    assert offsets[0].offset[0] == pytest.approx(1500.0, rel=0.2)
    assert r.diversity.n_modes == 2  # the odd episode forms no mode of its own
    md = r.to_markdown()
    assert f"| {bad} |" in md and f"outlier episodes (robust |z| > 5): [{bad}]" in md
    assert bad in r.diversity.excluded


def test_isolated_path_in_bimodal_data_is_an_outlier():
    # +300 px in x puts the path beside every other one, but the two strategies spread each
    # per-episode summary so wide that no single feature scores |z| > 5: isolation finds it.
    bad = 4
    store = make_store(two_strategies(), transform=lambda i, a: a + [300.0, 0.0] if i == bad else a)
    r = inspect(store)
    assert r.outlier_episodes == [bad]
    assert any("far from all others" in s for s in r.outliers[0].reasons)
    assert r.diversity.n_modes == 2
    # Even when it is clustered (outlier checks off) one odd episode forms no mode of its own.
    dv = inspect(store, outlier_z=1e9).diversity
    assert dv.excluded == [] and dv.n_modes == 2


def test_jerk_of_cubic_matches_closed_form_third_derivative():
    # x(t) = c0 + c1 t + c2 t^2 + c3 t^3 with t in seconds: x''' = 6 c3 exactly, and the third
    # finite difference of a cubic is exact, so jerk = |6 c3| at every frame of every episode.
    rng = np.random.default_rng(1)
    c3s, eps = [], []
    for length in (4, 9, 30, 17):
        c = rng.normal(size=(4, 2)) * [[100.0], [50.0], [20.0], [5.0]]
        t = np.arange(length)[:, None] / FPS
        eps.append({"action": c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3})
        c3s.append(c[3])
    short = {"action": np.zeros((3, 2))}  # too short for a third difference
    store = EpisodeStore.from_episodes(eps + [short], {"fps": FPS})
    expected = [6.0 * np.linalg.norm(c3) for c3 in c3s]
    jk = episode_jerk(store.data["action"], store.episode_ends, FPS)
    for name in ("rms", "mean", "max"):
        np.testing.assert_allclose(jk[name][:4], expected, rtol=1e-6)
        assert np.isnan(jk[name][4])
    r = inspect(store, max_jerk_percentile=50.0)
    np.testing.assert_allclose(r.jerk.per_episode[:4], expected, rtol=1e-6)
    assert "s^3" in r.jerk.units
    json.dumps(r.to_json(), allow_nan=False)  # the NaN of the short episode becomes null


def test_jerky_episode_is_highest_and_filtered_at_90th_percentile():
    noisy = 23
    rng = np.random.default_rng(5)
    store = make_store(two_strategies(),
                       transform=lambda i, a: a + rng.normal(0, 3.0, a.shape) if i == noisy else a)
    r = inspect(store, max_jerk_percentile=90.0)
    jerk = np.asarray(r.jerk.per_episode)
    assert int(np.argmax(jerk)) == noisy
    assert noisy in r.jerk.above
    assert r.jerk.threshold == pytest.approx(np.percentile(jerk, 90.0))
    new, summary = filter_episodes(store, max_jerk_percentile=90.0, report=r)
    dropped = {d["episode"] for d in summary["dropped"]}
    assert noisy in dropped
    assert dropped == set(np.nonzero(jerk > summary["jerk_threshold"])[0].tolist())
    kept = summary["kept"]
    assert all(jerk[e] <= summary["jerk_threshold"] for e in kept)
    assert sorted(kept + sorted(dropped)) == list(range(40))
    assert new.n_episodes == len(kept) == 36  # 90th percentile of 40 values: 4 above
    assert f"{noisy}" in r.to_markdown()


@pytest.mark.parametrize("factor", [1e-3, 10.0])
def test_unit_mixup_flagged_with_its_factor(factor):
    mixed = {3, 11, 20, 28, 35}
    store = make_store(two_strategies(45),
                       transform=lambda i, a: a * factor if i in mixed else a)
    r = inspect(store)
    assert set(r.inconsistent_episodes) == mixed
    assert all(c.kind == "scale" and c.dims == [0, 1] for c in r.consistency.flagged)
    assert len(r.consistency.groups) == 1
    est = r.consistency.groups[0]["factor"]
    assert abs(est / factor - 1) < 0.1  # the brief asks for 20%; matching paths does better
    for c in r.consistency.flagged:
        assert c.factor == est and abs(c.episode_factor / factor - 1) < 0.1
    assert r.consistency.groups[0]["likely"].startswith("x1/1000" if factor < 1 else "x10 ")
    new, summary = filter_episodes(store, max_jerk_percentile=None, drop_inconsistent=True,
                                   report=r)
    assert {d["episode"] for d in summary["dropped"]} == mixed
    assert new.n_episodes == 40


def test_sign_flip_detected():
    flipped = {6, 15}
    store = make_store(two_strategies(), transform=lambda i, a: -a if i in flipped else a)
    r = inspect(store)
    assert set(r.inconsistent_episodes) == flipped
    assert all(c.kind == "flip" for c in r.consistency.flagged)


def test_clip_fraction_matches_hand_count_with_narrow_ref_store(clean):
    rng = np.random.default_rng(2)
    ref_action = rng.uniform([150.0, 120.0], [350.0, 400.0], size=(500, 2))
    ref_state = np.c_[ref_action, np.full(500, 7.0), np.full(500, 1000.0)].astype(np.float32)
    ref = EpisodeStore.from_episodes([{"action": ref_action, "obs/state": ref_state}])
    r = inspect(clean, ref_store=ref)
    a = clean.data["action"]
    lo, hi = ref_action.min(axis=0), ref_action.max(axis=0)
    for d, s in enumerate(r.keys["action"]):
        hand = np.mean((a[:, d] < lo[d]) | (a[:, d] > hi[d]))
        assert 0.05 < hand < 0.95  # the planted narrow limits really clip
        assert s.clip_frac == hand
        assert (s.ref_min, s.ref_max) == (lo[d], hi[d])
        assert "clipped" in s.flags
    assert r.clip["source"] == "ref_store" and r.clip["n_frames"] == clean.n_frames
    # Against its own limits nothing is clipped: the extreme frames map to exactly -1 and 1.
    own = inspect(clean, ref_store=clean)
    assert all(s.clip_frac == 0.0 for dims in own.keys.values() for s in dims)
    assert [s.max_abs_normalized for s in own.keys["action"]] == pytest.approx([1.0, 1.0])
    # A checkpoint's normaliser dict works as the reference too.
    norm = {"format": "dpjax.normalizer", "version": 1,
            "keys": {"action": {"mode": "limits", "shape": [2], "min": lo.tolist(),
                                "max": hi.tolist()}}}
    r2 = inspect(clean, ref_store=norm)
    assert [s.clip_frac for s in r2.keys["action"]] == [s.clip_frac for s in r.keys["action"]]
    assert r2.clip["keys_without_limits"] == ["obs/state"]


def test_clip_fraction_default_uses_training_split(clean):
    from dpjax.data.windows import split_episodes

    r = inspect(clean, val_ratio=0.5, seed=3)
    train, val = split_episodes(clean.n_episodes, 0.5, 3)
    rows = lambda eps: np.concatenate([np.arange(clean.episode_starts()[e], clean.episode_ends[e])
                                       for e in eps])
    a = clean.data["action"]
    lo, hi = a[rows(train)].min(axis=0), a[rows(train)].max(axis=0)
    held = a[rows(val)]
    for d, s in enumerate(r.keys["action"]):
        assert s.clip_frac == np.mean((held[:, d] < lo[d]) | (held[:, d] > hi[d]))
    assert r.clip["val_episodes"] == val.tolist()


def test_constant_and_tiny_range_dimensions_flagged(clean_report):
    flags = [s.flags for s in clean_report.keys["obs/state"]]
    assert "constant" in flags[2]
    assert "tiny_range" in flags[3]
    assert not {"constant", "tiny_range", "degenerate"} & set(flags[0] + flags[1])
    md = clean_report.to_markdown()
    assert "obs/state[2]: is constant" in md


def test_two_strategies_found_with_equal_shares_and_label_agreement(clean_report):
    dv = clean_report.diversity
    assert dv.n_modes == 2
    assert dv.shares == pytest.approx([0.5, 0.5], abs=0.1)
    assert dv.label_key == "strategy"
    assert dv.label_agreement["ari"] == pytest.approx(1.0, abs=0.05)
    assert dv.label_agreement["purity"] == pytest.approx(1.0, abs=0.03)


def test_three_strategies_with_known_shares():
    strategies = ["left"] * 30 + ["right"] * 18 + ["centre"] * 12
    rng = np.random.default_rng(9)
    store = make_store(list(rng.permutation(strategies)), seed=4)
    r = inspect(store)
    # A 30% strategy is no outlier, though over half the episodes share another one.
    assert r.outliers == [] and r.consistency.flagged == []
    dv = r.diversity
    assert dv.n_modes == 3
    assert dv.shares == pytest.approx([0.5, 0.3, 0.2], abs=0.1)
    assert dv.label_agreement["ari"] == pytest.approx(1.0, abs=0.05)
    assert sorted(dv.label_agreement["mode_labels"]) == ["centre", "left", "right"]
    assert inspect(store, n_modes=2).diversity.n_modes == 2


def test_single_strategy_is_one_mode():
    dv = inspect(make_store(["left"] * 30, seed=7)).diversity
    assert dv.n_modes == 1 and dv.shares == [1.0]


def test_kmeans_silhouette_and_ari_on_known_blobs():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(c, 0.1, size=(25, 3)) for c in (0.0, 5.0, 10.0)])
    labels, centres, _ = kmeans(x, 3, seed=0)
    truth = np.repeat([0, 1, 2], 25)
    assert adjusted_rand_index(labels, truth) == 1.0
    np.testing.assert_allclose(np.sort(centres[:, 0]), [0, 5, 10], atol=0.1)
    assert silhouette(x, labels) > 0.9
    assert adjusted_rand_index([0, 0, 1, 1], [1, 1, 0, 0]) == 1.0
    # Hand-computed from the contingency tables (Hubert & Arabie): the unadjusted Rand index of
    # these pairs is 1/3 and 5/6, so a missing chance adjustment fails here.
    assert adjusted_rand_index([0, 1, 0, 1], [0, 0, 1, 1]) == pytest.approx(-0.5)
    assert adjusted_rand_index([0, 0, 1, 2], [0, 0, 1, 1]) == pytest.approx(4 / 7)
    np.testing.assert_array_equal(kmeans(x, 3, seed=0)[0], labels)  # deterministic


def test_filter_keeps_per_episode_meta_in_step_and_records_drops():
    bad = 9
    store = make_store(two_strategies(), transform=lambda i, a: a + [0.0, 2000.0] if i == bad else a,
                       extra_meta={"filtered": {"note": "earlier pass"}})
    new, summary = filter_episodes(store, max_jerk_percentile=95.0, drop_outliers=True)
    kept = summary["kept"]
    assert bad not in kept
    reasons = {d["episode"]: d["reasons"] for d in summary["dropped"]}
    assert any(r.startswith("outlier") for r in reasons[bad])
    assert sum(any("jerk" in r for r in rs) for rs in reasons.values()) == 2  # 95th pct of 40
    for name, values in store.meta["per_episode"].items():
        assert new.meta["per_episode"][name] == [values[e] for e in kept]
    for j, e in enumerate(kept):
        np.testing.assert_array_equal(new.episode(j)["action"], store.episode(e)["action"])
    rec = new.meta["filtered"]
    assert rec["kept"] == kept and rec["previous"] == {"note": "earlier pass"}
    assert rec["n_episodes_after"] == new.n_episodes == len(kept)
    json.dumps(new.meta, allow_nan=False)


def test_report_json_and_markdown(clean_report):
    assert isinstance(clean_report, Report)
    d = json.loads(json.dumps(clean_report.to_json(), allow_nan=False))
    assert d["summary"]["n_episodes"] == 40
    assert len(d["jerk"]["per_episode"]) == 40
    assert d["diversity"]["n_modes"] == 2
    md = clean_report.to_markdown()
    for section in ("## Per-dimension statistics", "## Outlier episodes", "## Jerk",
                    "## Consistency", "## Strategy diversity", "| action[0] |"):
        assert section in md


def test_fps_unknown_reported():
    store = make_store(two_strategies(10))
    store.meta.pop("fps")
    r = inspect(store)
    assert r.summary["fps"] == "unknown" and "frame^3" in r.jerk.units
    assert any("fps unknown" in i for i in r.issues)


PNG = b"\x89PNG\r\n\x1a\n"


def test_plot_report_writes_pngs(tmp_path):
    pytest.importorskip("matplotlib")
    store = make_store(two_strategies(20), transform=lambda i, a: a + [900.0, 0] if i == 4 else a)
    r = inspect(store, max_jerk_percentile=90.0)
    paths = plot_report(store, r, tmp_path / "plots")
    assert [os.path.basename(p) for p in paths] == ["action_hist.png", "action_paths.png",
                                                    "jerk.png", "modes.png"]
    for p in paths:
        with open(p, "rb") as f:
            head = f.read(8)
        assert head == PNG and os.path.getsize(p) > 1000
    # Actions of another dimensionality use the per-dimension time plots.
    rng = np.random.default_rng(0)
    eps = [{"action": np.cumsum(rng.normal(size=(30, 3)), axis=0)} for _ in range(8)]
    store3 = EpisodeStore.from_episodes(eps, {"fps": 10})
    paths3 = plot_report(store3, inspect(store3), tmp_path / "plots3")
    assert len(paths3) == 4 and all(open(p, "rb").read(8) == PNG for p in paths3)
