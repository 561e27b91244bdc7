"""Push-T geometry: the T block, goal coverage and keypoints, in pure JAX.

Everything is in the reference's workspace units (a 512 x 512 board, the same
numbers as gym-pusht / diffusion_policy's pymunk PushTEnv) and uses the
reference's body-frame convention:

* A pose is ``(x, y, angle)`` of the block's *local origin*, i.e. pymunk's
  ``body.position`` / ``body.angle``. A local point ``p`` maps to the world as
  ``R(angle) @ p + (x, y)``. The origin is the middle of the bar's outer edge,
  not the centre of gravity (``BLOCK_COG``); rotations about the centre of
  gravity therefore also move the origin (see ``pose_from_legacy_set``).
* Images put world ``y`` down the rows (pygame with pymunk's
  ``positive_y_is_up = False``), so at angle 0 the bar is at the top and the stem
  points down the image: a T the right way up.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# Reference T: add_tee(scale=30, length=4). Vertex order is the reference's
# (pymunk keeps it), so the polygons drawn and clipped are literally its shapes.
SCALE = 30.0
LENGTH = 4.0
BAR_VERTS = np.array(
    [
        (-LENGTH * SCALE / 2, SCALE),
        (LENGTH * SCALE / 2, SCALE),
        (LENGTH * SCALE / 2, 0.0),
        (-LENGTH * SCALE / 2, 0.0),
    ]
)
STEM_VERTS = np.array(
    [
        (-SCALE / 2, SCALE),
        (-SCALE / 2, LENGTH * SCALE),
        (SCALE / 2, LENGTH * SCALE),
        (SCALE / 2, SCALE),
    ]
)
# (2, 4, 2): the T as two rectangles with disjoint interiors.
BLOCK_POLYS = np.stack([BAR_VERTS, STEM_VERTS])
# Axis-aligned boxes of the same rectangles in the local frame: (xmin, ymin, xmax, ymax).
BLOCK_BOXES = np.array([[-60.0, 0.0, 60.0, 30.0], [-15.0, 30.0, 15.0, 120.0]])
BLOCK_AREA = 120.0 * 30.0 + 30.0 * 90.0  # 6300
# The reference sets the centre of gravity to the *unweighted* mean of the two
# rectangles' centroids, (0, 15) and (0, 75); the area-weighted centroid would
# be (0, 40.7). Kept as the reference has it since it changes how pushes rotate.
BLOCK_COG = np.array([0.0, 45.0])
# pymunk.moment_for_poly about the local origin, and the reference passes the
# bar's vertices twice (inertia2 uses vertices1): 2 * 1500, for mass 1.
BLOCK_MASS = 1.0
BLOCK_INERTIA = 3000.0

AGENT_RADIUS = 15.0
GOAL_POSE = np.array([256.0, 256.0, np.pi / 4])
WORKSPACE = 512.0
# Inner faces of the reference's wall segments ((5,5)..(506,506), radius 2).
WALL_LO = 7.0
WALL_HI = 504.0

# diffusion_policy's default block keypoints (PushTKeypointsEnv ->
# PymunkKeypointManager.create_from_pusht_env): the T is drawn with pygame at
# pose (256, 300, 0), the non-white pixels are taken as local points, 9 are
# chosen by farthest-point sampling from rng.choice(N) of
# np.random.default_rng(0), then rng.uniform(0, 1) is added to each. Reproduced
# by re-running that procedure (pygame 2.6.1, pymunk 6.6): 7507 mask pixels,
# giving the values below, which agree to 1e-6 with an independently generated
# copy from diffusion_policy's own environment. The outline is 2 px wide, which
# is why some keypoints lie up to ~2.8 units outside the T.
BLOCK_KEYPOINTS_LOCAL = np.array(
    [
        [9.2697867138, 90.0409735239],
        [-60.9834723645, -1.1867297608],
        [60.9127555773, -1.3933642242],
        [-0.2705034390, 25.5436249915],
        [-14.0649275762, 122.8158535541],
        [39.0027385002, 32.8574042766],
        [-39.9664144247, 32.7296554464],
        [-16.8243443794, 62.8631789223],
        [23.5414612202, -1.7002881095],
    ]
)

_MAX_VERTS = 8  # a rectangle clipped by a rectangle has at most 8 vertices


def rotation(angle: jax.Array) -> jax.Array:
  """2x2 rotation matrix for ``angle`` (counter-clockwise in x-right/y-up terms)."""
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.array([[c, -s], [s, c]])


def local_to_world(pose: jax.Array, points: jax.Array) -> jax.Array:
  """Maps local points ``[..., 2]`` to world for a pose ``(x, y, angle)``."""
  pose = jnp.asarray(pose)
  return jnp.asarray(points) @ rotation(pose[2]).T + pose[:2]


def world_to_local(pose: jax.Array, points: jax.Array) -> jax.Array:
  """Inverse of ``local_to_world``."""
  pose = jnp.asarray(pose)
  return (jnp.asarray(points) - pose[:2]) @ rotation(pose[2])


def block_polygons(pose: jax.Array) -> jax.Array:
  """The two rectangles of the T in world coordinates, ``[2, 4, 2]``."""
  return local_to_world(pose, jnp.asarray(BLOCK_POLYS, jnp.float32))


def block_keypoints(pose: jax.Array) -> jax.Array:
  """The reference's 9 block keypoints in world coordinates, ``[9, 2]``."""
  return local_to_world(pose, jnp.asarray(BLOCK_KEYPOINTS_LOCAL, jnp.float32))


