"""A top-down parallel-jaw grasp from an object's point cloud: the fallback when no proposed grasp is reachable.

Convention (GraspGen's): the gripper frame's +Z is the approach direction, +X the
closing direction, origin at the TCP between the pads.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.errors import GraspError


@dataclass(frozen=True)
class Grasp:
    """A grasp pose with its confidence."""

    T_world_tcp: np.ndarray
    """(4, 4) TCP pose at grasp, world frame."""
    width_m: float
    """Object width along the closing axis, metres."""
    confidence: float


def top_down_grasp(
    points_world: np.ndarray, *, max_width_m: float = 0.085, depth_below_top_m: float = 0.022,
    x_ref: np.ndarray | None = None,
) -> Grasp:
    """Close across the object's narrower horizontal extent, TCP just below the top face centre.

    Args:
        points_world: (N, 3) visible surface points of the object, metres.
        max_width_m: the gripper stroke; wider objects raise GraspError.
        depth_below_top_m: how far below the top surface the TCP goes.
        x_ref: preferred closing axis (world); of the symmetric choices the closest is
            taken, which keeps the wrist near its current turn.
    """
    if len(points_world) < 10:
        raise GraspError(f"only {len(points_world)} object points; need >= 10 for a grasp")
    top = float(np.percentile(points_world[:, 2], 97))
    upper = points_world[points_world[:, 2] > top - 0.012]
    xy = (upper if len(upper) >= 10 else points_world)[:, :2].astype(np.float32)
    (cx, cy), (w, h), ang = cv2.minAreaRect(xy)
    yaw = np.radians(ang)
    width = min(w, h)
    if h < w:  # close along the shorter side
        yaw += np.pi / 2
    if width > max_width_m:
        raise GraspError(f"object is {width:.3f} m wide; the gripper opens to {max_width_m} m")
    # The visible top face may be foreshortened toward the camera: use the full cloud's xy centre.
    centre = np.array([cx, cy])
    z_axis = np.array([0.0, 0.0, -1.0])
    x_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    if x_ref is not None:
        # A parallel jaw is symmetric under a half turn; a square footprint under a quarter turn.
        turns = (0.0, np.pi) if abs(w - h) > 0.01 else (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)
        cands = [np.array([np.cos(yaw + a), np.sin(yaw + a), 0.0]) for a in turns]
        x_axis = max(cands, key=lambda c: float(c @ x_ref))
    y_axis = np.cross(z_axis, x_axis)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_axis, y_axis, z_axis], axis=1)
    T[:3, 3] = [centre[0], centre[1], top - depth_below_top_m]
    return Grasp(T_world_tcp=T, width_m=float(width), confidence=1.0)
