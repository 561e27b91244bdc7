"""Batched-friendly JAX environments: `envs.make('pusht')`.

Every env implements `envs.base.Env` (pure single-episode reset/step/render, vmapped by
callers). Importing this package registers the built-in envs.
"""
from envs.base import Env, State
from envs.registry import default_config, make, register, registered

import envs.pusht  # noqa: E402,F401  (registers 'pusht')
import envs.arm  # noqa: E402,F401  (registers 'arm_block_push', 'arm_pick_place')
import envs.hand  # noqa: E402,F401  (registers 'hand_relocate', 'hand_reorient')

__all__ = ["Env", "State", "default_config", "make", "register", "registered"]
