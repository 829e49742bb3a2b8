"""Small rotation helpers shared by grounding, seating and grasping."""

from __future__ import annotations

import numpy as np


def rot_z(yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``yaw_rad`` about the z axis, radians."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_period(a: float, period: float) -> float:
    """``a`` shifted by whole periods into [-period / 2, period / 2): the smallest equivalent turn."""
    return float((a + period / 2) % period - period / 2)


__all__ = ["rot_z", "wrap_period"]
