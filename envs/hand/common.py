"""Pieces shared by the hand tasks (relocate.py, reorient.py)."""
from __future__ import annotations

import jax.numpy as jnp
from mujoco import mjx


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
