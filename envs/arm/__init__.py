"""Arm manipulation environments (Franka-Panda-like arm in MJX): the robot (envs/arm/robot.py),
the tasks 'arm_block_push' (envs/arm/block_push.py) and 'arm_pick_place' (envs/arm/pick_place.py),
registered here, and their scripted experts (envs/arm/expert.py, registered by envs.experts)."""
from envs import registry
from envs.arm.block_push import BlockPushConfig, BlockPushEnv
from envs.arm.pick_place import PickPlaceConfig, PickPlaceEnv

registry.register("arm_block_push", BlockPushEnv)
registry.register("arm_pick_place", PickPlaceEnv)

__all__ = ["BlockPushConfig", "BlockPushEnv", "PickPlaceConfig", "PickPlaceEnv"]
