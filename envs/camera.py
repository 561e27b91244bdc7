"""A pure-JAX camera for the MJX scenes (arm, hand): one `mjx.ray` per pixel against the geoms.

The models are primitives only (planes, boxes, capsules, spheres), which `mjx.ray` intersects
in closed form, so an image is a vmap of rays over pixels and, under the env's vmap, over
episodes: image observations come out of the same batched program as the physics, on the
accelerator, with no renderer process. Colour is the geom's rgba, flat-shaded by the angle
between the surface normal (from the point map's finite differences) and the model's light;
depth is the distance along each pixel's ray (metres, `far` where nothing is hit).

Conventions are MuJoCo's: a camera looks along its frame's -z with +y up and +x to the right,
`cam_fovy` is the vertical field of view in degrees, and image row 0 is the top.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

BACKGROUND = (150.0, 170.0, 200.0)   # sky colour of pixels whose ray hits nothing


def pixel_directions(fovy_deg: float, size: int) -> np.ndarray:
  """[size, size, 3] unit ray directions in the camera frame (pixel centres, row 0 at the top)."""
  f = 0.5 * size / np.tan(np.deg2rad(fovy_deg) / 2)
  c = np.arange(size) + 0.5 - size / 2
  x, y = np.meshgrid(c / f, -c / f)            # x along columns, y up along rows
  d = np.stack([x, y, -np.ones_like(x)], -1)
  return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


class RayCamera:
  """Renders camera `name` of a model at `size` x `size` px; `render(data) -> (rgb, depth)`."""

  def __init__(self, mj_model: mujoco.MjModel, model: mjx.Model, name: str, size: int,
               far: float = 5.0):
    cam = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
      names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
      raise ValueError(f"the model has no camera {name!r}; cameras: {names}")
    if int(model.mat_rgba.shape[0]) == 0:
      # mjx.ray reads mat_rgba[geom_matid] for its transparency filter even where no geom has a
      # material (geom_matid = -1 everywhere, so the value is never used): a model without
      # materials (the hand's) would fail to trace. One placeholder row keeps the gather valid.
      model = model.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))
    self.cam, self.size, self.far, self.model = cam, int(size), float(far), model
    self.dirs = jnp.asarray(pixel_directions(float(mj_model.cam_fovy[cam]), self.size))
    rgb = np.asarray(mj_model.geom_rgba[:, :3], np.float32) * 255.0
    self.colours = jnp.asarray(np.concatenate([rgb, [BACKGROUND]], 0))   # index -1 = background
    light = (np.asarray(mj_model.light_dir[0], np.float32) if mj_model.nlight
             else np.array([0.0, 0.0, -1.0], np.float32))
    self.to_light = jnp.asarray(-light / np.linalg.norm(light))

  def render(self, data: mjx.Data):
    """(uint8 [S, S, 3] colour, float32 [S, S] depth) of one state's kinematics."""
    pos = data.cam_xpos[self.cam]
    rot = data.cam_xmat[self.cam].reshape(3, 3)          # camera frame -> world
    dirs = self.dirs.reshape(-1, 3) @ rot.T
    dist, gid = jax.vmap(lambda v: mjx.ray(self.model, data, pos, v))(dirs)
    hit = gid >= 0
    depth = jnp.where(hit, dist, self.far).reshape(self.size, self.size)
    pts = pos + dirs.reshape(self.size, self.size, 3) * depth[..., None]
    # Normals from the point map: the cross product of the differences to the neighbours along
    # rows and columns, taking on each axis the smaller of the forward and backward difference,
    # so a pixel at a face's edge uses its neighbour on the same face and the edge stays unshaded.
    du = _smaller_difference(pts, axis=1)
    dv = _smaller_difference(pts, axis=0)
    n = jnp.cross(du, dv)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    shade = 0.35 + 0.65 * jnp.abs(n @ self.to_light)
    colour = self.colours[jnp.where(hit, gid, -1)].reshape(self.size, self.size, 3)
    colour = jnp.where(hit.reshape(self.size, self.size, 1), colour * shade[..., None], colour)
    return jnp.clip(colour, 0, 255).astype(jnp.uint8), depth


def _smaller_difference(pts, axis):
  """Per pixel, the forward or the backward difference of `pts` along `axis`, whichever is
  shorter (a one-sided difference at the border)."""
  d = jnp.diff(pts, axis=axis)                              # [.., S - 1, ..]
  first = jax.lax.slice_in_dim(d, 0, 1, axis=axis)
  last = jax.lax.slice_in_dim(d, d.shape[axis] - 1, d.shape[axis], axis=axis)
  fwd = jnp.concatenate([d, last], axis=axis)
  bwd = jnp.concatenate([first, d], axis=axis)
  use_fwd = (jnp.sum(fwd * fwd, -1, keepdims=True) <= jnp.sum(bwd * bwd, -1, keepdims=True))
  return jnp.where(use_fwd, fwd, bwd)
