"""Episode recordings for the rerun viewer.

``export_rrd(run_dir, out)`` turns a run directory into an ``.rrd`` file;
``LiveRerunStreamer`` is an ``EpisodeRunner`` listener that logs the same entities
while the episode runs (to a viewer it spawns or connects to, or to a file). The
core never imports rerun: this module reads what the loop writes and emits.

Entity paths (world = robot base frame, metres; 3D entities are in the world frame
unless they sit under ``world/camera``, whose children are in pixels):

    world                        ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/camera                 Transform3D T_world_cam + Pinhole (OpenCV axes), per step
    world/camera/rgb             Image: the step's start observation
    world/camera/depth           DepthImage, metres (``step_NNN/observation.npz``)
    world/camera/tracks          LineStrips2D: object tracks of the executed rollout, pixels
    world/points                 Points3D: start observation cloud (every 3rd pixel), coloured
    world/tracks                 LineStrips3D: the tracks lifted with the calibrated depth
    world/robot/<body>           Transform3D of fr3_link0..7, gripper, finger_{left,right}_body;
    world/robot/<body>/mesh      Mesh3D of its visual geoms, body frame (static)
    world/robot/tcp              Transform3D of the TCP (+ static TransformAxes3D)
    world/ee_path                LineStrips3D: planned TCP path (``trajectory.npz`` Ts_world_tcp)
    world/ee_path/waypoints      Points3D: grounded TCP waypoints
    world/ee_path/executed       LineStrips3D: TCP path of the executed joints
    world/grasps/candidates      Points3D (+ ``/approach`` Arrows3D): every candidate, coloured by filter
    world/grasps/chosen          Transform3D of the grasp used (+ ``/gripper`` wireframe at its width)
    world/hand/mesh              Mesh3D: calibrated hand, one per rollout frame
    world/hand/palm              Transform3D: palm frame per rollout frame
    world/hand/path              LineStrips3D: palm origins
    images/grid, images/flow, images/after   Image
    decisions                    TextLog: every decision asked and answered
    events                       TextLog: proposals, scores, flow switch, safety, verdicts, errors
    episode                      TextDocument (static): task, goal, seed, outcome

Timelines: ``step`` (sequence, the step number) on every row; ``sim_time`` (duration,
simulated seconds) on observations and robot motion; ``frame`` (sequence, rollout
video frame) on the hand; ``wall_time`` (timestamp) on text from the event log.
Quaternions are w-x-y-z everywhere else in NovaPlan; ``quat_wxyz_to_xyzw`` is the one
place they are reordered for rerun.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

# MuJoCo picks its GL backend when first imported; the core sets it (EGL) first.
import novaplan_core  # noqa: F401

# isort: split
import mujoco
import numpy as np
import trimesh
import viser.transforms as vtf

from novaplan_core.atomic import TornArtifact, load_json, load_npz, load_rgb, read_jsonl
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import NovaPlanError
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.recording_artifacts import (
    GROUNDING_FILE,
    OBSERVATION_FILE,
    GroundingRecord,
    ObservationRecord,
    grounding_record,
    observation_record,
    read_grounding,
    read_observation,
)
from novaplan_core.robot.kinematics import LINK_NAMES, Fr3Kinematics
from novaplan_core.robot_model.gripper import GRIPPER_STROKE

if TYPE_CHECKING:
    from novaplan_core.planning.loop import EpisodeEvent
    from novaplan_core.sim.world import SimWorld

log = logging.getLogger(__name__)
APPLICATION_ID = "novaplan"
"""rerun application id of every NovaPlan recording."""
POINT_STRIDE = 3
"""Pixel stride of the observation point cloud (as the loop's grounded cloud)."""
FINGER_BODIES = ("finger_left_body", "finger_right_body")
ROBOT_BODIES: tuple[str, ...] = ("fr3_link0", *LINK_NAMES, "gripper", *FINGER_BODIES)
"""Bodies under ``world/robot`` (plus the ``tcp`` frame)."""
FLUSH_TIMEOUT_S = 10.0
"""How long ``LiveRerunStreamer.close`` waits for the viewer to take what is pending, seconds."""
_SKIP_TEXT = {"observation", "tick", "timing", "step_done", "rollout_generated", "rollout_progress"}
_HAND_RGBA = (222, 168, 138, 200)


class RecordingError(NovaPlanError):
    """A recording cannot be written: bad run directory, unwritable output, or a rerun failure."""


def _rerun() -> Any:
    """The rerun module; ImportError with the install hint when the optional extra is missing."""
    try:
        import rerun
    except ImportError as exc:
        raise ImportError("rerun-sdk is not installed: pip install 'novaplan-console[rerun]' "
                          "(or pip install rerun-sdk)") from exc
    return rerun


def quat_wxyz_to_xyzw(wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions w-x-y-z (MuJoCo, viser, NovaPlan) to x-y-z-w (rerun)."""
    q = np.asarray(wxyz, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise RecordingError(f"quaternions have shape {q.shape}; expected (..., 4) in w-x-y-z order")
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def pose_columns(Ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) rigid transforms to ((N, 3) translations, (N, 4) x-y-z-w quaternions) for rerun."""
    T = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    return T[:, :3, 3].copy(), quat_wxyz_to_xyzw(vtf.SO3.from_matrix(T[:, :3, :3]).wxyz)


def _T(pos: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = vtf.SO3(np.asarray(quat_wxyz, dtype=np.float64)).as_matrix()
    T[:3, 3] = pos
    return T


def _geom_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray] | None:
    """((V, 3) vertices in the body frame, (F, 3) faces) of one geom, or None for planes and the like."""
    kind, size = model.geom_type[g], model.geom_size[g]
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v0, f0 = model.mesh_vertadr[m], model.mesh_faceadr[m]
        V = np.array(model.mesh_vert[v0:v0 + model.mesh_vertnum[m]], dtype=np.float64)
        F = np.array(model.mesh_face[f0:f0 + model.mesh_facenum[m]], dtype=np.int64)
    else:
        shapes = {  # int keys: model.geom_type holds plain integers
            int(mujoco.mjtGeom.mjGEOM_BOX): lambda: trimesh.creation.box(extents=2.0 * size),
            int(mujoco.mjtGeom.mjGEOM_CYLINDER): lambda: trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1]),
            int(mujoco.mjtGeom.mjGEOM_CAPSULE): lambda: trimesh.creation.capsule(radius=size[0], height=2.0 * size[1]),
            int(mujoco.mjtGeom.mjGEOM_SPHERE): lambda: trimesh.creation.icosphere(radius=size[0], subdivisions=2),
        }
        if int(kind) not in shapes:
            return None
        prim = shapes[int(kind)]()
        V, F = np.asarray(prim.vertices, dtype=np.float64), np.asarray(prim.faces, dtype=np.int64)
    return transform_points(_T(model.geom_pos[g], model.geom_quat[g]), V), F


