"""Non-prehensile recovery: the calibrated contact fingertip of a poke video becomes a straight push.

In non-prehensile mode hand flow calibrates the designated contact finger (the one
the prompt P tied to the red star). The robot pushes with its closed fingers: the TCP
comes down behind the contact point, at a height within the object's side, and
follows the fingertip's path from the first contact (t_start) to the end of the
push (t_end) projected onto one straight line (the paper's single straight push),
then backs off and rises. Nothing is carried, so no grasp is taken.
"""

from __future__ import annotations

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
PAD_HALF_DEPTH_M = 0.011
"""Closed pads: distance from the TCP to the pad face that touches the object, metres."""
FINGER_TIP_RADIUS_M = 0.0085
"""The human fingertip's centre is this far from the surface it touches, metres."""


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
                switch_record: dict, *, T_world_park: np.ndarray | None = None) -> GroundedMotion:
    """TCP waypoints of one straight push along the calibrated contact fingertip's path."""
    T_wc = obs.T_world_cam
    contact, d, length, frames = push_line(hand, T_wc)
    base_z = float(np.percentile(target.points[:, 2], 5)) if len(target.points) else 0.0
    z = max(POKE_MIN_HEIGHT_M, base_z + POKE_HEIGHT_FRACTION * (target.top_z - base_z))
    # The pad face, not the TCP, touches where the fingertip's surface did.
    touch = contact + d * FINGER_TIP_RADIUS_M
    start = touch - d * (PAD_HALF_DEPTH_M + POKE_STANDOFF_M)
    end = touch - d * PAD_HALF_DEPTH_M + d * length
    start[2] = end[2] = z
    # Tool z down; the closing axis across the push so both pads' faces push together.
    R = np.column_stack([np.cross([0.0, 0.0, -1.0], d), d, [0.0, 0.0, -1.0]])
    R[:, 0] = np.cross(R[:, 1], R[:, 2])

    def pose(p: np.ndarray) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return T

    up = np.array([0.0, 0.0, POKE_APPROACH_HEIGHT_M])
    n_push = max(2, int(np.ceil((length + POKE_STANDOFF_M) / 0.01)))
    push = [pose(start + (end - start) * s) for s in np.linspace(0.0, 1.0, n_push)]
    back = end - d * POKE_BACKOFF_M
    Ts = [pose(start + up), *push, pose(back), pose(back + up)]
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
