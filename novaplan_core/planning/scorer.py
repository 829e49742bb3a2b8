"""Geometric rollout scorer: the paper's hierarchical rubric measured on the tracked flow.

Checks, in order, stopping at the first failure:
1. target  - the tracked object moved and no other object did              (else 0.0)
2. physics - no teleport, vanishing object or object appearing from nowhere,
             and a hand touches the object while it is carried             (else 0.1)
3. motion  - the flow heads where the action says, and far enough           (else 0.2)
4. result  - the object ends where intended, and turned only if the action
             asks for a turn (a fast unasked twist breaks the continuity of
             its surface texture between frames)                           (else 0.2)
   A passing rollout scores 0.3 - 1.0 by how close it ends to the intended
   place, scaled toward 0.3 when the hand hid the object for much of the
   transport, and halved when the hand left the view: its flows, and so its
   grounding, rest on less evidence.

It needs no simulator ground truth: only the rollout's pixels (object and skin
colour masks), its calibrated depth and the perceived live scene.
"""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.config import SubtleChecksConfig
from novaplan_core.language import asks_alignment, requested_turn_deg
from novaplan_core.perception.props import perceive_receptacle, receptacle_kind
from novaplan_core.perception.receptacle_map import ReceptacleMap
from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.rollout_checks import (
    CONTACT_RADIUS_M,
    HANDLED_CONTACT_RADIUS_M,
    _check_video,
    appearance_breaks,
    appeared_objects,
    end_skin_area,
    first_frame_shape_error,
    grip_gaps,
    hand_contact_share,
    hand_cut_frames,
    hand_near_frames,
    hand_object_offsets,
    occluded_share,
    rest_drift,
    stack_offset_xy,
    top_face_turn_deg,
    visible_ratios,
    visible_share,
)
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.priors.blocks import BLOCK_SIZE
from novaplan_core.types import Observation, Proposal, Rollout, Score

MIN_OBJECT_MOTION_M = 0.02
"""The tracked object must move at least this far, metres (less for a short correction, below)."""
SHORT_MOTION_SHARE = 0.5
"""A move toward an intended place nearer than 4 cm needs only this share of the distance to it."""
MIN_SHORT_MOTION_M = 0.005
"""However near the intended place, the object must move at least this far, metres."""
OTHER_OBJECT_NEW_AREA = 0.3
"""Another object's final mask having this fraction of its initial area in new places means it moved."""
TELEPORT_STEP_M = 0.06
"""An object step larger than this between adjacent frames is a teleport, metres."""
TELEPORT_IMAGE_STEP_M = 0.03
"""A teleport's jump must also move the mask centroid at least this far in the image, metres at the
object's depth (an 8 cm jump shows >= 4.5 cm even along the camera's pitched view)."""
MIN_AREA_RATIO = 0.35
"""Final/initial mask area below this (or above its inverse) means it vanished or grew from nowhere."""
DIRECTION_COS_MIN = 0.7
"""The flow's displacement must point within ~45 degrees of the intended one."""
RESULT_TOLERANCE_M = 0.03
"""Final-position error at which the result score reaches its floor (0.3), metres."""

HAND_CUT_MAX_FRAMES = 2
"""A hand entering or leaving the view is cut by the image border for at most this many consecutive
frames (measured: one or two at 16 fps); cut for longer (a hand pushed out of view: 3-8), it left
the view during the action."""
HAND_OUT_FACTOR = 0.5
"""Result-score factor when the hand leaves the view: its flow misses those frames. The rollout stays
usable (the object flow and the rest of the hand flow remain) but ranks below rollouts that keep the
hand in view."""
PATH_MIN_VISIBLE = 0.25
"""Without a valid flow, frames where the object shows less than this share of its frame-0 area stay
off its path (their mask centroids are mostly silhouette, where depth is least reliable)."""
PATH_ERODE_PX = 2
"""Without a valid flow, per-frame centroids use the object mask shrunk by this many pixels: the
flying-pixel smear of generated depth reaches about two pixels from a silhouette."""
TRANSPORT_MIN_M = 0.015
"""A frame is part of the transport when the object is this far from both its start and its end
position, metres: it is off its support and must be held."""
MIN_CONTACT_SHARE = 0.6
"""The hand must touch the carried object in at least this share of the transport frames. Measured:
clean carries 1.0, a hand floating 6 cm above its object <= 0.31."""

