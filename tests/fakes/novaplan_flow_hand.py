"""Fake NovaPlan object-flow (contract section 2) and hand-flow (section 3) services.

Object flow: the depth job answers ``depth_scale * prior + depth_offset_m`` for every
frame; the flow job back-projects a pixel grid of frame 0 through the given depth
and [fx, fy, cx, cy] and moves it by ``rigid_motion``. Jobs stay ``queued`` until
done (the real server never sets ``processing``); unknown ids get 404.

Hand flow: /predict checks that the frames arrive in BGR order (the test frames
carry a pure red RGB marker in their top-left corner, which must arrive in channel
2) and answers a synthetic right hand per frame (``synthetic_joints``).
"""

from __future__ import annotations

import base64
import io
import time
import uuid
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import imageio.v3 as iio
import numpy as np
from fastapi import FastAPI, HTTPException
from fastapi.responses import JSONResponse, Response
from pydantic import AliasChoices, BaseModel, Field

from tests.fakes.novaplan_services import count_requests_503

MARKER_PX = 8
"""Side of the red marker patch in the top-left corner of every hand test frame, pixels."""


def _b64(text: str, field_name: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except ValueError:
        raise HTTPException(422, f"{field_name} is not base64") from None


def _npy(array: np.ndarray) -> Response:
    buf = io.BytesIO()
    np.save(buf, array)
    return Response(buf.getvalue(), media_type="application/octet-stream")


# ----------------------------------------------------------------------------- object flow

@dataclass(frozen=True)
class FlowKnobs:
    """Behaviour of the fake object-flow service (failure knobs as in ``VideoKnobs``).

    Attributes:
        depth_scale, depth_offset_m: the depth job answers ``scale * prior + offset`` (metres).
        delay_s: jobs stay queued this long, seconds.
        rot_step_deg: rotation about the camera y axis per frame of the rigid motion, degrees.
        trans_step_m: translation per frame of the rigid motion, metres.
        grid: the flow job tracks grid x grid points.
        malformed: result whose body is garbage: ``depths`` or ``coords_3d``; or ``status``.
    """

    depth_scale: float = 1.25
    depth_offset_m: float = -0.1
    delay_s: float = 0.2
    rot_step_deg: float = 2.0
    trans_step_m: tuple[float, float, float] = (0.01, 0.0, 0.005)
    grid: int = 6
    fail_with: str | None = None
    never_complete: bool = False
    unavailable_first: int = 0
    malformed: Literal["status", "depths", "coords_3d"] | None = None
    forget_jobs: bool = False


def rigid_motion(t: int, points0: np.ndarray, knobs: FlowKnobs) -> np.ndarray:
    """(N, 3) frame-t positions: rotate about the centroid by t * step about +y, then translate."""
    a = np.deg2rad(knobs.rot_step_deg * t)
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    c = points0.mean(axis=0)
    return (points0 - c) @ R.T + c + t * np.asarray(knobs.trans_step_m)


def grid_points(depth0: np.ndarray, intrinsics: list[float], grid: int) -> np.ndarray:
    """(grid * grid, 3) camera-frame points under a pixel grid of the image's centre half."""
    fx, fy, cx, cy = intrinsics
    H, W = depth0.shape
    us, vs = np.meshgrid(np.linspace(W / 4, 3 * W / 4, grid).round(), np.linspace(H / 4, 3 * H / 4, grid).round())
    u, v = us.ravel(), vs.ravel()
    z = depth0[v.astype(int), u.astype(int)].astype(np.float64)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)


class DepthRequest(BaseModel):
    task: str = "depth_estimation"
    video_mp4_base64: str
    depth_prior_base64: str
    intrinsics: list[float] = Field(min_length=4, max_length=4)
    depth_factor: float = Field(default=0.001, gt=0)


class FlowRequest(BaseModel):
    video_mp4_base64: str
    intrinsics: list[float] = Field(min_length=4, max_length=4)
    mask_prompt: str = Field(min_length=1)
    depth_npy_base64: str | None = None
    depth_source_job_id: str | None = None
    depth_video_mp4_base64: str | None = None
    depth_scale: float = Field(default=1.0, gt=0)


