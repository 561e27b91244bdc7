"""dpjax.xla_cpu: the XLA:CPU flag is added before JAX starts, never over the user's choice."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from dpjax import xla_cpu

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(code: str, xla_flags: str | None):
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  if xla_flags is not None:
    env["XLA_FLAGS"] = xla_flags
  env["PYTHONPATH"] = ROOT
  r = subprocess.run([sys.executable, "-W", "always", "-c", code], capture_output=True, text=True,
                     cwd=ROOT, env=env, timeout=120)
  assert r.returncode == 0, r.stderr
  return r


@pytest.mark.skipif(not xla_cpu._jaxlib_known(), reason="jaxlib release not checked for the flag")
def test_flag_is_added_on_import_and_reaches_xla():
  code = ("import os, envs, jax, jax.numpy as jnp\n"
          "print(os.environ['XLA_FLAGS'])\n"
          "print(float(jnp.ones(3).sum()))\n")  # XLA parses the flags here (it aborts on bad ones)
  out = _run(code, "--xla_cpu_multi_thread_eigen=false").stdout.split("\n")
  assert out[0].split() == [xla_cpu.FLAG, "--xla_cpu_multi_thread_eigen=false"] and out[1] == "3.0"
  assert _run("import os, dpjax; print(os.environ['XLA_FLAGS'])", None).stdout == xla_cpu.FLAG + "\n"


def test_the_users_setting_is_kept():
  for user in ("--xla_cpu_use_fusion_emitters=true", "--xla_cpu_use_fusion_emitters=false"):
    r = _run("import os, dpjax; print(os.environ['XLA_FLAGS'])", user)
    assert r.stdout == user + "\n"


@pytest.mark.skipif(not xla_cpu._jaxlib_known(), reason="jaxlib release not checked for the flag")
def test_too_late_on_the_cpu_warns_and_leaves_xla_flags_alone():
  r = _run("import os, jax.numpy as jnp\njnp.ones(2).block_until_ready()\nimport envs\n"
           "print(repr(os.environ.get('XLA_FLAGS')))", None)
  assert r.stdout == "None\n" and "backends were created before" in r.stderr, r.stderr
