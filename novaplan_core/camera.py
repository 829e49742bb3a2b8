"""The camera model: pinhole intrinsics shared by observations, perception and the backends.

Neutral of any world: the simulated front camera, a RealSense behind the file
handoff and the reference services all describe their images with this one
type. Conventions are OpenCV's: x right, y down, z forward; pixel centres at
integer coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics; u = fx X/Z + cx, v = fy Y/Z + cy (OpenCV, pixel centres at integers)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def as_list(self) -> list[float]:
        """[fx, fy, cx, cy], the reference services' order."""
        return [self.fx, self.fy, self.cx, self.cy]
