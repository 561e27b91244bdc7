"""MJX Push-T vs the reference pymunk simulator (gym-pusht); skipped unless it is available.

Runs when `gym_pusht` is importable here, or when PUSHT_REF_PYTHON names a python that has it
(e.g. PUSHT_REF_PYTHON=/work/refvenv/bin/python), in which case the reference runs there.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess

import numpy as np
import pytest

from envs.pusht import fidelity


def _ref_python():
  if importlib.util.find_spec("gym_pusht") is not None:
    return ""
  exe = os.environ.get("PUSHT_REF_PYTHON", "")
  if exe and subprocess.run([exe, "-c", "import gym_pusht"], capture_output=True).returncode == 0:
    return exe
  pytest.skip("gym_pusht not importable (set PUSHT_REF_PYTHON to a python that has it)")


def test_block_trajectories_track_the_reference():
  ref_python = _ref_python()
  rep = fidelity.run(16, 50, seed=1, ref_python=ref_python)
  assert rep["step10"]["ref_cog_moved_px_median"] > 10.0  # the pushes do move the block
  assert rep["step10"]["cog_err_px_median"] < 0.5
  assert rep["step10"]["angle_err_deg_median"] < 0.5
  assert rep["step50"]["cog_err_px_median"] < 1.0
  # Squeezes against walls bifurcate (see envs/pusht/fidelity.py); most episodes must agree.
  assert rep["step50"]["frac_cog_err_over_5px"] <= 0.25
  assert np.isfinite(rep["step50"]["cog_err_px_max"])
