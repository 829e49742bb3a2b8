"""Per-step artifacts a recording needs that the rest of the run directory does not keep.

The closed loop writes images, trajectories and NovaPlan's execution outputs; a
recording (``app.recording``) also wants the start observation's metric depth and
camera, the object tracks of the executed rollout, every grasp candidate and the
calibrated hand mesh. These two writers put them next to the other artifacts::

    step_NNN/observation.npz   write_observation(): depth, intrinsics, T_world_cam, q, gripper, time
    step_NNN/grounding.npz     write_grounding():   tracks, grasp candidates, hand mesh and poses

``observation_record`` / ``grounding_record`` build the same frozen values from live
objects (the live rerun stream uses them), and ``read_observation`` /
``read_grounding`` give them back from disk (None when a run predates them).
Frames: camera arrays are in the OpenCV camera frame, world arrays in the robot
base frame; metres and radians throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from novaplan_core.atomic import atomic_save_npz, load_npz
from novaplan_core.errors import NovaPlanError

if TYPE_CHECKING:
    from novaplan_core.perception.hand_flow import HandFlowResult, HandTrack
    from novaplan_core.perception.rollout_analysis import RolloutAnalysis
    from novaplan_core.planning.grasp_choice import GraspChoice
    from novaplan_core.types import Observation

OBSERVATION_FILE = "observation.npz"
"""Start observation of a step (the RGB is ``start.png``)."""
GROUNDING_FILE = "grounding.npz"
"""What the executed grounding saw and chose (the last grounding of the step wins)."""


@dataclass(frozen=True)
class ObservationRecord:
    """The metric part of a step's start observation."""

    depth: np.ndarray
    """(H, W) float32 metres along the optical axis; 0 where invalid."""
    K: np.ndarray
    """(3, 3) float64 pinhole matrix, pixels."""
    width: int
    height: int
    T_world_cam: np.ndarray
    """(4, 4) OpenCV camera frame to world."""
    q: np.ndarray
    """(7,) arm joint angles, rad."""
    gripper: float
    """Gripper half-opening, metres."""
    time_s: float
    """Simulation time of capture, s."""


@dataclass(frozen=True)
class GroundingRecord:
    """Tracks, grasp candidates and hand of the rollout a step executed."""

    tracks_uv: np.ndarray
    """(T, N, 2) float32 pixel positions of the object tracks (u right, v down)."""
    tracks_visible: np.ndarray
    """(T, N) bool."""
    track_points_cam: np.ndarray
    """(T, N, 3) float32 lifted track points, camera frame, metres; NaN where unknown."""
    grasp_Ts_world_tcp: np.ndarray
    """(G, 4, 4) candidate TCP poses, world frame (G may be 0)."""
    grasp_widths_m: np.ndarray
    """(G,) metres."""
    grasp_confidence: np.ndarray
    """(G,) proposer confidence in [0, 1]."""
    grasp_removed_by: tuple[str, ...]
    """(G,) the filter that dropped each candidate, "" where it was kept."""
    chosen_T_world_tcp: np.ndarray
    """(4, 4) the grasp the step uses."""
    chosen_width_m: float
    grasp_method: str
    """"hand_guided", "proposer" or "top_down_fallback"."""
    hand_frames: np.ndarray
    """(K,) int rollout frames with a calibrated hand (K = 0 without hand flow)."""
    hand_vertices_cam: np.ndarray
    """(K, V, 3) float32 calibrated hand mesh vertices, camera frame, metres."""
    hand_faces: np.ndarray
    """(F, 3) int32 triangle indices into the vertices."""
    Ts_cam_hand: np.ndarray
    """(K, 4, 4) palm frame on ``hand_frames``, camera frame."""


_R = TypeVar("_R", ObservationRecord, GroundingRecord)


def _save(path: Path, record: ObservationRecord | GroundingRecord) -> Path:
    """Write a record's fields to ``path`` atomically: a reader never sees a half-written file."""
    arrays: dict[str, Any] = {f.name: np.asarray(getattr(record, f.name)) for f in fields(record)}
    return atomic_save_npz(path, **arrays)


def _load(path: Path, cls: type[_R]) -> _R | None:
    """The record saved at ``path`` (scalars back to Python, string arrays to tuples), or None.

    Raises:
        TornArtifact: the file is truncated or corrupt (a reader reports it and goes on).
    """
    if not path.is_file():
        return None
    values: dict[str, Any] = {}
    z = load_npz(path)
    missing = [f.name for f in fields(cls) if f.name not in z]
    if missing:
        raise NovaPlanError(f"{path} lacks {missing}; was it written by another version? Has: {sorted(z)}")
    for f in fields(cls):
        a = z[f.name]
        if a.ndim == 0:
            values[f.name] = a.item()
        elif a.dtype.kind == "U":
            values[f.name] = tuple(str(s) for s in a)
        else:
            values[f.name] = a
    return cls(**values)


