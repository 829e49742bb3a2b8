"""From a hand estimator's per-detection output to the per-frame track hand flow calibrates."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from novaplan_core.backends.protocols import HandFrame
from novaplan_core.errors import CalibrationError
from novaplan_core.perception.hand_flow import HandTrack


def hand_track_from_frames(hands: Sequence[HandFrame], num_frames: int) -> HandTrack:
    """One right hand per frame (the paper's single-right-hand rule).

    When a frame has several right-hand detections the one closest to the previous
    frame's wrist is kept (the first one when there is no previous frame); left hands
    are ignored. Frames without a right hand are invalid.

    Raises:
        CalibrationError: a detection's frame index is outside [0, num_frames), or no
            frame has a right hand.
    """
    if num_frames < 1:
        raise CalibrationError(f"num_frames={num_frames}; a video has at least one frame")
    per_frame: dict[int, list[HandFrame]] = {}
    for h in hands:
        if not 0 <= h.frame_idx < num_frames:
            raise CalibrationError(f"hand detection at frame_idx={h.frame_idx}, outside the video's 0..{num_frames - 1}")
        if h.is_right:
            per_frame.setdefault(int(h.frame_idx), []).append(h)
    if not per_frame:
        raise CalibrationError(f"the hand estimator found no right hand in any of the {num_frames} frames "
                               f"({len(hands)} detections, all left hands or none)")
    joints = np.zeros((num_frames, 21, 3))
    valid = np.zeros(num_frames, dtype=bool)
    vertices: list[np.ndarray | None] = [None] * num_frames
    faces: np.ndarray | None = None
    have_mesh = all(h.vertices is not None and h.faces is not None for hs in per_frame.values() for h in hs)
    prev_wrist: np.ndarray | None = None
    for t in range(num_frames):
        cands = per_frame.get(t)
        if not cands:
            continue
        pick = cands[0] if prev_wrist is None else min(
            cands, key=lambda h: float(np.linalg.norm(np.asarray(h.joints)[0] - prev_wrist)))
        J = np.asarray(pick.joints, dtype=np.float64)
        if J.shape != (21, 3) or not np.all(np.isfinite(J)):
            raise CalibrationError(f"frame {t}: hand joints have shape {J.shape} or are not finite; expected (21, 3)")
        joints[t], valid[t] = J, True
        prev_wrist = J[0]
        if have_mesh:
            vertices[t] = np.asarray(pick.vertices, dtype=np.float64)
            faces = np.asarray(pick.faces, dtype=np.int64)
    if have_mesh and faces is not None:
        return HandTrack(joints=joints, valid=valid, vertices=vertices, faces=faces)
    return HandTrack(joints=joints, valid=valid)
