"""Hand flow to robot motion: the calibrated hand guides the grasp, then the gripper follows the hand.

The grasp is taken on the live object with the human contact fingertip as the
contact prior; T_hand->ee is fixed at the motion onset (the last frame before the
object starts to move, so the hand and the live object agree), and the TCP then
follows T_world_tcp[t] = T_world_cam T_cam_hand[t] T_hand_ee through the release. The
carried object's path is then anchored at its end to where the video's last frame shows the
object (``anchor_arrival``) and kept off the table with its unseen bottom (``resting_points``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import TrackingError
from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.fmb import PerceivedPart
from novaplan_core.perception.hand_flow import REST_NEW_AREA, HandFlowResult, new_area_ratios, rest_frame
from novaplan_core.perception.props import PerceivedReceptacle
from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.planning.grounding import GroundedMotion, frame_path, narrow_release, respect_supports
from novaplan_core.planning.part_seating import PartPlace, seat_part
from novaplan_core.planning.seating import release_opening, seat_in_receptacle, seats, with_block_bottom
from novaplan_core.types import Observation

ONSET_NEW_AREA = REST_NEW_AREA
"""The object has not moved yet while its new mask area stays below this share of the initial one."""
UPRIGHT_DEG = 15.0
"""The arrival correction starts after the last frame the object is tilted more than this, degrees."""
MAX_ARRIVAL_FIX_M = 0.10
"""Arrival corrections larger than this are distrusted and not applied, metres."""
RESTING_GAP_M = 0.015
"""An object whose lowest seen point is this close to the table rests on it, metres."""
BOTTOM_BAND_M = 0.01
"""Seen points this close above the lowest are its bottom edge, metres."""


def contact_points_world(hand: HandFlowResult, T_world_cam: np.ndarray, frame: int) -> np.ndarray:
    """(1, 3) the contact fingertip at ``frame``, world frame: the grasp selector's prior.

    The frame should be the motion onset: the live object is still at rest there,
    whereas at t_start (mask moved by epsilon) it has already travelled about its size.
    At the onset the tip snapped onto the resting object (``HandFlowResult.rest_contact``)
    is used when there is one; otherwise the calibrated tip.
    """
    p = hand.rest_contact() if frame == hand.t_rest else None
    if p is None:
        p = hand.tips_calibrated[frame]
    if not np.all(np.isfinite(p)):
        raise TrackingError(f"hand flow has no calibrated contact tip at frame {frame}")
    return (T_world_cam[:3, :3] @ p + T_world_cam[:3, 3])[None]


def motion_onset(analysis: RolloutAnalysis, hand: HandFlowResult) -> int:
    """Last frame up to t_start at which the object has not moved yet (and the hand is seen)."""
    onset = rest_frame(analysis.masks, np.isfinite(hand.Ts_cam_hand[:, 0, 0]), hand.t_start)
    if onset is None:
        raise TrackingError(f"no frame before t_start={hand.t_start} shows the hand with the object at rest")
    return onset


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


def resting_points(points: np.ndarray) -> np.ndarray:
    """(N + B, 3) an object's cloud plus its seen bottom edge dropped onto the table.

    A camera above the table does not see where a resting object meets it: the lowest seen points
    of a can stand ~4 mm up. Kept ``SUPPORT_CLEARANCE_M`` above the table by those, the object would
    press that much into it; the points within ``BOTTOM_BAND_M`` of the lowest, at the table's
    height, stand for the bottom. An object resting higher (on another) is returned as is.
    """
    z0 = float(points[:, 2].min())
    if z0 > RESTING_GAP_M:
        return points
    base = points[points[:, 2] < z0 + BOTTOM_BAND_M].copy()
    base[:, 2] = 0.0
    return np.concatenate([points, base])


def _tilt_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))


def _yaw_only(R: np.ndarray) -> np.ndarray:
    """The rotation about world z nearest ``R``'s heading (its x axis projected on the table)."""
    yaw = np.arctan2(R[1, 0], R[0, 0])
    c, s_ = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def anchor_arrival(
    Ms_world: np.ndarray, analysis: RolloutAnalysis, obs: Observation, target: PerceivedObject,
) -> np.ndarray:
    """Object motions whose end puts the object where the video's last frame shows it at rest.

    The hand's calibration drifts with the estimator's scale (2-5 cm by the set-down on simulated
    pours, mostly along the camera's depth axis). The object's visible-surface centroid in the
    first and last frames (both at rest, metric depth) says how far it really went; the difference
    from where the hand takes it is added in, ramped from 0 at the last frame the object is tilted
    more than ``UPRIGHT_DEG`` (or the first frame) to 1 at the end, so a pour keeps its path over
    the pot and the set-down moves; over the same ramp the hand's leftover tilt is removed (the
    object is set down upright, as it stood). Corrections above ``MAX_ARRIVAL_FIX_M`` (a bad depth
    frame) are not applied.
    """
    last = len(analysis.masks) - 1
    c0 = analysis.object_surface_centroid(0, obs.T_world_cam, obs.intrinsics)
    c1 = analysis.object_surface_centroid(last, obs.T_world_cam, obs.intrinsics)
    if c0 is None or c1 is None or len(Ms_world) < 2:
        return Ms_world
    want = target.centroid + (c1 - c0)
    got = Ms_world[-1, :3, :3] @ target.centroid + Ms_world[-1, :3, 3]
    fix = want - got
    if float(np.linalg.norm(fix)) > MAX_ARRIVAL_FIX_M:
        return Ms_world
    tilted = [k for k, M in enumerate(Ms_world) if _tilt_deg(M[:3, :3]) > UPRIGHT_DEG]
    k0 = tilted[-1] if tilted else 0
    w = np.clip((np.arange(len(Ms_world)) - k0) / max(1, len(Ms_world) - 1 - k0), 0.0, 1.0)
    out = Ms_world.copy()
    c = target.centroid
    for k in range(k0 + 1, len(out)):
        # the object was upright at rest and is set down at rest: the hand's leftover tilt goes,
        # turning about the object's centroid (a tilted base lands on its edge and slides)
        R = out[k, :3, :3]
        p = R @ c + out[k, :3, 3]
        R_up = _yaw_only(R)
        R = R @ pin.exp3(w[k] * pin.log3(R.T @ R_up))
        out[k, :3, :3] = R
        out[k, :3, 3] = p - R @ c
    out[:, :3, 3] += w[:, None] * fix
    return out


