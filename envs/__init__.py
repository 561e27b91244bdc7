"""Batched-friendly JAX environments: `envs.make('pusht')`.

Every env implements `envs.base.Env` (pure single-episode reset/step/render, vmapped by
callers). Importing this package registers the built-in envs.
"""
import contextlib
import io


def _import_mjx_quietly():
  # mujoco-mjx prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to
  # stdout on import when NVIDIA Warp is absent. dpjax runs MJX's JAX backend only, so those two
  # lines are noise in every log; anything else the import prints is passed on.
  buf = io.StringIO()
  try:
    with contextlib.redirect_stdout(buf):
      import mujoco.mjx  # noqa: F401
  finally:
    for line in buf.getvalue().splitlines():
      if not line.startswith(("Failed to import warp:", "Failed to import mujoco_warp:")):
        print(line)


_import_mjx_quietly()

from envs.base import Env, State  # noqa: E402
from envs.registry import default_config, make, register, registered  # noqa: E402

import envs.pusht  # noqa: E402,F401  (registers 'pusht')
import envs.arm  # noqa: E402,F401  (registers 'arm_block_push', 'arm_pick_place')
import envs.hand  # noqa: E402,F401  (registers 'hand_relocate', 'hand_reorient')

__all__ = ["Env", "State", "default_config", "make", "register", "registered"]
