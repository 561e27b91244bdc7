"""Fixed-length training windows over flat episode data.

Padding follows the reference SequenceSampler: a window of ``horizon`` frames
may start up to ``pad_before`` frames before an episode and end up to
``pad_after`` frames past it, the out-of-episode frames repeating the first or
last frame. With ``pad_before = n_obs_steps - 1`` every frame can be the last
observation of some window, and ``pad_after = n_action_steps - 1`` lets
action chunks run off the end of a demonstration.

A window is stored as ``(episode_start, episode_end, window_start)`` in an
int32 table, so gathering a batch is one clip and one integer-index per key:
cheap enough to do inside the jitted train step with the dataset resident on
the accelerator.
"""

from __future__ import annotations

import warnings
from typing import Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpjax.data.episodes import DatasetError, EpisodeStore, check_episode_ends


def min_episode_length(horizon: int, pad_before: int, pad_after: int) -> int:
    """Shortest episode that yields at least one window."""
    return max(1, horizon - pad_before - pad_after)


def _check_window_args(horizon: int, pad_before: int, pad_after: int) -> None:
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    # The reference clips these silently; out-of-range values are a config bug.
    for name, pad in (("pad_before", pad_before), ("pad_after", pad_after)):
        if not 0 <= pad <= horizon - 1:
            raise ValueError(f"{name} must be in [0, horizon - 1 = {horizon - 1}], got {pad}")


def make_windows(
    episode_ends: np.ndarray,
    horizon: int,
    pad_before: int,
    pad_after: int,
    episode_indices: Sequence[int] | None = None,
) -> tuple[np.ndarray, int]:
    """Enumerates every padded window of the chosen episodes.

    Args:
      episode_ends: exclusive cumulative episode ends ``[E]``.
      horizon: frames per window.
      pad_before: how far (frames) a window may start before its episode.
      pad_after: how far a window may run past its episode's end.
      episode_indices: episodes to use (default all), in the order given.

    Returns:
      ``(windows, n_short)``: int32 ``[W, 3]`` rows of
      ``(episode_start, episode_end, window_start)`` and the number of chosen
      episodes too short to yield any window (the caller must report these).
    """
    _check_window_args(horizon, pad_before, pad_after)
    ends = check_episode_ends(episode_ends)
    starts = np.concatenate([[0], ends[:-1]])
    if episode_indices is None:
        idx = np.arange(len(ends))
    else:
        idx = np.asarray(list(episode_indices), dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= len(ends)):
            raise IndexError(f"episode_indices out of range for {len(ends)} episodes: {idx}")
    if int(ends[-1]) + horizon > np.iinfo(np.int32).max:
        raise DatasetError(f"{int(ends[-1])} frames do not fit the int32 window table")
    rows, n_short = [], 0
    for i in idx:
        s, e = int(starts[i]), int(ends[i])
        # Window starts relative to the episode: -pad_before .. L - horizon + pad_after.
        rel = np.arange(-pad_before, (e - s) - horizon + pad_after + 1)
        if rel.size == 0:
            n_short += 1
            continue
        rows.append(np.stack([np.full_like(rel, s), np.full_like(rel, e), s + rel], axis=1))
    if not rows:
        return np.zeros((0, 3), np.int32), n_short
    return np.concatenate(rows).astype(np.int32), n_short


def short_episodes(
    episode_ends: np.ndarray, horizon: int, pad_before: int, pad_after: int,
    episode_indices: Sequence[int] | None = None,
) -> np.ndarray:
    """Indices of the chosen episodes that are too short to yield a window."""
    ends = check_episode_ends(episode_ends)
    lengths = np.diff(ends, prepend=0)
    idx = np.arange(len(ends)) if episode_indices is None else np.asarray(list(episode_indices))
    return idx[lengths[idx] < min_episode_length(horizon, pad_before, pad_after)]


def policy_windows(
    episode_ends: np.ndarray,
    horizon: int,
    n_obs_steps: int,
    n_action_steps: int,
    episode_indices: Sequence[int] | None = None,
) -> np.ndarray:
    """``make_windows`` with the diffusion-policy padding rule, for trainers.

    Uses ``pad_before = n_obs_steps - 1`` and ``pad_after = n_action_steps - 1``.
    Warns (naming them) about episodes too short to contribute, and raises
    DatasetError if no window is left at all.
    """
    if not 1 <= n_obs_steps <= horizon or not 1 <= n_action_steps <= horizon:
        raise ValueError(
            f"need 1 <= n_obs_steps, n_action_steps <= horizon; got n_obs_steps={n_obs_steps}, "
            f"n_action_steps={n_action_steps}, horizon={horizon}"
        )
    pb, pa = n_obs_steps - 1, n_action_steps - 1
    windows, n_short = make_windows(episode_ends, horizon, pb, pa, episode_indices)
    n_chosen = len(episode_ends) if episode_indices is None else len(list(episode_indices))
    need = min_episode_length(horizon, pb, pa)
    if n_short:
        short = short_episodes(episode_ends, horizon, pb, pa, episode_indices)
        shown = ", ".join(str(int(i)) for i in short[:10]) + (" ..." if len(short) > 10 else "")
        msg = (
            f"{n_short} of {n_chosen} episodes are shorter than {need} frames "
            f"(horizon={horizon}, n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps}) "
            f"and yield no training window: episodes [{shown}]"
        )
        if windows.shape[0] == 0:
            raise DatasetError(msg + "; no windows left")
        warnings.warn(msg, stacklevel=2)
    if windows.shape[0] == 0:
        raise DatasetError("no episodes selected; no windows to train on")
    return windows