@dataclass
class FakeFlowState:
    """Its knobs, received request bodies, jobs by id and a request counter."""

    knobs: FlowKnobs = field(default_factory=FlowKnobs)
    requests: list[dict[str, Any]] = field(default_factory=list)
    jobs: dict[str, dict[str, Any]] = field(default_factory=dict)
    counter: dict[str, int] = field(default_factory=dict)

    def reset(self, knobs: FlowKnobs) -> None:
        """Forget everything and behave as ``knobs`` says from the next request on."""
        self.knobs = knobs
        self.requests.clear()
        self.jobs.clear()
        self.counter.clear()


def make_object_flow_app(knobs: FlowKnobs = FlowKnobs()) -> tuple[FastAPI, FakeFlowState]:
    """The fake object-flow service (no /health, as at the reference commit) and its state."""
    app, state = FastAPI(title="fake NovaPlan object flow"), FakeFlowState(knobs=knobs)
    count_requests_503(app, state)

    def video(b64: str) -> np.ndarray:
        try:
            return np.asarray(iio.imread(_b64(b64, "video_mp4_base64"), extension=".mp4", plugin="FFMPEG"))
        except Exception as exc:
            raise HTTPException(422, f"video_mp4_base64 is not an MP4: {exc}") from None

    def new_job(results: dict[str, np.ndarray], extra: dict[str, Any]) -> dict[str, str]:
        job_id = str(uuid.uuid4())
        state.jobs[job_id] = {"t0": time.monotonic(), "results": results, "extra": extra}
        return {"status": "queued", "job_id": job_id}

    @app.post("/jobs/depth_estimation")
    def depth_estimation(req: DepthRequest) -> Any:
        state.requests.append(req.model_dump())
        frames = video(req.video_mp4_base64)
        prior_raw = cv2.imdecode(np.frombuffer(_b64(req.depth_prior_base64, "depth_prior_base64"), np.uint8),
                                 cv2.IMREAD_UNCHANGED)
        if prior_raw is None or prior_raw.ndim != 2 or prior_raw.dtype != np.uint16:
            raise HTTPException(422, "depth_prior_base64 must be a single-channel uint16 PNG")
        if prior_raw.shape != frames.shape[1:3]:
            raise HTTPException(422, f"depth prior {prior_raw.shape} is not aligned with video {frames.shape[1:3]}")
        prior = prior_raw.astype(np.float64) * req.depth_factor
        depth = np.repeat((state.knobs.depth_scale * prior + state.knobs.depth_offset_m)[None], len(frames), axis=0)
        return new_job({"depths": depth.astype(np.float32)}, {})

    @app.post("/jobs/flow_extraction")
    def flow_extraction(req: FlowRequest) -> Any:
        state.requests.append(req.model_dump())
        sources = [s for s in (req.depth_npy_base64, req.depth_source_job_id, req.depth_video_mp4_base64) if s]
        if len(sources) != 1:
            raise HTTPException(422, f"exactly one depth source is required, got {len(sources)}")
        if req.depth_npy_base64 is None:
            raise HTTPException(422, "the fake only implements depth_npy_base64")
        frames = video(req.video_mp4_base64)
        depth = np.load(io.BytesIO(_b64(req.depth_npy_base64, "depth_npy_base64")), allow_pickle=False)
        depth = depth[..., 0] if depth.ndim == 4 else depth
        if depth.shape != frames.shape[:3]:
            raise HTTPException(422, f"depth {depth.shape} is not frame-matched to video {frames.shape[:3]}")
        p0 = grid_points(depth[0] * req.depth_scale, req.intrinsics, state.knobs.grid)
        coords = np.stack([rigid_motion(t, p0, state.knobs) for t in range(len(frames))]).astype(np.float32)
        vis = np.ones(coords.shape[:2], np.float32)
        vis[1::2, 0] = 0.0
        steps = [state.knobs.rot_step_deg] * (len(frames) - 1)
        evaluation = {"valid": True, "should_switch_to_hand": state.knobs.rot_step_deg > 45.0, "flow_switch_theta_deg": 45.0,
                      "max_rotation_deg": state.knobs.rot_step_deg, "rotation_degrees": steps, "failed_steps": [],
                      "reason": "fake rigid motion"}
        return new_job({"coords_3d": coords, "visibilities": vis}, {"object_flow_evaluation": evaluation})

    def done(job: dict[str, Any]) -> bool:
        return not state.knobs.never_complete and time.monotonic() - job["t0"] >= state.knobs.delay_s

    @app.get("/status/{job_id}")
    def status(job_id: str) -> Any:
        if state.knobs.malformed == "status":
            return Response(b"<html>oops</html>", media_type="text/html")
        job = state.jobs.get(job_id)
        if job is None or state.knobs.forget_jobs:
            return JSONResponse({"detail": "Job not found"}, status_code=404)
        if not done(job):
            return {"status": "queued", "timing": None, "error": None}
        if state.knobs.fail_with:
            return {"status": "failed", "timing": {"prepare_s": 0.0, "total_s": state.knobs.delay_s}, "error": state.knobs.fail_with}
        flags = {f"has_{name}": True for name in job["results"]}
        return {"status": "completed", "timing": {"prepare_s": 0.0, "total_s": state.knobs.delay_s}, "error": None,
                **flags, **job["extra"]}

    @app.get("/result/{job_id}/{name}")
    def result(job_id: str, name: str) -> Any:
        job = state.jobs.get(job_id)
        if job is None:
            return JSONResponse({"detail": "Job not found"}, status_code=404)
        if not done(job):
            return JSONResponse({"detail": "Not ready"}, status_code=404)
        if name not in job["results"]:
            return JSONResponse({"detail": f"{name} not available for this job"}, status_code=404)
        if state.knobs.malformed == name:
            return Response(b"definitely not npy", media_type="application/octet-stream")
        return _npy(job["results"][name])

    return app, state


