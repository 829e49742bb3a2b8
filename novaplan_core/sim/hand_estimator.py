"""Simulated hand-pose estimator: HaMeR-like per-frame hands at an unknown, drifting scale.

A monocular hand model gets the hand's image right but not its size or distance:
its 3D joints are the true ones scaled about the camera centre by an unknown
factor, and that factor drifts as the hand moves toward or away from the camera
("projective drift"). This simulation produces exactly that from the hand the
simulated video model rendered, with joint noise, so the calibration downstream
has real work to do. It reads the rendered hand from the rollout's sidecar (it is
the simulator's stand-in for a network looking at those pixels); the pipeline
itself never does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.sim.hand import capsule_mesh
from novaplan_core.types import Rollout


@dataclass(frozen=True)
class HandEstimatorNoise:
    """Error model of the simulated estimator."""

    scale_range: tuple[float, float] = (0.6, 1.6)
    """The unknown global scale factor is drawn uniformly from this range."""
    drift_max: float = 0.12
    """The scale changes linearly over the video by up to this fraction (projective drift)."""
    joint_noise_m: float = 0.0015
    """Isotropic joint noise (before scaling), metres."""


@dataclass(frozen=True)
class HandEstimate:
    """Per-frame hands in the camera frame, in the estimator's (unknown) scale."""

    joints: np.ndarray
    """(T, 21, 3) OpenPose-order joints, camera frame; NaN where no hand was detected."""
    vertices: list[np.ndarray | None]
    """Per frame (V, 3) mesh vertices in the same frame and scale, or None."""
    faces: np.ndarray
    """(F, 3) int triangle indices into each frame's vertices."""
    valid: np.ndarray
    """(T,) bool: a hand was detected in that frame."""
    is_right: bool = True
    scale_truth: np.ndarray | None = None
    """(T,) the scale factors applied (ground truth, for tests only)."""


class SimHandEstimator:
    """Estimates the rendered hand of a simulated rollout, HaMeR-style."""

    def __init__(self, noise: HandEstimatorNoise | None = None):
        self.noise = noise or HandEstimatorNoise()

    def estimate(self, rollout: Rollout, T_world_cam: np.ndarray, seed: int = 0) -> HandEstimate:
        """Hands of every frame of ``rollout`` (camera frame given by ``T_world_cam``)."""
        side = rollout.sidecar or {}
        hands = side.get("hand_joints_world")
        T = len(rollout.frames)
        if hands is None or len(hands) != T:
            raise ValueError("this rollout carries no simulated hand (not from the simulated video model)")
        rng = np.random.default_rng(seed)
        s0 = rng.uniform(*self.noise.scale_range)
        drift = rng.uniform(-self.noise.drift_max, self.noise.drift_max)
        scales = s0 * (1.0 + drift * np.arange(T) / max(1, T - 1))
        T_cw = np.linalg.inv(T_world_cam)
        joints = np.full((T, 21, 3), np.nan)
        verts: list[np.ndarray | None] = [None] * T
        faces = np.zeros((0, 3), dtype=np.int64)
        valid = np.zeros(T, dtype=bool)
        hand_scale = float(side.get("hand_scale", 1.0))
        for t, jw in enumerate(hands):
            if jw is None:
                continue
            jw = np.asarray(jw, dtype=np.float64)
            v_world, faces = capsule_mesh(jw, hand_scale)
            jc = jw @ T_cw[:3, :3].T + T_cw[:3, 3]
            vc = v_world @ T_cw[:3, :3].T + T_cw[:3, 3]
            jc = jc + rng.normal(0.0, self.noise.joint_noise_m, jc.shape)
            joints[t] = scales[t] * jc
            verts[t] = scales[t] * vc
            valid[t] = True
        return HandEstimate(joints=joints, vertices=verts, faces=faces, valid=valid, scale_truth=scales)
