"""Demonstration data: episode storage, training windows, normalisation."""

from dpjax.data.episodes import (
    DatasetError,
    EpisodeStore,
    check_episode_ends,
    load,
    save,
    validate,
)
from dpjax.data.formats import detect_format, open_dataset, parse_key_map, save_dataset
from dpjax.data.normalize import Normalizer
from dpjax.data.windows import (
    WindowDataset,
    gather_windows,
    make_windows,
    min_episode_length,
    policy_windows,
    sample_rows,
    sequential_rows,
    short_episodes,
    split_episodes,
    window_frame_indices,
)

__all__ = [
    "DatasetError",
    "EpisodeStore",
    "Normalizer",
    "WindowDataset",
    "check_episode_ends",
    "detect_format",
    "open_dataset",
    "parse_key_map",
    "save_dataset",
    "gather_windows",
    "load",
    "make_windows",
    "min_episode_length",
    "policy_windows",
    "sample_rows",
    "save",
    "sequential_rows",
    "short_episodes",
    "split_episodes",
    "validate",
    "window_frame_indices",
]