TURN_SEEN_DEG = 70.0
"""A net yaw of the object flow at least this large counts as a turn, degrees: most of a quarter turn
made slowly enough for the flow to follow (fast ones break the texture continuity instead). Measured:
the flow of clean carries drifts up to 46 degrees."""

VISIBILITY_FULL = 0.7
"""Median visible share (see ``visible_share``) over the transport at which the result score is not
reduced. Measured at 320x240 over 40 layouts: clean carries >= 0.76."""
VISIBILITY_FLOOR = 0.4
"""Median visible share at or below which the result score drops to its floor (0.3). Measured: a hand
covering the object's camera-facing side leaves <= 0.39."""






RECEPTACLE_SURFACE_HEIGHT = 0.7
"""A block resting in a container or slot shows its visible surface this many block heights above the
floor (the walls hide its lower part; on a block or the table it is about half)."""


def intended_destination(proposal: Proposal, scene: dict[str, PerceivedObject],
                         obs: Observation | None = None, receptacles: ReceptacleMap | None = None,
                         ) -> np.ndarray | None:
    """Where the tracked object's visible-surface centroid should end up (world), if a target is named.

    On a block: one block height above the target's visible surface. Into a container or a
    slot (``obs`` needed to see it): over the opening's centre, resting on its floor; with
    ``receptacles``, its remembered pose while a block covers it (``ReceptacleMap.see``).
    """
    if proposal.target_object is None:
        return None
    if receptacle_kind(proposal.target_object) is not None:
        if obs is None:
            return None
        rec = (receptacles.see(obs, proposal.target_object, scene) if receptacles is not None
               else perceive_receptacle(obs, proposal.target_object))
        if rec is None:
            return None
        return rec.centre + np.array([0.0, 0.0, RECEPTACLE_SURFACE_HEIGHT * BLOCK_SIZE])
    tgt = scene.get(colour_of(proposal.target_object))
    if tgt is None:
        return None
    return tgt.centroid + np.array([0.0, 0.0, BLOCK_SIZE])


def transport_frames(path: np.ndarray) -> np.ndarray:
    """Indices of the frames where the object is away from both its start and its end position.

    Args:
        path: (T, 3) object position per frame, metres, NaN where unknown.
    """
    known = np.isfinite(path).all(axis=1)
    idx = np.flatnonzero(known)
    if len(idx) < 2:
        return np.zeros(0, dtype=int)
    start, end = path[idx[0]], path[idx[-1]]
    with np.errstate(invalid="ignore"):
        away = known & (np.linalg.norm(path - start, axis=1) > TRANSPORT_MIN_M) \
            & (np.linalg.norm(path - end, axis=1) > TRANSPORT_MIN_M)
    return np.flatnonzero(away)




















def _flow_yaw_deg(Ts_motion: np.ndarray, T_world_cam: np.ndarray) -> float:
    """Net turn of the fitted object motion about the world vertical, degrees."""
    R_wc = T_world_cam[:3, :3]
    R = R_wc @ Ts_motion[-1][:3, :3] @ R_wc.T
    return float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def _mask_centre(mask: np.ndarray) -> np.ndarray | None:
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()]) if len(u) else None


