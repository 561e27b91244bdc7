"""Data-quality report for demonstration datasets, run before training a policy.

A diffusion policy learns whatever the demonstrations contain, including their
defects, and the defects rarely raise an error: a checkpoint trained on them
simply behaves badly. This module looks for the problems that most often do
the damage, using numpy only so it runs anywhere the data can be loaded:

* normalisation: per-dimension statistics, the fraction of frames that min-max
  ("limits") normalisation fitted on the training split (or on a reference
  dataset/checkpoint normaliser) would map outside [-1, 1], constant or
  near-constant dimensions, and limits stretched by a few extreme frames;
* outlier episodes: per-episode summaries scored by robust z-scores, so the
  outliers themselves cannot hide by inflating the spread, plus isolation in
  trajectory space (distance to the nearest other paths), which still works
  when the strategies of a multimodal dataset spread every summary wide;
* jerk: the third finite difference of the actions times fps^3, per episode,
  because noisy teleoperation is learned as noise;
* unit/frame mix-ups: a subset of episodes whose actions are scaled (metres vs
  millimetres), flipped or offset relative to the bulk;
* strategy diversity: k-means over resampled, normalised trajectories, with
  the number of modes chosen by silhouette, and agreement with per-episode
  labels when the dataset has them.

``inspect`` returns a ``Report`` (structured, ``to_json``/``to_markdown``);
``filter_episodes`` drops jerky (and optionally outlier/inconsistent)
episodes, recording what it dropped in the new store's meta; ``plot_report``
draws the figures (matplotlib, optional extra ``dpjax[plots]``).

Thresholds (module constants; the main ones are also keyword arguments of
``inspect``):

* ``OUTLIER_Z = 5``: for a normally distributed feature |z| > 5 has
  probability ~6e-7, so with ~10 features per episode and thousands of
  episodes the expected number of false alarms stays far below one, while a
  genuinely broken episode (an offset, a spike, a wrong unit) scores in the
  tens or thousands. Robust z (median, and the larger of MAD and the 5..95%
  quantile range as scale) is used because the ordinary standard deviation
  is inflated by exactly the episodes we are looking for, while MAD alone
  flags the minority strategy of a multimodal dataset.
* ``NN_K = 2``, ``NN_FACTOR = 3``: an episode is isolated when its distance
  to the 2nd nearest other path (resampled, scaled by the 5..95% range of
  each dimension) exceeds 3x the median such distance and its robust z in
  log distance exceeds ``OUTLIER_Z``; with k = 2 a group of three or more
  alike episodes is a rare mode rather than three outliers.
* ``SCALE_FACTOR = 3``: legitimate per-episode scale differences of absolute
  positions stay well within 3x, while the usual unit mix-ups are 10x (cm/mm),
  25.4x (inch/mm), 57.3x (rad/deg), 1000x (m/mm). A mix-up of 2-2.5x cannot be
  told apart from a short or slow episode by per-episode statistics alone.
  An episode must also have robust |z| > ``OUTLIER_Z`` in log-scale, so data
  whose episodes legitimately differ a lot in scale does not raise alarms.
* ``RANGE_EPS = 1e-4``: the Normalizer's own threshold; below it a dimension
  is left unscaled (only shifted), so it is reported as degenerate.
* ``TINY_REL_RANGE = 1e-3``: a range below 0.1% of the magnitude leaves about
  four significant digits for the normalised value in float32, and usually
  means a dimension that is constant up to sensor noise.
* ``STRETCH_CORE = 0.5``: if the central 99% of frames occupy less than half
  of the min-max range, a few extreme frames set the limits and the bulk of
  the data is squeezed into a fraction of [-1, 1].
* ``MIN_SILHOUETTE = 0.5``: "reasonable structure" in Kaufman & Rousseeuw's
  reading of the mean silhouette; below it the trajectories are reported as
  one mode rather than inventing clusters in a continuum. A k is only
  eligible if every mode holds at least ``MIN_MODE_SIZE = 3`` episodes (and
  ``MIN_MODE_SHARE = 2%``): one odd episode is not a strategy.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from dpjax.data.episodes import PER_EPISODE_KEY, DatasetError, EpisodeStore

__all__ = [
    "Consistency",
    "DimStats",
    "Diversity",
    "Inconsistency",
    "JerkSummary",
    "OutlierEpisode",
    "Report",
    "adjusted_rand_index",
    "episode_jerk",
    "filter_episodes",
    "inspect",
    "kmeans",
    "normalized_outside",
    "plot_report",
    "silhouette",
]

OUTLIER_Z = 5.0
SCALE_FACTOR = 3.0
RANGE_EPS = 1e-4
TINY_REL_RANGE = 1e-3
STRETCH_CORE = 0.5
CORE_PERCENTILES = (0.5, 99.5)
MIN_SILHOUETTE = 0.5
# A mode must hold at least this many episodes (and MIN_MODE_SHARE of them):
# a cluster of one or two episodes is an oddity, not a strategy.
MIN_MODE_SIZE = 3
MIN_MODE_SHARE = 0.02
# Fewer episodes than this get no outlier / consistency checks: robust
# statistics of a handful of values flag ordinary variation.
MIN_EPISODES_STATS = 8
# Isolation outliers: distance to the NN_K-th nearest other path more than
# NN_FACTOR x the median such distance (and robust z > OUTLIER_Z). With
# NN_K = 2, a group of three or more similar episodes is never isolated.
NN_K = 2
NN_FACTOR = 3.0
MAX_MODES = 8
N_POINTS = 16
N_INIT = 10
SILHOUETTE_MAX_POINTS = 2000
# Same defaults as TrainConfig (val_ratio, seed), so the default limits are the
# ones a default training run would fit.
DEFAULT_VAL_RATIO = 0.02
DEFAULT_SEED = 0
# Keys with more per-frame elements than this (images) get no per-dimension table.
MAX_DIMS_PER_KEY = 64
LABEL_KEYS = ("strategy", "mode", "label", "labels", "cluster")
_MAD_TO_SIGMA = 1.4826  # MAD of a normal distribution is 0.6745 sigma
_MEANAD_TO_SIGMA = 1.2533  # mean absolute deviation of a normal is 0.7979 sigma
_QRANGE_TO_SIGMA = 3.2897  # 5..95% quantile range of a normal is 3.29 sigma
# Conversion factors a scale mismatch is compared with (factor, what it usually means).
NICE_FACTORS = (
    (10.0, "cm vs mm"),
    (100.0, "m vs cm"),
    (1000.0, "m vs mm"),
    (2.54, "inch vs cm"),
    (25.4, "inch vs mm"),
    (39.37, "m vs inch"),
    (3.2808, "m vs feet"),
    (180.0 / math.pi, "radians vs degrees"),
    (512.0, "[0, 1] vs Push-T pixels (0..512)"),
)
_NICE_TOL = math.log(1.2)


# ============================================================================ report types


@dataclasses.dataclass
class DimStats:
    """Statistics of one feature dimension and how normalisation would treat it.

    ``clip_frac`` is the fraction of the evaluated frames (see ``Report.clip``)
    that min-max normalisation with limits ``[ref_min, ref_max]`` maps outside
    [-1, 1], i.e. values the policy never saw during training.
    """

    key: str
    dim: int
    name: str
    min: float
    max: float
    mean: float
    std: float
    p_lo: float
    p_hi: float
    core_frac: float
    ref_min: float | None = None
    ref_max: float | None = None
    clip_frac: float | None = None
    max_abs_normalized: float | None = None
    flags: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class OutlierEpisode:
    """An episode with at least one robust |z| above the threshold."""

    episode: int
    max_abs_z: float
    reasons: list[str]


@dataclasses.dataclass
class JerkSummary:
    """Per-episode jerk of the actions (and optionally of a position key).

    ``per_episode`` holds the RMS of the jerk magnitude (norm over dimensions)
    of each episode, NaN for episodes shorter than 4 frames. RMS is the
    primary statistic because isolated spikes are what a policy learns as
    jitter; ``mean`` and ``max`` are kept alongside.
    """

    key: str
    units: str
    per_episode: list[float]
    mean: list[float]
    max: list[float]
    percentiles: dict[str, float]
    max_jerk_percentile: float | None
    threshold: float | None
    above: list[int]
    position_key: str | None = None
    position_per_episode: list[float] | None = None


@dataclasses.dataclass
class Inconsistency:
    """An episode whose action scale or location disagrees with the bulk.

    kind: ``scale`` (values ~ ``factor`` x bulk, the estimate of the episode's
    group; ``episode_factor`` is this episode's own estimate from its most
    similar bulk paths, ``magnitude_ratio`` the crude ratio of its RMS
    magnitude to the bulk median; ``dims`` lists the affected dimensions), ``flip`` (sign of ``dims`` flipped) or ``offset`` (location of
    ``dims`` shifted by ``offset``).
    """

    episode: int
    kind: str
    dims: list[int]
    factor: float | None = None
    episode_factor: float | None = None
    magnitude_ratio: float | None = None
    likely: str | None = None
    offset: list[float] | None = None
    detail: str = ""


@dataclasses.dataclass
class Consistency:
    """Per-episode scale/location consistency of the actions."""

    key: str
    scale_factor: float
    reference_scale: float
    n_bulk: int
    flagged: list[Inconsistency]
    groups: list[dict[str, Any]]


@dataclasses.dataclass
class Diversity:
    """Strategy-diversity estimate from k-means on resampled trajectories.

    ``assignment[i]`` is the mode of episode ``i`` (modes sorted by share,
    largest first), -1 for episodes left out (outliers / inconsistent ones,
    which would otherwise form spurious modes of their own).
    """

    key: str
    n_points: int
    n_modes: int
    shares: list[float]
    sizes: list[int]
    assignment: list[int]
    excluded: list[int]
    silhouettes: dict[str, float]
    chosen_by: str
    label_key: str | None = None
    label_agreement: dict[str, Any] | None = None


@dataclasses.dataclass
class Report:
    """Everything ``inspect`` found; ``to_markdown`` prints it, ``to_json`` stores it."""

    summary: dict[str, Any]
    action_key: str
    keys: dict[str, list[DimStats]]
    clip: dict[str, Any]
    outliers: list[OutlierEpisode]
    jerk: JerkSummary
    consistency: Consistency
    diversity: Diversity
    issues: list[str]
    thresholds: dict[str, Any]

    @property
    def outlier_episodes(self) -> list[int]:
        return [o.episode for o in self.outliers]

    @property
    def inconsistent_episodes(self) -> list[int]:
        return sorted({c.episode for c in self.consistency.flagged})

    def to_json(self) -> dict[str, Any]:
        """Plain dict (NaN/inf as None) that ``json.dumps(..., allow_nan=False)`` accepts."""
        return _jsonable(dataclasses.asdict(self))

    def to_markdown(self) -> str:
        return _markdown(self)


# ============================================================================ helpers


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def _f(x: Any) -> float:
    return float(x)


def _episode_ids(store: EpisodeStore) -> np.ndarray:
    return np.repeat(np.arange(store.n_episodes), store.episode_lengths())


def _flat(store: EpisodeStore, key: str) -> np.ndarray:
    if key not in store.data:
        raise DatasetError(f"quality: key '{key}' not in dataset (has {sorted(store.data)})")
    x = np.asarray(store.data[key])
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise DatasetError(f"quality: key '{key}' has non-numeric dtype {x.dtype}")
    return x.reshape(x.shape[0], -1).astype(np.float64)


def _dim_names(key: str, frame_shape: tuple[int, ...]) -> list[str]:
    if len(frame_shape) <= 1:
        return [f"{key}[{i}]" for i in range(int(np.prod(frame_shape, dtype=int)))]
    return [f"{key}[{','.join(map(str, ix))}]" for ix in np.ndindex(*frame_shape)]


def _robust_z(x: np.ndarray, floor: np.ndarray | float,
              ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column-wise robust z-scores of ``x [E, F]`` (NaN-aware) against rows ``ref``.

    The scale is the larger of two estimates that both equal sigma for normal
    data: 1.4826 * MAD, and the 5..95% inter-quantile range / 3.29. MAD alone
    is fooled by multimodal features (demonstrations of several strategies):
    when over half the episodes share one strategy it measures only that
    mode's spread, and a legitimate 30% strategy would score |z| > 5. The
    quantile range spans every mode holding more than ~5% of the episodes and
    still ignores the outermost 5% (the quantiles are rounded inwards, so a
    single extreme episode never enters them). Where both are 0 (most values
    coincide) it falls back to 1.2533 * mean absolute deviation, and it never
    goes below ``floor``, so float rounding on a constant feature is no alarm.
    ``ref`` (bool mask or indices, default all rows) selects the episodes the
    median and scale are computed from; every row is scored.
    Returns (z, median, scale).
    """
    full = x
    if ref is not None:
        x = x[ref]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns (1-frame episodes)
        med = np.nanmedian(x, axis=0)
        dev = np.abs(x - med)
        mad = np.nanmedian(dev, axis=0) * _MAD_TO_SIGMA
        mean_ad = np.nanmean(dev, axis=0) * _MEANAD_TO_SIGMA
        scale = mad.copy()
        for j in range(x.shape[1]):
            col = x[:, j][np.isfinite(x[:, j])]
            if col.size >= 2:
                q_lo = np.percentile(col, 5.0, method="higher")
                q_hi = np.percentile(col, 95.0, method="lower")
                scale[j] = max(scale[j], (q_hi - q_lo) / _QRANGE_TO_SIGMA)
    scale = np.where(scale > 0, scale, mean_ad)
    scale = np.maximum(np.nan_to_num(scale), floor)
    z = (full - med) / scale
    return z, med, scale