class RobotPoser:
    """World poses of the FR3's bodies from joint logs (``Fr3Kinematics``), and their visual meshes."""

    def __init__(self, model: mujoco.MjModel):
        """Args:
            model: a compiled scene with the FR3 and the gripper (``sim.scene.compile_scene``).
        """
        self.model = model
        self.kin = Fr3Kinematics(model)
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        b0 = model.body("fr3_link0").id
        self.T_world_link0 = np.eye(4)
        self.T_world_link0[:3, :3] = data.xmat[b0].reshape(3, 3)
        self.T_world_link0[:3, 3] = data.xpos[b0]
        self._fingers = {}
        for name in FINGER_BODIES:
            b = model.body(name).id
            axis = model.jnt_axis[model.body_jntadr[b]]
            self._fingers[name] = (_T(model.body_pos[b], model.body_quat[b]), np.asarray(axis, dtype=np.float64))

    def poses(self, q: np.ndarray, gripper: np.ndarray) -> dict[str, np.ndarray]:
        """Body name (``ROBOT_BODIES`` but the static link0, plus "tcp") -> (N, 4, 4) T_world_body.

        Args:
            q: (N, 7) arm joint angles, rad.
            gripper: (N,) finger half-opening, metres.
        """
        Q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        grip = np.broadcast_to(np.asarray(gripper, dtype=np.float64), (len(Q),))
        names = (*LINK_NAMES, "gripper", "tcp")
        out = {n: np.stack([self.kin.fk_frame(qi, n) for qi in Q]) for n in names}
        for name, (T_gripper_finger0, axis) in self._fingers.items():
            slide = np.tile(np.eye(4), (len(Q), 1, 1))
            slide[:, :3, 3] = grip[:, None] * axis
            out[name] = out["gripper"] @ T_gripper_finger0 @ slide
        return out

    def meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Body name -> ((V, 3) vertices, body frame; (F, 3) faces; (V, 4) uint8 colours) of its visual geoms."""
        out = {}
        for name in ROBOT_BODIES:
            b = self.model.body(name).id
            Vs, Fs, Cs, n = [], [], [], 0
            for g in np.flatnonzero(self.model.geom_bodyid == b):
                if self.model.geom_group[g] == 3:  # menagerie's collision meshes
                    continue
                mesh = _geom_mesh(self.model, int(g))
                if mesh is None:
                    continue
                mat = self.model.geom_matid[g]
                rgba = self.model.mat_rgba[mat] if mat >= 0 else self.model.geom_rgba[g]
                Vs.append(mesh[0])
                Fs.append(mesh[1] + n)
                Cs.append(np.tile(np.round(np.asarray(rgba) * 255).astype(np.uint8), (len(mesh[0]), 1)))
                n += len(mesh[0])
            if Vs:
                out[name] = (np.concatenate(Vs), np.concatenate(Fs), np.concatenate(Cs))
        return out


def _intrinsics(obs: ObservationRecord) -> CameraIntrinsics:
    K = obs.K
    return CameraIntrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                            width=obs.width, height=obs.height)


@dataclass(frozen=True)
class _When:
    """Where on the timelines a row goes."""

    step: int
    sim_time: float | None = None
    frame: int | None = None
    wall_time: float | None = None


def _gripper_wireframe(width_m: float) -> list[np.ndarray]:
    """Parallel-jaw outline in the TCP frame (+Z approach, X closing), opened to ``width_m``."""
    h = max(float(width_m), 0.0) / 2.0 + 0.004
    return [np.array([[-h, 0, 0], [-h, 0, -0.045], [h, 0, -0.045], [h, 0, 0]]),
            np.array([[0, 0, -0.045], [0, 0, -0.11]])]


class _Recorder:
    """Logs NovaPlan's entities to one rerun ``RecordingStream``; shared by the export and the live stream."""

    def __init__(self, rec: Any, robot: RobotPoser):
        self.rr = _rerun()
        self.rec = rec
        self.robot = robot
        self.entities: set[str] = set()
        self.steps: set[int] = set()
        rec.set_log_time_enabled(False)  # the built-in timelines would say when the file was written
        rec.set_log_tick_enabled(False)

    def _at(self, when: _When) -> None:
        self.rec.reset_time()
        self.steps.add(when.step)
        self.rec.set_time("step", sequence=when.step)
        if when.sim_time is not None:
            self.rec.set_time("sim_time", duration=float(when.sim_time))
        if when.frame is not None:
            self.rec.set_time("frame", sequence=int(when.frame))
        if when.wall_time is not None:
            self.rec.set_time("wall_time", timestamp=float(when.wall_time))

    def log(self, when: _When | None, path: str, *archetypes: Any) -> None:
        if when is None:
            self.rec.log(path, *archetypes, static=True)
        else:
            self._at(when)
            self.rec.log(path, *archetypes)
        self.entities.add(path)

    def _columns(self, path: str, step: int, columns: Any, **times: Sequence[float] | Sequence[int]) -> None:
        rr = self.rr
        n = len(next(iter(times.values())))
        idx = [rr.TimeColumn("step", sequence=[step] * n)]
        for name, values in times.items():
            idx.append(rr.TimeColumn(name, duration=values) if name == "sim_time"
                       else rr.TimeColumn(name, sequence=values))
        self.rec.send_columns(path, indexes=idx, columns=columns)
        self.entities.add(path)
        self.steps.add(step)

    def transform(self, when: _When | None, path: str, T: np.ndarray, *extra: Any) -> None:
        t, q = pose_columns(T)
        self.log(when, path, self.rr.Transform3D(translation=t[0], quaternion=self.rr.Quaternion(xyzw=q[0])), *extra)

    def static_scene(self, episode_md: str) -> None:
        rr = self.rr
        self.log(None, "world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        for name, (V, F, C) in self.robot.meshes().items():
            normals = trimesh.Trimesh(V, F, process=False).vertex_normals
            self.log(None, f"world/robot/{name}/mesh",
                     rr.Mesh3D(vertex_positions=V, triangle_indices=F, vertex_colors=C, vertex_normals=normals))
        self.transform(None, "world/robot/fr3_link0", self.robot.T_world_link0)
        self.log(None, "world/robot/tcp", rr.TransformAxes3D(0.08))
        self.log(None, "world/grasps/chosen", rr.TransformAxes3D(0.05))
        self.log(None, "world/hand/palm", rr.TransformAxes3D(0.04))
        self.log(None, "episode", rr.TextDocument(episode_md, media_type=rr.MediaType.MARKDOWN))

    def robot_motion(self, step: int, sim_times: np.ndarray, q: np.ndarray, gripper: np.ndarray,
                     executed_path: bool = False) -> None:
        """Body transforms on ``sim_time``; with ``executed_path`` also the TCP's path as one strip."""
        rr = self.rr
        times = [float(t) for t in np.atleast_1d(sim_times)]
        poses = self.robot.poses(q, gripper)
        for name, Ts in poses.items():
            t, quat = pose_columns(Ts)
            self._columns(f"world/robot/{name}", step, rr.Transform3D.columns(translation=t, quaternion=quat),
                          sim_time=times)
        if executed_path and len(times) > 1:
            self.log(_When(step, sim_time=times[-1]), "world/ee_path/executed",
                     rr.LineStrips3D([poses["tcp"][:, :3, 3]], colors=[[255, 170, 0]], radii=0.002))

    def camera(self, when: _When, rgb: np.ndarray | None, png: bytes | None, obs: ObservationRecord | None,
               T_world_cam: np.ndarray, K: CameraIntrinsics) -> None:
        """Camera pose and pinhole, its RGB (PNG bytes or an array) and, with ``obs``, depth and cloud."""
        rr = self.rr
        pinhole = rr.Pinhole(image_from_camera=K.K, resolution=[K.width, K.height],
                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.25)
        self.transform(when, "world/camera", T_world_cam, pinhole)
        if png is not None:
            self.log(when, "world/camera/rgb", rr.EncodedImage(contents=png, media_type=rr.MediaType.PNG))
        elif rgb is not None:
            self.log(when, "world/camera/rgb", rr.Image(rgb))
        if obs is None:
            return
        self.log(when, "world/camera/depth", rr.DepthImage(obs.depth, meter=1.0))
        pts, uv = depth_to_points(obs.depth, K, stride=POINT_STRIDE)
        colors = rgb[uv[:, 1], uv[:, 0]] if rgb is not None and rgb.shape[:2] == obs.depth.shape else None
        self.log(when, "world/points", rr.Points3D(transform_points(T_world_cam, pts), colors=colors, radii=0.0015))

    def image(self, when: _When, path: str, rgb: np.ndarray | None = None, png: bytes | None = None) -> None:
        rr = self.rr
        if png is not None:
            self.log(when, path, rr.EncodedImage(contents=png, media_type=rr.MediaType.PNG))
        elif rgb is not None:
            self.log(when, path, rr.Image(rgb))

    def plan(self, when: _When, Ts_world_tcp: np.ndarray, waypoints: np.ndarray | None) -> None:
        rr = self.rr
        P = np.asarray(Ts_world_tcp, dtype=np.float64)[:, :3, 3]
        self.log(when, "world/ee_path", rr.LineStrips3D([P], colors=[[0, 200, 255]], radii=0.002))
        if waypoints is not None and len(waypoints):
            W = np.asarray(waypoints, dtype=np.float64)[:, :3, 3]
            self.log(when, "world/ee_path/waypoints", rr.Points3D(W, colors=[[0, 120, 255]], radii=0.005))

    def grasp(self, when: _When, T_world_tcp: np.ndarray, width_m: float) -> None:
        self.transform(when, "world/grasps/chosen", T_world_tcp)
        self.log(when, "world/grasps/chosen/gripper",
                 self.rr.LineStrips3D(_gripper_wireframe(width_m), colors=[[0, 230, 90]], radii=0.0015,
                                      labels=[f"{100 * width_m:.1f} cm", ""]))

    def grounding(self, when: _When, g: GroundingRecord, T_world_cam: np.ndarray) -> None:
        """Tracks (pixels and lifted), grasp candidates and the calibrated hand of one grounding."""
        rr = self.rr
        uv, vis = g.tracks_uv, g.tracks_visible
        strips = [uv[vis[:, n], n] for n in range(uv.shape[1])]
        self.log(when, "world/camera/tracks", rr.LineStrips2D([s for s in strips if len(s) > 1], radii=1.0))
        P = g.track_points_cam
        lifted = []
        for n in range(P.shape[1]):
            ok = vis[:, n] & np.all(np.isfinite(P[:, n]), axis=1)
            if ok.sum() > 1:
                lifted.append(transform_points(T_world_cam, P[ok, n].astype(np.float64)))
        self.log(when, "world/tracks", rr.LineStrips3D(lifted, radii=0.001))
        if len(g.grasp_Ts_world_tcp):
            Ts = g.grasp_Ts_world_tcp
            kept = np.array([r == "" for r in g.grasp_removed_by])
            colors = np.where(kept[:, None], [[40, 220, 90]], [[200, 60, 60]]).astype(np.uint8)
            approach = 0.04 * Ts[:, :3, 2]
            self.log(when, "world/grasps/candidates",
                     rr.Points3D(Ts[:, :3, 3], colors=colors, radii=0.003,
                                 labels=[r or f"kept {c:.2f}" for r, c in zip(g.grasp_removed_by, g.grasp_confidence)]))
            self.log(when, "world/grasps/candidates/approach",
                     rr.Arrows3D(origins=Ts[:, :3, 3] - approach, vectors=approach, colors=colors, radii=0.0008))
        self.hand(when, g.hand_frames, g.Ts_cam_hand, T_world_cam, g.hand_vertices_cam, g.hand_faces)

    def hand(self, when: _When, frames: np.ndarray, Ts_cam_hand: np.ndarray, T_world_cam: np.ndarray,
             vertices_cam: np.ndarray | None = None, faces: np.ndarray | None = None) -> None:
        """Palm poses (and meshes) of the calibrated hand on the ``frame`` timeline."""
        if len(frames) == 0:
            return
        rr = self.rr
        Ts = T_world_cam @ np.asarray(Ts_cam_hand, dtype=np.float64)
        t, quat = pose_columns(Ts)
        self._columns("world/hand/palm", when.step, rr.Transform3D.columns(translation=t, quaternion=quat),
                      frame=[int(f) for f in frames])
        self.log(when, "world/hand/path", rr.LineStrips3D([t], colors=[[0, 220, 220]], radii=0.0015))
        if vertices_cam is None or faces is None or len(vertices_cam) == 0:
            return
        for f, V in zip(frames, vertices_cam):
            self.log(_When(when.step, when.sim_time, int(f)), "world/hand/mesh",
                     rr.Mesh3D(vertex_positions=transform_points(T_world_cam, np.asarray(V, np.float64)),
                               triangle_indices=faces, albedo_factor=_HAND_RGBA))

    def text(self, when: _When, record: dict) -> None:
        line = event_text(record)
        if line is not None:
            path, level, msg = line
            self.log(when, path, self.rr.TextLog(msg, level=level))


def event_text(e: dict) -> tuple[str, str, str] | None:
    """(entity, level, text) of one event-log record, or None for records that are not text."""
    kind = e.get("kind", "")
    if kind in _SKIP_TEXT:
        return None
    step = e.get("step", 0)
    if kind == "decision_pending":
        return "decisions", "INFO", f"step {step} {e.get('kind_')} asked: {e.get('summary')}"
    if kind == "decision_made":
        rid = f", rollout {e['rollout_id']}" if e.get("rollout_id") is not None else ""
        note = f" ({e['note']})" if e.get("note") else ""
        return "decisions", "INFO", f"step {step} {e.get('kind_')}: {e.get('action')}{rid}{note}"
    if kind == "proposal":
        return "events", "INFO", f"step {step} proposal: {e.get('action')}"
    if kind == "rollouts_scored":
        scores = ", ".join(f"#{s.get('rollout_id')} {s.get('score', 0.0):.2f}" for s in e.get("scores", []))
        return "events", "INFO", f"step {step} scores: {scores}"
    if kind == "flow_switch":
        return "events", "INFO", f"step {step} flow: {e.get('selected_flow')} ({e.get('reason')})"
    if kind == "grasp":
        return "events", "INFO", (f"step {step} grasp: {e.get('method')}, width {100 * float(e.get('width_m') or 0):.1f} cm,"
                                  f" score {float(e.get('score') or 0):.2f}")
    if kind == "trajectory_planned":
        safety = e.get("safety") or {}
        verdict = "safety ok" if safety.get("ok") else f"SAFETY FAILED: {'; '.join(safety.get('violations', []))}"
        return ("events", "INFO" if safety.get("ok") else "WARN",
                f"step {step} trajectory {e.get('duration_s', 0):.1f} s, {verdict}")
    if kind == "verified":
        passed = bool(e.get("success"))
        return ("events", "INFO" if passed else "WARN",
                f"step {step} verified: {'success' if passed else 'FAILED'} - {e.get('reason')}")
    if kind in ("error", "aborted", "grounding_failed"):
        return "events", "ERROR", f"step {step} {kind}: {e.get('message') or e.get('error')}"
    data = {k: v for k, v in e.items() if k not in ("t", "kind", "step", "traceback")}
    return "events", "INFO", f"step {step} {kind}: {json.dumps(data)[:400]}"


def episode_markdown(events: Sequence[dict], summary: dict | None) -> str:
    """The ``episode`` document: task, goal, seed and, once known, the outcome."""
    start = next((e for e in events if e.get("kind") == "episode_started"), {})
    lines = [f"# {start.get('episode_id', 'episode')}", "", f"- task: {start.get('task', '?')}",
             f"- goal: {start.get('goal', '?')}", f"- seed: {start.get('seed', '?')}",
             f"- robot: {start.get('robot_source', '?')}"]
    if summary:
        lines += [f"- success: {summary.get('success')}",
                  f"- steps: {summary.get('steps_completed')}/{summary.get('steps_total')}",
                  f"- recoveries: {summary.get('recoveries')}", f"- error: {summary.get('error')}"]
    return "\n".join(lines) + "\n"


# -- export -------------------------------------------------------------------------------------------


def _check_run_dir(run_dir: Path | str) -> Path:
    run = Path(run_dir)
    if not run.exists():
        raise RecordingError(f"run directory {run} does not exist")
    if not run.is_dir():
        raise RecordingError(f"run directory {run} is not a directory")
    if not (run / "events.jsonl").is_file():
        raise RecordingError(f"{run} is not a run directory: it has no events.jsonl "
                             "(expected runs/<episode_id>/events.jsonl with step_NNN/ beside it)")
    return run


def _check_out_path(out_path: Path | str) -> Path:
    out = Path(out_path)
    if out.suffix != ".rrd":
        raise RecordingError(f"output {out} must end in .rrd")
    if out.is_dir():
        raise RecordingError(f"output {out} is a directory; give a file name ending in .rrd")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise RecordingError(f"cannot write {out}: its directory {parent} does not exist or is not a directory")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise RecordingError(f"cannot write {out}: permission denied")
    return out


def read_events(run: Path, torn: list[str] | None = None) -> list[dict]:
    """Every record of ``run/events.jsonl``; torn lines (a kill mid-write) are skipped.

    Args:
        torn: when given, a line naming the skipped lines is appended to it.
    """
    read = read_jsonl(run / "events.jsonl")
    note = read.warning(run / "events.jsonl")
    if note is not None and torn is not None:
        torn.append(note)
    return [e for e in read.records if "kind" in e]


def _artifact(load: Callable[[Path], Any], path: Path, torn: list[str]) -> Any:
    """``load(path)``; None when the file is absent, or torn (then a line naming it goes to ``torn``)."""
    if not path.is_file():
        return None
    try:
        return load(path)
    except TornArtifact as exc:
        torn.append(str(exc))
        return None


def _png(path: Path, torn: list[str]) -> tuple[bytes, np.ndarray] | None:
    """(file bytes, (H, W, 3) uint8 RGB) of a PNG, or None if absent or torn (reported in ``torn``)."""
    rgb = _artifact(load_rgb, path, torn)
    return (path.read_bytes(), rgb) if rgb is not None else None


def _step_ids(run: Path, events: Sequence[dict]) -> list[int]:
    dirs = {int(p.name[5:]) for p in run.glob("step_[0-9][0-9][0-9]") if p.is_dir() and p.name[5:].isdigit()}
    return sorted(dirs | {int(e["step"]) for e in events if int(e.get("step", 0)) >= 1})


def _export_step(r: _Recorder, run: Path, step: int, events: Sequence[dict], missing: list[str],
                 torn: list[str]) -> None:
    sd = run / f"step_{step:03d}"
    obs_ev = next((e for e in reversed(events) if e["kind"] == "observation"), None)
    obs = _artifact(lambda p: read_observation(p.parent), sd / OBSERVATION_FILE, torn)
    t0 = obs.time_s if obs is not None else float(obs_ev.get("time_s", 0.0)) if obs_ev else None
    when = _When(step, sim_time=t0)
    if obs is None:
        missing.append(f"{sd.name}/observation.npz")
        from novaplan_core.sim.scene import camera_pose, default_intrinsics  # deferred: only a torn run needs them

        T_world_cam, K = camera_pose(), default_intrinsics()  # the simulated camera's, for want of the record
    else:
        T_world_cam, K = obs.T_world_cam, _intrinsics(obs)
    start = _png(sd / "start.png", torn)
    if start is not None or obs is not None:
        r.camera(when, start[1] if start else None, start[0] if start else None, obs, T_world_cam, K)
    traj_path, exec_path = sd / "trajectory.npz", sd / "executed.npz"
    traj = _artifact(load_npz, traj_path, torn)
    if traj is not None and "Ts_world_tcp" not in traj:
        torn.append(f"{traj_path}: no Ts_world_tcp (keys: {sorted(traj)}); not a trajectory the loop wrote; skipped")
        traj = None
    open_m = GRIPPER_STROKE / 2.0
    if obs_ev is not None and obs_ev.get("q") is not None and t0 is not None:
        grip = obs.gripper if obs is not None else float(traj["gripper"][0]) if traj is not None else open_m
        r.robot_motion(step, np.array([t0]), np.asarray(obs_ev["q"])[None], np.array([grip]))
    for name, entity in (("grid_scored.png", "images/grid"), ("flow.png", "images/flow"), ("after.png", "images/after")):
        img = _png(sd / name, torn)
        if img is not None:
            r.image(when, entity, png=img[0])
    grounding = _artifact(lambda p: read_grounding(p.parent), sd / GROUNDING_FILE, torn)
    if grounding is not None:
        r.grounding(when, grounding, T_world_cam)
    else:
        if any(e["kind"] == "grounded" for e in events):
            missing.append(f"{sd.name}/grounding.npz")
        hand_poses = sd / "execution_step" / "hand_poses.npz"
        hp = _artifact(load_npz, hand_poses, torn)
        if hp is not None and {"frame_indices", "T_camera_from_hand"} <= set(hp):
            r.hand(when, hp["frame_indices"], hp["T_camera_from_hand"], T_world_cam)
    grasp = next((e for e in reversed(events) if e["kind"] == "grasp"), None)
    if grasp is not None:
        r.grasp(when, np.asarray(grasp["T_world_tcp"]), float(grasp.get("width_m") or 0.0))
    if traj is not None:
        r.plan(when, traj["Ts_world_tcp"], traj.get("waypoints_world_tcp"))
    executed = _artifact(load_npz, exec_path, torn) if t0 is not None else None
    if executed is not None and {"t", "q"} <= set(executed):
        t, q = executed["t"], executed["q"]
        if len(t):
            grip_t = (np.interp(t, traj["times"], traj["gripper"]) if traj is not None
                      else np.full(len(t), open_m))
            r.robot_motion(step, t0 + t, q, grip_t, executed_path=True)
    for e in events:
        r.text(_When(step, wall_time=e.get("t")), e)


def export_rrd(run_dir: Path | str, out_path: Path | str,
               progress: Callable[[str], None] | None = None) -> dict:
    """Write a run directory's episode to a rerun recording.

    Args:
        run_dir: ``runs/<episode_id>`` (its ``events.jsonl`` and ``step_NNN/`` artifacts).
        out_path: the ``.rrd`` file to write (replaced if it exists; written whole or not at all).
        progress: called with a line of text per step.

    Returns:
        Summary: ``out``, ``episode_id``, ``steps`` (count), ``step_ids``, ``entities`` (sorted
        paths), ``missing`` (artifacts this run lacks, so their entities are absent), ``torn``
        (one line per torn or corrupt file or event line that was skipped), ``bytes``.

    Raises:
        RecordingError: the run directory is missing or not a run directory, the output is
            not writable, or rerun failed to write it.
        ImportError: rerun-sdk is not installed.
    """
    run, out = _check_run_dir(run_dir), _check_out_path(out_path)
    say = progress or (lambda msg: None)
    torn: list[str] = []
    events = read_events(run, torn)
    rr = _rerun()
    from novaplan_core.sim.scene import compile_scene

    start = next((e for e in events if e.get("kind") == "episode_started"), {})
    episode_id = str(start.get("episode_id") or run.name)
    summary_path = run / "closed_loop_summary.json"
    summary = _artifact(load_json, summary_path, torn)
    tmp = out.with_name(f".{out.name}.partial")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=episode_id)
    try:
        rec.save(tmp)
    except RuntimeError as exc:
        raise RecordingError(f"cannot write {out}: {exc}") from exc
    missing: list[str] = []
    try:
        r = _Recorder(rec, RobotPoser(compile_scene().model))
        r.static_scene(episode_markdown(events, summary))
        steps = _step_ids(run, events)
        for e in (e for e in events if int(e.get("step", 0)) < 1 and e.get("kind") != "episode_started"):
            r.text(_When(0, wall_time=e.get("t")), e)
        for k, step in enumerate(steps):
            say(f"step {step} ({k + 1}/{len(steps)})")
            _export_step(r, run, step, [e for e in events if e.get("step") == step], missing, torn)
        rec.flush()
        rec.disconnect()
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise RecordingError(f"rerun wrote nothing to {tmp}")
        with open(tmp, "rb") as fh:  # on disk before it takes the final name (rerun's sink does not fsync)
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"out": str(out), "episode_id": episode_id, "steps": len(r.steps), "step_ids": sorted(r.steps),
            "entities": sorted(r.entities), "missing": missing, "torn": torn, "bytes": out.stat().st_size}