def _final_position(analysis: RolloutAnalysis, path_all: np.ndarray, flow_valid: bool, dest: np.ndarray,
                    T_world_cam: np.ndarray, K) -> np.ndarray | None:
    """The object's final visible-surface centroid (world), or a stand-in where a depth hole covers it.

    With a valid flow the tracked motion's end stands in. Without, the final mask centroid's
    viewing ray at the intended place's depth: only the error across the view is measured then.
    """
    last = len(path_all) - 1
    p = analysis.object_surface_centroid(last, T_world_cam, K)
    if p is not None:
        return p
    if flow_valid:
        return path_all[last]
    c_end = _mask_centre(analysis.masks[last])
    if c_end is None:
        return None
    z = (np.linalg.inv(T_world_cam) @ np.append(dest, 1.0))[2]
    ray = np.array([(c_end[0] - K.cx) / K.fx, (c_end[1] - K.cy) / K.fy, 1.0])
    return (T_world_cam @ np.append(z * ray, 1.0))[:3]


LIFTED_M = 0.02
"""An object whose path rises this far above its start is lifted: held by fingers that touch it, metres."""
HAND_SLIP_EDGE_FRAMES = 2
"""Carry frames at either end that the hand-slip check does not judge (lift-off and landing)."""
HAND_SLIP_MAX_FRAMES = 6
"""A hand away from its grip on the held object for more carry frames than this (or not in one run) is not
passing through it: a turn of the object swings the offset for the rest of the carry."""
GRIP_GAP_QUANTILE = 0.25
"""The grip gap of a carry is this quantile of its frames' gaps: some frames of a real grip show the skin
at the object even where the others see the fingers from a side."""
HELD_MIN_VISIBLE = 0.6
"""The hand-slip and grip-gap checks judge carry frames where the object shows at least this share of its
unoccluded area (measured: clean carries about 0.9, a hand covering the object's camera side <= 0.4)."""
GRIP_MIN_FRAMES = 3
"""Fewer such frames than this and the grip gap is not judged."""
FLAT_START_DEG = 10.0
"""A block whose first-frame top face is within this of level started flat, degrees (the tilt check
judges only those: one that started tipped may be set down flat)."""


def _subtle_physics(rollout: Rollout, analysis: RolloutAnalysis, obs: Observation, carry: np.ndarray,
                    filled: np.ndarray, px_per_m: float, checks: SubtleChecksConfig, details: dict) -> str | None:
    """The physics of the subtle failures: a bent object surface, an object drifting on its own, and (a
    carried block) a hand passing into it or closing short of it. Returns the failure, or None.

    Reads the calibrated depth of frame 0 against the live sensor depth, the per-frame visible-surface
    centroids with the frames where skin is near the object, and per carry frame the hand's skin points
    and the object's (``perception.rollout_checks``). Writes what it measured into ``details``.
    """
    T_wc, K, n = obs.T_world_cam, obs.intrinsics, len(rollout.frames)
    shape = first_frame_shape_error(analysis.depth_metric[0], obs.depth, analysis.masks[0])
    near = hand_near_frames(rollout.frames, analysis.masks, px_per_m)
    cents = [analysis.object_surface_centroid(t, T_wc, K, erode_px=1) for t in range(n)]
    drift, rest_n = rest_drift(cents, near)
    details.update(shape_error_m=None if shape is None else round(shape, 4), rest_drift_m=round(drift, 4),
                   rest_frames=rest_n)
    if shape is not None and shape > checks.shape_error_max_m:
        return (f"physics: the object's surface is bent in the generated depth ({shape * 1000:.1f} mm from "
                f"the live view's shape; at most {checks.shape_error_max_m * 1000:.1f})")
    if drift > checks.rest_drift_max_m:
        return (f"physics: the object slides {drift * 100:.1f} cm with no hand at it (over the last {rest_n} "
                f"frames; at most {checks.rest_drift_max_m * 100:.1f})")
    if "block" not in rollout.proposal.track_object.lower() or len(carry) == 0:
        return None
    # Where the hand hides much of the object, neither where the object is nor whether fingers touch it is
    # seen well (and the visibility factor already ranks such a rollout down): the grip is judged on the
    # rest. The carry's first and last frames are left out: lifting off and landing, the hand's visible
    # part changes.
    areas = analysis.masks.reshape(n, -1).sum(axis=1)
    seen_well = carry[visible_ratios(areas, filled, carry, T_wc) >= HELD_MIN_VISIBLE]
    judged = seen_well[HAND_SLIP_EDGE_FRAMES:len(seen_well) - HAND_SLIP_EDGE_FRAMES]
    offs = hand_object_offsets(rollout.frames, analysis.depth_metric, analysis.masks, judged, K, T_wc)
    seen = np.isfinite(offs).all(axis=1)
    if seen.sum() >= GRIP_MIN_FRAMES:
        dev = np.linalg.norm(offs[seen] - np.median(offs[seen], axis=0), axis=1)
        off = dev > checks.hand_slip_m
        slips = int(off.sum())
        details.update(hand_slip_m=round(float(dev.max()), 4), hand_slip_frames=slips)
        # Passing through is a few frames away from the grip and back, the carry going on either side; a
        # turn of the held object (asked or not) swings the offset round for the rest of the carry instead.
        run = np.flatnonzero(off)
        transient = slips > 0 and run[-1] - run[0] + 1 == slips and slips <= HAND_SLIP_MAX_FRAMES \
            and run[0] > 0 and run[-1] < len(dev) - 1
        if checks.hand_slip_frames <= slips and transient:
            return (f"physics: the hand passes into the object (its grip moves {dev.max() * 100:.1f} cm on the "
                    f"object for {slips} carry frames)")
    if float(np.max(filled[:, 2]) - filled[0, 2]) >= LIFTED_M and len(seen_well) >= GRIP_MIN_FRAMES:
        gaps = grip_gaps(rollout.frames, analysis.depth_metric, analysis.masks, seen_well, K)
        gaps = gaps[np.isfinite(gaps)]
        if len(gaps):
            gap = float(np.quantile(gaps, GRIP_GAP_QUANTILE))
            details["grip_gap_m"] = round(gap, 4)
            if gap > checks.grip_gap_max_m:
                return (f"physics: the lifted object floats: the fingers stay {gap * 100:.1f} cm from it "
                        f"(at most {checks.grip_gap_max_m * 100:.1f})")
    return None


