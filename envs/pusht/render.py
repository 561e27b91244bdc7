"""A pure-JAX rasteriser of the Push-T scene that mimics the reference's images.

The reference draws the 512 x 512 board with pygame (one pixel per unit, pixel (col, row)
covering world [col, col + 1) x [row, row + 1), world y down the rows) and then shrinks it with
``cv2.resize`` (bilinear). Here every output pixel blends the same four board pixels that
cv2's bilinear resize reads, each board pixel being classified at its centre, so the result is
close to the reference's image without drawing the 512 x 512 board.

Reference palette and layers (bottom to top): white background; goal T LightGreen; walls
LightGray (segments of radius 2); block T filled 1.2 x LightSlateGray with a LightSlateGray
outline of half-width 2 around each of its two rectangles (hence the line across the T where
bar and stem meet); agent RoyalBlue disk of radius 15 with a lighter disk of radius 11.
(pymunk's red contact-point dots, drawn while the agent touches the block, are left out.)
Against gym-pusht's own 96 x 96 images of four states: mean |difference| 0.8 / 255 per
channel, 0.4% of pixels off by more than 30 (edge pixels of slanted polygon sides).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.pusht import geometry

WHITE = (255, 255, 255)
GOAL = (144, 238, 144)        # LightGreen
WALL = (211, 211, 211)        # LightGray
BLOCK_FILL = (143, 163, 184)  # light_color(LightSlateGray) = 1.2 * (119, 136, 153)
BLOCK_EDGE = (119, 136, 153)  # LightSlateGray
AGENT = (65, 105, 225)        # RoyalBlue
AGENT_INNER = (78, 126, 255)  # light_color(RoyalBlue), clipped at 255

_OUTLINE = 2.0  # half-width of the block outline and of the walls
_WALL_C = (5.0, 506.0)


def _in_boxes(local, boxes):
  """[P] bool: local points [P, 2] inside any of the boxes [B, 4] (xmin, ymin, xmax, ymax)."""
  x, y = local[:, None, 0], local[:, None, 1]
  inside = (x >= boxes[:, 0]) & (x <= boxes[:, 2]) & (y >= boxes[:, 1]) & (y <= boxes[:, 3])
  return jnp.any(inside, axis=1)


def _near_box_edges(local, boxes, width):
  """[P] bool: within `width` of the boundary of any of the boxes."""
  x, y = local[:, None, 0], local[:, None, 1]
  # Distance to a box boundary = |signed distance| of the box.
  dx = jnp.maximum(boxes[:, 0] - x, x - boxes[:, 2])
  dy = jnp.maximum(boxes[:, 1] - y, y - boxes[:, 3])
  outside = jnp.sqrt(jnp.maximum(dx, 0.0) ** 2 + jnp.maximum(dy, 0.0) ** 2)
  sdf = jnp.where((dx <= 0) & (dy <= 0), jnp.maximum(dx, dy), outside)
  return jnp.any(jnp.abs(sdf) <= width, axis=1)


def _near_walls(p):
  x, y = p[:, 0], p[:, 1]
  lo, hi = _WALL_C
  span_x = (x >= lo - _OUTLINE) & (x <= hi + _OUTLINE)
  span_y = (y >= lo - _OUTLINE) & (y <= hi + _OUTLINE)
  near_v = (jnp.abs(x - lo) <= _OUTLINE) | (jnp.abs(x - hi) <= _OUTLINE)
  near_h = (jnp.abs(y - lo) <= _OUTLINE) | (jnp.abs(y - hi) <= _OUTLINE)
  return (near_v & span_y) | (near_h & span_x)


def shade_points(points, agent_pos, block_pose, goal_pose):
  """RGB float32 [P, 3] (0..255) of the scene at world points [P, 2]."""
  boxes = jnp.asarray(geometry.BLOCK_BOXES, jnp.float32)
  col = lambda c: jnp.asarray(c, jnp.float32)
  rgb = jnp.broadcast_to(col(WHITE), points.shape[:1] + (3,))

  def paint(rgb, mask, c):
    return jnp.where(mask[:, None], col(c), rgb)

  goal_local = geometry.world_to_local(goal_pose, points)
  rgb = paint(rgb, _in_boxes(goal_local, boxes), GOAL)
  rgb = paint(rgb, _near_walls(points), WALL)
  local = geometry.world_to_local(block_pose, points)
  rgb = paint(rgb, _in_boxes(local, boxes), BLOCK_FILL)
  rgb = paint(rgb, _near_box_edges(local, boxes, _OUTLINE), BLOCK_EDGE)
  r2 = jnp.sum(jnp.square(points - agent_pos), axis=-1)
  rgb = paint(rgb, r2 <= geometry.AGENT_RADIUS ** 2, AGENT)
  rgb = paint(rgb, r2 <= (geometry.AGENT_RADIUS - 4) ** 2, AGENT_INNER)
  return rgb


def _bilinear_taps(size: int):
  """Board-pixel indices (i0, i1) and weights (w0, w1) cv2's bilinear resize uses, [size]."""
  scale = geometry.WORKSPACE / size
  src = (np.arange(size) + 0.5) * scale - 0.5
  i0 = np.floor(src)
  w1 = src - i0
  i0 = np.clip(i0, 0, geometry.WORKSPACE - 1)
  i1 = np.clip(i0 + 1, 0, geometry.WORKSPACE - 1)
  return i0, i1, 1.0 - w1, w1


def render(agent_pos, block_pose, goal_pose=None, size: int = 96) -> jax.Array:
  """uint8 [size, size, 3] image; row = world y, column = world x (reference layout)."""
  if goal_pose is None:
    goal_pose = jnp.asarray(geometry.GOAL_POSE, jnp.float32)
  i0, i1, w0, w1 = _bilinear_taps(size)
  centres = np.stack([i0, i1], axis=1) + 0.5           # [size, 2] board-pixel centres
  weights = np.stack([w0, w1], axis=1)                  # [size, 2]
  # Sample points: (row tap, col tap) for every output pixel -> [size, 2, size, 2, 2].
  ys = centres[:, :, None, None]
  xs = centres[None, None, :, :]
  pts = np.stack(np.broadcast_arrays(xs, ys), axis=-1).reshape(-1, 2)
  rgb = shade_points(jnp.asarray(pts, jnp.float32), jnp.asarray(agent_pos, jnp.float32),
                     jnp.asarray(block_pose, jnp.float32), jnp.asarray(goal_pose, jnp.float32))
  rgb = rgb.reshape(size, 2, size, 2, 3)
  w = jnp.asarray(weights[:, :, None, None, None] * weights[None, None, :, :, None], jnp.float32)
  img = jnp.sum(rgb * w, axis=(1, 3))
  return jnp.clip(jnp.round(img), 0, 255).astype(jnp.uint8)