def ground_hand_flow(
    analysis: RolloutAnalysis, hand: HandFlowResult, obs: Observation, target: PerceivedObject,
    cfg: NovaPlanConfig, grasp: Grasp, switch_record: dict, *,
    T_world_park: np.ndarray | None = None, support: PerceivedObject | None = None,
    seat: PerceivedReceptacle | None = None, part_seat: tuple[PerceivedPart, PartPlace] | None = None,
) -> GroundedMotion:
    """TCP waypoints that follow the calibrated hand from the motion onset to the arrival.

    ``seat``: the receptacle an insertion goes into (``seating.seat_in_receptacle``), if any.
    ``part_seat``: a kit part and where it goes (``part_seating.seat_part``), if any.
    """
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
    # The carried object's motion is the TCP's; end it where the video sets the object down,
    # and keep it off the table and the support.
    Ms_world = np.array([T @ np.linalg.inv(grasp.T_world_tcp) for T in Ts])
    Ms_world = anchor_arrival(Ms_world, analysis, obs, target)
    pts = resting_points(target.points)
    Ms_world = respect_supports(Ms_world, pts if seat is None else with_block_bottom(pts), support)
    if seat is not None and seats(seat):
        Ms_world = seat_in_receptacle(Ms_world, grasp, resting_points(target.points), seat)
    seat_record = None
    if part_seat is not None:
        Ms_world, seat_record = seat_part(Ms_world, *part_seat)
    Ts = np.array([M @ grasp.T_world_tcp for M in Ms_world])
    Ms_cam = np.array([np.linalg.inv(T_wc) @ M @ T_wc for M in Ms_world])
    motion = frame_path(grasp, Ts, cfg, T_world_park, "hand", frames, Ms_cam, switch_record)
    if (opening := release_opening(grasp, seat)) is not None:
        motion = narrow_release(motion, opening)
    return motion if seat_record is None else dataclasses.replace(motion, part_seat=seat_record)
