"""How programs that step MJX envs are compiled on the CPU: `xla_cpu.jit` (XLA:CPU fusion
emitters off for that program only).

XLA:CPU's fusion emitters (the default in jax 0.10) compile MJX's body-tree passes over a deep
kinematic chain into code whose run time grows steeply with depth and batch. Measured on 2 CPU
cores, jax 0.10.2: `mjx.kinematics` of a 7-body hinge chain at batch 16 took 105 ms with them and
0.6 ms without; the Panda arm's control step (IK + 20 substeps) at batch 16 took 16.0 s with them
and 65-76 ms without (~200x). Push-T and hand physics and the DDIM chunk also ran faster without
them. Training programs did not: with the emitters off for the whole process (XLA_FLAGS
--xla_cpu_use_fusion_emitters=false) the test suite took 21 min instead of 18, its image and
data-parallel training tests 1.5-3x longer. So the option is set per program, through
`jax.jit(..., compiler_options=...)`, on programs that step envs: expert collection, the env
benchmark, the env tests and the policy evaluation (an arm policy evaluated over 16 episodes x 8
steps on 2 cores: 0.56 s instead of 148 s; Push-T state and image evaluations ~10% faster,
compiling ~20% faster; BENCHMARKS.md, "XLA:CPU fusion emitters and the arm"). Only on the CPU
backend of the jaxlib releases it was checked on (VERIFIED); elsewhere `jit` is plain `jax.jit`.
jaxlib 0.11.2 rejects the option ("INVALID_ARGUMENT: No such compile option", checked on the GPU
machine's CPU backend, 2026-12-15), so 0.11 stays out of VERIFIED.
"""
from __future__ import annotations

import functools
import importlib.metadata

import jax

OPTIONS = {"xla_cpu_use_fusion_emitters": False}
VERIFIED = ((0, 9), (0, 10))  # jaxlib (major, minor) releases checked to accept OPTIONS


@functools.lru_cache(maxsize=None)
def _jaxlib_release() -> tuple[int, int] | None:
  """(major, minor) of the installed jaxlib, read once (every `jit` call asks)."""
  try:
    major, minor = importlib.metadata.version("jaxlib").split(".")[:2]
    return int(major), int(minor)
  except (importlib.metadata.PackageNotFoundError, ValueError):
    return None


def _jaxlib_known() -> bool:
  return _jaxlib_release() in VERIFIED


def compiler_options() -> dict | None:
  """The compiler options for a program that steps MJX envs on this backend (None: defaults)."""
  if jax.default_backend() == "cpu" and _jaxlib_known():
    return dict(OPTIONS)
  return None


def jit(fn, **kw):
  """`jax.jit(fn, **kw)` with `compiler_options()`: use it for programs that step MJX envs."""
  return jax.jit(fn, compiler_options=compiler_options(), **kw)
