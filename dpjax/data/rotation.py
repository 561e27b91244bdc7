"""Rotations in actions: axis-angle <-> the continuous 6-D representation.

diffusion_policy trains its absolute-action robomimic tasks (``*_abs``) on actions whose
axis-angle rotation (3 numbers, discontinuous at pi and wrapped in ways a regressor cannot follow)
is replaced by the first two rows of its rotation matrix (6 numbers; Zhou et al., CVPR 2019, as
pytorch3d's ``matrix_to_rotation_6d`` lays them out). ``to_6d`` does that to the axis-angle
triples starting at the given action dimensions, ``from_6d`` undoes it on a policy's output (the
6 numbers are made a rotation again by Gram-Schmidt, so any prediction maps to one):

    python -m dpjax.data convert lift_abs.hdf5 data/lift_abs_6d --action_rotation_6d=3
    # a robosuite OSC_POSE action [pos 3, axis-angle 3, gripper 1] -> [pos 3, rot6d 6, gripper 1];
    # Transport (two arms): --action_rotation_6d=3,10
    actions = rotation.from_6d(policy_actions, starts=(3,))   # back to robosuite's 7-D actions

The converted dataset records the starts in ``meta['action_rotation_6d']``; ``starts`` always
index the axis-angle action (before conversion). Computed in float64, returned in the input's
float dtype.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

META_KEY = "action_rotation_6d"


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """[..., 3] rotation vectors (axis * angle) -> [..., 3, 3] matrices (Rodrigues)."""
    v = np.asarray(v, np.float64)
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                  np.stack([-y, x, zero], -1)], -2)  # [v]_x
    small = theta < 1e-6
    t = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta ** 2 / 6.0, np.sin(t) / t)            # sin(th)/th
    b = np.where(small, 0.5 - theta ** 2 / 24.0, (1.0 - np.cos(t)) / t ** 2)  # (1-cos th)/th^2
    return np.eye(3) + a * k + b * (k @ k)


def matrix_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices -> [..., 3] rotation vectors with angle in [0, pi]; through
    the unit quaternion (largest-component branch), so it stays exact near pi."""
    m = np.asarray(m, np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2 up to the common scale; pick the largest to divide by
    cand = np.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr,
                     1 + 2 * m[..., 2, 2] - tr], -1)
    i = np.argmax(cand, -1)
    r = np.sqrt(np.maximum(np.take_along_axis(cand, i[..., None], -1)[..., 0], 1e-30))
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    q = np.select(
        [i[..., None] == 0, i[..., None] == 1, i[..., None] == 2, i[..., None] == 3],
        [np.stack([r, d21 / r, d02 / r, d10 / r], -1), np.stack([d21 / r, r, s10 / r, s02 / r], -1),
         np.stack([d02 / r, s10 / r, r, s21 / r], -1), np.stack([d10 / r, s02 / r, s21 / r, r], -1)])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)  # w >= 0: the angle in [0, pi]
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    scale = np.where(s < 1e-12, 2.0, angle / np.where(s < 1e-12, 1.0, s))
    return xyz * scale[..., None]


def matrix_to_6d(m: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 6]: the first two rows."""
    m = np.asarray(m, np.float64)
    return m[..., :2, :].reshape(m.shape[:-2] + (6,))


def matrix_from_6d(d6: np.ndarray) -> np.ndarray:
    """[..., 6] -> [..., 3, 3]: Gram-Schmidt on the two rows, the third their cross product."""
    d6 = np.asarray(d6, np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    b2 = b2 / np.linalg.norm(b2, axis=-1, keepdims=True)
    return np.stack([b1, b2, np.cross(b1, b2)], -2)


def _check_starts(dim: int, starts: Sequence[int], six: bool) -> list[int]:
    """``starts`` sorted, checked to be separate triples that fit a ``dim``-D action (axis-angle,
    or after ``to_6d`` when ``six``, where each conversion before a rotation shifts it by 3)."""
    starts = sorted(int(s) for s in starts)
    if not starts:
        raise ValueError("name at least one rotation start (e.g. 3)")
    for a, b in zip(starts, starts[1:]):
        if b < a + 3:
            raise ValueError(f"rotation starts {starts} overlap: each axis-angle takes 3 dims")
    end = starts[-1] + 3 + (3 * len(starts) if six else 0)
    if starts[0] < 0 or end > dim:
        raise ValueError(f"rotation starts {starts} do not fit a {dim}-D "
                         f"{'6-D-rotation' if six else 'axis-angle'} action")
    return starts


def _map_rotations(action: np.ndarray, starts: list[int], width: int, fn) -> np.ndarray:
    """``action`` with each rotation (``width`` numbers; the one of axis-angle start s sits at
    s + (width - 3) j after j earlier conversions) replaced by ``fn`` of it, in float64."""
    parts, prev = [], 0
    for j, s in enumerate(starts):
        at = s + (width - 3) * j
        parts += [action[..., prev:at].astype(np.float64), fn(action[..., at:at + width])]
        prev = at + width
    parts.append(action[..., prev:].astype(np.float64))
    return np.concatenate(parts, -1).astype(action.dtype)


def to_6d(action: np.ndarray, starts: Sequence[int]) -> np.ndarray:
    """[..., A] actions with axis-angle triples at ``starts`` -> [..., A + 3 len(starts)]."""
    action = np.asarray(action)
    starts = _check_starts(action.shape[-1], starts, six=False)
    return _map_rotations(action, starts, 3, lambda v: matrix_to_6d(axis_angle_to_matrix(v)))


def from_6d(action: np.ndarray, starts: Sequence[int]) -> np.ndarray:
    """The inverse of ``to_6d`` (``starts`` as given to it)."""
    action = np.asarray(action)
    starts = _check_starts(action.shape[-1], starts, six=True)
    return _map_rotations(action, starts, 6, lambda d: matrix_to_axis_angle(matrix_from_6d(d)))


def convert_store(store, starts: Sequence[int], action_key: str = "action"):
    """A copy of an EpisodeStore whose actions carry 6-D rotations; the starts go into its meta."""
    from dpjax.data.episodes import DatasetError, EpisodeStore
    if action_key not in store.data:
        raise DatasetError(f"the dataset has no {action_key!r} key to convert")
    if store.meta.get(META_KEY):
        raise DatasetError(f"the dataset's actions already carry 6-D rotations "
                           f"(meta[{META_KEY!r}] = {store.meta[META_KEY]})")
    data = dict(store.data)
    data[action_key] = to_6d(store.data[action_key], starts)
    meta = dict(store.meta, **{META_KEY: sorted(int(s) for s in starts)})
    return EpisodeStore(data=data, episode_ends=store.episode_ends, meta=meta)