# -- live ---------------------------------------------------------------------------------------------


class LiveRerunStreamer:
    """An ``EpisodeRunner`` listener that logs the episode to rerun as it runs (``export_rrd``'s entities).

    One streamer per episode (one recording). Decisions and the other text come from the
    run's event log, which the streamer follows once told where it is::

        streamer = LiveRerunStreamer(spawn=True, world=world)      # or url=..., or path=...
        runner = EpisodeRunner(world, task, supervisor, cfg, runs_root=..., seed=..., listeners=[streamer])
        streamer.follow(runner.log.dir)
        runner.run()
        streamer.close()

    The robot moves on every ``tick`` when ``world`` is given (else at each observation).
    A ``grounded`` event that carries ``hand_track=`` (the ``HandTrack``) adds the hand mesh;
    without it the palm poses are logged.
    """

    def __init__(self, *, spawn: bool = False, url: str | None = None, path: Path | str | None = None,
                 world: SimWorld | None = None, run_dir: Path | str | None = None,
                 recording_id: str | None = None, model: mujoco.MjModel | None = None):
        """Args:
            spawn: start a rerun viewer process and stream to it.
            url: stream to a running viewer's gRPC endpoint, e.g. "rerun+http://127.0.0.1:9876/proxy".
            path: write the stream to this ``.rrd`` file instead.
            world: the simulated world the runner drives (its live joints on each tick).
            run_dir: the episode's run directory to follow for text (or call ``follow`` later).
            recording_id: rerun recording id (default: random; ``follow`` does not change it).
            model: MjModel with the FR3 for the robot meshes (default ``world.model``, else a fresh scene).

        Raises:
            RecordingError: not exactly one of spawn / url / path, or the sink failed.
            ImportError: rerun-sdk is not installed.
        """
        sinks = [name for name, on in (("spawn", spawn), ("url", url is not None), ("path", path is not None)) if on]
        if len(sinks) != 1:
            raise RecordingError(f"give exactly one of spawn=True, url=..., path=...; got {sinks or 'none'}")
        rr = _rerun()
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        try:
            if spawn:
                self.rec.spawn()
            elif url is not None:
                self.rec.connect_grpc(url)
            else:
                self.rec.save(_check_out_path(path or ""))
        except RuntimeError as exc:
            raise RecordingError(f"cannot open the rerun {sinks[0]} sink: {exc}") from exc
        if model is None:
            from novaplan_core.sim.scene import compile_scene

            model = world.model if world is not None else compile_scene().model
        self.world = world
        self._sink = sinks[0]
        self._closed = False
        self._r = _Recorder(self.rec, RobotPoser(model))
        self._r.static_scene("# live episode\n")
        self._log_path: Path | None = None
        self._log_offset = 0
        self._log_events: list[dict] = []
        from novaplan_core.sim.scene import camera_pose  # the live stream mirrors the simulated world

        self._t_world_cam = camera_pose()
        self._waypoints: np.ndarray | None = None
        self._tcp: list[np.ndarray] = []
        self._step_t0 = 0.0
        if run_dir is not None:
            self.follow(run_dir)

    @property
    def entities(self) -> set[str]:
        """Entity paths logged so far."""
        return set(self._r.entities)

    def follow(self, run_dir: Path | str) -> None:
        """Read decisions and other text from ``run_dir/events.jsonl`` as the episode appends to it."""
        self._log_path = Path(run_dir) / "events.jsonl"
        self._log_offset = 0

    def _pump_log(self) -> None:
        path = self._log_path
        if path is None or not path.is_file():
            return
        with open(path, "rb") as fh:
            fh.seek(self._log_offset)
            chunk = fh.read()
        end = chunk.rfind(b"\n") + 1  # only whole lines; the rest is still being written
        self._log_offset += end
        for line in chunk[:end].decode("utf-8").splitlines():
            if line.strip():
                try:
                    e = json.loads(line)
                except json.JSONDecodeError:  # a line torn by a killed writer: skip it, keep streaming
                    log.warning("skipped a torn line of %s", path)
                    continue
                if not isinstance(e, dict):
                    continue
                self._log_events.append(e)
                if e.get("kind") == "episode_started":
                    self._r.log(None, "episode", self._r.rr.TextDocument(
                        episode_markdown([e], None), media_type=self._r.rr.MediaType.MARKDOWN))
                else:
                    self._r.text(_When(int(e.get("step", 0)), wall_time=e.get("t")), e)

    @staticmethod
    def _world_state(world: SimWorld) -> tuple[float, np.ndarray, float]:
        """(sim time s, (7,) arm joints rad, finger half-opening m) of the live world."""
        with world.lock:
            return (float(world.data.time), world.data.qpos[world.scene.arm_qpos_adr].copy(),
                    float(world.data.qpos[world.scene.finger_qpos_adr].mean()))

    def __call__(self, event: EpisodeEvent) -> None:
        """Log one episode event (the ``EpisodeRunner`` listener signature); ignored after ``close``."""
        if self._closed:
            return
        step, data, r = event.step, event.data, self._r
        if event.kind == "tick" and self.world is not None:
            t, q, grip = self._world_state(self.world)
            r.robot_motion(step, np.array([t]), q[None], np.array([grip]))
            self._tcp.append(r.robot.kin.fk(q)[:3, 3])
        elif event.kind == "observation" and data.get("obs") is not None:
            obs = data["obs"]
            rec = observation_record(obs)
            self._t_world_cam, self._step_t0, self._tcp = rec.T_world_cam, rec.time_s, []
            when = _When(step, sim_time=rec.time_s)
            r.camera(when, np.asarray(obs.rgb), None, rec, rec.T_world_cam, obs.intrinsics)
            r.robot_motion(step, np.array([rec.time_s]), rec.q[None], np.array([rec.gripper]))
        elif event.kind == "rollouts_scored" and data.get("grid_image") is not None:
            r.image(_When(step, sim_time=self._step_t0), "images/grid", rgb=np.asarray(data["grid_image"]))
        elif event.kind == "grounded":
            when = _When(step, sim_time=self._step_t0)
            if data.get("flow_image") is not None:
                r.image(when, "images/flow", rgb=np.asarray(data["flow_image"]))
            self._waypoints = data.get("Ts_world_tcp")
            choice = data.get("grasp_choice")
            if data.get("analysis") is not None and choice is not None:
                r.grounding(when, grounding_record(data["analysis"], choice, data.get("hand_flow"),
                                                   data.get("hand_track")), self._t_world_cam)
            if choice is not None:
                r.grasp(when, choice.grasp.T_world_tcp, choice.grasp.width_m)
        elif event.kind == "trajectory_planned" and data.get("traj") is not None:
            r.plan(_When(step, sim_time=self._step_t0), data["traj"].Ts_world_tcp, self._waypoints)
            self._tcp = []
        elif event.kind == "executed" and len(self._tcp) > 1:
            r.log(_When(step), "world/ee_path/executed",
                  r.rr.LineStrips3D([np.stack(self._tcp)], colors=[[255, 170, 0]], radii=0.002))
        self._pump_log()

    def close(self) -> None:
        """Flush what is pending and close the sink (a file is complete after this); idempotent.

        Raises:
            RecordingError: the viewer could not be reached within ``FLUSH_TIMEOUT_S``.
        """
        if self._closed:
            return
        self._closed = True
        self._pump_log()
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as exc:
            raise RecordingError(f"the rerun {self._sink} sink did not take the stream: {exc}") from exc
        finally:
            self.rec.disconnect()

    def __enter__(self) -> LiveRerunStreamer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
