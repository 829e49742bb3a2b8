"""The Franka FR3 arm's specification: joint names, limits and the parked pose (Franka datasheet).

What any FR3 is, real or simulated: the simulator builds its model from these
numbers and the kinematics, IK and safety check read them from here.
"""

from __future__ import annotations

import numpy as np

ARM_JOINTS: tuple[str, ...] = tuple(f"fr3_joint{i}" for i in range(1, 8))
"""Joint names, base to flange, as in menagerie's fr3.xml."""

JOINT_LOWER = np.array([-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508])
"""FR3 joint position lower limits, radians."""
JOINT_UPPER = np.array([2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508])
"""FR3 joint position upper limits, radians."""
JOINT_VEL_LIMITS = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])
"""FR3 joint velocity limits (Franka datasheet), radians per second."""
JOINT_TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
"""FR3 joint torque limits, newton-metres."""
HOME_QPOS = np.array([0.0, -0.7739, 0.0, -2.2450, 0.0, 1.4711, 0.785398])
"""Parked pose, TCP at (0.30, 0, 0.50) m pointing down: high and back, clear of the camera's view of the table."""