def window_frame_indices(windows: jax.Array, rows: jax.Array, horizon: int) -> jax.Array:
    """Flat frame index of every element of the selected windows, ``[B, horizon]``.

    Clipping to the window's own episode is what repeats the edge frames.
    """
    w = jnp.asarray(windows)[jnp.asarray(rows)]
    t = w[:, 2:3] + jnp.arange(horizon, dtype=w.dtype)[None, :]
    return jnp.clip(t, w[:, 0:1], w[:, 1:2] - 1)


def gather_windows(
    data: Mapping[str, jax.Array], windows: jax.Array, rows: jax.Array, horizon: int
) -> dict[str, jax.Array]:
    """Gathers windows ``rows`` of the table from flat ``data``; pure and jittable.

    ``horizon`` must be static (it fixes the output shape). Returns key ->
    ``[B, horizon, *trailing]``.
    """
    idx = window_frame_indices(windows, rows, horizon)
    return {k: jnp.asarray(v)[idx] for k, v in data.items()}


def sample_rows(rng: jax.Array, n_windows: int | jax.Array, batch_size: int) -> jax.Array:
    """Uniform window rows with replacement, int32 ``[batch_size]``; jittable."""
    return jax.random.randint(rng, (batch_size,), 0, n_windows, dtype=jnp.int32)


def sequential_rows(n_windows: int, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Every window exactly once, in fixed-shape batches for jitted evaluation.

    Returns ``(rows, mask)``, both ``[n_batches, batch_size]``; the last batch
    is padded with row 0 and ``mask`` is False there so losses can ignore it.
    """
    if n_windows < 1 or batch_size < 1:
        raise ValueError(f"need n_windows >= 1 and batch_size >= 1, got {n_windows}, {batch_size}")
    n_batches = -(-n_windows // batch_size)
    flat = np.arange(n_batches * batch_size)
    mask = flat < n_windows
    rows = np.where(mask, flat, 0).astype(np.int32)
    return rows.reshape(n_batches, batch_size), mask.reshape(n_batches, batch_size)


def split_episodes(
    n_episodes: int, val_ratio: float, seed: int, max_n_train: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Random train/validation split by episode, deterministic in ``seed``.

    Like the reference: with ``val_ratio > 0`` at least one episode goes to
    validation when there are two or more, and at least one always stays in
    training. ``max_n_train`` then keeps a seeded random subset of training
    episodes (the rest are used for neither). Returns sorted int64 arrays.
    """
    if n_episodes < 1:
        raise ValueError(f"need at least one episode, got {n_episodes}")
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must be in [0, 1), got {val_ratio}")
    rng = np.random.default_rng(seed)
    n_val = 0 if val_ratio == 0 else min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    perm = rng.permutation(n_episodes)
    val = np.sort(perm[:n_val]).astype(np.int64)
    train = np.sort(perm[n_val:]).astype(np.int64)
    if max_n_train is not None:
        if max_n_train < 1:
            raise ValueError(f"max_n_train must be >= 1, got {max_n_train}")
        if len(train) > max_n_train:
            train = np.sort(rng.choice(train, size=max_n_train, replace=False)).astype(np.int64)
    return train, val


@struct.dataclass
class WindowDataset:
    """Device-resident flat data plus its window table, sampled inside jit.

    Pass the whole dataset as an argument of the jitted train step and call
    ``sample``; nothing goes through the host per batch.
    """

    data: dict[str, jax.Array]
    windows: jax.Array  # int32 [W, 3]
    horizon: int = struct.field(pytree_node=False)

    @classmethod
    def create(
        cls,
        store: EpisodeStore,
        horizon: int,
        n_obs_steps: int,
        n_action_steps: int,
        keys: Iterable[str] | None = None,
    ) -> "WindowDataset":
        """Puts ``store`` (optionally only ``keys``) on device with its windows.

        Select train/val episodes with ``store.select`` first so each split
        holds only its own frames.
        """
        keys = sorted(store.data) if keys is None else list(keys)
        missing = [k for k in keys if k not in store.data]
        if missing:
            raise DatasetError(f"keys {missing} not in dataset (has {sorted(store.data)})")
        windows = policy_windows(store.episode_ends, horizon, n_obs_steps, n_action_steps)
        return cls(
            data={k: jnp.asarray(store.data[k]) for k in keys},
            windows=jnp.asarray(windows),
            horizon=horizon,
        )

    @property
    def n_windows(self) -> int:
        return int(self.windows.shape[0])

    def gather(self, rows: jax.Array) -> dict[str, jax.Array]:
        """Windows ``rows`` as key -> ``[B, horizon, ...]``."""
        return gather_windows(self.data, self.windows, rows, self.horizon)

    def sample(self, rng: jax.Array, batch_size: int) -> dict[str, jax.Array]:
        """A uniform batch of windows (with replacement); jittable."""
        return self.gather(sample_rows(rng, self.windows.shape[0], batch_size))
