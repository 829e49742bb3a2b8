"""Seat the end of a grounded carry of a kit part (FMB-like U, bar, arch) where the camera says it goes.

A socket leaves 1.5 mm per side; the tracked flow of an imagined insertion is right to several
millimetres and a few degrees, so a flow end taken as is sets the arch's legs on the board's top
between its leg holes. Where the flow already ends over the part's place (within
``SNAP_MAX_M``), the last pose is replaced by the seated one and the descent before it made
vertical, as ``seating.seat_in_receptacle`` does for a block in a slot:

- pose: the part's body frame (perceived before the grasp: its top outline's centre and turn, the
  kit's CAD for the offset from the top) ends at the place's centre, flat, turned like the place
  at the turn (modulo the part's symmetry) nearest the flow's;
- height: the part's lowest point ``SEAT_CLEARANCE_M`` above the place's floor (a socket's floor,
  or the U's arm tops for the bar laid across them).

The correction is blended in along the transfer (0 at the grasp, full where the descent starts)
about the part's origin, so the carry stays continuous. The place comes from the camera (the
assembly planner's kept socket map, or the seated U as perceived), never from the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from novaplan_core.geometry.rotations import rot_z, wrap_period
from novaplan_core.perception.fmb import PerceivedPart
from novaplan_core.priors.fmb_kit import PART_BOXES, part_bottom

SNAP_MAX_M = 0.03
"""The flow's end is seated only when the part's origin ends this close (xy) to its place, metres
(the assembly check's result tolerance is far tighter; a flow ending farther is not this step)."""
SEAT_CLEARANCE_M = 0.002
"""The part is let go with its lowest point this far above the place's floor, metres."""
DESCENT_XY_M = 0.015
"""Trailing frames whose part origin is this close (xy) to the flow's end form the descent, metres."""


@dataclass(frozen=True)
class PartPlace:
    """Where a kit part ends: the seated part's body-frame origin in xy, its turn, and the floor it rests on."""

    xy: np.ndarray
    """(2,) world xy of the seated part's bounding-box centre, metres."""
    yaw_rad: float
    """Turn of the place about world z (the part's x along it), radians."""
    turns: int
    """Turns about z that map the part onto the place (1: the U, 2: bar and arch)."""
    floor_z: float
    """Height the part's lowest point rests at, world frame, metres."""


def part_origin(part: PerceivedPart) -> np.ndarray:
    """(3,) world position of the perceived part's body-frame origin (its bounding-box centre), metres."""
    top_above = max(c[2] + h[2] for c, h in PART_BOXES[part.shape])
    return np.array([part.centre[0], part.centre[1], part.top_z - top_above])


def seat_part(Ms_world: np.ndarray, part: PerceivedPart, place: PartPlace) -> tuple[np.ndarray, dict]:
    """Object motions whose end seats ``part`` flat and square on ``place``.

    Args:
        Ms_world: (K, 4, 4) the carried part's motion from the grasp frame to each transport frame,
            world frame (pose_k = Ms_world[k] @ pose_0).
        part: the part as perceived before the grasp.
        place: where it goes.

    Returns:
        (K, 4, 4) the corrected motions (``Ms_world`` itself when the flow's end is farther than
        ``SNAP_MAX_M`` from the place or has fewer than two frames), and a record for the event log:
        ``seated``, the flow end's ``end_offset_m`` from the place and ``turn_deg`` (the correction).
    """
    record: dict = {"seated": False, "place_xy": place.xy.tolist(), "place_yaw_deg": float(np.degrees(place.yaw_rad)),
                    "floor_z": place.floor_z, "part_xy": part.centre[:2].tolist(),
                    "part_yaw_deg": float(np.degrees(part.yaw_rad))}
    if len(Ms_world) < 2:
        return Ms_world, record
    o0 = part_origin(part)
    path = Ms_world[:, :3, :3] @ o0 + Ms_world[:, :3, 3]
    end = path[-1]
    record["end_offset_m"] = float(np.linalg.norm(end[:2] - place.xy))
    if record["end_offset_m"] > SNAP_MAX_M:
        return Ms_world, record
    x_end = Ms_world[-1, :3, :3] @ np.array([np.cos(part.yaw_rad), np.sin(part.yaw_rad), 0.0])
    yaw_end = float(np.arctan2(x_end[1], x_end[0]))
    period = 2 * np.pi / place.turns
    gap = wrap_period(place.yaw_rad - yaw_end, period)
    R_new = rot_z(yaw_end + gap - part.yaw_rad)  # level: a turn about world z from the part's start
    record.update(seated=True, turn_deg=float(np.degrees(gap)), end_z_error_m=float(
        end[2] - (place.floor_z + SEAT_CLEARANCE_M - part_bottom(part.shape))))
    want = np.array([place.xy[0], place.xy[1], place.floor_z + SEAT_CLEARANCE_M - part_bottom(part.shape)])
    near = np.linalg.norm(path[:, :2] - end[:2], axis=1) <= DESCENT_XY_M
    k_desc = len(path) - 1
    while k_desc > 0 and near[k_desc - 1]:
        k_desc -= 1
    R_fix = R_new @ Ms_world[-1, :3, :3].T
    t_fix = want - end
    travel = float(np.linalg.norm(path[k_desc, :2] - path[0, :2]))
    out = Ms_world.copy()
    for k in range(len(out)):
        if k >= k_desc:  # the descent: straight down over the place, flat and turned like it
            R, p = R_new, want + np.array([0.0, 0.0, max(0.0, float(path[k, 2] - end[2]))])
        else:
            w = float(np.clip(np.linalg.norm(path[k, :2] - path[0, :2]) / max(travel, 1e-9), 0.0, 1.0))
            R = pin.exp3(w * pin.log3(R_fix)) @ Ms_world[k, :3, :3]
            p = path[k] + w * t_fix
        out[k, :3, :3] = R
        out[k, :3, 3] = p - R @ o0
    return out, record


__all__ = ["PartPlace", "SEAT_CLEARANCE_M", "SNAP_MAX_M", "part_origin", "seat_part"]