# ----------------------------------------------------------------------------- hand flow

def synthetic_joints(frame_idx: int) -> np.ndarray:
    """(21, 3) joints of the fake right hand in frame ``frame_idx``: a fan of 5 fingers, moving +x."""
    joints = [np.zeros(3)]
    for f in range(5):
        direction = np.array([np.sin(0.3 * (f - 2)), -np.cos(0.3 * (f - 2)), 0.0])
        joints += [0.04 * direction * (j + 1) for j in range(4)]
    return np.asarray(joints) + np.array([0.01 * frame_idx, 0.0, 0.5])


def synthetic_mesh(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(42, 3) vertices (joints and a copy 5 mm behind) and (20, 3) faces between them."""
    vertices = np.concatenate([joints, joints + [0.0, 0.0, 0.005]])
    faces = np.array([[i, i + 1, i + 21] for i in range(20)])
    return vertices, faces


@dataclass(frozen=True)
class HandKnobs:
    """Behaviour of the fake hand-flow service.

    Attributes:
        error_status: if set, /predict answers this status with ``{"detail": error_detail}``.
        error_detail: the detail of that error.
        require_bgr_marker: reject (400) frames whose top-left red marker is not in channel 2.
        unavailable_first: the first N requests get HTTP 503.
        loaded_detector: a request naming another ``body_detector`` gets 409.
    """

    error_status: int | None = None
    error_detail: str = "HaMeR prediction failed: CUDA out of memory"
    require_bgr_marker: bool = True
    unavailable_first: int = 0
    loaded_detector: str = "vitdet"


class PredictRequest(BaseModel):
    rgb_videob64: str = Field(validation_alias=AliasChoices("rgb_videob64", "rgb_video_b64"))
    camera_intrinsics: list[Any] | None = Field(default=None, validation_alias=AliasChoices("camera_intrinsics",
                                                                                           "intrinsics"))
    batch_size: int = Field(default=8, ge=1)
    stride: int = Field(default=1, ge=1)
    max_frames: int = -1
    return_mesh_arrays: bool = True
    body_detector: str | None = None


@dataclass
class FakeHandState:
    """Its knobs, received requests (without the video) and the channel means of the marker patch seen."""

    knobs: HandKnobs = field(default_factory=HandKnobs)
    requests: list[dict[str, Any]] = field(default_factory=list)
    marker_means: list[list[float]] = field(default_factory=list)
    counter: dict[str, int] = field(default_factory=dict)

    def reset(self, knobs: HandKnobs) -> None:
        """Forget everything and behave as ``knobs`` says from the next request on."""
        self.knobs = knobs
        self.requests.clear()
        self.marker_means.clear()
        self.counter.clear()


def _intrinsics_matrix(raw: list[Any] | None, width: int, height: int) -> np.ndarray:
    if raw is None:
        f = 0.8 * max(width, height)
        return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    arr = np.asarray(raw, dtype=np.float64)
    if (arr.ndim == 2 and arr.shape[1] == 4) or (arr.ndim == 3 and arr.shape[1:] == (3, 3)):
        arr = arr[0]
    if arr.shape == (4,):
        fx, fy, cx, cy = arr
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if arr.shape == (3, 3):
        return arr
    raise HTTPException(400, f"camera_intrinsics has shape {np.asarray(raw).shape}; expected [3,3], [T,3,3], [4] or [T,4]")


def make_hand_app(knobs: HandKnobs = HandKnobs()) -> tuple[FastAPI, FakeHandState]:
    """The fake hand-flow service and its state."""
    app, state = FastAPI(title="fake NovaPlan hand flow"), FakeHandState(knobs=knobs)
    count_requests_503(app, state)

    @app.get("/health")
    def health() -> Any:
        return {"ok": True, "service": "novaplan-hand-flow", "backend": "hamer", "hamer_dir": "/fake",
                "runtime_loaded": True, "default_body_detector": state.knobs.loaded_detector}

    @app.post("/predict")
    def predict(req: PredictRequest) -> Any:
        state.requests.append(req.model_dump(exclude={"rgb_videob64"}))
        if req.max_frames == 0:
            raise HTTPException(422, "max_frames must be -1 or > 0")
        if state.knobs.error_status is not None:
            raise HTTPException(state.knobs.error_status, state.knobs.error_detail)
        if req.body_detector not in (None, state.knobs.loaded_detector):
            raise HTTPException(409, f"body_detector {req.body_detector!r} differs from the loaded "
                                     f"{state.knobs.loaded_detector!r}")
        try:
            video = np.load(io.BytesIO(base64.b64decode(req.rgb_videob64, validate=True)), allow_pickle=False)
        except ValueError as exc:
            raise HTTPException(400, f"could not decode rgb_videob64 as a .npy array: {exc}") from None
        if video.ndim != 4 or video.shape[3] != 3:
            raise HTTPException(400, f"rgb_videob64 must hold a (T,H,W,3) array, got {video.shape}")
        means = video[:, :MARKER_PX, :MARKER_PX].reshape(-1, 3).astype(np.float64).mean(axis=0)
        state.marker_means.append(means.tolist())
        if state.knobs.require_bgr_marker and not (means[2] > 200 and means[0] < 60):
            raise HTTPException(400, f"red marker patch arrived with channel means {means.round(1).tolist()}: "
                                     "expected red in channel 2 (BGR order); frames look RGB")
        T, H, W = video.shape[:3]
        K = _intrinsics_matrix(req.camera_intrinsics, W, H)
        indices = list(range(0, T, req.stride))[: req.max_frames if req.max_frames > 0 else None]
        meshes = []
        for f in indices if req.return_mesh_arrays else []:
            joints = synthetic_joints(f)
            vertices, faces = synthetic_mesh(joints)
            names = ("mcp", "pip", "dip", "tip")
            fingers = {n: {p: joints[1 + 4 * i + j].tolist() for j, p in enumerate(names)}
                       for i, n in enumerate(("thumb", "index", "middle", "ring", "pinky"))}
            semantic = {"frame": "cam", "wrist": joints[0].tolist(), "fingers": fingers,
                        "keypoints_3d": joints.tolist(), "index_tip": joints[8].tolist()}
            meshes.append({"frame_idx": f, "hand_id": 0, "is_right": True, "vertices": vertices.tolist(),
                           "vertices_weak": vertices.tolist(), "verts_local": (vertices - joints[0]).tolist(),
                           "verts_rot": (vertices - joints[0]).tolist(), "faces": faces.tolist(),
                           "semantic_xyz": semantic, "semantic_xyz_weak": semantic, "R_pnp": np.eye(3).tolist(),
                           "t_pnp": joints[0].tolist(), "t_weak": joints[0].tolist(), "ok_pnp": True,
                           "pnp_reprojection_error": 0.5, "K_REAL": K.tolist(), "K_WEAK": K.tolist()})
        return {"ok": True, "out_folder": None, "num_frames": T, "real_meshes": meshes, "timing": {"total_s": 0.01}}

    return app, state
