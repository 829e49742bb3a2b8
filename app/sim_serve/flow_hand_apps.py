"""The simulated world as NovaPlan's object-flow service (section 2, :7001) and hand-flow service (section 3, :8080).

Object flow: ``POST /jobs/depth_estimation`` returns the simulated monocular depth of a
video the simulator rendered, calibrated on frame 0 against the sensor prior with one
affine RANSAC fit (the contract's calibration); ``POST /jobs/flow_extraction`` tracks the
object named by ``mask_prompt`` with the core's colour masks and Lucas-Kanade tracks
lifted on the given depth (where the reference runs SAM3 + TAPIP3D) and evaluates it
with the section-6 rule. Jobs stay ``queued`` until ``completed`` or ``failed``, as the
reference's do; results are ``.npy`` arrays.

Hand flow: ``POST /predict`` estimates the hand of a rendered video with the simulated
HaMeR-like estimator and answers ``real_meshes`` records (camera frame, at the
estimator's unknown size, as HaMeR's are).
"""

from __future__ import annotations

import dataclasses
import io
import queue
import threading
import uuid
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, HTTPException
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from novaplan_core.backends import media
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import BackendPayloadError, NovaPlanError
from novaplan_core.perception.object_flow import object_flow
from novaplan_core.perception.segmentation import masks_video
from novaplan_core.planning.switching import object_flow_evaluation
from novaplan_core.sim.serve.world_services import SimServices

JOBS_KEPT = 128
"""Finished jobs whose results are kept (oldest dropped first)."""


class DepthRequest(BaseModel):
    """POST /jobs/depth_estimation body (the contract's required fields and the ones the simulator uses)."""

    model_config = ConfigDict(extra="ignore")
    task: Literal["depth_estimation"] = "depth_estimation"
    video_mp4_base64: str = Field(min_length=1)
    depth_prior_base64: str = Field(min_length=1)
    intrinsics: list[float] = Field(min_length=4, max_length=4)
    depth_factor: float = Field(default=0.001, gt=0)
    depth_model: Literal["moge2"] = "moge2"
    calibration_mode: Literal["affine"] = "affine"
    inlier_threshold: float = Field(default=0.15, gt=0)


class FlowRequest(BaseModel):
    """POST /jobs/flow_extraction body (``depth_npy_base64`` is the depth source the simulator takes)."""

    model_config = ConfigDict(extra="ignore")
    video_mp4_base64: str = Field(min_length=1)
    intrinsics: list[float] = Field(min_length=4, max_length=4)
    mask_prompt: str = Field(min_length=1)
    depth_npy_base64: str | None = None
    depth_source_job_id: str | None = None
    depth_video_mp4_base64: str | None = None
    depth_scale: float = Field(default=1.0, gt=0)
    flow_switch_theta_deg: float = Field(default=45.0, ge=0, le=180)


class PredictRequest(BaseModel):
    """POST /predict body."""

    model_config = ConfigDict(extra="ignore", populate_by_name=True)
    rgb_videob64: str | None = Field(default=None, alias="rgb_videob64")
    rgb_video_b64: str | None = None
    camera_intrinsics: list[Any] | None = None
    intrinsics: list[Any] | None = None
    stride: int = Field(default=1, ge=1)
    max_frames: int = -1
    return_mesh_arrays: bool = True
    out_folder: str | None = None


def _intrinsics(values: list[float], width: int, height: int, what: str) -> CameraIntrinsics:
    fx, fy, cx, cy = (float(v) for v in values)
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise HTTPException(422, f"{what} = {values}: need finite [fx, fy, cx, cy] with fx, fy > 0")
    return CameraIntrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy)


def _npy(array: np.ndarray) -> Response:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return Response(buf.getvalue(), media_type="application/octet-stream")


