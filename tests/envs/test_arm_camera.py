"""The arm's ray-cast camera (envs/camera.py) against closed-form geometry.

The 'top' camera sits at (0.5, 0, 1.3) looking straight down (camera x = world -y, camera y =
world +x), so a pixel whose camera-frame ray is (x, y, -1) meets the table plane z = 0 at depth
1.3 * |(x, y, 1)|, at the world point (0.5 + 1.3 y, -1.3 x), and a block's top face (z = 2 h)
at depth (1.3 - 2 h) * |(x, y, 1)|, where the flat face, lit from straight above, shows the
block's rgba unshaded.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import camera
from envs.arm import common

S = 64


def test_pixel_directions_closed_form():
  d = camera.pixel_directions(45.0, S)
  assert d.shape == (S, S, 3)
  np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
  f = 0.5 * S / np.tan(np.deg2rad(22.5))
  # Row 0 looks up (+y), column 0 looks left (-x), both by atan((S/2 - 0.5) / f).
  ang = np.arctan((S / 2 - 0.5) / f)
  assert np.arctan2(d[0, S // 2, 1], -d[0, S // 2, 2]) == pytest.approx(ang, abs=1e-5)
  assert np.arctan2(d[S // 2, 0, 0], -d[S // 2, 0, 2]) == pytest.approx(-ang, abs=1e-5)
  # The vertical field of view spans rows' outer edges: tan(fovy / 2) = (S / 2) / f.
  assert np.degrees(2 * np.arctan(0.5 * S / f)) == pytest.approx(45.0)


@pytest.fixture(scope="module")
def top_view():
  env = envs.make("arm_block_push", render_size=S)
  h = env.config.block_half
  a_xy, b_xy = np.array([0.62, 0.17]), np.array([0.62, -0.17])
  objs = np.concatenate([np.asarray(common.cube_qpos(a_xy, 0.0, h)),
                         np.asarray(common.cube_qpos(b_xy, 0.0, h))])
  state = jax.jit(env.reset_to_state)(jnp.asarray(env.make_state_vector(objs)))
  rgb, depth = jax.jit(lambda s: env.render_camera(s, "top"))(state)
  return env, a_xy, np.asarray(rgb), np.asarray(depth)


def _rays():
  d = camera.pixel_directions(45.0, S).astype(np.float64)
  x, y = d[..., 0] / -d[..., 2], d[..., 1] / -d[..., 2]
  return x, y, np.sqrt(x * x + y * y + 1)


def test_top_camera_depth_of_the_table_and_a_block(top_view):
  env, a_xy, rgb, depth = top_view
  assert rgb.shape == (S, S, 3) and rgb.dtype == np.uint8 and depth.shape == (S, S)
  x, y, norm = _rays()
  table = 1.3 * norm
  # Nothing is seen through the table; most of the view is the bare table (the arm, the two
  # blocks and the hand cover the rest).
  assert np.all(depth <= table + 1e-3)
  on_table = np.abs(depth - table) < 1e-3
  assert 0.7 < on_table.mean() < 0.99, on_table.mean()
  # Pixels whose ray meets the plane z = 2h inside block_a's top face (2 mm margin) see it.
  h = env.config.block_half
  up = 1.3 - 2 * h
  wx, wy = 0.5 + up * y, -up * x
  inside = (np.abs(wx - a_xy[0]) < h - 2e-3) & (np.abs(wy - a_xy[1]) < h - 2e-3)
  assert inside.sum() >= 4
  np.testing.assert_allclose(depth[inside], up * norm[inside], atol=1e-3)
  want = np.floor(np.array([0.85, 0.2, 0.2]) * 255)
  np.testing.assert_allclose(rgb[inside].astype(float), np.broadcast_to(want, rgb[inside].shape),
                             atol=2)
  # Bare table pixels away from any edge are the table plane's colour, unshaded.
  geom = env.robot.mj_model.geom("table_top").id
  table_rgb = np.floor(env.robot.mj_model.geom_rgba[geom, :3] * 255)
  interior = on_table & np.roll(on_table, 1, 0) & np.roll(on_table, 1, 1)
  np.testing.assert_allclose(rgb[interior].astype(float),
                             np.broadcast_to(table_rgb, rgb[interior].shape), atol=2)


def test_camera_observations_and_errors():
  env = envs.make("arm_pick_place", cameras=("front",), render_size=S)
  assert env.observation_shapes["image_front"] == (S, S, 3)
  with pytest.raises(ValueError, match="no camera 'side'"):
    envs.make("arm_block_push", cameras=("side",))


def test_dataset_frames_of_a_camera_key_match_the_env(top_view):
  """Training renders 'image_top' frames from stored states exactly as the env's camera does."""
  from dpjax import train
  from dpjax.data.episodes import EpisodeStore
  env, _, rgb, _ = top_view
  h = env.config.block_half
  states = []
  for dx in (0.0, 0.05, -0.05):
    objs = np.concatenate([np.asarray(common.cube_qpos([0.62 + dx, 0.17], 0.0, h)),
                           np.asarray(common.cube_qpos([0.62, -0.17], 0.0, h))])
    states.append(env.make_state_vector(objs))
  store = EpisodeStore.from_episodes(
      [{"state": np.stack(states), "action": np.zeros((3, 3), np.float32)}],
      {"env": "arm_block_push"})
  frames = train.dataset_images(store, "image_top", S, log=lambda *_: None, chunk=4)
  assert frames.shape == (3, S, S, 3) and frames.dtype == np.uint8
  # The fixture's state: the same pixels, up to a rounding step where the batched program (a
  # chunk of 4) and the single render sum a ray's terms in another order.
  diff = np.abs(frames[0].astype(int) - rgb.astype(int))
  assert diff.max() <= 1 and (diff > 0).mean() < 1e-3, (diff.max(), (diff > 0).mean())
  assert np.any(frames[1] != frames[0]) and np.any(frames[2] != frames[0])
  with pytest.raises(ValueError, match="no camera 'side'"):
    train.dataset_images(store, "image_side", S, log=lambda *_: None, chunk=4)
