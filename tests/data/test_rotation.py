"""Axis-angle <-> 6-D rotations in actions, against closed forms and the quaternion formula."""
from __future__ import annotations

import numpy as np
import pytest

from dpjax.data import rotation


def _quat_matrix(v):
  """The rotation matrix of rotation vector v from its unit quaternion (an independent route)."""
  theta = np.linalg.norm(v)
  u = v / theta if theta > 0 else np.zeros(3)
  w, (x, y, z) = np.cos(theta / 2), np.sin(theta / 2) * u
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                   [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                   [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _random_rotvecs(rng, n, max_angle=np.pi):
  axis = rng.normal(size=(n, 3))
  axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
  return axis * rng.uniform(0, max_angle, (n, 1))


def test_closed_forms():
  quarter_z = rotation.axis_angle_to_matrix(np.array([0, 0, np.pi / 2]))
  np.testing.assert_allclose(quarter_z, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
  np.testing.assert_allclose(rotation.matrix_to_6d(quarter_z), [0, -1, 0, 1, 0, 0], atol=1e-15)
  np.testing.assert_array_equal(rotation.axis_angle_to_matrix(np.zeros(3)), np.eye(3))
  np.testing.assert_array_equal(rotation.matrix_to_axis_angle(np.eye(3)), np.zeros(3))
  half_x = rotation.axis_angle_to_matrix(np.array([np.pi, 0, 0]))
  np.testing.assert_allclose(half_x, np.diag([1, -1, -1]), atol=1e-15)
  np.testing.assert_allclose(np.abs(rotation.matrix_to_axis_angle(half_x)), [np.pi, 0, 0],
                             atol=1e-12)


def test_matrices_match_the_quaternion_formula_and_invert():
  rng = np.random.default_rng(0)
  near_pi = _random_rotvecs(rng, 20)
  near_pi *= (np.pi - 1e-9) / np.linalg.norm(near_pi, axis=-1, keepdims=True)
  v = np.concatenate([_random_rotvecs(rng, 200), _random_rotvecs(rng, 20, 1e-7), near_pi])
  m = rotation.axis_angle_to_matrix(v)
  np.testing.assert_allclose(m, np.stack([_quat_matrix(x) for x in v]), atol=1e-12)
  np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape),
                             atol=1e-12)
  # back to a rotation vector: the same rotation (v and -v are one rotation at exactly pi)
  back = rotation.matrix_to_axis_angle(m)
  np.testing.assert_allclose(rotation.axis_angle_to_matrix(back), m, atol=1e-9)
  inside = np.linalg.norm(v, axis=-1) < np.pi - 1e-3
  np.testing.assert_allclose(back[inside], v[inside], atol=1e-9)
  assert np.all(np.linalg.norm(back, axis=-1) <= np.pi + 1e-12)


def test_6d_of_a_noisy_prediction_is_still_a_rotation():
  rng = np.random.default_rng(1)
  m = rotation.axis_angle_to_matrix(_random_rotvecs(rng, 50))
  noisy = rotation.matrix_to_6d(m) + 0.05 * rng.normal(size=(50, 6))
  r = rotation.matrix_from_6d(noisy)
  np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape),
                             atol=1e-12)
  np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
  np.testing.assert_allclose(rotation.matrix_from_6d(rotation.matrix_to_6d(m)), m, atol=1e-12)
  # Gram-Schmidt keeps the first row's direction
  np.testing.assert_allclose(r[:, 0], noisy[:, :3] / np.linalg.norm(noisy[:, :3], axis=-1,
                                                                    keepdims=True), atol=1e-12)


def test_actions_one_and_two_arms_round_trip():
  rng = np.random.default_rng(2)
  # robosuite OSC_POSE: [pos 3, axis-angle 3, gripper 1]
  one = np.concatenate([rng.normal(size=(30, 3)), _random_rotvecs(rng, 30, 3.0),
                        rng.uniform(-1, 1, (30, 1))], -1).astype(np.float32)
  six = rotation.to_6d(one, [3])
  assert six.shape == (30, 10) and six.dtype == np.float32
  np.testing.assert_array_equal(six[:, :3], one[:, :3])
  np.testing.assert_array_equal(six[:, 9], one[:, 6])
  np.testing.assert_allclose(six[:, 3:9], rotation.matrix_to_6d(
      np.stack([_quat_matrix(x) for x in one[:, 3:6].astype(np.float64)])), atol=1e-6)
  np.testing.assert_allclose(rotation.from_6d(six, [3]), one, atol=1e-5)
  # Transport: two arms, [pos, rot, grip] x 2 = 14-D -> 20-D
  two = np.concatenate([one, one[::-1]], -1)
  six2 = rotation.to_6d(two, [3, 10])
  assert six2.shape == (30, 20)
  np.testing.assert_array_equal(six2[:, 10:13], two[:, 7:10])
  np.testing.assert_array_equal(six2[:, 13:19], six[::-1, 3:9])
  np.testing.assert_allclose(rotation.from_6d(six2, [10, 3]), two, atol=1e-5)


@pytest.mark.parametrize("starts, dim, match", [
    ([], 7, "at least one"), ([3, 4], 14, "overlap"), ([5], 7, "do not fit a 7-D"),
    ([-1], 7, "do not fit")])
def test_bad_starts_are_named(starts, dim, match):
  with pytest.raises(ValueError, match=match):
    rotation.to_6d(np.zeros((2, dim)), starts)


def test_a_store_is_converted_once():
  from dpjax.data import DatasetError, EpisodeStore
  rng = np.random.default_rng(3)
  store = EpisodeStore(data={"action": np.concatenate([np.zeros((6, 3)), _random_rotvecs(rng, 6),
                                                       np.ones((6, 1))], -1)},
                       episode_ends=np.array([2, 6]), meta={"env": "lift"})
  out = rotation.convert_store(store, [3])
  assert out.data["action"].shape == (6, 10) and out.meta["action_rotation_6d"] == [3]
  assert store.data["action"].shape == (6, 7) and "action_rotation_6d" not in store.meta
  with pytest.raises(DatasetError, match="already carry 6-D rotations"):
    rotation.convert_store(out, [3])
