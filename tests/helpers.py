"""Shared builders for tests (a scene, a world, a clean rollout)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal

CLEAN = FlawRates.none()


CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium, driven by playwright in the browser tests."""
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
"""Headless flags under which WebGL works here (software ANGLE) and nothing phones home."""


def stacking_proposal(obj: str = "blue", target: str = "red") -> Proposal:
    return Proposal(
        action=f"Reach to the {obj} block, grasp it from the top, lift it, move it above the {target} block, "
               f"center it, and lower until seated.",
        track_object=f"{obj} block", target_object=f"{target} block",
    )


def truth_motion_cam(sidecar: dict, T_world_cam: np.ndarray) -> np.ndarray:
    """(T, 3) true object centre per frame in the camera frame."""
    P = np.asarray(sidecar["object_positions_world"])
    Pc = (np.linalg.inv(T_world_cam) @ np.c_[P, np.ones(len(P))].T).T[:, :3]
    return Pc


def world_and_video(seed: int = 0, flaws: FlawRates = CLEAN) -> tuple[SimWorld, SimVideoModel]:
    world = SimWorld(seed)
    return world, SimVideoModel(world, flaws)
