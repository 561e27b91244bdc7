"""Push-T: registers 'pusht' with envs.registry."""
from envs import registry
from envs.pusht.env import PushTConfig, PushTEnv

registry.register("pusht", PushTEnv)

__all__ = ["PushTConfig", "PushTEnv"]
