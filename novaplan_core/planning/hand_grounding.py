"""Hand flow to robot motion: the calibrated hand guides the grasp, then the gripper follows the hand.

The grasp is taken on the live object with the human contact fingertip as the
contact prior; T_hand->ee is fixed at the motion onset (the last frame before the
object starts to move, so the hand and the live object agree), and the TCP then
follows T_world_tcp[t] = T_world_cam T_cam_hand[t] T_hand_ee through the release.
"""

from __future__ import annotations

import numpy as np

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import TrackingError
from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.hand_flow import HandFlowResult, new_area_ratios
from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.planning.grounding import GroundedMotion, frame_path, respect_supports
from novaplan_core.types import Observation

ONSET_NEW_AREA = 0.05
"""The object has not moved yet while its new mask area stays below this share of the initial one."""


def contact_points_world(hand: HandFlowResult, T_world_cam: np.ndarray, frame: int) -> np.ndarray:
    """(1, 3) the calibrated contact fingertip at ``frame``, world frame: the grasp selector's prior.

    The frame should be the motion onset: the live object is still at rest there,
    whereas at t_start (mask moved by epsilon) it has already travelled about its size.
    """
    p = hand.tips_calibrated[frame]
    if not np.all(np.isfinite(p)):
        raise TrackingError(f"hand flow has no calibrated contact tip at frame {frame}")
    return (T_world_cam[:3, :3] @ p + T_world_cam[:3, 3])[None]


def motion_onset(analysis: RolloutAnalysis, hand: HandFlowResult) -> int:
    """Last frame up to t_start at which the object has not moved yet (and the hand is seen)."""
    ratios = new_area_ratios(analysis.masks)
    seen = np.isfinite(hand.Ts_cam_hand[:, 0, 0])
    still = [t for t in range(hand.t_start + 1) if ratios[t] < ONSET_NEW_AREA and seen[t]]
    if not still:
        raise TrackingError(f"no frame before t_start={hand.t_start} shows the hand with the object at rest")
    return max(still)


def motion_arrival(analysis: RolloutAnalysis, hand: HandFlowResult) -> int:
    """First frame from t_end on at which the object sits in its final footprint (the release).

    The calibration's t_end anchor falls while the object is still about its size from
    where it ends; the gripper must follow the hand on to the arrival (with the drift
    correction at full weight from t_end).
    """
    ratios = new_area_ratios(analysis.masks, -1)
    seen = np.isfinite(hand.Ts_cam_hand[:, 0, 0])
    done = [t for t in range(max(hand.t_end, 0), len(ratios)) if ratios[t] < ONSET_NEW_AREA and seen[t]]
    return min(done) if done else max(t for t in range(len(ratios)) if seen[t])


def ground_hand_flow(
    analysis: RolloutAnalysis, hand: HandFlowResult, obs: Observation, target: PerceivedObject,
    cfg: NovaPlanConfig, grasp: Grasp, switch_record: dict, *,
    T_world_park: np.ndarray | None = None, support: PerceivedObject | None = None,
) -> GroundedMotion:
    """TCP waypoints that follow the calibrated hand from the motion onset to the arrival."""
    if not hand.valid:
        raise TrackingError(f"hand flow is not valid: {hand.rejection_reason}")
    T_wc = obs.T_world_cam
    onset = motion_onset(analysis, hand)
    arrival = motion_arrival(analysis, hand)
    frames = np.array([t for t in range(onset, arrival + 1) if np.isfinite(hand.Ts_cam_hand[t, 0, 0])])
    if len(frames) < 2:
        raise TrackingError(f"hand flow covers {len(frames)} frame(s) from the onset {onset}; need >= 2")
    T_cam_tcp = np.linalg.inv(T_wc) @ grasp.T_world_tcp
    T_hand_ee = np.linalg.inv(hand.Ts_cam_hand[onset]) @ T_cam_tcp
    Ts = np.array([T_wc @ hand.Ts_cam_hand[t] @ T_hand_ee for t in frames])
    # The carried object's motion is the TCP's; keep it off the table and the support.
    Ms_world = np.array([T @ np.linalg.inv(grasp.T_world_tcp) for T in Ts])
    Ms_world = respect_supports(Ms_world, target.points, support)
    Ts = np.array([M @ grasp.T_world_tcp for M in Ms_world])
    Ms_cam = np.array([hand.Ts_cam_hand[t] @ np.linalg.inv(hand.Ts_cam_hand[onset]) for t in frames])
    return frame_path(grasp, Ts, cfg, T_world_park, "hand", frames, Ms_cam, switch_record)
