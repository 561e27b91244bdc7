"""What a result was computed with: package versions, Python, the accelerator and the CPU model.

A seed fixes a run on one software and hardware stack. XLA compiles for the host's instruction
set, so floating-point sums can round differently on another CPU model, and a training run of
thousands of steps drifts from there: the README's main job gave other numbers on an AMD EPYC
host than on the Intel Xeon hosts of earlier runs (BENCHMARKS.md, 2026-12-21). Checkpoint metadata
and eval.json carry this record, so two results can be told apart by what produced them.
"""
from __future__ import annotations

import importlib.metadata
import platform

PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx", "numpy")


def cpu_model() -> str:
  """The host CPU's model name (/proc/cpuinfo on Linux; platform.processor() elsewhere)."""
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or platform.machine()


def runinfo() -> dict:
  """{'python', 'packages': {name: version or None}, 'device', 'cpu'} of this process."""
  import jax
  versions = {}
  for name in PACKAGES:
    try:
      versions[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      versions[name] = None
  return dict(python=platform.python_version(), packages=versions,
              device=str(jax.devices()[0].device_kind), cpu=cpu_model())