def _subtle_result(rollout: Rollout, analysis: RolloutAnalysis, obs: Observation, err_xy: float | None,
                   px_per_m: float, checks: SubtleChecksConfig, details: dict) -> str | None:
    """The end pose of the subtle failures: hidden by the hand, a block a little off its block, tilted."""
    end_skin = end_skin_area(rollout.frames[-1], analysis.masks[-1], px_per_m)
    details["end_skin_m2"] = round(end_skin, 6)
    if end_skin >= checks.end_skin_max_m2:
        return f"result: the hand still covers the object in the last frame ({end_skin * 1e4:.0f} cm^2): its end pose is not seen"
    if err_xy is not None and err_xy > checks.stack_tolerance_m:
        return (f"result: ends {err_xy * 100:.1f} cm off the block it is set on (at most "
                f"{checks.stack_tolerance_m * 100:.1f})")
    if "block" in rollout.proposal.track_object.lower():
        tilt, start = top_face_turn_deg(analysis.depth_metric, analysis.masks, obs.intrinsics, obs.T_world_cam)
        details.update(top_tilt_deg=None if tilt is None else round(tilt, 1),
                       start_tilt_deg=None if start is None else round(start, 1))
        # a block that starts tipped may rightly be set down flat: only one that started flat is judged
        if tilt is not None and start is not None and start <= FLAT_START_DEG and tilt > checks.tilt_max_deg:
            return f"result: the block ends tilted {tilt:.0f} deg (resting on an edge; at most {checks.tilt_max_deg:.0f})"
    return None


def _visibility_factor(share: float) -> float:
    return float(np.clip((share - VISIBILITY_FLOOR) / (VISIBILITY_FULL - VISIBILITY_FLOOR), 0.0, 1.0))


