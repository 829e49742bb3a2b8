"""The Franka FR3 arm as an editable ``mujoco.MjSpec`` (the robot's description lives in the core:
``robot_model.description``; re-exported here for the simulator's modules)."""

from __future__ import annotations

from novaplan_core.robot_model.description import load_fr3_spec
from novaplan_core.robot_model.fr3 import (
    ARM_JOINTS,
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_TORQUE_LIMITS,
    JOINT_UPPER,
    JOINT_VEL_LIMITS,
)

__all__ = [
    "ARM_JOINTS",
    "HOME_QPOS",
    "JOINT_LOWER",
    "JOINT_TORQUE_LIMITS",
    "JOINT_UPPER",
    "JOINT_VEL_LIMITS",
    "load_fr3_spec",
]