def cog_world(pose: jax.Array) -> jax.Array:
  """World position of the block's centre of gravity."""
  return local_to_world(pose, jnp.asarray(BLOCK_COG, jnp.float32))


def pose_from_legacy_set(position: jax.Array, angle: jax.Array) -> jax.Array:
  """The pose gym-pusht actually ends up in after ``_set_state(x, y, angle)``.

  gym-pusht (and diffusion_policy with ``legacy=True``, which its eval runner
  uses) sets ``body.position`` while the angle is still 0, then sets the angle.
  pymunk rotates about the centre of gravity, so the origin moves to
  ``position + c - R(angle) c``. Returns that ``(x, y, angle)``.
  """
  c = jnp.asarray(BLOCK_COG, jnp.float32)
  origin = jnp.asarray(position) + c - rotation(angle) @ c
  return jnp.concatenate([origin, jnp.reshape(angle, (1,))])


def _clip_halfplane(verts, count, normal, offset):
  """Sutherland-Hodgman step: keeps the part of a convex polygon with n.p <= offset.

  ``verts`` is a fixed ``[_MAX_VERTS, 2]`` buffer whose first ``count`` rows are
  the polygon. Fixed shapes keep it jit/vmap friendly.
  """
  idx = jnp.arange(_MAX_VERTS)
  valid = idx < count
  prev_idx = jnp.where(idx == 0, count - 1, idx - 1)
  cur, prev = verts, verts[jnp.maximum(prev_idx, 0)]
  d_cur = cur @ normal - offset
  d_prev = prev @ normal - offset
  in_cur, in_prev = d_cur <= 0, d_prev <= 0
  # Edge prev->cur crosses the line: emit the crossing point before cur.
  denom = d_prev - d_cur
  t = d_prev / jnp.where(denom == 0, 1.0, denom)
  cross = prev + t[:, None] * (cur - prev)
  emit_cross = valid & (in_cur != in_prev)
  emit_cur = valid & in_cur
  cand = jnp.stack([cross, cur], axis=1).reshape(2 * _MAX_VERTS, 2)
  keep = jnp.stack([emit_cross, emit_cur], axis=1).reshape(2 * _MAX_VERTS)
  slot = jnp.cumsum(keep) - 1
  slot = jnp.where(keep, slot, 2 * _MAX_VERTS)  # out of range -> dropped
  out = jnp.zeros_like(verts).at[slot].set(cand, mode="drop")
  return out, jnp.minimum(jnp.sum(keep), _MAX_VERTS)


def _polygon_area(verts, count):
  """Shoelace area of the first ``count`` vertices of a fixed buffer (>= 0 for CCW)."""
  idx = jnp.arange(_MAX_VERTS)
  nxt = verts[jnp.where(idx + 1 < count, idx + 1, 0)]
  cross = verts[:, 0] * nxt[:, 1] - verts[:, 1] * nxt[:, 0]
  return 0.5 * jnp.sum(jnp.where(idx < count, cross, 0.0))


def convex_box_intersection_area(quad: jax.Array, box: jax.Array) -> jax.Array:
  """Exact area of (convex quadrilateral) ∩ (axis-aligned box).

  Args:
    quad: ``[4, 2]`` convex polygon, either orientation.
    box: ``(xmin, ymin, xmax, ymax)``.
  """
  verts = jnp.zeros((_MAX_VERTS, 2), quad.dtype).at[:4].set(quad)
  count = jnp.asarray(4)
  planes = (
      (jnp.array([-1.0, 0.0]), -box[0]),
      (jnp.array([0.0, -1.0]), -box[1]),
      (jnp.array([1.0, 0.0]), box[2]),
      (jnp.array([0.0, 1.0]), box[3]),
  )
  for normal, offset in planes:
    verts, count = _clip_halfplane(verts, count, normal.astype(quad.dtype), offset)
  return jnp.abs(_polygon_area(verts, count))


def coverage(block_pose: jax.Array, goal_pose: jax.Array | None = None) -> jax.Array:
  """area(block ∩ goal) / area(goal), exactly (up to float rounding).

  The T is the union of two rectangles with disjoint interiors, so the
  intersection of two Ts is the disjoint union of the four rectangle-rectangle
  intersections. The block is expressed in the goal's frame, where the goal's
  rectangles are axis-aligned boxes and coordinates stay small (good for float32).
  """
  if goal_pose is None:
    goal_pose = jnp.asarray(GOAL_POSE, jnp.float32)
  block_pose = jnp.asarray(block_pose, jnp.float32)
  goal_pose = jnp.asarray(goal_pose, jnp.float32)
  world = block_polygons(block_pose)  # [2, 4, 2]
  in_goal = world_to_local(goal_pose, world)
  boxes = jnp.asarray(BLOCK_BOXES, jnp.float32)
  areas = jax.vmap(
      lambda q: jax.vmap(lambda b: convex_box_intersection_area(q, b))(boxes)
  )(in_goal)
  return jnp.sum(areas) / BLOCK_AREA
