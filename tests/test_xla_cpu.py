"""dpjax.xla_cpu: env programs on the CPU compile with the fusion emitters off, others don't."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from dpjax import xla_cpu


@pytest.mark.skipif(not xla_cpu._jaxlib_known(), reason="jaxlib release not checked")
def test_env_jit_passes_the_option_on_the_cpu_and_computes_the_same():
  assert jax.default_backend() == "cpu"
  assert xla_cpu.compiler_options() == {"xla_cpu_use_fusion_emitters": False}
  f = lambda x: jnp.cumsum(jnp.sin(x) * x, axis=-1)
  x = jnp.linspace(-2.0, 2.0, 64).reshape(4, 16)
  fast = xla_cpu.jit(f).lower(x).compile()  # XLA rejects an option it does not know here
  assert fast(x).tolist() == jax.jit(f)(x).tolist()


def test_elsewhere_it_is_plain_jit(monkeypatch):
  monkeypatch.setattr(xla_cpu, "VERIFIED", ())
  assert xla_cpu.compiler_options() is None
  assert float(xla_cpu.jit(lambda x: 2 * x)(3.0)) == 6.0
