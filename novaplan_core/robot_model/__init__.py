"""What the robot is: the FR3 arm and its gripper, as numbers any backend shares (real or simulated)."""

from novaplan_core.robot_model.fr3 import (
    ARM_JOINTS,
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_TORQUE_LIMITS,
    JOINT_UPPER,
    JOINT_VEL_LIMITS,
)
from novaplan_core.robot_model.gripper import GRIPPER_STROKE, GRIPPER_TCP_OFFSET

__all__ = [
    "ARM_JOINTS",
    "GRIPPER_STROKE",
    "GRIPPER_TCP_OFFSET",
    "HOME_QPOS",
    "JOINT_LOWER",
    "JOINT_TORQUE_LIMITS",
    "JOINT_UPPER",
    "JOINT_VEL_LIMITS",
]
