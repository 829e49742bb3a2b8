"""From a chosen rollout to an end-effector path: object flow through a fixed grasp.

After the grasp the object is assumed rigidly attached to the gripper, so the
TCP follows T_world_tcp[t] = M_world[t] . T_world_tcp_grasp, with M_world[t] the
object's frame-0 -> t motion expressed in the world frame. The path is framed by
a pre-grasp approach, the grasp, the transport, the release and a retreat.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import TrackingError
from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.fmb import PerceivedPart
from novaplan_core.perception.props import PerceivedReceptacle
from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.planning.part_seating import PartPlace, seat_part
from novaplan_core.planning.seating import release_opening, seat_in_receptacle, seats, with_block_bottom
from novaplan_core.planning.switching import flow_switch_record
from novaplan_core.robot_model.gripper import GRIPPER_STROKE
from novaplan_core.types import Observation

GRIPPER_OPEN = GRIPPER_STROKE / 2.0
GRIPPER_CLOSED = 0.0
SUPPORT_CLEARANCE_M = 0.002
"""Carried objects stay this far above the surface they are set on, metres."""
SUPPORT_OVERLAP_M = 0.04
"""The support counts as under the object when their xy centres are this close, metres."""
MOTION_START_M = 0.003
"""The transport starts at the first frame whose object displacement exceeds this, metres."""


@dataclass(frozen=True)
class GroundedMotion:
    """The TCP waypoints of one step and the records NovaPlan writes next to them."""

    flow_source: str
    """"object" (hand flow arrives with the full grounding)."""
    grasp: Grasp
    Ts_world_tcp: np.ndarray
    """(N, 4, 4) TCP waypoints, world frame."""
    gripper: np.ndarray
    """(N,) gripper half-opening at each waypoint, metres."""
    labels: tuple[str, ...]
    """(N,) what each waypoint is: pregrasp, grasp, close, transport, release, retreat."""
    frame_indices: np.ndarray
    """(K,) int64 video frames the transport waypoints come from."""
    Ts_motion_cam: np.ndarray
    """(K, 4, 4) object motion frame 0 -> frame_indices[k], camera frame."""
    switch_record: dict
    part_seat: dict | None = None
    """How a kit part's end was seated (``part_seating.seat_part``'s record), or None."""

    @property
    def relative_ee_transforms(self) -> np.ndarray:
        """NovaPlan's (K, 4, 4) deltas in the camera frame: delta[t] = T[t] T[t-1]^-1, entry 0 identity."""
        out = np.tile(np.eye(4), (len(self.Ts_motion_cam), 1, 1))
        for k in range(1, len(out)):
            out[k] = self.Ts_motion_cam[k] @ np.linalg.inv(self.Ts_motion_cam[k - 1])
        return out


def _transport_frames(analysis: RolloutAnalysis, p0_cam: np.ndarray) -> np.ndarray:
    """Frames from the last static one before the object moves to the end of its motion."""
    path = np.array([(T @ p0_cam)[:3] for T in analysis.flow.Ts_motion])
    disp = np.linalg.norm(path - path[0], axis=1)
    moving = np.flatnonzero(disp > MOTION_START_M)
    if moving.size == 0:
        raise TrackingError("the object never moves in this rollout: nothing to ground")
    start = max(0, int(moving[0]) - 1)
    step = np.linalg.norm(np.diff(path, axis=0), axis=1)
    active = np.flatnonzero(step > 0.001)
    end = int(active[-1]) + 1 if active.size else len(path) - 1
    return np.arange(start, max(end, start + 1) + 1)


def _level_small_tilts(Ms_world: np.ndarray, pivot: np.ndarray, below_deg: float) -> np.ndarray:
    """Remove tilt (keep yaw and the pivot's path) when the whole motion tilts less than ``below_deg``.

    Tracking a small object leaves a few degrees of tilt noise that would be placed
    as a tilted, falling block; deliberate tilts (pouring, tipping) are larger and are
    kept untouched. 0 disables this.
    """
    if below_deg <= 0:
        return Ms_world
    up = np.array([0.0, 0.0, 1.0])
    tilts = [np.degrees(np.arccos(np.clip((M[:3, :3] @ up) @ up, -1.0, 1.0))) for M in Ms_world]
    if max(tilts) >= below_deg:
        return Ms_world
    out = Ms_world.copy()
    for k, M in enumerate(Ms_world):
        x = M[:3, :3] @ np.array([1.0, 0.0, 0.0])
        yaw = np.arctan2(x[1], x[0])
        c, s_ = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        moved_pivot = M[:3, :3] @ pivot + M[:3, 3]
        out[k, :3, :3] = R
        out[k, :3, 3] = moved_pivot - R @ pivot
    return out


def respect_supports(
    Ms_world: np.ndarray, object_points: np.ndarray, support: PerceivedObject | None,
) -> np.ndarray:
    """Lift object poses whose carried points would sink into the table or the support.

    Imagined motion is right to a few millimetres; pressing a held block that much
    into the block below tilts it in the jaws. So the lowest carried point stays
    ``SUPPORT_CLEARANCE_M`` above the table (z = 0) and, where the object overlaps the
    support in xy, above the support's perceived top.
    """
    out = Ms_world.copy()
    for k, M in enumerate(Ms_world):
        pts = object_points @ M[:3, :3].T + M[:3, 3]
        floor = 0.0
        if support is not None:
            centre = pts[:, :2].mean(axis=0)
            if np.linalg.norm(centre - support.centroid[:2]) < SUPPORT_OVERLAP_M:
                floor = max(floor, support.top_z)
        lift = floor + SUPPORT_CLEARANCE_M - float(pts[:, 2].min())
        if lift > 0:
            out[k, 2, 3] += lift
    return out


