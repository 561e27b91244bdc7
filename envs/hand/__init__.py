"""The dexterous hand: registers 'hand_relocate' with envs.registry."""
from envs import registry
from envs.hand.relocate import HandRelocateEnv

registry.register("hand_relocate", HandRelocateEnv)
from envs.hand.reorient import HandReorientEnv

registry.register("hand_reorient", HandReorientEnv)
