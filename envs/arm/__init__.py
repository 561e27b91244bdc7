"""Arm manipulation environments (Franka-Panda-like arm in MJX). So far only the robot:
envs/arm/robot.py; tasks, experts and registration come on top of it."""