def observation_record(obs: Observation) -> ObservationRecord:
    """The metric part of an observation, as a recording keeps it."""
    K = obs.intrinsics
    return ObservationRecord(
        depth=np.asarray(obs.depth, np.float32), K=K.K, width=int(K.width), height=int(K.height),
        T_world_cam=np.asarray(obs.T_world_cam, np.float64), q=np.asarray(obs.q, np.float64),
        gripper=float(obs.gripper), time_s=float(obs.time_s),
    )


def calibrated_hand_mesh(
    hand: HandFlowResult | None, track: HandTrack | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The calibrated ("cyan") hand of every frame that has one, camera frame.

    Returns:
        (frames (K,) int64, vertices (K, V, 3) float32 metres, faces (F, 3) int32,
        Ts_cam_hand (K, 4, 4)); K = 0 without a calibrated hand.
    """
    from novaplan_core.perception.hand_flow import hand_mesh, scaled_vertices

    empty = (np.zeros(0, np.int64), np.zeros((0, 0, 3), np.float32), np.zeros((0, 3), np.int32),
             np.zeros((0, 4, 4)))
    if hand is None or track is None or not np.isfinite(hand.s_start):
        return empty
    frames = [t for t in range(len(track)) if track.valid[t] and np.all(np.isfinite(hand.Ts_cam_hand[t]))]
    if not frames:
        return empty
    verts = [scaled_vertices(hand, track, t, "calibrated") for t in frames]
    counts = sorted({len(v) for v in verts})
    if len(counts) != 1:  # one face list serves every frame only if the topology stays
        raise NovaPlanError(f"hand mesh vertex counts differ between frames: {counts}; expected one topology")
    faces = hand_mesh(track, frames[0])[1]
    return (np.asarray(frames, np.int64), np.stack(verts).astype(np.float32), np.asarray(faces, np.int32),
            np.asarray(hand.Ts_cam_hand[frames], np.float64))


def grounding_record(
    analysis: RolloutAnalysis, choice: GraspChoice,
    hand: HandFlowResult | None = None, hand_track: HandTrack | None = None,
) -> GroundingRecord:
    """What a recording keeps of one grounding.

    Args:
        analysis: the re-imagined rollout's analysis (its object tracks).
        choice: the grasp choice (every candidate and what filtered it).
        hand: calibrated hand flow, when the step computed one.
        hand_track: the hand estimate ``hand`` was calibrated from (its mesh).
    """
    flow = analysis.flow
    cands, sel = choice.candidates, choice.selection
    G = len(cands) if cands is not None else 0
    removed = ("",) * G if sel is None else tuple(r or "" for r in sel.removed_by)
    frames, verts, faces, Ts_cam_hand = calibrated_hand_mesh(hand, hand_track)
    return GroundingRecord(
        tracks_uv=np.asarray(flow.tracks.uv, np.float32), tracks_visible=np.asarray(flow.tracks.visible, bool),
        track_points_cam=np.asarray(flow.points, np.float32),
        grasp_Ts_world_tcp=np.asarray(cands.Ts_world_tcp) if cands is not None else np.zeros((0, 4, 4)),
        grasp_widths_m=np.asarray(cands.widths_m) if cands is not None else np.zeros(0),
        grasp_confidence=np.asarray(cands.confidence) if cands is not None else np.zeros(0),
        grasp_removed_by=removed, chosen_T_world_tcp=np.asarray(choice.grasp.T_world_tcp, np.float64),
        chosen_width_m=float(choice.grasp.width_m), grasp_method=choice.method,
        hand_frames=frames, hand_vertices_cam=verts, hand_faces=faces, Ts_cam_hand=Ts_cam_hand,
    )


def save_observation(step_dir: Path, record: ObservationRecord) -> Path:
    """Write ``step_dir/observation.npz``; returns its path."""
    return _save(Path(step_dir) / OBSERVATION_FILE, record)


def save_grounding(step_dir: Path, record: GroundingRecord) -> Path:
    """Write ``step_dir/grounding.npz``; returns its path."""
    return _save(Path(step_dir) / GROUNDING_FILE, record)


def write_observation(step_dir: Path, obs: Observation) -> Path:
    """Keep the step's start observation (depth, camera, robot state) in ``step_dir/observation.npz``."""
    return save_observation(step_dir, observation_record(obs))


def write_grounding(
    step_dir: Path, analysis: RolloutAnalysis, choice: GraspChoice,
    hand: HandFlowResult | None = None, hand_track: HandTrack | None = None,
) -> Path:
    """Keep the grounding about to be planned in ``step_dir/grounding.npz`` (see ``grounding_record``)."""
    return save_grounding(step_dir, grounding_record(analysis, choice, hand, hand_track))


def read_observation(step_dir: Path) -> ObservationRecord | None:
    """The step's ``observation.npz``, or None if the run did not write one."""
    return _load(Path(step_dir) / OBSERVATION_FILE, ObservationRecord)


def read_grounding(step_dir: Path) -> GroundingRecord | None:
    """The step's ``grounding.npz``, or None if the run did not write one."""
    return _load(Path(step_dir) / GROUNDING_FILE, GroundingRecord)
