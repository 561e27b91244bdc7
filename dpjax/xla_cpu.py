"""XLA:CPU options that dpjax and its MJX envs need, applied on import (before JAX compiles).

XLA:CPU's fusion emitters (the default in jax 0.10) compile MJX's body-tree passes over a deep
kinematic chain into code whose run time grows steeply with depth and batch. Measured on 2 CPU
cores, jax 0.10.2: `mjx.kinematics` of a 7-body hinge chain at batch 16 took 105 ms with them and
0.6 ms without; the Panda arm's control step (IK + 20 substeps) at batch 16 took 16.0 s with them
and 76 ms without (211x), and at batch 64 it no longer stalls. With them off, Push-T and hand
physics and the DDIM chunk also ran faster there (5,091 vs 4,598 Push-T steps/s at batch 256,
925 vs 753 hand steps/s at batch 16, 13.9 vs 21.8 ms per DDIM-10 chunk) and the U-Net training
step was unchanged (145 ms at batch 64). XLA reads XLA_FLAGS when JAX creates its first backend,
so this must run before any JAX computation: `import envs` and `import dpjax.<module>` both do it
first. A flag already in XLA_FLAGS (either value) is left as the user set it. GPU compilation is
unaffected (the flag is XLA:CPU's).

XLA aborts the process on a flag it does not know, so the flag is only added for the jaxlib
releases it was checked on (VERIFIED: 0.9.2 and 0.10.2 on the 2-core machine); on others this does
nothing until they are checked.
"""
from __future__ import annotations

import importlib.metadata
import os
import sys
import warnings

FLAG = "--xla_cpu_use_fusion_emitters=false"
VERIFIED = ((0, 9), (0, 10))  # jaxlib (major, minor) releases that know FLAG


def _jaxlib_known() -> bool:
  try:
    major, minor = importlib.metadata.version("jaxlib").split(".")[:2]
    return (int(major), int(minor)) in VERIFIED
  except (importlib.metadata.PackageNotFoundError, ValueError):
    return False


def _backends_initialized() -> bool:
  if "jax" not in sys.modules:  # nothing can have run yet (and importing jax here costs ~1 s)
    return False
  try:
    from jax._src import xla_bridge
    return bool(xla_bridge.backends_are_initialized())
  except Exception:  # a jax without this private helper: assume not yet
    return False


def apply() -> bool:
  """Adds FLAG to XLA_FLAGS unless the user set that option; True if XLA will see it."""
  flags = os.environ.get("XLA_FLAGS", "")
  if "xla_cpu_use_fusion_emitters" in flags:
    return FLAG in flags.split()
  if not _jaxlib_known():
    return False
  if _backends_initialized():
    import jax
    if jax.default_backend() != "cpu":
      return False
    warnings.warn(f"JAX's backends were created before dpjax/envs was imported, so XLA_FLAGS "
                  f"lacks {FLAG}: MJX arm and hand programs on the CPU may run 100x slower. "
                  f"Import envs (or dpjax) first, or set XLA_FLAGS={FLAG}.", stacklevel=3)
    return False
  # First: XLA ignores every flag after a token that is not a --flag.
  os.environ["XLA_FLAGS"] = f"{FLAG} {flags}".strip()
  return True


apply()