def _robust_z_two_pass(x: np.ndarray, floor: np.ndarray | float, z_thr: float,
                       ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_robust_z``, then again without the rows the first pass flagged.

    The 5..95% quantiles tolerate about 5% bad episodes; a second pass with
    the clear outliers of the first removed keeps a somewhat larger batch of
    them from widening the scale and hiding a milder one.
    """
    n = x.shape[0]
    mask = np.ones(n, bool) if ref is None else np.isin(np.arange(n), np.arange(n)[ref])
    z, _, _ = _robust_z(x, floor, mask)
    flagged = np.nan_to_num(np.abs(z), nan=0.0).max(axis=1, initial=0.0) > z_thr
    second = mask & ~flagged
    if second.sum() >= max(3, mask.sum() // 2) and (mask & flagged).any():
        return _robust_z(x, floor, second)
    return _robust_z(x, floor, mask)


def _per_episode_reduce(values: np.ndarray, ep: np.ndarray, n: int, how: str) -> np.ndarray:
    """Mean / max / min over the frames of each episode of ``values [N, F]``."""
    out = np.full((n, values.shape[1]), np.nan)
    if values.shape[0] == 0:
        return out
    if how == "mean":
        counts = np.bincount(ep, minlength=n).astype(np.float64)
        for j in range(values.shape[1]):
            s = np.bincount(ep, weights=values[:, j], minlength=n)
            with np.errstate(invalid="ignore", divide="ignore"):
                out[:, j] = np.where(counts > 0, s / np.maximum(counts, 1), np.nan)
        return out
    fn = np.maximum if how == "max" else np.minimum
    init = -np.inf if how == "max" else np.inf
    acc = np.full((n, values.shape[1]), init)
    fn.at(acc, ep, values)
    present = np.bincount(ep, minlength=n) > 0
    out[present] = acc[present]
    return out


def _percentile_dict(v: np.ndarray) -> dict[str, float]:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {}
    d = {f"p{p:g}": _f(np.percentile(v, p)) for p in (50, 75, 90, 95, 99)}
    d["max"] = _f(v.max())
    return d


def _ordinal(k: int) -> str:
    suffix = "th" if 10 <= k % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(k % 10, "th")
    return f"{k}{suffix}"


def _nice_factor(factor: float) -> str | None:
    if not factor > 0:
        return None
    lf = math.log(factor)
    for f, what in NICE_FACTORS:
        for sign in (1.0, -1.0):
            if abs(lf - sign * math.log(f)) < _NICE_TOL:
                return f"x{f:g} ({what})" if sign > 0 else f"x1/{f:g} ({what})"
    return None


def _split_gaps(values: np.ndarray, gap: float) -> list[np.ndarray]:
    """1-D clustering: indices of ``values`` grouped where sorted gaps exceed ``gap``."""
    order = np.argsort(values, kind="stable")
    breaks = np.nonzero(np.diff(values[order]) > gap)[0] + 1
    return [g for g in np.split(order, breaks) if g.size]


# ============================================================================ normalisation


def _reference_limits(
    store: EpisodeStore,
    keys: Sequence[str],
    ref_store: EpisodeStore | Mapping[str, Any] | None,
    val_ratio: float,
    seed: int,
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], np.ndarray, dict[str, Any]]:
    """Limits per key and the frame rows the clip fraction is evaluated on."""
    limits: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if isinstance(ref_store, EpisodeStore):
        for k in keys:
            if k in ref_store.data and ref_store.data[k].shape[1:] == store.data[k].shape[1:]:
                r = _flat(ref_store, k)
                limits[k] = (r.min(axis=0), r.max(axis=0))
        rows = np.arange(store.n_frames)
        info = {"source": "ref_store", "ref_episodes": ref_store.n_episodes,
                "evaluated": "all frames", "n_frames": int(rows.size)}
        return limits, rows, info
    if isinstance(ref_store, Mapping):
        # Normalizer.to_dict() form, e.g. meta["normalizer"] of a checkpoint.
        entries = ref_store.get("keys", ref_store)
        for k in keys:
            e = entries.get(k) if isinstance(entries, Mapping) else None
            if not isinstance(e, Mapping) or e.get("mode", "limits") != "limits":
                continue
            lo = np.asarray(e["min"], np.float64).reshape(-1)
            hi = np.asarray(e["max"], np.float64).reshape(-1)
            if lo.size == int(np.prod(store.data[k].shape[1:], dtype=int)):
                limits[k] = (lo, hi)
        rows = np.arange(store.n_frames)
        info = {"source": "normalizer", "evaluated": "all frames", "n_frames": int(rows.size)}
        return limits, rows, info
    if ref_store is not None:
        raise TypeError(f"ref_store must be an EpisodeStore or a normalizer dict, got "
                        f"{type(ref_store).__name__}")
    from dpjax.data.windows import split_episodes  # same split as training

    train, val = split_episodes(store.n_episodes, val_ratio, seed)
    starts, ends = store.episode_starts(), store.episode_ends
    frames = lambda eps: (np.concatenate([np.arange(starts[i], ends[i]) for i in eps])
                          if len(eps) else np.zeros(0, np.int64))
    train_rows, val_rows = frames(train), frames(val)
    for k in keys:
        x = _flat(store, k)[train_rows]
        limits[k] = (x.min(axis=0), x.max(axis=0))
    if val_rows.size:
        rows, evaluated = val_rows, "held-out episodes"
    else:
        rows, evaluated = np.arange(store.n_frames), "all frames (no held-out split)"
    info = {"source": "training split", "val_ratio": val_ratio, "seed": seed,
            "train_episodes": len(train), "val_episodes": [int(i) for i in val],
            "evaluated": evaluated, "n_frames": int(rows.size)}
    return limits, rows, info


def normalized_outside(x: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       range_eps: float = RANGE_EPS) -> tuple[np.ndarray, np.ndarray]:
    """Which values of ``x [N, D]`` min-max normalisation with ``lo/hi`` puts outside [-1, 1].

    Mirrors ``Normalizer`` ("limits"): a dimension with range below
    ``range_eps`` is only shifted to centre 0. Returns (outside mask, |y|).
    """
    rng = hi - lo
    flat = rng < range_eps
    safe = np.where(flat, 1.0, rng)
    y = np.where(flat, x - (lo + hi) / 2, 2.0 * (x - lo) / safe - 1.0)
    # Exact comparisons for scaled dims: no rounding at x == lo or x == hi.
    outside = np.where(flat, np.abs(y) > 1.0, (x < lo) | (x > hi))
    return outside, np.abs(y)


def _dim_stats(store: EpisodeStore, key: str, limits, rows, tiny_rel: float,
               stretch_core: float) -> list[DimStats]:
    x = _flat(store, key)
    names = _dim_names(key, store.data[key].shape[1:])
    lo, hi = x.min(axis=0), x.max(axis=0)
    p_lo, p_hi = np.percentile(x, CORE_PERCENTILES, axis=0)
    rng = hi - lo
    core = np.where(rng > 0, (p_hi - p_lo) / np.where(rng > 0, rng, 1.0), 1.0)
    if key in limits:
        outside, ay = normalized_outside(x[rows], *limits[key])
        clip = outside.mean(axis=0) if rows.size else np.zeros(x.shape[1])
        max_ay = ay.max(axis=0) if rows.size else np.zeros(x.shape[1])
    out = []
    for d in range(x.shape[1]):
        flags = []
        mag = max(abs(lo[d]), abs(hi[d]))
        if rng[d] == 0:
            flags.append("constant")
        elif rng[d] < RANGE_EPS:
            flags.append("degenerate")
        elif rng[d] < tiny_rel * mag:
            flags.append("tiny_range")
        if rng[d] > 0 and core[d] < stretch_core:
            flags.append("stretched")
        s = DimStats(key=key, dim=d, name=names[d], min=_f(lo[d]), max=_f(hi[d]),
                     mean=_f(x[:, d].mean()), std=_f(x[:, d].std()), p_lo=_f(p_lo[d]),
                     p_hi=_f(p_hi[d]), core_frac=_f(core[d]), flags=flags)
        if key in limits:
            s.ref_min, s.ref_max = _f(limits[key][0][d]), _f(limits[key][1][d])
            s.clip_frac, s.max_abs_normalized = _f(clip[d]), _f(max_ay[d])
            if s.clip_frac > 0:
                flags.append("clipped")
        out.append(s)
    return out


# ============================================================================ outliers


def _outliers(x: np.ndarray, ep: np.ndarray, n: int, names: Sequence[str], z_thr: float,
              ref: np.ndarray | None = None) -> tuple[list[OutlierEpisode], dict[str, Any]]:
    """Robust z of per-episode mean/min/max per dimension and log step sizes.

    ``ref`` (bool mask) are the episodes the reference statistics come from:
    the caller leaves out episodes of mismatched scale, which are known bad
    and would otherwise widen the scale for every other feature.
    """
    mean = _per_episode_reduce(x, ep, n, "mean")
    mn = _per_episode_reduce(x, ep, n, "min")
    mx = _per_episode_reduce(x, ep, n, "max")
    same = ep[1:] == ep[:-1]
    step = np.linalg.norm(np.diff(x, axis=0), axis=1)[same][:, None]
    step_ep = ep[1:][same]
    step_mean = _per_episode_reduce(step, step_ep, n, "mean")
    step_max = _per_episode_reduce(step, step_ep, n, "max")
    # Steps are positive and spread multiplicatively: score them in log space
    # (a 3x faster episode is as unusual as a 3x slower one).
    tiny = 1e-6 * max(float(np.nanmedian(step_mean)) if np.isfinite(step_mean).any() else 0.0,
                      1e-12)
    feats = np.concatenate([mean, mn, mx, np.log(step_mean + tiny), np.log(step_max + tiny)], 1)
    fnames = ([f"mean {s}" for s in names] + [f"min {s}" for s in names]
              + [f"max {s}" for s in names] + ["log mean step", "log max step"])
    mag = float(np.abs(x).max()) if x.size else 0.0
    d = x.shape[1]
    floor = np.concatenate([np.full(3 * d, 1e-6 * max(mag, 1e-12)), np.full(2, 1e-3)])
    z, med, _ = _robust_z_two_pass(feats, floor, z_thr, ref)
    out = []
    az = np.nan_to_num(np.abs(z), nan=0.0)
    for e in np.nonzero((az > z_thr).any(axis=1))[0]:
        cols = np.argsort(-az[e])
        cols = [c for c in cols if az[e, c] > z_thr]
        reasons = []
        for c in cols:
            val, m = feats[e, c], med[c]
            if fnames[c].startswith("log"):
                val, m = math.exp(val), math.exp(m)
                label = fnames[c][4:]
            else:
                label = fnames[c]
            reasons.append(f"{label} z={z[e, c]:+.1f} ({val:.4g} vs median {m:.4g})")
        out.append(OutlierEpisode(episode=int(e), max_abs_z=_f(az[e].max()), reasons=reasons))

    # Isolation in trajectory space: per-episode summaries of a multimodal
    # dataset are spread wide by the strategies themselves, so an episode
    # whose path lies away from every other one can still look ordinary
    # feature by feature. Its distance to the NN_K-th nearest other episode
    # does not care how many modes there are.
    lengths = np.bincount(ep, minlength=n)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    paths = _resample(x, starts, lengths, np.arange(n), N_POINTS)
    q_lo, q_hi = np.percentile(x, [5.0, 95.0], axis=0)
    width = np.where(q_hi - q_lo > 0, q_hi - q_lo, 1.0)
    emb = ((paths - np.median(x, axis=0)) / width).reshape(n, -1)
    ref_idx = np.arange(n) if ref is None else np.nonzero(ref)[0]
    if ref_idx.size > NN_K + 1:
        dk = _kth_neighbour_distance(emb, emb[ref_idx], ref_idx, NN_K)
        tiny = 1e-9 * max(float(np.median(dk[ref_idx])), 1e-300)
        ldk = np.log(dk + tiny)[:, None]
        zk, mk, _ = _robust_z_two_pass(ldk, 1e-3, z_thr, ref_idx)
        zk, ratio = zk[:, 0], np.exp(ldk[:, 0] - mk[0])
        by_ep = {o.episode: o for o in out}
        for e in np.nonzero((zk > z_thr) & (ratio > NN_FACTOR))[0]:
            reason = (f"path far from all others: distance to {_ordinal(NN_K)} nearest episode "
                      f"x{ratio[e]:.3g} the median (z={zk[e]:+.1f})")
            if e in by_ep:
                by_ep[e].reasons.append(reason)
                by_ep[e].max_abs_z = max(by_ep[e].max_abs_z, _f(zk[e]))
            else:
                by_ep[e] = OutlierEpisode(episode=int(e), max_abs_z=_f(zk[e]), reasons=[reason])
        out = [by_ep[e] for e in sorted(by_ep)]
    return out, {"features": fnames + [f"log distance to {_ordinal(NN_K)} nearest path"]}


def _kth_neighbour_distance(x: np.ndarray, ref: np.ndarray, ref_idx: np.ndarray, k: int,
                            chunk: int = 1024) -> np.ndarray:
    """Euclidean distance of every row of ``x`` to its k-th nearest row of ``ref`` (not itself)."""
    out = np.empty(x.shape[0])
    rsq = np.sum(ref**2, axis=1)
    for a in range(0, x.shape[0], chunk):
        xa = x[a:a + chunk]
        d2 = np.sum(xa**2, axis=1)[:, None] + rsq[None] - 2.0 * xa @ ref.T
        rows = np.arange(a, a + len(xa))
        d2[rows[:, None] == ref_idx[None]] = np.inf  # an episode is not its own neighbour
        out[a:a + len(xa)] = np.sqrt(np.maximum(np.partition(d2, k - 1, axis=1)[:, k - 1], 0.0))
    return out


# ============================================================================ jerk


def episode_jerk(x: np.ndarray, episode_ends: np.ndarray, fps: float) -> dict[str, np.ndarray]:
    """Per-episode jerk of flat ``x [N, D]``: third finite difference times fps^3.

    Differences never straddle two episodes. The jerk magnitude at each valid
    frame is the norm over dimensions; per episode the RMS, mean and max are
    returned (NaN for episodes shorter than 4 frames).
    """
    ends = np.asarray(episode_ends, np.int64)
    n = ends.shape[0]
    ep = np.repeat(np.arange(n), np.diff(ends, prepend=0))
    out = {k: np.full(n, np.nan) for k in ("rms", "mean", "max")}
    if x.shape[0] < 4:
        return out
    d3 = x[3:] - 3.0 * x[2:-1] + 3.0 * x[1:-2] - x[:-3]
    valid = ep[3:] == ep[:-3]
    mag = np.linalg.norm(d3[valid], axis=1) * float(fps) ** 3
    e = ep[:-3][valid]
    counts = np.bincount(e, minlength=n)
    has = counts > 0
    c = np.maximum(counts, 1)
    out["rms"][has] = np.sqrt(np.bincount(e, weights=mag**2, minlength=n) / c)[has]
    out["mean"][has] = (np.bincount(e, weights=mag, minlength=n) / c)[has]
    out["max"][has] = _per_episode_reduce(mag[:, None], e, n, "max")[has, 0]
    return out


def _jerk_threshold(values: np.ndarray, percentile: float | None) -> float | None:
    v = values[np.isfinite(values)]
    if percentile is None or v.size == 0:
        return None
    if not 0.0 <= percentile <= 100.0:
        raise ValueError(f"max_jerk_percentile must be in [0, 100], got {percentile}")
    return _f(np.percentile(v, percentile))


# ============================================================================ consistency


def _match_scale(path: np.ndarray, bulk_paths: np.ndarray, n_best: int = 5) -> float | None:
    """Factor c making ``path [M, D]`` look most like the bulk paths ``[B, M, D]``.

    For every bulk path b the least-squares scale about the origin is
    c_b = <p, b> / <b, b>; the median c_b of the ``n_best`` paths that fit
    best (smallest relative residual) is returned. Comparing with the most
    similar demonstrations, rather than with the bulk median magnitude, keeps
    the estimate of a unit factor independent of which strategy the
    mismatched episodes happened to follow. None if there is no bulk.
    """
    if bulk_paths.shape[0] == 0:
        return None
    p = path.reshape(-1)
    b = bulk_paths.reshape(bulk_paths.shape[0], -1)
    bb = np.sum(b * b, axis=1)
    ok = bb > 0
    if not ok.any() or not np.any(p):
        return None
    c = (b[ok] @ p) / bb[ok]
    resid = np.linalg.norm(p[None] - c[:, None] * b[ok], axis=1)
    best = np.argsort(resid, kind="stable")[:n_best]
    return float(np.median(c[best]))


def _consistency(x: np.ndarray, ep: np.ndarray, n: int, key: str, factor_thr: float,
                 z_thr: float, dim_names: Sequence[str]) -> Consistency:
    """Scale (log magnitude and spread) and location consistency across episodes.

    An episode is a scale mismatch when both its magnitude (RMS about 0, which
    a unit conversion multiplies) and its spread (within-episode std) differ
    from the bulk by more than ``factor_thr`` in the same direction, with
    robust |z| > ``z_thr`` in log space; this is checked for the whole action
    vector and per dimension. Episodes of consistent scale whose per-dimension
    median sits beyond ``z_thr`` are offsets, or flips if the negated median
    fits the bulk.
    """
    d = x.shape[1]
    lengths = np.bincount(ep, minlength=n)
    mag_d = np.sqrt(_per_episode_reduce(x**2, ep, n, "mean"))
    mean_d = _per_episode_reduce(x, ep, n, "mean")
    spread_d = np.sqrt(np.maximum(_per_episode_reduce(x**2, ep, n, "mean") - mean_d**2, 0.0))
    mag = np.sqrt(np.mean(mag_d**2, axis=1))
    spread = np.sqrt(np.mean(spread_d**2, axis=1))
    tiny = 1e-12 * max(float(np.abs(x).max()), 1e-300)
    lmag, lspread = np.log(mag + tiny), np.log(spread + tiny)
    lmag_d, lspread_d = np.log(mag_d + tiny), np.log(spread_d + tiny)
    has_spread = (lengths >= 2) & (spread > 0)
    log_thr = math.log(factor_thr)

    groups = _split_gaps(lmag, log_thr / 2)
    bulk = max(groups, key=len)
    ref = float(np.median(lmag[bulk]))

    def z_against(values: np.ndarray, members: np.ndarray, valid: np.ndarray) -> tuple:
        m = members[valid[members]]
        if m.size == 0:
            return np.zeros_like(values), 0.0
        # log units: 0.1% differences are never an alarm
        z, med, _ = _robust_z(values[:, None], 1e-3, m)
        return z[:, 0], float(med[0])

    zm, _ = z_against(lmag, bulk, np.ones(n, bool))
    zs, med_s = z_against(lspread, bulk, has_spread)
    ratio_m = lmag - ref
    ratio_s = lspread - med_s

    def mismatch(rm, zm_, rs, zs_, spread_ok):
        big_m = (np.abs(rm) > log_thr) & (np.abs(zm_) > z_thr)
        big_s = (np.abs(rs) > log_thr) & (np.abs(zs_) > z_thr) & (np.sign(rs) == np.sign(rm))
        return big_m & np.where(spread_ok, big_s, True)

    vec_flag = mismatch(ratio_m, zm, ratio_s, zs, has_spread)
    dim_flag = np.zeros((n, d), bool)
    dim_ratio = np.zeros((n, d))
    for j in range(d):
        ok_j = (lengths >= 2) & (spread_d[:, j] > 0)
        zmj, medmj = z_against(lmag_d[:, j], bulk, np.ones(n, bool))
        zsj, medsj = z_against(lspread_d[:, j], bulk, ok_j)
        rm, rs = lmag_d[:, j] - medmj, lspread_d[:, j] - medsj
        dim_flag[:, j] = mismatch(rm, zmj, rs, zsj, ok_j)
        dim_ratio[:, j] = rm
    scale_eps = np.nonzero(vec_flag | dim_flag.any(axis=1))[0]

    flagged: list[Inconsistency] = []
    group_info: list[dict[str, Any]] = []
    # Each mismatched episode's factor is estimated against its most similar
    # bulk paths; episodes are then grouped by (log) factor, since a unit
    # mix-up hits a whole batch of episodes alike, and the group median is
    # reported as the batch's factor.
    if scale_eps.size:
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        paths = _resample(x, starts, lengths, np.arange(n), N_POINTS)
        ref_eps = np.setdiff1d(bulk, scale_eps)
        per_ep = []
        for e in scale_eps:
            dims = np.arange(d) if vec_flag[e] else np.nonzero(dim_flag[e])[0]
            crude = ratio_m[e] if vec_flag[e] else float(np.median(dim_ratio[e][dims]))
            c = _match_scale(paths[e][:, dims], paths[ref_eps][:, :, dims])
            per_ep.append(math.log(c) if c is not None and c > 0 else crude)
        per_ep = np.array(per_ep)
        for g in _split_gaps(per_ep, math.log(1.5)):
            eps = scale_eps[g]
            factor = math.exp(float(np.median(per_ep[g])))
            likely = _nice_factor(factor)
            group_info.append({"episodes": [int(e) for e in sorted(eps)], "factor": factor,
                               "likely": likely})
            for e, own in zip(eps, per_ep[g]):
                dims = list(range(d)) if vec_flag[e] else [int(j) for j in np.nonzero(dim_flag[e])[0]]
                crude = ratio_m[e] if vec_flag[e] else float(np.median(dim_ratio[e][dims]))
                what = "all dims" if len(dims) == d else ", ".join(dim_names[j] for j in dims)
                flagged.append(Inconsistency(
                    episode=int(e), kind="scale", dims=dims, factor=factor,
                    episode_factor=math.exp(float(own)), magnitude_ratio=math.exp(float(crude)),
                    likely=likely,
                    detail=f"{what} ~x{factor:.4g} of the bulk"
                           + (f", likely {likely}" if likely else "")))

    # Location: per-dimension episode medians against the episodes of consistent scale.
    rest = np.setdiff1d(np.arange(n), scale_eps)
    if rest.size >= 3:
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        med_loc = np.stack([np.median(x[starts[e]:starts[e] + lengths[e]], axis=0)
                            for e in range(n)])
        mag_all = float(np.abs(x).max()) if x.size else 0.0
        floor = 1e-6 * max(mag_all, 1e-12)
        _, bmed, bscale = _robust_z_two_pass(med_loc, floor, z_thr, rest)
        z = (med_loc - bmed) / bscale
        zneg = (-med_loc - bmed) / bscale
        for e in rest:
            dims = np.nonzero(np.abs(z[e]) > z_thr)[0]
            if dims.size == 0:
                continue
            names = ", ".join(dim_names[j] for j in dims)
            if np.all(np.abs(zneg[e, dims]) <= z_thr):
                flagged.append(Inconsistency(
                    episode=int(e), kind="flip", dims=[int(j) for j in dims],
                    detail=f"sign of {names} flipped (negated median fits the bulk)"))
            else:
                off = (med_loc[e, dims] - bmed[dims]).tolist()
                flagged.append(Inconsistency(
                    episode=int(e), kind="offset", dims=[int(j) for j in dims], offset=off,
                    detail=f"{names} offset by {', '.join(f'{o:+.4g}' for o in off)} "
                           f"(median z {', '.join(f'{z[e, j]:+.1f}' for j in dims)})"))
    flagged.sort(key=lambda c: c.episode)
    return Consistency(key=key, scale_factor=factor_thr, reference_scale=math.exp(ref),
                       n_bulk=int(len(bulk)), flagged=flagged, groups=group_info)


# ============================================================================ diversity


def _resample(x: np.ndarray, starts: np.ndarray, lengths: np.ndarray, eps: np.ndarray,
              n_points: int) -> np.ndarray:
    """Each episode's path linearly resampled to ``n_points`` over normalised time."""
    tq = np.linspace(0.0, 1.0, n_points)
    out = np.empty((len(eps), n_points, x.shape[1]))
    for i, e in enumerate(eps):
        seg = x[starts[e]:starts[e] + lengths[e]]
        if len(seg) == 1:
            out[i] = seg[0]
            continue
        t = np.linspace(0.0, 1.0, len(seg))
        for j in range(x.shape[1]):
            out[i, :, j] = np.interp(tq, t, seg[:, j])
    return out


def kmeans(x: np.ndarray, k: int, seed: int = 0, n_init: int = N_INIT,
           max_iter: int = 100) -> tuple[np.ndarray, np.ndarray, float]:
    """Lloyd's k-means with k-means++ seeding; best of ``n_init`` restarts.

    Deterministic in ``seed``. Empty clusters are re-seeded with the point
    farthest from its centre. Returns (labels, centres, inertia).
    """
    rng = np.random.default_rng(seed)
    n = x.shape[0]
    if not 1 <= k <= n:
        raise ValueError(f"kmeans: k={k} must be in [1, {n}]")
    best = None
    for _ in range(n_init):
        centres = [x[rng.integers(n)]]
        d2 = np.sum((x - centres[0]) ** 2, axis=1)
        for _ in range(1, k):
            total = d2.sum()
            i = rng.choice(n, p=d2 / total) if total > 0 else rng.integers(n)
            centres.append(x[i])
            d2 = np.minimum(d2, np.sum((x - x[i]) ** 2, axis=1))
        c = np.array(centres)
        labels = np.full(n, -1)
        for _ in range(max_iter):
            dist = np.sum((x[:, None, :] - c[None]) ** 2, axis=2)
            new = np.argmin(dist, axis=1)
            for j in range(k):
                if not np.any(new == j):
                    far = int(np.argmax(dist[np.arange(n), new]))
                    new[far] = j
            if np.array_equal(new, labels):
                break
            labels = new
            c = np.stack([x[labels == j].mean(axis=0) if np.any(labels == j) else c[j]
                          for j in range(k)])
        inertia = float(np.sum((x - c[labels]) ** 2))
        if best is None or inertia < best[2] - 1e-12:
            best = (labels.copy(), c.copy(), inertia)
    return best


def silhouette(x: np.ndarray, labels: np.ndarray, seed: int = 0,
               max_points: int = SILHOUETTE_MAX_POINTS) -> float:
    """Mean silhouette (Rousseeuw 1987); singletons score 0. Subsamples large sets."""
    labels = np.asarray(labels)
    if len(np.unique(labels)) < 2:
        return float("nan")
    if x.shape[0] > max_points:
        idx = np.random.default_rng(seed).choice(x.shape[0], max_points, replace=False)
        x, labels = x[idx], labels[idx]
    sq = np.sum(x**2, axis=1)
    dist = np.sqrt(np.maximum(sq[:, None] + sq[None] - 2.0 * x @ x.T, 0.0))
    ks = np.unique(labels)
    sums = np.stack([dist[:, labels == j].sum(axis=1) for j in ks], axis=1)
    sizes = np.array([np.sum(labels == j) for j in ks])
    own = np.searchsorted(ks, labels)
    own_size = sizes[own]
    a = np.where(own_size > 1, sums[np.arange(len(x)), own] / np.maximum(own_size - 1, 1), 0.0)
    other = sums / sizes[None]
    other[np.arange(len(x)), own] = np.inf
    b = other.min(axis=1)
    s = np.where(own_size > 1, (b - a) / np.maximum(np.maximum(a, b), 1e-300), 0.0)
    return float(np.mean(s))


def adjusted_rand_index(a: Sequence[Any], b: Sequence[Any]) -> float:
    """Adjusted Rand index of two labelings (1 = identical partitions, ~0 = chance)."""
    _, ai = np.unique(np.asarray(a), return_inverse=True)
    _, bi = np.unique(np.asarray(b), return_inverse=True)
    table = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(table, (ai, bi), 1)
    comb = lambda v: v * (v - 1) / 2.0
    sum_ij = comb(table).sum()
    sa, sb = comb(table.sum(1)).sum(), comb(table.sum(0)).sum()
    expected = sa * sb / comb(len(ai)) if len(ai) > 1 else 0.0
    top = (sa + sb) / 2.0
    if top == expected:
        return 1.0
    return float((sum_ij - expected) / (top - expected))


def _diversity(store: EpisodeStore, x: np.ndarray, key: str, exclude: set[int],
               n_modes: int | None, max_modes: int, min_sil: float, n_points: int,
               seed: int, label_key: str | None) -> Diversity:
    n = store.n_episodes
    eps = np.array([e for e in range(n) if e not in exclude], np.int64)
    if eps.size < max(3, n // 2):  # too much excluded: cluster everything
        eps = np.arange(n)
    starts, lengths = store.episode_starts(), store.episode_lengths()
    paths = _resample(x, starts, lengths, eps, n_points)
    lo = paths.reshape(-1, x.shape[1]).min(axis=0)
    hi = paths.reshape(-1, x.shape[1]).max(axis=0)
    rng = np.where(hi - lo > RANGE_EPS, hi - lo, 1.0)
    emb = (2.0 * (paths - lo) / rng - 1.0).reshape(len(eps), -1)

    sils: dict[str, float] = {}
    results = {1: (np.zeros(len(eps), int), None, 0.0)}
    k_max = min(max_modes, len(eps) - 1)
    if n_modes is not None:
        if n_modes < 1:
            raise ValueError(f"n_modes must be >= 1, got {n_modes}")
        k = min(int(n_modes), len(eps))
        results[k] = kmeans(emb, k, seed=seed) if k > 1 else results[1]
        if 2 <= k < len(eps):
            sils[str(k)] = silhouette(emb, results[k][0], seed=seed)
        chosen_by = "n_modes given"
    else:
        for k in range(2, k_max + 1):
            results[k] = kmeans(emb, k, seed=seed)
            sils[str(k)] = silhouette(emb, results[k][0], seed=seed)
        min_size = max(MIN_MODE_SIZE, math.ceil(MIN_MODE_SHARE * len(eps)))
        eligible = {kk: v for kk, v in sils.items()
                    if np.bincount(results[int(kk)][0]).min() >= min_size}
        k = 1
        if eligible:
            best = max(eligible, key=lambda s: eligible[s])
            if eligible[best] >= min_sil:
                k = int(best)
        chosen_by = (f"max silhouette over k=2..{k_max} with every mode >= {min_size} "
                     f"episodes (>= {min_sil:g}, else 1 mode)"
                     if k_max >= 2 else "too few episodes to cluster")
    labels = results[k][0]
    sizes = np.bincount(labels, minlength=k)
    order = np.argsort(-sizes, kind="stable")
    relabel = np.empty(k, int)
    relabel[order] = np.arange(k)
    labels = relabel[labels]
    sizes = sizes[order]
    assignment = np.full(n, -1)
    assignment[eps] = labels

    agreement = None
    per_ep = store.meta.get(PER_EPISODE_KEY) or {}
    if label_key is None:
        label_key = next((c for c in LABEL_KEYS if c in per_ep), None)
    if label_key is not None:
        if label_key not in per_ep:
            raise DatasetError(f"quality: meta['{PER_EPISODE_KEY}'] has no '{label_key}' "
                               f"(has {sorted(per_ep)})")
        truth = [json.dumps(per_ep[label_key][e], sort_keys=True) for e in eps]
        _, ti = np.unique(truth, return_inverse=True)
        table = np.zeros((k, ti.max() + 1), int)
        np.add.at(table, (labels, ti), 1)
        agreement = {
            "ari": adjusted_rand_index(labels, ti),
            "purity": float(table.max(axis=1).sum() / len(eps)),
            "n_labels": int(ti.max() + 1),
            "mode_labels": [json.loads(sorted(set(truth))[int(np.argmax(r))]) for r in table],
        }
    return Diversity(key=key, n_points=n_points, n_modes=int(k),
                     shares=[float(s / len(eps)) for s in sizes], sizes=[int(s) for s in sizes],
                     assignment=[int(a) for a in assignment],
                     excluded=[int(e) for e in np.setdiff1d(np.arange(n), eps)],
                     silhouettes=sils, chosen_by=chosen_by, label_key=label_key,
                     label_agreement=agreement)


# ============================================================================ inspect


def inspect(
    store: EpisodeStore,
    action_key: str = "action",
    obs_keys: Sequence[str] | None = None,
    ref_store: EpisodeStore | Mapping[str, Any] | None = None,
    max_jerk_percentile: float | None = None,
    n_modes: int | None = None,
    *,
    position_key: str | None = None,
    val_ratio: float = DEFAULT_VAL_RATIO,
    seed: int = DEFAULT_SEED,
    outlier_z: float = OUTLIER_Z,
    scale_factor: float = SCALE_FACTOR,
    max_modes: int = MAX_MODES,
    min_silhouette: float = MIN_SILHOUETTE,
    n_points: int = N_POINTS,
    label_key: str | None = None,
    tiny_rel_range: float = TINY_REL_RANGE,
    stretch_core: float = STRETCH_CORE,
) -> Report:
    """Runs every check on ``store`` and returns the Report.

    Args:
      action_key: the key the policy predicts.
      obs_keys: keys to tabulate besides the actions; None = every other
        numeric key with at most MAX_DIMS_PER_KEY elements per frame.
      ref_store: where normalisation limits come from: another EpisodeStore
        (e.g. the dataset a checkpoint was trained on) or a
        ``Normalizer.to_dict()`` dict (only its "limits" keys whose name and
        size match are used); clip fractions are then over all frames. None
        fits limits on the training split (``val_ratio``, ``seed``, as in
        training) and evaluates the held-out episodes.
      max_jerk_percentile: list the episodes whose jerk exceeds this
        percentile of the per-episode jerk.
      n_modes: force this many strategy modes; None chooses k in
        1..``max_modes`` by silhouette.
      position_key: also report the jerk of this key (e.g. "obs/agent_pos").
      label_key: per-episode meta list to compare the modes with; None picks
        the first of LABEL_KEYS present.
    """
    if action_key not in store.data:
        raise DatasetError(f"inspect: action key '{action_key}' not in dataset "
                           f"(has {sorted(store.data)})")
    n = store.n_episodes
    lengths = store.episode_lengths()
    fps_meta = store.meta.get("fps")
    fps = float(fps_meta) if isinstance(fps_meta, (int, float)) and fps_meta > 0 else None
    summary = {
        "env": store.meta.get("env", "unknown"),
        "n_episodes": n,
        "n_frames": store.n_frames,
        "length_min": int(lengths.min()),
        "length_median": float(np.median(lengths)),
        "length_max": int(lengths.max()),
        "fps": fps_meta if fps is not None else "unknown",
    }
    skipped = []
    if obs_keys is None:
        obs_keys = []
        for k in sorted(store.data):
            a = store.data[k]
            if k == action_key or not (np.issubdtype(a.dtype, np.floating)
                                       or np.issubdtype(a.dtype, np.integer)):
                continue
            if int(np.prod(a.shape[1:], dtype=int)) > MAX_DIMS_PER_KEY:
                skipped.append(k)
                continue
            obs_keys.append(k)
    keys = [action_key] + [k for k in obs_keys if k != action_key]
    for k in keys:
        if k not in store.data:
            raise DatasetError(f"inspect: key '{k}' not in dataset (has {sorted(store.data)})")
    summary["keys_skipped"] = skipped

    limits, rows, clip_info = _reference_limits(store, keys, ref_store, val_ratio, seed)
    clip_info["keys_without_limits"] = [k for k in keys if k not in limits]
    key_stats = {k: _dim_stats(store, k, limits, rows, tiny_rel_range, stretch_core)
                 for k in keys}

    x = _flat(store, action_key)
    ep = _episode_ids(store)
    names = _dim_names(action_key, store.data[action_key].shape[1:])
    if n >= MIN_EPISODES_STATS:
        consistency = _consistency(x, ep, n, action_key, scale_factor, outlier_z, names)
        scale_bad = {c.episode for c in consistency.flagged if c.kind == "scale"}
        ref = np.array([e not in scale_bad for e in range(n)])
        outliers, _ = _outliers(x, ep, n, names, outlier_z, ref if ref.sum() >= 3 else None)
    else:  # a median and MAD of a handful of episodes would flag noise
        consistency = Consistency(key=action_key, scale_factor=scale_factor,
                                  reference_scale=float("nan"), n_bulk=n, flagged=[], groups=[])
        outliers = []

    jk = episode_jerk(x, store.episode_ends, fps or 1.0)
    threshold = _jerk_threshold(jk["rms"], max_jerk_percentile)
    above = ([] if threshold is None else
             [int(e) for e in np.nonzero(np.nan_to_num(jk["rms"], nan=-np.inf) > threshold)[0]])
    units = f"{action_key} units / s^3 (fps {fps:g})" if fps else f"{action_key} units / frame^3"
    jerk = JerkSummary(key=action_key, units=units, per_episode=jk["rms"].tolist(),
                       mean=jk["mean"].tolist(), max=jk["max"].tolist(),
                       percentiles=_percentile_dict(jk["rms"]),
                       max_jerk_percentile=max_jerk_percentile, threshold=threshold, above=above)
    if position_key is not None:
        jerk.position_key = position_key
        jerk.position_per_episode = episode_jerk(_flat(store, position_key), store.episode_ends,
                                                 fps or 1.0)["rms"].tolist()

    exclude = {o.episode for o in outliers} | {c.episode for c in consistency.flagged}
    diversity = _diversity(store, x, action_key, exclude, n_modes, max_modes, min_silhouette,
                           n_points, seed, label_key)

    thresholds = {"outlier_z": outlier_z, "scale_factor": scale_factor,
                  "range_eps": RANGE_EPS, "tiny_rel_range": tiny_rel_range,
                  "stretch_core": stretch_core, "core_percentiles": list(CORE_PERCENTILES),
                  "min_silhouette": min_silhouette, "max_modes": max_modes,
                  "max_jerk_percentile": max_jerk_percentile}
    report = Report(summary=summary, action_key=action_key, keys=key_stats, clip=clip_info,
                    outliers=outliers, jerk=jerk, consistency=consistency, diversity=diversity,
                    issues=[], thresholds=thresholds)
    report.issues = _issues(report)
    return report


def _issues(r: Report) -> list[str]:
    """One line per finding, most damaging first."""
    out = []
    if r.summary["n_episodes"] < MIN_EPISODES_STATS:
        out.append(f"only {r.summary['n_episodes']} episodes: outlier and consistency checks "
                   f"need at least {MIN_EPISODES_STATS}, skipped")
    if r.summary["fps"] == "unknown":
        out.append("fps unknown (meta['fps'] missing): jerk is per frame^3, not per s^3")
    for c in r.consistency.groups:
        out.append(f"scale mismatch: episodes {c['episodes']} have {r.action_key} ~x{c['factor']:.4g} "
                   f"of the bulk" + (f" (likely {c['likely']})" if c["likely"] else ""))
    other = [c for c in r.consistency.flagged if c.kind != "scale"]
    if other:
        out.append(f"{r.action_key} flipped/offset in episodes {sorted({c.episode for c in other})}")
    if r.outliers:
        out.append(f"outlier episodes (robust |z| > {r.thresholds['outlier_z']:g}): "
                   f"{r.outlier_episodes}")
    for key, dims in r.keys.items():
        for s in dims:
            if "clipped" in s.flags:
                out.append(f"{s.name}: {100 * s.clip_frac:.2f}% of evaluated frames fall outside "
                           f"[-1, 1] after normalisation (max |y| {s.max_abs_normalized:.3g})")
            for flag, msg in (("constant", "is constant"),
                              ("degenerate", f"range < {RANGE_EPS:g}: the normaliser leaves it unscaled"),
                              ("tiny_range", "range is tiny relative to its magnitude"),
                              ("stretched", f"central {CORE_PERCENTILES[1] - CORE_PERCENTILES[0]:g}% of "
                                            f"frames use only {100 * s.core_frac:.0f}% of the range")):
                if flag in s.flags:
                    out.append(f"{s.name}: {msg}")
    if r.jerk.above:
        out.append(f"jerk above the {r.jerk.max_jerk_percentile:g}th percentile "
                   f"({r.jerk.threshold:.4g}): episodes {r.jerk.above}")
    act = r.keys[r.action_key]
    ranges = np.array([s.max - s.min for s in act])
    if ranges.size > 1 and ranges.min() > 0 and ranges.max() / ranges.min() > 100:
        out.append(f"{r.action_key} dimensions span ranges differing by x{ranges.max() / ranges.min():.0f}: "
                   f"fine for 'limits' normalisation, harmful without it")
    return out


# ============================================================================ markdown


def _g(x: Any, fmt: str = ".4g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, fmt)


def _markdown(r: Report) -> str:
    s = r.summary
    lines = [
        "# Data-quality report",
        "",
        f"env `{s['env']}`: {s['n_episodes']} episodes, {s['n_frames']} frames, length "
        f"min/median/max {s['length_min']}/{s['length_median']:g}/{s['length_max']}, "
        f"fps {s['fps']}",
        "",
        "## Issues",
        "",
    ]
    lines += [f"- {i}" for i in r.issues] or ["- none found"]
    c = r.clip
    if c["source"] == "training split":
        src = (f"limits fitted on the training split ({c['train_episodes']} episodes, val_ratio "
               f"{c['val_ratio']:g}, seed {c['seed']}); clipped = fraction of {c['evaluated']} "
               f"({c['n_frames']} frames) outside [-1, 1]")
    else:
        src = (f"limits from {c['source']}; clipped = fraction of {c['evaluated']} "
               f"({c['n_frames']} frames) outside [-1, 1]")
    lines += ["", "## Per-dimension statistics", "", src, "",
              "| dim | min | max | mean | std | limits | clipped | flags |",
              "|---|---|---|---|---|---|---|---|"]
    for dims in r.keys.values():
        for d in dims:
            lim = "-" if d.ref_min is None else f"[{d.ref_min:.4g}, {d.ref_max:.4g}]"
            clip = "-" if d.clip_frac is None else f"{100 * d.clip_frac:.2f}%"
            lines.append(f"| {d.name} | {d.min:.4g} | {d.max:.4g} | {d.mean:.4g} | {d.std:.4g} | "
                         f"{lim} | {clip} | {', '.join(d.flags)} |")
    if r.summary.get("keys_skipped"):
        lines.append(f"\n(not tabulated, > {MAX_DIMS_PER_KEY} elements per frame: "
                     f"{', '.join(r.summary['keys_skipped'])})")
    lines += ["", f"## Outlier episodes (robust |z| > {r.thresholds['outlier_z']:g})", ""]
    if r.outliers:
        lines += ["| episode | max abs z | reasons |", "|---|---|---|"]
        for o in r.outliers:
            lines.append(f"| {o.episode} | {o.max_abs_z:.1f} | {'; '.join(o.reasons[:3])} |")
    else:
        lines.append("none")
    j = r.jerk
    lines += ["", "## Jerk (RMS of the third difference per episode)", "", f"units: {j.units}", ""]
    if j.percentiles:
        lines += ["| " + " | ".join(j.percentiles) + " |",
                  "|" + "---|" * len(j.percentiles),
                  "| " + " | ".join(f"{v:.4g}" for v in j.percentiles.values()) + " |"]
    if j.threshold is not None:
        lines += ["", f"above the {j.max_jerk_percentile:g}th percentile ({j.threshold:.4g}): "
                      f"episodes {j.above}"]
    top = np.argsort(-np.nan_to_num(np.asarray(j.per_episode), nan=-np.inf))[:5]
    lines += ["", "highest: " + ", ".join(f"{int(e)} ({j.per_episode[e]:.4g})" for e in top
                                           if math.isfinite(j.per_episode[e]))]
    if j.position_key:
        pos = np.asarray(j.position_per_episode, float)
        lines.append(f"\n{j.position_key} jerk: " + ", ".join(
            f"{k} {v:.4g}" for k, v in _percentile_dict(pos).items()))
    cs = r.consistency
    lines += ["", f"## Consistency of {cs.key} across episodes (scale factor > "
                  f"{cs.scale_factor:g}, robust |z| > {r.thresholds['outlier_z']:g})", "",
              f"bulk: {cs.n_bulk} episodes, RMS magnitude {_g(cs.reference_scale)}", ""]
    if cs.flagged:
        lines += ["| episode | kind | factor | detail |", "|---|---|---|---|"]
        for f in cs.flagged:
            lines.append(f"| {f.episode} | {f.kind} | {_g(f.factor)} | {f.detail} |")
    else:
        lines.append("consistent")
    dv = r.diversity
    lines += ["", "## Strategy diversity", "",
              f"{dv.n_modes} mode(s) from k-means on {dv.key} paths resampled to {dv.n_points} "
              f"points ({dv.chosen_by})", "",
              "shares: " + ", ".join(f"mode {i}: {100 * sh:.1f}% ({sz})"
                                     for i, (sh, sz) in enumerate(zip(dv.shares, dv.sizes)))]
    if dv.silhouettes:
        lines.append("silhouette: " + ", ".join(f"k={k}: {v:.3f}" for k, v in dv.silhouettes.items()))
    if dv.excluded:
        lines.append(f"excluded (outliers / inconsistent): {dv.excluded}")
    if dv.label_agreement:
        a = dv.label_agreement
        lines.append(f"agreement with meta['{PER_EPISODE_KEY}']['{dv.label_key}'] "
                     f"({a['n_labels']} labels): ARI {a['ari']:.3f}, purity {a['purity']:.3f}; "
                     f"mode labels {a['mode_labels']}")
    return "\n".join(lines) + "\n"


# ============================================================================ filtering


def filter_episodes(
    store: EpisodeStore,
    max_jerk_percentile: float | None = 90.0,
    drop_outliers: bool = False,
    drop_inconsistent: bool = False,
    *,
    action_key: str = "action",
    report: Report | None = None,
    **inspect_kwargs: Any,
) -> tuple[EpisodeStore, dict[str, Any]]:
    """Drops jerky (and optionally outlier / inconsistent) episodes.

    An episode is dropped for jerk when its per-episode RMS jerk is strictly
    above the ``max_jerk_percentile`` percentile over all episodes (None:
    no jerk filtering). ``report`` reuses an ``inspect`` result of this very
    store. The returned summary (episode indices of ``store``) is also stored
    as ``meta['filtered']`` of the new store, with any earlier filtering
    record kept under ``'previous'``; per-episode meta stays in step via
    ``select``.
    """
    if report is None:
        report = inspect(store, action_key=action_key, **inspect_kwargs)
    if report.summary["n_episodes"] != store.n_episodes:
        raise DatasetError(f"filter_episodes: report is for {report.summary['n_episodes']} "
                           f"episodes, store has {store.n_episodes}")
    reasons: dict[int, list[str]] = {}
    jerk = np.asarray(report.jerk.per_episode, np.float64)
    threshold = _jerk_threshold(jerk, max_jerk_percentile)
    if threshold is not None:
        for e in np.nonzero(np.nan_to_num(jerk, nan=-np.inf) > threshold)[0]:
            reasons.setdefault(int(e), []).append(
                f"jerk {jerk[e]:.4g} > {max_jerk_percentile:g}th percentile {threshold:.4g}")
    if drop_outliers:
        for o in report.outliers:
            reasons.setdefault(o.episode, []).append("outlier: " + "; ".join(o.reasons[:3]))
    if drop_inconsistent:
        for c in report.consistency.flagged:
            reasons.setdefault(c.episode, []).append(f"inconsistent ({c.kind}): {c.detail}")
    kept = [e for e in range(store.n_episodes) if e not in reasons]
    if not kept:
        raise DatasetError(f"filter_episodes: every one of the {store.n_episodes} episodes "
                           f"would be dropped")
    new = store.select(kept)
    summary = _jsonable({
        "max_jerk_percentile": max_jerk_percentile,
        "jerk_threshold": threshold,
        "jerk_units": report.jerk.units,
        "drop_outliers": drop_outliers,
        "drop_inconsistent": drop_inconsistent,
        "n_episodes_before": store.n_episodes,
        "n_episodes_after": new.n_episodes,
        "n_frames_before": store.n_frames,
        "n_frames_after": new.n_frames,
        "kept": kept,
        "dropped": [{"episode": e, "reasons": reasons[e]} for e in sorted(reasons)],
    })
    record = dict(summary)
    if "filtered" in store.meta:
        record["previous"] = store.meta["filtered"]
    new.meta["filtered"] = record
    return new, summary


# ============================================================================ plots


def plot_report(store: EpisodeStore, report: Report, out_dir: str | os.PathLike) -> list[str]:
    """Writes the report's figures as PNGs into ``out_dir``; returns their paths.

    Uses matplotlib's object API with the Agg canvas (no pyplot, so the
    caller's backend and global state are untouched).
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
    except ImportError as e:
        raise ImportError("plot_report needs matplotlib: install the optional extra "
                          "'dpjax[plots]' (pip install 'dpjax[plots]')") from e
    if report.summary["n_episodes"] != store.n_episodes:
        raise DatasetError(f"plot_report: report is for {report.summary['n_episodes']} "
                           f"episodes, store has {store.n_episodes}")
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    key = report.action_key
    x = _flat(store, key)
    d = x.shape[1]
    starts, lengths = store.episode_starts(), store.episode_lengths()
    segs = [x[s:s + l] for s, l in zip(starts, lengths)]
    paths = []

    def save(fig: Figure, name: str) -> None:
        FigureCanvasAgg(fig)
        p = os.path.join(out_dir, name)
        fig.savefig(p, dpi=90)
        paths.append(p)

    # Histograms per action dimension with the normalisation limits.
    ncol = min(d, 4)
    nrow = -(-d // ncol)
    fig = Figure(figsize=(4 * ncol, 3 * nrow), layout="constrained")
    for j, s in enumerate(report.keys[key]):
        ax = fig.add_subplot(nrow, ncol, j + 1)
        ax.hist(x[:, j], bins=60, color="0.4")
        if s.ref_min is not None:
            for v in (s.ref_min, s.ref_max):
                ax.axvline(v, color="tab:red", ls="--", lw=1)
        clip = "" if s.clip_frac is None else f", clipped {100 * s.clip_frac:.2f}%"
        ax.set_title(f"{s.name}{clip}", fontsize=9)
        ax.set_yscale("log")
    fig.suptitle(f"{key} per dimension (red: normalisation limits, {report.clip['source']})",
                 fontsize=10)
    save(fig, "action_hist.png")

    # Trajectories, problem episodes highlighted.
    marks = [("outlier", report.outlier_episodes, "tab:red"),
             ("jerky", report.jerk.above, "tab:orange"),
             ("inconsistent", report.inconsistent_episodes, "tab:purple")]
    if d == 2:
        fig = Figure(figsize=(6, 6), layout="constrained")
        ax = fig.add_subplot(1, 1, 1)
        ax.add_collection(LineCollection(segs, colors="0.6", linewidths=0.6, alpha=0.5))
        for label, eps, color in marks:
            if eps:
                ax.add_collection(LineCollection([segs[e] for e in eps], colors=color,
                                                 linewidths=1.5, label=f"{label} {eps[:8]}"))
        ax.autoscale()
        ax.set_xlabel(f"{key}[0]")
        ax.set_ylabel(f"{key}[1]")
        if any(eps for _, eps, _ in marks):
            ax.legend(fontsize=7)
        ax.set_title(f"{key} paths of {store.n_episodes} episodes", fontsize=10)
    else:
        fig = Figure(figsize=(8, 2.2 * d), layout="constrained")
        for j in range(d):
            ax = fig.add_subplot(d, 1, j + 1)
            ax.add_collection(LineCollection([np.c_[np.arange(len(s)), s[:, j]] for s in segs],
                                             colors="0.6", linewidths=0.6, alpha=0.5))
            for label, eps, color in marks:
                if eps:
                    ax.add_collection(LineCollection(
                        [np.c_[np.arange(len(segs[e])), segs[e][:, j]] for e in eps],
                        colors=color, linewidths=1.5, label=label))
            ax.autoscale()
            ax.set_ylabel(f"{key}[{j}]")
        ax.set_xlabel("frame")
    save(fig, "action_paths.png")

    # Per-episode jerk distribution with the threshold.
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    jerk = np.asarray(report.jerk.per_episode, float)
    jerk = jerk[np.isfinite(jerk)]
    if jerk.size:
        pos = jerk[jerk > 0]
        if pos.size:
            bins = np.logspace(np.log10(pos.min()), np.log10(pos.max()) + 1e-9, 40)
            ax.hist(pos, bins=bins, color="0.4")
            ax.set_xscale("log")
        thr, p = report.jerk.threshold, report.jerk.max_jerk_percentile
        if thr is None:
            thr, p = float(np.percentile(jerk, 90.0)), 90.0
        if thr > 0:
            ax.axvline(thr, color="tab:red", ls="--", label=f"{p:g}th percentile {thr:.3g}")
            ax.legend(fontsize=8)
    ax.set_xlabel(f"RMS jerk ({report.jerk.units})")
    ax.set_ylabel("episodes")
    save(fig, "jerk.png")

    # Mode shares (and, for 2-D actions, the paths coloured by mode).
    dv = report.diversity
    fig = Figure(figsize=(10 if d == 2 else 5, 4), layout="constrained")
    ax = fig.add_subplot(1, 2 if d == 2 else 1, 1)
    ax.bar(np.arange(dv.n_modes), dv.shares, color=[f"C{i % 10}" for i in range(dv.n_modes)])
    ax.set_xticks(np.arange(dv.n_modes))
    ax.set_xlabel("mode")
    ax.set_ylabel("share of episodes")
    ax.set_title(f"{dv.n_modes} mode(s)", fontsize=10)
    if d == 2:
        ax = fig.add_subplot(1, 2, 2)
        for m in range(dv.n_modes):
            eps = [e for e, a in enumerate(dv.assignment) if a == m]
            ax.add_collection(LineCollection([segs[e] for e in eps], colors=f"C{m % 10}",
                                             linewidths=0.8, label=f"mode {m}"))
        ax.autoscale()
        ax.legend(fontsize=7)
        ax.set_title(f"{key} paths by mode", fontsize=10)
    save(fig, "modes.png")
    return paths