def make_object_flow_app(services: SimServices, cfg: NovaPlanConfig | None = None) -> FastAPI:
    """The object-flow / depth service over ``services``."""
    cfg = cfg or NovaPlanConfig()
    app = FastAPI(title="NovaPlan object-flow service (simulated world)")
    lock = threading.Lock()
    records: dict[str, dict[str, Any]] = {}
    results: dict[str, dict[str, np.ndarray]] = {}
    order: list[str] = []

    def finish(job_id: str, arrays: dict[str, np.ndarray] | None, extra: dict[str, Any], error: str | None) -> None:
        with lock:
            if error is not None:
                records[job_id] = {"status": "failed", "timing": None, "error": error}
                return
            kept = arrays or {}
            results[job_id] = kept
            records[job_id] = {"status": "completed", "timing": {"prepare_s": 0.0, "total_s": 0.0}, "error": None,
                               **{f"has_{k}": True for k in kept}, **extra}
            order.append(job_id)
            while len(order) > JOBS_KEPT:
                old = order.pop(0)
                results.pop(old, None)
                records.pop(old, None)

    def queue_job(work: Any) -> str:
        job_id = str(uuid.uuid4())
        with lock:
            records[job_id] = {"status": "queued", "timing": None, "error": None}

        def done(result: Any, error: BaseException | None) -> None:
            if error is not None:
                message = str(error) if isinstance(error, NovaPlanError) else f"{type(error).__name__}: {error}"
                finish(job_id, None, {}, message)
            else:
                finish(job_id, result[0], result[1], None)

        try:
            services.submit(work, done)
        except queue.Full:
            with lock:
                del records[job_id]
            raise HTTPException(503, "the simulator's job queue is full; try again shortly") from None
        return job_id

    def video(b64: str, what: str) -> np.ndarray:
        try:
            return media.decode_mp4(media.b64decode(b64, what=what), what=what)
        except BackendPayloadError as exc:
            raise HTTPException(422, str(exc)) from None

    @app.post("/jobs/depth_estimation")
    def depth_estimation(req: DepthRequest) -> Any:
        frames = video(req.video_mp4_base64, "video_mp4_base64")
        try:
            prior = media.decode_depth_png(media.b64decode(req.depth_prior_base64, what="depth_prior_base64"),
                                           what="depth_prior_base64", depth_factor=req.depth_factor)
        except BackendPayloadError as exc:
            raise HTTPException(422, str(exc)) from None
        if prior.shape != frames.shape[1:3]:
            raise HTTPException(422, f"depth_prior is {prior.shape[1]}x{prior.shape[0]}; the video is "
                                     f"{frames.shape[2]}x{frames.shape[1]}")
        _intrinsics(req.intrinsics, frames.shape[2], frames.shape[1], "intrinsics")
        depth_cfg = dataclasses.replace(cfg.depth, inlier_threshold_m=req.inlier_threshold)
        return {"status": "queued", "job_id": queue_job(
            lambda: ({"depths": services.metric_depth(frames, prior, depth_cfg)}, {}))}

    @app.post("/jobs/flow_extraction")
    def flow_extraction(req: FlowRequest) -> Any:
        if req.depth_npy_base64 is None:
            raise HTTPException(422, "the simulated service takes its depth as depth_npy_base64 (metric, [T,H,W]); "
                                     "depth_source_job_id and depth_video_mp4_base64 are not offered")
        frames = video(req.video_mp4_base64, "video_mp4_base64")
        try:
            depth = media.load_npy(media.b64decode(req.depth_npy_base64, what="depth_npy_base64"),
                                   what="depth_npy_base64").astype(np.float32) * float(req.depth_scale)
        except BackendPayloadError as exc:
            raise HTTPException(422, str(exc)) from None
        if depth.ndim == 4 and depth.shape[3] == 1:
            depth = depth[..., 0]
        if depth.shape != frames.shape[:3]:
            raise HTTPException(422, f"depth_npy is {depth.shape}; the video is (T, H, W) = {frames.shape[:3]}")
        K = _intrinsics(req.intrinsics, frames.shape[2], frames.shape[1], "intrinsics")

        def work() -> tuple[dict[str, np.ndarray], dict[str, Any]]:
            masks = masks_video(frames, req.mask_prompt)
            flow = object_flow(frames, depth, masks, K, cfg.object_flow)
            arrays = {"coords_3d": np.nan_to_num(flow.points).astype(np.float32),
                      "visibilities": flow.visible.astype(np.float32),
                      "intrinsics": np.repeat(K.K[None], len(frames), axis=0),
                      "extrinsics": np.repeat(np.eye(4)[None], len(frames), axis=0)}
            evaluation = object_flow_evaluation(flow, req.flow_switch_theta_deg, cfg.switch.min_rotation_points)
            return arrays, {"object_flow_evaluation": evaluation}

        return {"status": "queued", "job_id": queue_job(work)}

    @app.get("/status/{job_id}")
    def status(job_id: str) -> Any:
        with lock:
            record = records.get(job_id)
        if record is None:
            return JSONResponse({"detail": "Job not found"}, status_code=404)
        return record

    @app.get("/result/{job_id}/{name}")
    def result(job_id: str, name: str) -> Any:
        with lock:
            record, arrays = records.get(job_id), results.get(job_id)
        if record is None:
            return JSONResponse({"detail": "Job not found"}, status_code=404)
        if arrays is None:
            return JSONResponse({"detail": "Not ready"}, status_code=404)
        if name not in arrays:
            return JSONResponse({"detail": f"{name} is not an artifact of this job; it has {sorted(arrays)}"},
                                status_code=404)
        return _npy(arrays[name])

    return app


