"""A batch of parallel-jaw grasp candidates, and the frame construction they share.

Gripper frame (GraspGen's convention): origin at the TCP (midpoint between the pad
centres), +Z = approach direction (palm toward the object), +X = closing direction,
+Y = Z x X. The TCP sits 0.13 m along +Z from the FR3 flange. ``Ts_world_tcp[g]`` maps
gripper-frame points of grasp g to the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.errors import GraspError
from novaplan_core.grasping.top_grasp import Grasp


@dataclass(frozen=True)
class GraspSet:
    """G grasp candidates of one object, world frame.

    Any proposer (this package's antipodal sampler or a GraspGen server) can fill one.
    """

    Ts_world_tcp: np.ndarray
    """(G, 4, 4) TCP poses at grasp; columns 0-2 of the rotation are the closing, Y and approach axes."""
    widths_m: np.ndarray
    """(G,) object width along the closing axis (pad opening at contact), metres."""
    confidence: np.ndarray
    """(G,) S_conf: proposer confidence in [0, 1]."""

    def __post_init__(self) -> None:
        Ts = np.asarray(self.Ts_world_tcp, dtype=float)
        w = np.asarray(self.widths_m, dtype=float)
        c = np.asarray(self.confidence, dtype=float)
        if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
            raise GraspError(f"Ts_world_tcp has shape {Ts.shape}; expected (G, 4, 4)")
        if w.shape != (len(Ts),) or c.shape != (len(Ts),):
            raise GraspError(
                f"widths_m {w.shape} and confidence {c.shape} must both be ({len(Ts)},), one per pose"
            )
        if len(c) and (not np.all(np.isfinite(c)) or c.min() < 0.0 or c.max() > 1.0):
            raise GraspError(f"confidence spans [{c.min()}, {c.max()}]; allowed: [0, 1]")
        if len(w) and (not np.all(np.isfinite(w)) or w.min() < 0.0):
            raise GraspError(f"widths_m has minimum {w.min()}; allowed: finite and >= 0 m")
        object.__setattr__(self, "Ts_world_tcp", Ts)
        object.__setattr__(self, "widths_m", w)
        object.__setattr__(self, "confidence", c)

    def __len__(self) -> int:
        return len(self.widths_m)

    @property
    def closing_axes(self) -> np.ndarray:
        """(G, 3) gripper +X in the world."""
        return self.Ts_world_tcp[:, :3, 0]

    @property
    def approach_axes(self) -> np.ndarray:
        """(G, 3) gripper +Z in the world."""
        return self.Ts_world_tcp[:, :3, 2]

    @property
    def positions(self) -> np.ndarray:
        """(G, 3) TCP positions in the world, metres."""
        return self.Ts_world_tcp[:, :3, 3]

    def subset(self, mask: np.ndarray) -> GraspSet:
        """The candidates selected by a (G,) bool mask or an integer index array."""
        m = np.asarray(mask)
        if m.dtype == bool and m.shape != (len(self),):
            raise GraspError(f"mask has shape {m.shape}; expected ({len(self)},)")
        return GraspSet(self.Ts_world_tcp[m], self.widths_m[m], self.confidence[m])

    def grasp(self, index: int) -> Grasp:
        """Candidate ``index`` as a single ``Grasp``."""
        if not -len(self) <= index < len(self):
            raise GraspError(f"index {index} is out of range for {len(self)} grasps")
        return Grasp(
            T_world_tcp=self.Ts_world_tcp[index].copy(), width_m=float(self.widths_m[index]),
            confidence=float(self.confidence[index]),
        )

    @staticmethod
    def concatenate(sets: list[GraspSet]) -> GraspSet:
        """All candidates of several sets, in order."""
        if not sets:
            return GraspSet(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0))
        return GraspSet(
            np.concatenate([s.Ts_world_tcp for s in sets]), np.concatenate([s.widths_m for s in sets]),
            np.concatenate([s.confidence for s in sets]),
        )


def frames_from_axes(closing: np.ndarray, approach: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """Right-handed TCP poses from closing (X) and approach (Z) directions.

    The approach is re-orthogonalised against the closing axis.

    Args:
        closing: (G, 3) closing directions, world frame (need not be unit).
        approach: (G, 3) approach directions, world frame, not parallel to ``closing``.
        tcp: (G, 3) TCP positions, world frame, metres.

    Returns:
        (G, 4, 4) T_world_tcp.
    """
    x = closing / np.linalg.norm(closing, axis=1, keepdims=True)
    z = approach - np.sum(approach * x, axis=1, keepdims=True) * x
    nz = np.linalg.norm(z, axis=1, keepdims=True)
    if len(nz) and nz.min() < 1e-9:
        raise GraspError("an approach direction is parallel to its closing axis; they must differ")
    z = z / nz
    y = np.cross(z, x)
    T = np.tile(np.eye(4), (len(x), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, z, tcp
    return T
