"""The simulated hand: its state in the world and its capsules drawn into a MuJoCo scene.

The skeleton and mesh model (21 joints, OpenPose order) is ``geometry.hand_model``; this
module re-exports it for the simulator's modules.

Joint order: 0 wrist; thumb 1-4; index 5-8; middle 9-12; ring 13-16; pinky 17-20,
each finger MCP, PIP, DIP, tip (the thumb's four are CMC, MCP, IP, tip).

Hand frame ("palm frame"): origin at the wrist, +x from the wrist toward the
middle MCP, +z the palm normal pointing out of the palm, +y = z x x (toward the
thumb). Lengths are metres for ``scale`` = 1 (an adult hand, ~0.19 m long).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from novaplan_core.geometry.hand_model import (
    BONES,
    FINGERS,
    FINGERTIP_IDS,
    MCP_IDS,
    capsule_mesh,
    finger_of_bone,
    hand_joints_local,
    palm_capsules,
)

SKIN_RGBA = (0.87, 0.66, 0.54, 1.0)
"""Skin colour of the rendered hand."""


@dataclass(frozen=True)
class HandState:
    """One frame of the simulated hand in the world."""

    T_world_hand: np.ndarray
    """(4, 4) hand (palm) frame to world."""
    grip: float
    scale: float = 1.0
    finger_grips: Mapping[str, float] | None = None
    """Per-finger grips overriding ``grip`` (see ``hand_joints_local``)."""

    def joints_world(self) -> np.ndarray:
        """(21, 3) joint positions in the world frame, metres."""
        local = hand_joints_local(self.grip, self.scale, self.finger_grips)
        return local @ self.T_world_hand[:3, :3].T + self.T_world_hand[:3, 3]


def add_hand_to_scene(scene: mujoco.MjvScene, joints: np.ndarray, scale: float = 1.0, rgba=SKIN_RGBA) -> None:
    """Append the hand's capsules to an ``MjvScene`` as user geoms (rendered in RGB and depth)."""
    rgba_arr = np.asarray(rgba, dtype=np.float32)
    for p0, p1, r in palm_capsules(joints, scale):
        if scene.ngeom >= scene.maxgeom:
            break
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(
            geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).reshape(-1), rgba_arr,
        )
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, r, p0.astype(np.float64), p1.astype(np.float64))
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR
        scene.ngeom += 1


__all__ = [
    "BONES",
    "FINGERS",
    "FINGERTIP_IDS",
    "MCP_IDS",
    "SKIN_RGBA",
    "HandState",
    "add_hand_to_scene",
    "capsule_mesh",
    "finger_of_bone",
    "hand_joints_local",
    "palm_capsules",
]
