"""Seat the end of a grounded carry in the perceived receptacle: a precise, vertical placement.

The imagined insertion ends inside the slot (or cup), but its tracked flow is right only to
several millimetres and a few degrees (measured on block insertion: tilt noise of 7-51 deg at the
end, yaw 15 deg off), while a slot leaves 3 mm of play per side: such an end wedges the block on
the rim. Where the flow already ends over the receptacle's opening, the last pose is replaced by
the one the camera asks for, and the descent before it made vertical:

- yaw: a parallel-jaw grasp squares a block to the jaws, so the held block's faces are normal to
  the TCP's closing axis (TCP x); the closing axis ends square to the receptacle (modulo 90 deg)
  at the turn nearest the flow's;
- tilt: none (the block is set down flat);
- xy: the held block's centre over the opening's centre; the block sits centred between the jaws
  along the closing axis and where the grasp took it along the fingers;
- height: the block's bottom ``SEAT_CLEARANCE_M`` above the opening's floor. Its top face is seen
  and the bottom is one block edge (``BLOCK_SIZE``) below: a block taken out of a drawer shows
  only its upper part, so its lowest seen point is no bottom (``with_block_bottom``; measured: set
  down 7 mm into a cup's floor, it tilted 53 deg in the jaws).

The turn about the vertical and the xy shift are blended in along the transfer (0 at the grasp,
full where the descent starts) about the carried block's centre, so the carry stays continuous and
at the flow's height (which clears what lies under the path); the descent keeps the flow's height
profile, shifted to end seated. Into a cup the jaws then open only just enough to let go
(``release_opening``): its walls stand beside the finger pads. Everything here comes from the
camera (the perceived block's points and the perceived receptacle), never from the simulator.
"""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.geometry.rotations import rot_z, wrap_period
from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.props import PerceivedReceptacle, receptacle_kind
from novaplan_core.priors.blocks import BLOCK_SIZE

SEAT_CLEARANCE_M = 0.002
"""The seated block's bottom is let go this far above the opening's floor, metres (as
``grounding.SUPPORT_CLEARANCE_M`` for any support)."""
SEAT_KINDS = ("slot", "cup", "container")
"""Receptacle kinds whose insertion is seated."""
NARROW_RELEASE_KINDS = ("cup", "container")
"""Receptacles whose walls stand beside the finger pads of a seated block: a block seated square and
centred in a cup leaves each pad in a 10 mm gap to the wall, and jaws opened fully jam the pads
against the walls and drag the block out on the retreat (measured)."""
RELEASE_GAP_M = 0.0015
"""Into those, the jaws open only this much wider than the block per side to let go of it, metres
(they open fully on the way to the park pose, above the walls)."""
SEAT_SNAP_MAX_M = 0.03
"""The flow's end is seated only when the held block's centre ends this close (xy) to the opening's
centre, metres (the scorer's result tolerance: a rollout ending farther is not an insertion)."""
DESCENT_XY_M = 0.015
"""Trailing frames whose block centre is this close (xy) to the flow's end form the descent, metres:
the imagined insertion lowers the block straight down from 3 cm above the rim."""
TOP_FACE_BAND_M = 0.004
"""Visible points this close below the object's top form its top face, metres (its xy centre is the
block's; the visible-surface centroid leans toward the camera)."""
MIN_TOP_POINTS = 10
"""Fewer top-face points than this and the visible points' xy centre stands in."""
FLAT_TOP_SHARE = 0.6
"""A block stands flat when its top band (``TOP_FACE_BAND_M``) spans at least this share of its edge
both ways; a block tilted 10 deg or more shows a strip under 25 mm wide there."""
SQUARE_TURN_RAD = np.pi / 2
"""A square block fits a square slot every quarter turn."""


def top_face(points: np.ndarray) -> tuple[np.ndarray, float]:
    """((3,) centre, narrower side) of an object's top face: its outline's xy centre at the top's
    height, and the outline's narrower side, world frame, metres.

    Args:
        points: (N, 3) visible surface points of the object, world frame, metres.
    """
    top = float(np.percentile(points[:, 2], 97))
    face = points[points[:, 2] > top - TOP_FACE_BAND_M]
    if len(face) < MIN_TOP_POINTS:
        return np.array([*points[:, :2].mean(axis=0), top]), 0.0
    (cx, cy), (w, h), _ = cv2.minAreaRect(face[:, :2].astype(np.float32))
    return np.array([cx, cy, top]), float(min(w, h))


def top_face_centre(points: np.ndarray) -> np.ndarray:
    """(3,) centre of an object's top face (``top_face``), world frame, metres."""
    return top_face(points)[0]


def stands_flat(points: np.ndarray) -> bool:
    """Whether the block's top face is level: its top band is a whole face, not a tilted block's edge.

    Args:
        points: (N, 3) visible surface points of the block, world frame, metres.
    """
    return top_face(points)[1] >= FLAT_TOP_SHARE * BLOCK_SIZE


