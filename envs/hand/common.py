"""Pieces shared by the hand tasks (relocate.py, reorient.py)."""
from __future__ import annotations

import jax.numpy as jnp
from mujoco import mjx

from envs import camera as camera_lib


class ModelCameras:
  """The model's cameras ('front', 'top' in hand.xml), ray-cast (envs/camera.py): for a hand env
  with `mj_model`, `mjx_model`, `config.render_size` and its mjx.Data in pipeline_state['data']."""

  @property
  def camera_names(self) -> tuple[str, ...]:
    return tuple(self.mj_model.camera(i).name for i in range(self.mj_model.ncam))

  def render_camera(self, state, name: str):
    """(uint8 [S, S, 3] colour, float32 [S, S] depth in m) of camera `name` at ``render_size``."""
    cam = camera_lib.RayCamera(self.mj_model, self.mjx_model, name, self.config.render_size)
    return cam.render(state.pipeline_state["data"])


def data_from_vector(mj_model, mjx_model, vec):
  """mjx.Data from the leading ``[qpos, qvel, ctrl]`` of a state vector (after ``mjx.forward``),
  and the offset where the task's own entries start."""
  nq, nv, nu = mj_model.nq, mj_model.nv, mj_model.nu
  d = mjx.make_data(mjx_model)
  d = d.replace(qpos=vec[:nq], qvel=vec[nq:nq + nv], ctrl=vec[nq + nv:nq + nv + nu])
  return mjx.forward(mjx_model, d), nq + nv + nu


def disk(img, gx, gy, centre, radius, color):
  """Paint the pixels of grid (gx, gy) within `radius` of `centre` (xy) with `color`."""
  mask = (gx - centre[0]) ** 2 + (gy - centre[1]) ** 2 <= radius * radius
  return jnp.where(mask[..., None], jnp.asarray(color, jnp.uint8), img)
