"""Geometric rollout scorer: the paper's hierarchical rubric measured on the tracked flow.

Checks, in order, stopping at the first failure:
1. target  - the tracked object moved and no other object did      (else 0.0)
2. physics - no teleport, vanishing or appearing object, valid flow (else <= 0.1)
3. motion  - the flow heads where the action says, and far enough   (else <= 0.2)
4. result  - the final state matches the intended outcome          (0.3 - 1.0)

It needs no simulator ground truth: only the rollout's pixels, its calibrated
depth and the perceived live scene.
"""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.types import Observation, Proposal, Rollout, Score

MIN_OBJECT_MOTION_M = 0.02
"""The tracked object must move at least this far, metres."""
OTHER_OBJECT_NEW_AREA = 0.3
"""Another object's final mask having this fraction of its initial area in new places means it moved."""
TELEPORT_STEP_M = 0.06
"""An object step larger than this between adjacent frames is a teleport, metres."""
MIN_AREA_RATIO = 0.35
"""Final/initial mask area below this (or above its inverse) means it vanished or grew from nowhere."""
DIRECTION_COS_MIN = 0.7
"""The flow's displacement must point within ~45 degrees of the intended one."""
RESULT_TOLERANCE_M = 0.03
"""Final-position error at which the result score reaches its floor (0.3), metres."""


def intended_destination(proposal: Proposal, scene: dict[str, PerceivedObject]) -> np.ndarray | None:
    """Where the tracked object's visible-surface centroid should end up (world), if a target is named."""
    if proposal.target_object is None:
        return None
    tgt = scene.get(colour_of(proposal.target_object))
    if tgt is None:
        return None
    return tgt.centroid + np.array([0.0, 0.0, BLOCK_SIZE])


def score_rollout(
    rollout: Rollout, analysis: RolloutAnalysis | None, obs: Observation, scene: dict[str, PerceivedObject],
    error: str | None = None,
) -> Score:
    """Score one rollout; ``analysis`` is None when grounding failed with ``error``."""
    rid = rollout.rollout_id
    if analysis is None:
        return Score(rid, 0.1, False, f"physics: could not be grounded ({error})", "physics")
    flow = analysis.flow
    T_wc = obs.T_world_cam
    p0 = analysis.object_surface_centroid(0, T_wc, obs.intrinsics)
    if p0 is None:
        return Score(rid, 0.0, False, "target: tracked object not visible in the first frame", "target")
    # The object's path: frame-0 centroid carried by the fitted motion (camera frame -> world).
    # Where point tracking broke (fast turns, occlusion) the per-frame mask centroids stand
    # in: losing track is the tracker's failure, not the video's physics.
    if flow.valid:
        p0_cam = np.linalg.inv(T_wc) @ np.append(p0, 1.0)
        path = np.array([(T_wc @ (T @ p0_cam))[:3] for T in flow.Ts_motion])
        path_source = "object flow"
    else:
        seen = [analysis.object_surface_centroid(t, T_wc, obs.intrinsics) for t in range(len(rollout.frames))]
        path = np.array([c for c in seen if c is not None])
        path_source = "mask centroids"
    moved = float(np.linalg.norm(path[-1] - path[0]))
    tracked_colour = colour_of(rollout.proposal.track_object)
    for colour in scene:
        if colour == tracked_colour:
            continue
        m0 = colour_mask(rollout.frames[0], colour)
        m1 = colour_mask(rollout.frames[-1], colour)
        # Occlusion only removes pixels; an object that moved shows up where it was not.
        grown = cv2.dilate(m0.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        appeared = (m1 & ~grown).sum() / max(1, m0.sum())
        if appeared > OTHER_OBJECT_NEW_AREA:
            return Score(rid, 0.0, False, f"target: the {colour} block moved instead", "target")
    if moved < MIN_OBJECT_MOTION_M:
        return Score(rid, 0.0, False, f"target: the {tracked_colour} block did not move ({moved * 100:.1f} cm)", "target")
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    a0, a1 = analysis.masks[0].sum(), analysis.masks[-1].sum()
    ratio = a1 / max(a0, 1)
    if steps.max() > TELEPORT_STEP_M:
        return Score(rid, 0.1, False, f"physics: object jumps {steps.max() * 100:.1f} cm in one frame", "physics")
    if ratio < MIN_AREA_RATIO or ratio > 1 / MIN_AREA_RATIO:
        return Score(rid, 0.1, False, f"physics: object area changes x{ratio:.2f}", "physics")
    dest = intended_destination(rollout.proposal, scene)
    details = {"moved_m": moved, "max_step_m": float(steps.max()), "path_source": path_source,
               "flow_valid": flow.valid}
    if dest is None:
        return Score(rid, 0.3, True, "result: moved, but no target to check against", None, details)
    want = dest - p0
    got = path[-1] - p0
    cos = float(want[:2] @ got[:2] / max(1e-9, np.linalg.norm(want[:2]) * np.linalg.norm(got[:2])))
    progress = float(got[:2] @ want[:2] / max(1e-9, want[:2] @ want[:2]))
    details.update(direction_cos=cos, progress=progress)
    if cos < DIRECTION_COS_MIN:
        return Score(rid, 0.2, False, f"motion: heads {np.degrees(np.arccos(np.clip(cos, -1, 1))):.0f} deg off the target", "motion", details)
    if progress < 0.75:
        return Score(rid, 0.2, False, f"motion: incomplete ({progress * 100:.0f}% of the way)", "motion", details)
    p_final = analysis.object_surface_centroid(len(rollout.frames) - 1, T_wc, obs.intrinsics)
    if p_final is None:
        return Score(rid, 0.2, False, "result: object not visible in the final frame", "result", details)
    err = float(np.linalg.norm(p_final - dest))
    details["final_error_m"] = err
    if err > RESULT_TOLERANCE_M:
        return Score(rid, 0.2, False, f"result: ends {err * 100:.1f} cm from the intended place", "result", details)
    score = 0.3 + 0.7 * (1.0 - err / RESULT_TOLERANCE_M)
    return Score(rid, round(score, 3), True, f"result: placed {err * 100:.1f} cm from the intended place", None, details)
