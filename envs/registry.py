"""Name -> env factory registry.

    register('pusht', PushTEnv)            # PushTEnv(config) builds it; PushTEnv.default_config()
    env = make('pusht', image_obs=True)    # defaults with overrides, validated by name

A factory is a callable taking one positional argument, the env's config (a frozen
dataclass), and returning an `envs.base.Env`. Its default configuration comes from the
`default_config` argument of `register` or else from `factory.default_config()`.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

_FACTORIES: dict[str, Callable[[Any], Any]] = {}
_DEFAULTS: dict[str, Callable[[], Any]] = {}


def register(name: str, factory: Callable[[Any], Any],
             default_config: Callable[[], Any] | None = None) -> None:
  """Registers `factory` under `name` (re-registering a name replaces it)."""
  if default_config is None:
    default_config = getattr(factory, "default_config", None)
  if default_config is None:
    raise ValueError(f"env {name!r}: give default_config or a factory with .default_config()")
  _FACTORIES[name] = factory
  _DEFAULTS[name] = default_config


def registered() -> list[str]:
  """Sorted names of the registered envs."""
  return sorted(_FACTORIES)


def _check(name: str) -> None:
  if name not in _FACTORIES:
    raise ValueError(f"unknown env {name!r}; registered envs: {registered()}")


def default_config(name: str) -> Any:
  """The default configuration (a frozen dataclass) of env `name`."""
  _check(name)
  return _DEFAULTS[name]()


def make(name: str, **config_overrides) -> Any:
  """Builds env `name` from its default config with `config_overrides` applied."""
  cfg = default_config(name)
  if config_overrides:
    fields = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(config_overrides) - fields)
    if unknown:
      raise ValueError(f"unknown config key(s) {unknown} for env {name!r}; "
                       f"valid keys: {sorted(fields)}")
    cfg = dataclasses.replace(cfg, **config_overrides)
  return _FACTORIES[name](cfg)
