"""Per-key affine normalisation ``y = x * scale + offset`` fitted on a dataset.

Statistics are computed per feature element (reducing only the leading frame
axis) in float64 and stored as float32 arrays in a flax.struct pytree, so a
Normalizer can be an argument of jitted code. ``to_dict``/``from_dict`` give a
JSON form that is saved next to every checkpoint: a policy is useless without
the exact statistics it was trained with.

Modes:
  limits   -- min-max to [-1, 1] (the reference default for actions).
  gaussian -- zero mean, unit standard deviation.
  identity -- scale 1, offset 0 (e.g. data already in a fixed range).

Degenerate dimensions: a dimension whose range (limits) or std (gaussian) is
below ``range_eps`` (1e-4 by default, as in the reference) carries no usable
scale, and dividing by it would blow up noise. Such a dimension keeps scale 1
and is only shifted: limits maps it around 0 with offset ``-(min + max) / 2``,
gaussian with offset ``-mean``. Output stays finite and near 0, and
unnormalize still inverts normalize exactly up to float rounding.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpjax.data.episodes import DatasetError

MODES = ("limits", "gaussian", "identity")
FORMAT_NAME = "dpjax.normalizer"
FORMAT_VERSION = 1
_STAT_NAMES = ("min", "max", "mean", "std")


def _fit_key(x: np.ndarray, mode: str, range_eps: float) -> tuple[dict, dict]:
    x = x.astype(np.float64)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
    }
    if mode == "limits":
        rng = stats["max"] - stats["min"]
        flat = rng < range_eps
        scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, rng))
        offset = np.where(flat, -(stats["min"] + stats["max"]) / 2, -1.0 - scale * stats["min"])
    elif mode == "gaussian":
        flat = stats["std"] < range_eps
        scale = np.where(flat, 1.0, 1.0 / np.where(flat, 1.0, stats["std"]))
        offset = -stats["mean"] * scale
    else:  # identity
        scale = np.ones_like(stats["mean"])
        offset = np.zeros_like(stats["mean"])
    params = {"scale": scale, "offset": offset}
    f32 = lambda d: {k: jnp.asarray(v, dtype=jnp.float32) for k, v in d.items()}
    return f32(params), f32(stats)


@struct.dataclass
class Normalizer:
    """Fitted per-key affine maps plus the raw statistics they came from.

    Attributes:
      params: key -> {'scale', 'offset'} float32 arrays of the per-frame shape.
      stats: key -> {'min', 'max', 'mean', 'std'} float32 arrays, for reports.
      modes: static ((key, mode), ...) pairs, sorted by key (hashable for jit).
    """

    params: dict[str, dict[str, jax.Array]]
    stats: dict[str, dict[str, jax.Array]]
    modes: tuple[tuple[str, str], ...] = struct.field(pytree_node=False)

    @classmethod
    def fit(
        cls,
        data: Mapping[str, np.ndarray],
        modes: Mapping[str, str],
        range_eps: float = 1e-4,
    ) -> "Normalizer":
        """Fits one affine map per key in ``modes`` from flat ``[N, ...]`` arrays."""
        params, stats = {}, {}
        for key, mode in sorted(modes.items()):
            if mode not in MODES:
                raise ValueError(f"normalizer mode for '{key}' is {mode!r}; expected one of {MODES}")
            if key not in data:
                raise DatasetError(f"normalizer: key '{key}' not in data (has {sorted(data)})")
            x = np.asarray(data[key])
            if x.ndim == 0 or x.shape[0] == 0:
                raise DatasetError(f"normalizer: key '{key}' has no frames (shape {x.shape})")
            if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)
                    or x.dtype == np.bool_):
                raise DatasetError(f"normalizer: key '{key}' has non-numeric dtype {x.dtype}")
            if not np.isfinite(x).all():
                frame = int(np.argmin(np.isfinite(x.reshape(x.shape[0], -1)).all(axis=1)))
                raise DatasetError(f"normalizer: key '{key}' has non-finite values (first at frame {frame})")
            params[key], stats[key] = _fit_key(x, mode, range_eps)
        return cls(params=params, stats=stats, modes=tuple(sorted(modes.items())))

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.modes)

    def mode(self, key: str) -> str:
        return dict(self.modes)[key]

    def _get(self, key: str, x: jax.Array) -> dict[str, jax.Array]:
        if key not in self.params:
            raise KeyError(f"normalizer has no key '{key}' (has {list(self.params)})")
        p = self.params[key]
        shape = tuple(p["scale"].shape)
        if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape):]) != shape:
            raise ValueError(
                f"normalizer key '{key}': input shape {tuple(x.shape)} does not end in the "
                f"fitted per-frame shape {shape}"
            )
        return p

    def normalize(self, key: str, x: jax.Array) -> jax.Array:
        """Maps raw ``x`` of shape ``[..., *frame_shape]`` to normalised units."""
        x = jnp.asarray(x)
        p = self._get(key, x)
        return x * p["scale"] + p["offset"]

    def unnormalize(self, key: str, y: jax.Array) -> jax.Array:
        """Inverse of ``normalize``."""
        y = jnp.asarray(y)
        p = self._get(key, y)
        return (y - p["offset"]) / p["scale"]

    def normalize_batch(self, batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        """Normalises every key the normalizer knows; other keys pass through."""
        return {k: self.normalize(k, v) if k in self.params else v for k, v in batch.items()}

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (nested lists); float32 values survive exactly."""
        keys = {}
        for key, mode in self.modes:
            entry = {"mode": mode, "shape": list(self.params[key]["scale"].shape)}
            for name in ("scale", "offset"):
                entry[name] = np.asarray(self.params[key][name], np.float64).tolist()
            for name in _STAT_NAMES:
                entry[name] = np.asarray(self.stats[key][name], np.float64).tolist()
            keys[key] = entry
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "keys": keys}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Normalizer":
        """Rebuilds a Normalizer from ``to_dict`` output, checking every field."""
        if not isinstance(d, Mapping) or d.get("format") != FORMAT_NAME:
            raise DatasetError(f"normalizer dict: format must be {FORMAT_NAME!r}")
        if d.get("version") != FORMAT_VERSION:
            raise DatasetError(f"normalizer dict: unknown version {d.get('version')!r}")
        if not isinstance(d.get("keys"), Mapping):
            raise DatasetError("normalizer dict: missing 'keys'")
        params, stats, modes = {}, {}, []
        for key, entry in d["keys"].items():
            try:
                mode, shape = entry["mode"], tuple(int(s) for s in entry["shape"])
                arrays = {
                    n: np.asarray(entry[n], np.float64).reshape(shape)
                    for n in ("scale", "offset", *_STAT_NAMES)
                }
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"normalizer dict: bad entry for key '{key}': {e}") from e
            if mode not in MODES:
                raise DatasetError(f"normalizer dict: key '{key}' has unknown mode {mode!r}")
            bad = [n for n, a in arrays.items() if not np.isfinite(a).all()]
            if bad or np.any(arrays["scale"] == 0):
                raise DatasetError(f"normalizer dict: key '{key}' has non-finite or zero-scale fields {bad}")
            f32 = lambda names: {n: jnp.asarray(arrays[n], jnp.float32) for n in names}
            params[key] = f32(("scale", "offset"))
            stats[key] = f32(_STAT_NAMES)
            modes.append((key, mode))
        return cls(params=params, stats=stats, modes=tuple(sorted(modes)))
