"""Values passed between the stages of one step (frozen dataclasses)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from novaplan_core.camera import CameraIntrinsics


@dataclass(frozen=True)
class Observation:
    """One RGB-D frame from the fixed camera plus the robot state."""

    rgb: np.ndarray
    """(H, W, 3) uint8, RGB."""
    depth: np.ndarray
    """(H, W) float32, metres along the optical axis; 0 where invalid."""
    intrinsics: CameraIntrinsics
    T_world_cam: np.ndarray
    """(4, 4) OpenCV camera frame to world (robot base) frame."""
    q: np.ndarray
    """(7,) arm joint positions, radians."""
    gripper: float
    """Gripper half-opening, metres."""
    time_s: float = 0.0
    """Simulation (or wall) time of capture, seconds."""

    def resized(self, width: int, height: int) -> Observation:
        """The same observation at another resolution (area-averaged RGB, nearest depth, scaled intrinsics)."""
        import cv2

        K = self.intrinsics
        sx, sy = width / K.width, height / K.height
        K2 = CameraIntrinsics(fx=K.fx * sx, fy=K.fy * sy, cx=(K.cx + 0.5) * sx - 0.5, cy=(K.cy + 0.5) * sy - 0.5,
                              width=width, height=height)
        return Observation(
            rgb=cv2.resize(self.rgb, (width, height), interpolation=cv2.INTER_AREA),
            depth=cv2.resize(self.depth, (width, height), interpolation=cv2.INTER_NEAREST),
            intrinsics=K2, T_world_cam=self.T_world_cam, q=self.q, gripper=self.gripper, time_s=self.time_s,
        )


@dataclass(frozen=True)
class Proposal:
    """A sub-goal proposed by the planner."""

    action: str
    """Action text, worded as the paper words them (also the video prompt's core)."""
    track_object: str
    """Name of the object whose motion grounds the action, e.g. "blue block"."""
    reasoning: str = ""
    target_object: str | None = None
    """The object the tracked one is placed on or in, if any."""
    mode: str = "grasp"
    """"grasp" (pick and move) or "non_prehensile" (one push with ``contact_finger``: a recovery)."""
    contact_finger: str | None = None
    """The finger that pushes, non-prehensile only."""
    video_prompt: str | None = None
    """The exact video prompt (the recovery's prompt P); None lets the imaginer word it."""
    goal_frame: np.ndarray | None = field(default=None, repr=False, compare=False)
    """(H, W, 3) uint8 target frame for first-last-frame generation (recovery), or None."""
    contact_px: tuple[float, float] | None = None
    """(u, v) pixel of the red contact star in the first frame, non-prehensile only."""
    first_frame: np.ndarray | None = field(default=None, repr=False, compare=False)
    """(H, W, 3) uint8 conditioning image when it is not the plain observation (the observation with the
    red contact star drawn on it, non-prehensile), or None."""

    def record(self) -> dict:
        """JSON-safe fields for logs (the goal frame is saved as an image, not inlined)."""
        return {"action": self.action, "track_object": self.track_object, "reasoning": self.reasoning,
                "target_object": self.target_object, "mode": self.mode, "contact_finger": self.contact_finger,
                "video_prompt": self.video_prompt, "has_goal_frame": self.goal_frame is not None,
                "contact_px": list(self.contact_px) if self.contact_px is not None else None}


@dataclass(frozen=True)
class Rollout:
    """One imagined video of a proposal."""

    rollout_id: int
    """Zero-based candidate id (the grid label)."""
    proposal: Proposal
    seed: int
    frames: np.ndarray
    """(T, H, W, 3) uint8 RGB."""
    depth: np.ndarray
    """(T, H, W) float32 generated depth: relative, unknown affine scale/shift."""
    fps: int = 16
    backend: str = "sim"
    sidecar: dict | None = field(default=None, repr=False, compare=False)
    """Simulator ground truth (flaw labels, true poses). The pipeline never reads it."""


@dataclass(frozen=True)
class Score:
    """A rollout's score under the paper's hierarchical rubric."""

    rollout_id: int
    score: float
    """In [0, 1]."""
    success: bool
    """True exactly when score >= 0.3."""
    reason: str
    failed_check: str | None = None
    """"target", "physics", "motion", "result", or None when all checks pass."""
    details: dict = field(default_factory=dict)
