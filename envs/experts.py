"""Expert registry: scripted or planning experts that implement the Policy interface.

An expert is used exactly like a learned policy (`init(env_state)`, `act(params, pstate,
env_state, rng)`, with params=None), so `dpjax.collect` is the same batched rollout as
`dpjax.eval`. Experts may read the privileged simulator state in `env_state`.
"""
from __future__ import annotations

from typing import Callable

_EXPERTS: dict[tuple[str, str], Callable] = {}
_DEFAULT: dict[str, str] = {}


def register_expert(env_name: str, name: str, constructor: Callable, default: bool = False):
  """`constructor(env, **config)` -> expert. The first (or default=True) one is the env's default."""
  _EXPERTS[(env_name, name)] = constructor
  if default or env_name not in _DEFAULT:
    _DEFAULT[env_name] = name


def experts_for(env_name: str) -> list[str]:
  _import_builtin()
  return sorted(n for (e, n) in _EXPERTS if e == env_name)


def make_expert(env, env_name: str, name: str = "", **config):
  """The expert `name` (default: the env's default expert) for an env instance."""
  _import_builtin()
  name = name or _DEFAULT.get(env_name, "")
  if (env_name, name) not in _EXPERTS:
    raise ValueError(f"no expert {name!r} for env {env_name!r}; available: {experts_for(env_name)}")
  return _EXPERTS[(env_name, name)](env, **config)


def _import_builtin():
  # Experts live beside their envs and register on import.
  import importlib
  for mod in ("envs.pusht.expert", "envs.arm.expert", "envs.hand.expert"):
    try:
      importlib.import_module(mod)
    except ModuleNotFoundError as e:
      if e.name != mod:
        raise