def score_rollout(
    rollout: Rollout, analysis: RolloutAnalysis | None, obs: Observation, scene: dict[str, PerceivedObject],
    error: str | None = None, receptacles: ReceptacleMap | None = None, checks: SubtleChecksConfig | None = None,
) -> Score:
    """Score one rollout; ``analysis`` is None when grounding failed with ``error``.

    ``receptacles``: the episode's remembered receptacle poses, for the intended place while a block
    covers the receptacle (``intended_destination``); None reads the live view only. ``checks``: the
    thresholds of the subtle-failure checks (default ``SubtleChecksConfig()``).
    """
    checks = checks or SubtleChecksConfig()
    rid = rollout.rollout_id
    if analysis is None:
        return Score(rid, 0.1, False, f"physics: could not be grounded ({error})", "physics")
    _check_video(rollout.frames, analysis.masks)
    flow = analysis.flow
    T_wc = obs.T_world_cam
    K = obs.intrinsics
    n = len(rollout.frames)
    tracked_colour = colour_of(rollout.proposal.track_object)
    p0 = analysis.object_surface_centroid(0, T_wc, K)
    if p0 is None and analysis.masks[0].any() and tracked_colour in scene:
        # A hole in the generated depth over the object: the first frame is the live view, whose
        # sensor depth gave the perceived object.
        p0 = scene[tracked_colour].centroid
    if p0 is None:
        return Score(rid, 0.0, False, "target: tracked object not visible in the first frame", "target")
    # The object's path: frame-0 centroid carried by the fitted motion (camera frame -> world).
    # Where point tracking broke (fast turns, occlusion) the per-frame mask centroids stand
    # in: losing track is the tracker's failure, not the video's physics.
    areas = analysis.masks.reshape(n, -1).sum(axis=1)
    a0, a1 = int(areas[0]), int(areas[-1])
    if flow.valid:
        p0_cam = np.linalg.inv(T_wc) @ np.append(p0, 1.0)
        path_all = np.array([(T_wc @ (T @ p0_cam))[:3] for T in flow.Ts_motion])
        path_source = "object flow"
    else:
        # Generated depth smears across silhouettes, and the few pixels of a mostly hidden
        # object are mostly silhouette: measure on the mask's core, where there is one.
        seen = [analysis.object_surface_centroid(t, T_wc, K, erode_px=PATH_ERODE_PX)
                if areas[t] >= PATH_MIN_VISIBLE * a0 else None for t in range(n)]
        seen[0] = p0
        path_all = np.array([np.full(3, np.nan) if c is None else c for c in seen])
        path_source = "mask centroids"
    known = np.flatnonzero(np.isfinite(path_all).all(axis=1))
    path = path_all[known]
    if len(path) == 0:  # a learned segmenter's masks may give no point of the object a position in any frame
        return Score(rid, 0.0, False, f"target: the {tracked_colour} block has no measured position in any frame "
                     f"({path_source})", "target")
    moved = float(np.linalg.norm(path[-1] - path[0]))
    # How far the object went, not only where it ended: a pour sets the can back, and re-seating a
    # wedged block lifts it and sets it down a centimetre away (the result checks judge the end).
    finite = path[np.all(np.isfinite(path), axis=1)]
    if len(finite):
        moved = max(moved, float(np.linalg.norm(finite - path[0], axis=1).max()))
    # where the tracked object stood in the first frame, what was behind it comes into view when it moves
    uncovered = cv2.dilate(analysis.masks[0].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    for colour in scene:
        if colour == tracked_colour:
            continue
        m0 = colour_mask(rollout.frames[0], colour)
        m1 = colour_mask(rollout.frames[-1], colour)
        # Occlusion only removes pixels; an object that moved shows up where it was not (and was not hidden).
        grown = cv2.dilate(m0.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        appeared = (m1 & ~grown & ~uncovered).sum() / max(1, m0.sum())
        if appeared > OTHER_OBJECT_NEW_AREA:
            return Score(rid, 0.0, False, f"target: the {colour} block moved instead", "target")
    dest = intended_destination(rollout.proposal, scene, obs, receptacles)
    # a short correction (a push of a block resting 2 cm off its place) needs only part of its length
    need = MIN_OBJECT_MOTION_M if dest is None else min(
        MIN_OBJECT_MOTION_M, max(MIN_SHORT_MOTION_M, SHORT_MOTION_SHARE * float(np.linalg.norm((dest - p0)[:2]))))
    if moved < need:
        return Score(rid, 0.0, False, f"target: the {tracked_colour} block did not move ({moved * 100:.1f} cm; "
                     f"needs {need * 100:.1f} cm)", "target")
    d0 = analysis.depth_metric[0][analysis.masks[0]]
    d0 = d0[np.isfinite(d0) & (d0 > 0)]
    px_per_m = K.fx / (float(np.median(d0)) if len(d0) else float(np.linalg.norm(p0 - T_wc[:3, 3])))
    # Per-frame steps; across frames where the object was hidden, the mean step per frame. A
    # jump must show in the image too: on a partly hidden object the hand's depth bleeds in.
    steps = np.zeros(1)
    if len(known) > 1:
        gaps = np.diff(known)
        centres = np.array([_mask_centre(analysis.masks[t]) for t in known])
        image_steps = np.linalg.norm(np.diff(centres, axis=0), axis=1) / px_per_m / gaps
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1) / gaps
        steps = np.where(image_steps > TELEPORT_IMAGE_STEP_M, steps, np.minimum(steps, image_steps))
    # Areas compared at one scale (apparent area ~ 1 / depth^2: a block carried toward the camera is
    # not growing), and growth discounted by the share of the first outline a nearer surface hides (a
    # block lifted out over a drawer wall is uncovered, not created). Shrinking is judged as before.
    d1 = analysis.depth_metric[-1][analysis.masks[-1]]
    d1 = d1[np.isfinite(d1) & (d1 > 0)]
    scale = (float(np.median(d1)) / float(np.median(d0))) ** 2 if len(d0) and len(d1) else 1.0
    ratio = a1 * scale / max(a0, 1)
    hidden = occluded_share(analysis.masks[0], analysis.depth_metric[0])
    ratio = min(ratio, max(MIN_AREA_RATIO, ratio * max(1.0 - hidden, 0.2)))
    if steps.max() > TELEPORT_STEP_M:
        return Score(rid, 0.1, False, f"physics: object jumps {steps.max() * 100:.1f} cm in one frame", "physics")
    if ratio < MIN_AREA_RATIO or ratio > 1 / MIN_AREA_RATIO:
        return Score(rid, 0.1, False, f"physics: object area changes x{ratio:.2f}", "physics")
    filled = np.stack([np.interp(np.arange(n), known, path[:, k]) for k in range(3)], axis=1)
    carry = transport_frames(filled)
    radius = HANDLED_CONTACT_RADIUS_M if "handle" in rollout.proposal.action.lower() else CONTACT_RADIUS_M
    contact, judged = hand_contact_share(rollout.frames, analysis.masks, carry, px_per_m, radius)
    visible = visible_share(areas, filled, carry, T_wc)
    details = {"moved_m": moved, "max_step_m": float(steps.max()), "path_source": path_source,
               "flow_valid": flow.valid, "transport_frames": len(carry), "hand_contact_share": round(contact, 3),
               "visible_share": round(visible, 3)}
    appeared = appeared_objects(rollout.frames[0], rollout.frames[-1], analysis.masks[-1], px_per_m,
                                tracked_first=analysis.masks[0])
    if appeared:
        return Score(rid, 0.1, False, f"physics: an object appears that was not in the scene "
                     f"({max(appeared) * 1e4:.0f} cm^2)", "physics", details)
    if judged and contact < MIN_CONTACT_SHARE:
        return Score(rid, 0.1, False, f"physics: the object moves with no hand touching it "
                     f"(contact in {contact * 100:.0f}% of {judged} transport frames)", "physics", details)
    subtle = _subtle_physics(rollout, analysis, obs, carry, filled, px_per_m, checks, details)
    if subtle is not None:
        return Score(rid, 0.1, False, subtle, "physics", details)
    if dest is None:
        return Score(rid, 0.3, True, "result: moved, but no target to check against", None, details)
    want = dest - p0
    got = path[-1] - p0
    cos = float(want[:2] @ got[:2] / max(1e-9, np.linalg.norm(want[:2]) * np.linalg.norm(got[:2])))
    progress = float(got[:2] @ want[:2] / max(1e-9, want[:2] @ want[:2]))
    details.update(direction_cos=cos, progress=progress)
    # A heading is not defined for a move shorter than the result's own tolerance (re-seating a block
    # wedged on its slot's rim): then only where the object ends counts.
    headed = float(np.linalg.norm(want[:2])) >= RESULT_TOLERANCE_M
    if headed and cos < DIRECTION_COS_MIN:
        return Score(rid, 0.2, False, f"motion: heads {np.degrees(np.arccos(np.clip(cos, -1, 1))):.0f} deg off the target", "motion", details)
    if headed and progress < 0.75:
        return Score(rid, 0.2, False, f"motion: incomplete ({progress * 100:.0f}% of the way)", "motion", details)
    p_final = _final_position(analysis, path_all, flow.valid, dest, T_wc, K)
    if p_final is None:
        return Score(rid, 0.2, False, "result: object not visible in the final frame", "result", details)
    err = float(np.linalg.norm(p_final - dest))
    details["final_error_m"] = err
    if err > RESULT_TOLERANCE_M:
        return Score(rid, 0.2, False, f"result: ends {err * 100:.1f} cm from the intended place", "result", details)
    target = rollout.proposal.target_object or ""
    on_block = receptacle_kind(target) is None and "block" in target.lower()
    err_xy = None
    if on_block:  # the block and the one it stands on, in the last frame
        err_xy = stack_offset_xy(analysis.depth_metric[-1], analysis.masks[-1],
                                 colour_mask(rollout.frames[-1], colour_of(target)), K, T_wc, BLOCK_SIZE)
        details["stack_offset_m"] = None if err_xy is None else round(err_xy, 4)
    subtle = _subtle_result(rollout, analysis, obs, err_xy, px_per_m, checks, details)
    if subtle is not None:
        return Score(rid, 0.2, False, subtle, "result", details)
    asked = requested_turn_deg(rollout.proposal.action)
    breaks = appearance_breaks(rollout.frames, analysis.masks, carry, px_per_m)
    yaw = _flow_yaw_deg(flow.Ts_motion, T_wc) if flow.valid else 0.0
    turned = bool(breaks) or abs(yaw) >= TURN_SEEN_DEG
    details.update(requested_turn_deg=asked, texture_breaks=breaks, flow_yaw_deg=round(yaw, 1))
    if turned and not asked and not asks_alignment(rollout.proposal.action):
        where = f"texture breaks at frame {breaks[0][0]}" if breaks else f"flow turns {yaw:.0f} deg"
        return Score(rid, 0.2, False, f"result: the object turns although no turn was asked ({where})", "result", details)
    if asked and not turned:
        return Score(rid, 0.2, False, f"result: the requested {asked:.0f}-degree turn is not seen", "result", details)
    placement = 1.0 - err / RESULT_TOLERANCE_M
    seen_factor = _visibility_factor(visible)
    cut = hand_cut_frames(rollout.frames)
    hand_factor = HAND_OUT_FACTOR if cut > HAND_CUT_MAX_FRAMES else 1.0
    details.update(visibility_factor=round(seen_factor, 3), hand_cut_frames=cut)
    score = 0.3 + 0.7 * placement * seen_factor * hand_factor
    reason = f"result: placed {err * 100:.1f} cm from the intended place"
    if seen_factor < 1.0:
        reason += f"; the object is hidden during the transport ({visible * 100:.0f}% visible)"
    if hand_factor < 1.0:
        reason += f"; the hand leaves the view for {cut} frames"
    return Score(rid, round(score, 3), True, reason, None, details)