def make_hand_flow_app(services: SimServices, timeout_s: float = 600.0) -> FastAPI:
    """The hand-flow service over ``services``: HaMeR-like meshes of the simulator's own videos."""
    app = FastAPI(title="NovaPlan hand-flow service (simulated world)")

    @app.get("/health")
    def health() -> Any:
        return {"ok": True, "service": "novaplan-hand-flow", "backend": "simulated-hamer", "hamer_dir": None,
                "runtime_loaded": True, "default_body_detector": "simulated"}

    @app.post("/predict")
    def predict(req: PredictRequest) -> Any:
        b64 = req.rgb_videob64 or req.rgb_video_b64
        if not b64:
            raise HTTPException(422, "rgb_videob64 is required: base64 numpy.save bytes of a (T, H, W, 3) video")
        if req.max_frames == 0:
            raise HTTPException(422, "max_frames=0 selects no frame; give -1 (all) or a count > 0")
        try:
            bgr = media.load_npy(media.b64decode(b64, what="rgb_videob64"), what="rgb_videob64")
        except BackendPayloadError as exc:
            raise HTTPException(400, str(exc)) from None
        if bgr.ndim != 4 or bgr.shape[3] != 3:
            raise HTTPException(400, f"rgb_videob64 is {bgr.shape}; expected (T, H, W, 3)")
        if bgr.dtype != np.uint8:
            arr = bgr.astype(np.float64)
            bgr = np.clip(arr * 255.0 if arr.max() <= 1.0 else arr, 0, 255).astype(np.uint8)
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        T, H, W = rgb.shape[:3]
        values = req.camera_intrinsics or req.intrinsics
        K = None
        if values is not None:
            flat = np.asarray(values, dtype=float)
            if flat.shape == (3, 3):
                flat = np.array([flat[0, 0], flat[1, 1], flat[0, 2], flat[1, 2]])
            if flat.shape != (4,):
                raise HTTPException(400, f"camera_intrinsics has shape {flat.shape}; the simulated service takes "
                                         "[fx, fy, cx, cy] or a 3x3 matrix")
            K = _intrinsics(list(flat), W, H, "camera_intrinsics")
        try:
            est = services.run_sync(lambda: services.hands_of(rgb, K), timeout_s=timeout_s)
        except NovaPlanError as exc:
            raise HTTPException(400, str(exc)) from None
        frames = list(range(0, T, req.stride))
        if req.max_frames > 0:
            frames = frames[:req.max_frames]
        meshes = []
        for t in frames:
            if not est.valid[t]:
                continue
            joints = np.asarray(est.joints[t], dtype=float)
            verts = est.vertices[t]
            record: dict[str, Any] = {
                "frame_idx": int(t), "hand_id": 0, "is_right": bool(est.is_right),
                "semantic_xyz": {"frame": "cam", "wrist": joints[0].tolist(), "keypoints_3d": joints.tolist(),
                                 "index_tip": joints[8].tolist()},
                "ok_pnp": True,
            }
            if req.return_mesh_arrays and verts is not None:
                record["vertices"] = np.asarray(verts, dtype=float).tolist()
                record["faces"] = np.asarray(est.faces, dtype=int).tolist()
            meshes.append(record)
        return {"ok": True, "out_folder": req.out_folder, "num_frames": T, "real_meshes": meshes,
                "timing": {"total_s": 0.0}}

    return app