def held_centre(grasp: Grasp, points: np.ndarray) -> np.ndarray:
    """(3,) the held object's top-face centre once the jaws have closed, world frame, metres.

    The jaws centre the object along the closing axis (TCP x); along the fingers and vertically it
    stays where the grasp took it.

    Args:
        points: (N, 3) visible surface points of the object before the grasp, world frame, metres.
    """
    c = top_face_centre(points)
    T_tcp_world = np.linalg.inv(grasp.T_world_tcp)
    c_tcp = T_tcp_world[:3, :3] @ c + T_tcp_world[:3, 3]
    c_tcp[0] = 0.0
    return grasp.T_world_tcp[:3, :3] @ c_tcp + grasp.T_world_tcp[:3, 3]


def with_block_bottom(points: np.ndarray) -> np.ndarray:
    """(N + F, 3) a block's visible points plus its unseen bottom: the top face one edge lower.

    A block in a drawer or behind a wall shows only its upper part; kept clear of a floor by its
    lowest seen point it is set down that much into the floor and tilts in the jaws (measured: 7 mm
    into a cup's floor). A block that does not stand flat is returned as is.

    Args:
        points: (N, 3) visible surface points of the block, world frame, metres.
    """
    if not stands_flat(points):
        return points
    top = float(np.percentile(points[:, 2], 97))
    bottom = points[points[:, 2] > top - TOP_FACE_BAND_M].copy()
    bottom[:, 2] = top - BLOCK_SIZE
    return np.vstack([points, bottom])


def release_opening(grasp: Grasp, receptacle: PerceivedReceptacle | None) -> float | None:
    """Gripper half-opening to let go of a block in ``receptacle`` (metres), or None to open fully."""
    if receptacle is None or receptacle_kind(receptacle.name) not in NARROW_RELEASE_KINDS:
        return None
    return grasp.width_m / 2 + RELEASE_GAP_M


def seats(receptacle: PerceivedReceptacle | None) -> bool:
    """Whether a carry into ``receptacle`` ends seated (``seat_in_receptacle`` applies)."""
    return receptacle is not None and receptacle_kind(receptacle.name) in SEAT_KINDS and receptacle.floor_seen


def seat_in_receptacle(
    Ms_world: np.ndarray, grasp: Grasp, object_points: np.ndarray, receptacle: PerceivedReceptacle,
) -> np.ndarray:
    """Object motions whose end seats the held block square, flat and centred in ``receptacle``.

    Args:
        Ms_world: (K, 4, 4) the carried object's motion from the grasp frame to each transport
            frame, world frame (T_world_tcp[k] = Ms_world[k] @ grasp.T_world_tcp).
        grasp: the grasp the object is held with.
        object_points: (N, 3) the object's visible points before the grasp, world frame, metres.
        receptacle: the slot the block goes into, as perceived (or remembered).

    Returns:
        (K, 4, 4) the corrected motions; ``Ms_world`` unchanged when the flow does not end over
        the opening (farther than ``SEAT_SNAP_MAX_M``), has fewer than two frames, or the block does
        not stand flat before the grasp (``stands_flat``: a block wedged tilted is levelled by the
        flow's own turn, which a flat seat would undo).
    """
    if len(Ms_world) < 2 or not stands_flat(object_points):
        return Ms_world
    c_hand = held_centre(grasp, object_points)
    path = Ms_world[:, :3, :3] @ c_hand + Ms_world[:, :3, 3]
    end = path[-1]
    if float(np.linalg.norm(end[:2] - receptacle.centre[:2])) > SEAT_SNAP_MAX_M:
        return Ms_world
    # yaw: the closing axis ends square to the slot, at the quarter turn nearest the flow's end
    x_end = Ms_world[-1, :3, :3] @ grasp.T_world_tcp[:3, 0]
    yaw_end = float(np.arctan2(x_end[1], x_end[0]))
    x_grasp = grasp.T_world_tcp[:3, 0]
    yaw_grasp = float(np.arctan2(x_grasp[1], x_grasp[0]))
    yaw_new = yaw_end + wrap_period(receptacle.yaw_rad - yaw_end, SQUARE_TURN_RAD)
    R_new = rot_z(yaw_new - yaw_grasp)  # level: the object's motion is a turn about world z only
    # height: the block's bottom (one edge below its top face) just above the opening's floor
    want = np.array([receptacle.centre[0], receptacle.centre[1],
                     receptacle.floor_z + SEAT_CLEARANCE_M + BLOCK_SIZE])
    near = np.linalg.norm(path[:, :2] - end[:2], axis=1) <= DESCENT_XY_M
    k_desc = len(path) - 1
    while k_desc > 0 and near[k_desc - 1]:
        k_desc -= 1
    turn = yaw_new - yaw_end
    t_fix = np.append(want[:2] - end[:2], 0.0)
    travel = float(np.linalg.norm(path[k_desc, :2] - path[0, :2]))
    out = Ms_world.copy()
    for k in range(len(out)):
        if k >= k_desc:  # the descent: straight down over the opening, flat and square, ending seated
            R, p = R_new, want + np.array([0.0, 0.0, max(0.0, float(path[k, 2] - end[2]))])
        else:  # the transfer: turned and shifted toward the seated pose, at the flow's height
            w = float(np.clip(np.linalg.norm(path[k, :2] - path[0, :2]) / max(travel, 1e-9), 0.0, 1.0))
            R = rot_z(w * turn) @ Ms_world[k, :3, :3]  # a turn about the vertical: no corner dips
            p = path[k] + w * t_fix
        out[k, :3, :3] = R
        out[k, :3, 3] = p - R @ c_hand
    return out
