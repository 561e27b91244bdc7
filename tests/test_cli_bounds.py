"""Counts no run can use (zero episodes, a zero batch, negative steps) stop every command line
naming the flag, with exit code 1 and nothing written; `--batch=0` once looped forever in the
collector."""
import os
import subprocess
import sys

import pytest

from conftest import ROOT


@pytest.mark.parametrize("module,bad", [
    ("dpjax.collect", "--batch=0"),
    ("dpjax.collect", "--episodes=0"),
    ("dpjax.collect", "--steps=-1"),
    ("dpjax.eval", "--episodes=0"),
    ("dpjax.eval", "--steps=-3"),
    ("dpjax.eval", "--latency_iters=0"),
    ("dpjax.sweep", "--latency_iters=0"),
    ("dpjax.main", "--collect_batch=0"),
    ("dpjax.main", "--lr=0"),
])
def test_out_of_range_flag_is_named(tmp_path, module, bad):
  out = tmp_path / "out"
  args = {"dpjax.collect": [f"--out={out}"], "dpjax.eval": [f"--checkpoint={tmp_path}", f"--out={out}"],
          "dpjax.sweep": [f"--checkpoint={tmp_path}", f"--out={out}"],
          "dpjax.main": [f"--root={out}"]}[module]
  r = subprocess.run([sys.executable, "-m", module, *args, bad], cwd=ROOT, capture_output=True,
                     text=True, timeout=120, env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert r.returncode == 1, (r.stdout[-1000:], r.stderr[-2000:])
  assert bad.split("=")[0] in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]
  assert not out.exists()


def test_collect_refuses_a_zero_batch():
  from dpjax import collect
  with pytest.raises(ValueError, match="batch=0"):
    collect.collect("pusht", 4, batch=0)
