"""Non-prehensile recovery: the calibrated contact fingertip of a poke video becomes a straight push.

In non-prehensile mode hand flow calibrates the designated contact finger (the one
the prompt P tied to the red star). Its path from the first contact (t_start) to the
end of the push (t_end), projected onto one straight horizontal line (the paper's
single straight push), gives the push direction and length. The robot pushes with
its closed fingers: the TCP comes down behind the live object's back face (measured
on its perceived points along that direction, which is sturdier than the fingertip's
absolute position: the calibration snaps the tip to the mean object point under it,
biased toward the camera), at a height within the object's side, pushes by the
fingertip's travel, then backs off and rises. Nothing is carried, so no grasp is taken.
"""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import TrackingError
from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.hand_flow import HandFlowResult
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.planning.grounding import GRIPPER_CLOSED, GroundedMotion
from novaplan_core.types import Observation

POKE_STANDOFF_M = 0.03
"""The push starts this far behind the contact point along the push direction, metres."""
POKE_APPROACH_HEIGHT_M = 0.08
"""The closed gripper comes down to the push height from this far above it, metres."""
POKE_MIN_HEIGHT_M = 0.012
"""The TCP pushes at least this far above the table (the pads reach ~1 cm below it), metres."""
POKE_HEIGHT_FRACTION = 0.5
"""... and at this fraction of the object's visible height (its side, not its top edge)."""
POKE_MIN_PUSH_M = 0.005
"""A fingertip path shorter than this is no push, metres."""
POKE_BACKOFF_M = 0.02
"""After the push the gripper backs off this far before rising, metres."""
TOP_FACE_BAND_M = 0.01
"""Points within this of the object's top height outline its footprint, metres."""
PAD_HALF_DEPTH_M = 0.011
"""Closed pads: distance from the TCP to the pad face that touches the object, metres."""


def push_line(hand: HandFlowResult, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """(contact point (3,), unit push direction (3,) horizontal, push length, frames) in the world frame.

    The contact point is the calibrated fingertip at t_start; the direction and length
    come from its horizontal displacement to t_end.
    """
    if not hand.valid:
        raise TrackingError(f"poke hand flow is not valid: {hand.rejection_reason}")
    if hand.mode != "non_prehensile":
        raise TrackingError(f"poke grounding needs non_prehensile hand flow, got mode {hand.mode!r}")
    frames = np.array([t for t in hand.frame_indices if np.all(np.isfinite(hand.tips_calibrated[t]))])
    if len(frames) < 2:
        raise TrackingError(f"poke hand flow has {len(frames)} calibrated contact frame(s); need >= 2")
    tips = hand.tips_calibrated[frames] @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    d = tips[-1] - tips[0]
    d[2] = 0.0
    length = float(np.linalg.norm(d))
    if length < POKE_MIN_PUSH_M:
        raise TrackingError(f"the contact fingertip moves {length * 1000:.1f} mm horizontally; a push needs "
                            f">= {POKE_MIN_PUSH_M * 1000:.0f} mm")
    return tips[0], d / length, length, frames


def ground_poke(hand: HandFlowResult, obs: Observation, target: PerceivedObject, cfg: NovaPlanConfig,
                switch_record: dict, *, T_world_park: np.ndarray | None = None,
                x_ref: np.ndarray | None = None, object_shift: np.ndarray | None = None) -> GroundedMotion:
    """TCP waypoints of one straight push of ``target`` by the calibrated contact fingertip's travel.

    Args:
        x_ref: preferred world direction of the tool x axis (the pads are symmetric, so the
            yaw is chosen of the two that keeps the wrist nearer it); None: no preference.
        object_shift: (3,) the object's displacement over the video (its visible surface in the
            first and last frames), world frame: when given, the push's direction and length (what
            the video shows the object do); else the contact fingertip's travel.

    Raises:
        TrackingError: invalid or non-push hand flow, or no object points to push.
    """
    T_wc = obs.T_world_cam
    _, d, length, frames = push_line(hand, T_wc)
    if object_shift is not None:
        shift = np.array([object_shift[0], object_shift[1], 0.0])
        if float(np.linalg.norm(shift)) >= POKE_MIN_PUSH_M:
            length = float(np.linalg.norm(shift))
            d = shift / length
    pts = np.asarray(target.points, dtype=float)
    if len(pts) < 10:
        raise TrackingError(f"the {target.name} shows {len(pts)} points; need >= 10 to place the push")
    base_z = float(np.percentile(pts[:, 2], 5))
    z = max(POKE_MIN_HEIGHT_M, base_z + POKE_HEIGHT_FRACTION * (target.top_z - base_z))
    # The object's footprint from its top-face points: centre, face normals, half extents.
    top = pts[pts[:, 2] > target.top_z - TOP_FACE_BAND_M][:, :2]
    if len(top) < 10:
        top = pts[:, :2]
    (cx, cy), (w, h), ang = cv2.minAreaRect(top.astype(np.float32))
    a = np.radians(ang)
    axes = [(np.array([np.cos(a), np.sin(a)]), w / 2), (np.array([-np.sin(a), np.cos(a)]), h / 2)]
    # The face the push presses on: the one whose outward normal points most against d.
    n, half = max(((s * ax, hl) for ax, hl in axes for s in (-1.0, 1.0)), key=lambda t: float(-t[0] @ d[:2]))
    cos_nd = max(float(-n @ d[:2]), 0.3)
    centre = np.array([cx, cy])
    touch2 = centre - d[:2] * (half / cos_nd)  # where the line through the centre along d leaves that face
    touch = np.array([*touch2, z])
    # The TCP runs along d; the pads' edge (tool y) faces the pressed face squarely.
    lead = PAD_HALF_DEPTH_M / cos_nd
    start = touch - d * (lead + POKE_STANDOFF_M)
    end = touch - d * lead + d * length
    start[2] = end[2] = z
    y_tool = np.array([-n[0], -n[1], 0.0])
    R = np.column_stack([np.cross(y_tool, [0.0, 0.0, -1.0]), y_tool, [0.0, 0.0, -1.0]])
    if x_ref is not None and float(R[:, 0] @ x_ref) < 0:  # the same push with the hand turned half round
        R[:, :2] *= -1.0

    def pose(p: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return T

    up = np.array([0.0, 0.0, POKE_APPROACH_HEIGHT_M])
    n_push = max(2, int(np.ceil((length + POKE_STANDOFF_M) / 0.01)))
    push = [pose(start + (end - start) * s) for s in np.linspace(0.0, 1.0, n_push)]
    off = end - d * POKE_BACKOFF_M
    Ts = [pose(start + up), *push, pose(off), pose(off + up)]
    labels = ["approach", *["push"] * n_push, "backoff", "retreat"]
    if T_world_park is not None:
        Ts.append(T_world_park)
        labels.append("park")
    grip = np.full(len(Ts), GRIPPER_CLOSED)
    # NovaPlan's relative transforms: the fingertip's translation over the push, camera frame.
    Ms_cam = np.tile(np.eye(4), (len(frames), 1, 1))
    for k, t in enumerate(frames):
        Ms_cam[k, :3, 3] = hand.tips_calibrated[t] - hand.tips_calibrated[frames[0]]
    return GroundedMotion(
        flow_source="hand", grasp=Grasp(T_world_tcp=pose(start), width_m=0.0, confidence=1.0),
        Ts_world_tcp=np.array(Ts), gripper=grip, labels=tuple(labels), frame_indices=frames.astype(np.int64),
        Ts_motion_cam=Ms_cam, switch_record=switch_record,
    )