def ground_object_flow(
    analysis: RolloutAnalysis, obs: Observation, target: PerceivedObject, cfg: NovaPlanConfig, grasp: Grasp,
    *, T_world_park: np.ndarray | None = None, support: PerceivedObject | None = None,
    switch_record: dict | None = None, seat: PerceivedReceptacle | None = None,
    part_seat: tuple[PerceivedPart, PartPlace] | None = None,
) -> GroundedMotion:
    """Turn the object's tracked motion into TCP waypoints through a fixed grasp.

    Args:
        grasp: the grasp on ``target`` (it fixes T_obj->ee).
        T_world_park: if given, the path ends by returning the TCP there, out of the camera's way.
        support: the perceived object the action places onto, if any; with the table it
            bounds how low the carried object may go (see ``respect_supports``).
        switch_record: the flow-switch decision record to carry along (computed here when None).
        seat: the receptacle an insertion goes into; a slot's end pose is seated square, flat and
            centred in it (``seating.seat_in_receptacle``).
        part_seat: a kit part (as perceived before the grasp) and where it goes; the end pose is
            seated flat and square there (``part_seating.seat_part``).
    """
    T_wc = obs.T_world_cam
    T_cw = np.linalg.inv(T_wc)
    p0_cam = T_cw @ np.append(target.centroid, 1.0)
    frames = _transport_frames(analysis, p0_cam)
    Ms = analysis.flow.Ts_motion[frames]
    Ms_world = np.array([T_wc @ M @ T_cw for M in Ms])
    Ms_world = _level_small_tilts(Ms_world, target.centroid, cfg.motion.level_tilt_below_deg)
    Ms_world = respect_supports(Ms_world, target.points if seat is None else with_block_bottom(target.points),
                                support)
    if seat is not None and seats(seat):
        Ms_world = seat_in_receptacle(Ms_world, grasp, target.points, seat)
    seat_record = None
    if part_seat is not None:
        Ms_world, seat_record = seat_part(Ms_world, *part_seat)
    Ts_transport = np.array([M @ grasp.T_world_tcp for M in Ms_world])
    record = switch_record or flow_switch_record(analysis.flow, cfg.switch.theta_max_deg, hand_flow=None,
                                                 min_rotation_points=cfg.switch.min_rotation_points)
    motion = frame_path(grasp, Ts_transport, cfg, T_world_park, "object", frames, Ms, record)
    if (opening := release_opening(grasp, seat)) is not None:
        motion = narrow_release(motion, opening)
    return motion if seat_record is None else dataclasses.replace(motion, part_seat=seat_record)


def narrow_release(motion: GroundedMotion, opening_m: float) -> GroundedMotion:
    """``motion`` letting go with the gripper's half-opening ``opening_m`` (metres) until it parks."""
    grip = motion.gripper.copy()
    for k, label in enumerate(motion.labels):
        if label in ("release", "retreat"):
            grip[k] = min(float(grip[k]), opening_m)
    return dataclasses.replace(motion, gripper=grip)


JAW_HALF_TURN = np.diag([-1.0, -1.0, 1.0, 1.0])
"""A half turn about the TCP's approach axis (z): a parallel jaw holds the same there, its fingers swapped."""


def half_turned(motion: GroundedMotion) -> GroundedMotion:
    """``motion`` with the jaws a half turn about their approach axis at every waypoint but the park pose.

    The carried object follows the same path (every waypoint of ``frame_path`` but ``park`` is the
    grasp moved rigidly with the object, or shifted along the world vertical, and both commute with a
    turn about the TCP's z); only the arm's joint path differs: the wrist turns the other way, which
    can keep a carry off the joint limits and branch flips the grasp's own yaw runs into.
    """
    Ts = motion.Ts_world_tcp.copy()
    turn = np.array([label != "park" for label in motion.labels])
    Ts[turn] = Ts[turn] @ JAW_HALF_TURN
    grasp = dataclasses.replace(motion.grasp, T_world_tcp=motion.grasp.T_world_tcp @ JAW_HALF_TURN)
    return dataclasses.replace(motion, grasp=grasp, Ts_world_tcp=Ts)


def frame_path(
    grasp: Grasp, Ts_transport: np.ndarray, cfg: NovaPlanConfig, T_world_park: np.ndarray | None,
    source: str, frames: np.ndarray, Ms_cam: np.ndarray, switch_record: dict,
) -> GroundedMotion:
    """Pre-grasp (back along the approach), grasp, close, transport, release, retreat (up), park."""
    back = np.eye(4)
    back[2, 3] = -cfg.motion.pregrasp_height_m
    pre = grasp.T_world_tcp @ back
    retreat_up = np.eye(4)
    retreat_up[2, 3] = cfg.motion.retreat_height_m
    retreat = retreat_up @ Ts_transport[-1]
    Ts = [pre, grasp.T_world_tcp, grasp.T_world_tcp, *Ts_transport[1:], Ts_transport[-1], retreat]
    labels = ["pregrasp", "grasp", "close", *["transport"] * (len(Ts_transport) - 1), "release", "retreat"]
    grip = [GRIPPER_OPEN, GRIPPER_OPEN, GRIPPER_CLOSED, *[GRIPPER_CLOSED] * (len(Ts_transport) - 1),
            GRIPPER_OPEN, GRIPPER_OPEN]
    if T_world_park is not None:
        Ts.append(T_world_park)
        labels.append("park")
        grip.append(GRIPPER_OPEN)
    return GroundedMotion(
        flow_source=source, grasp=grasp, Ts_world_tcp=np.array(Ts), gripper=np.array(grip),
        labels=tuple(labels), frame_indices=frames.astype(np.int64), Ts_motion_cam=Ms_cam,
        switch_record=switch_record,
    )
