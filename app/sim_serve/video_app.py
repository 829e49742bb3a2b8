"""The simulated world as NovaPlan's video generation service (contract section 1, port 7000).

``POST /submit`` queues a job on the simulator's render thread; ``GET /status/{id}``
walks it through ``queued`` -> ``processing`` -> ``completed`` | ``failed``; the results
are the MP4 (``/result/{id}/binary``, multipart for several videos), every file as
base64 (``/result/{id}/all``) and the inline flow image (``/result/{id}/flow``).
``/health`` reports contract version 3 with inline flow, one worker (one GL context).
"""

from __future__ import annotations

import base64
import queue
import threading
import time
import uuid
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, HTTPException
from fastapi.responses import Response
from pydantic import BaseModel, Field

from novaplan_core.backends import media
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import BackendPayloadError, NovaPlanError
from novaplan_core.sim.serve.world_services import SimServices, VideoJob

CONTRACT_VERSION = 3
MAX_FRAMES = 241
"""Longest video the simulated model is asked for, frames."""


class SubmitRequest(BaseModel):
    """POST /submit body: the contract's fields (unknown fields are ignored, as by the real server)."""

    mode: Literal["full", "generate_only", "flow_only"] = "full"
    prompt: str = Field(default="A single human right hand performs the requested action.", min_length=1)
    negative_prompt: str | None = None
    first_frame_base64: str | None = None
    last_frame_base64: str | None = None
    fast_mode: bool = True
    seed: int = 0
    width: int = Field(default=1280, gt=0, le=4096)
    height: int = Field(default=720, gt=0, le=4096)
    frames: int = Field(default=41, ge=8, le=MAX_FRAMES)
    fps: int = Field(default=16, gt=0, le=240)
    num_videos: int = Field(default=1, gt=0, le=16)
    mask_prompt: str = Field(default="object", min_length=1)


def _image(b64: str, field: str) -> np.ndarray:
    try:
        return media.decode_image_rgb(media.b64decode(b64, what=field), what=field)
    except BackendPayloadError as exc:
        raise HTTPException(422, str(exc)) from None


class _Jobs:
    """Job records by id (in memory only, like the reference service)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.records: dict[str, dict[str, Any]] = {}
        self.videos: dict[str, list[tuple[str, bytes]]] = {}
        self.flows: dict[str, list[tuple[str, bytes]]] = {}


def make_video_app(services: SimServices, cfg: NovaPlanConfig | None = None) -> FastAPI:
    """The video service over ``services`` (its world, simulated video model and render thread)."""
    cfg = cfg or NovaPlanConfig()
    app = FastAPI(title="NovaPlan video service (simulated world)")
    jobs = _Jobs()

    @app.get("/health")
    def health() -> Any:
        with jobs.lock:
            done = sum(1 for r in jobs.records.values() if r["status"] == "completed")
            busy = any(r["status"] == "processing" for r in jobs.records.values())
        return {"status": "ok", "contract_version": CONTRACT_VERSION, "wan_full_inline_flow": True,
                "flow_only_available": False, "worker_count": 1, "mode_aware_worker_affinity": True,
                "workers": [{"worker": "sim-render", "busy": busy, "estimated_residency": "generation+flow",
                             "completed_jobs": done, "last_mode": "full" if done else None}],
                "backend": "simulated"}

    @app.post("/submit")
    def submit(req: SubmitRequest) -> Any:
        if req.mode == "flow_only":
            raise HTTPException(422, "mode 'flow_only' is not offered by the simulated video service; "
                                     "use 'full' or 'generate_only'")
        if not req.first_frame_base64:
            raise HTTPException(422, "first_frame_base64 is required for video generation")
        first = _image(req.first_frame_base64, "first_frame_base64")
        last = _image(req.last_frame_base64, "last_frame_base64") if req.last_frame_base64 else None
        h, w = services.world.scene.intrinsics.height, services.world.scene.intrinsics.width
        if (req.width, req.height) != (w, h):
            raise HTTPException(422, f"width x height = {req.width} x {req.height}; the simulated camera renders "
                                     f"{w} x {h}")
        job_id = uuid.uuid4().hex
        with jobs.lock:
            jobs.records[job_id] = {"status": "queued", "t0": time.monotonic()}
        multi = req.num_videos > 1

        def work() -> None:
            with jobs.lock:
                jobs.records[job_id]["status"] = "processing"
            t0 = time.monotonic()
            videos, flows = [], []
            for k in range(1, req.num_videos + 1):
                tag = f"{job_id}_v{k}" if multi else job_id
                rollout = services.imagine(VideoJob(
                    prompt=req.prompt, seed=req.seed + k - 1, num_frames=req.frames, fps=req.fps, width=req.width,
                    height=req.height, first_frame=first, last_frame=last, mask_prompt=req.mask_prompt))
                videos.append((f"wan_{tag}_00001_.mp4", media.encode_mp4(rollout.frames, fps=req.fps)))
                if req.mode == "full":
                    flows.append((f"flow_{tag}_00001_.png", media.encode_png_rgb(services.flow_image(rollout, cfg))))
            total = time.monotonic() - t0
            names = [n for n, _ in videos]
            record: dict[str, Any] = {
                "status": "completed",
                "timing": {"prepare_s": 0.0, "comfy_processing_s": total, "total_s": total, "node_breakdown": []},
                "wan_video": names[0], "all_videos": names,
                "video_outputs": [{"filename": n, "subfolder": "", "type": "output"} for n in names],
                "flow_images": [{"filename": n, "subfolder": "", "type": "output"} for n, _ in flows],
            }
            if multi:
                record.update(generated_videos=len(names), num_videos_generated=len(names))
            with jobs.lock:
                jobs.videos[job_id], jobs.flows[job_id] = videos, flows
                jobs.records[job_id] = record

        def done(_result: Any, error: BaseException | None) -> None:
            if error is not None:
                message = str(error) if isinstance(error, NovaPlanError) else f"{type(error).__name__}: {error}"
                with jobs.lock:
                    jobs.records[job_id] = {"status": "failed", "error": message}

        try:
            services.submit(work, done)
        except queue.Full:
            with jobs.lock:
                del jobs.records[job_id]
            raise HTTPException(503, "the simulator's render queue is full; try again shortly") from None
        return {"job_id": job_id}

    @app.get("/status/{job_id}")
    def status(job_id: str) -> Any:
        with jobs.lock:
            record = jobs.records.get(job_id)
            return {"status": "not_found"} if record is None else {k: v for k, v in record.items() if k != "t0"}

    @app.get("/result/{job_id}/binary")
    def binary(job_id: str) -> Any:
        with jobs.lock:
            blobs = [b for _, b in jobs.videos.get(job_id, [])]
        if not blobs:
            return Response(b"No video found", status_code=404, media_type="text/plain")
        if len(blobs) == 1:
            return Response(blobs[0], media_type="video/mp4")
        boundary = f"----VideoBoundary{job_id}"
        chunks: list[bytes] = []
        for i, blob in enumerate(blobs):
            chunks += [f"--{boundary}\r\nContent-Type: video/mp4\r\nContent-Disposition: inline; "
                       f"filename=video_{i + 1}.mp4\r\nX-Video-Index: {i}\r\n\r\n".encode(), blob, b"\r\n"]
        chunks.append(f"--{boundary}--\r\n".encode())
        return Response(b"".join(chunks), media_type=f"multipart/mixed; boundary={boundary}")

    @app.get("/result/{job_id}/all")
    def all_results(job_id: str) -> Any:
        with jobs.lock:
            videos, flows = jobs.videos.get(job_id, []), jobs.flows.get(job_id, [])

        def entries(blobs: list[tuple[str, bytes]]) -> list[dict[str, Any]]:
            return [{"filename": n, "subfolder": "", "size_bytes": len(b),
                     "data_base64": base64.b64encode(b).decode()} for n, b in blobs]
        return {"job_id": job_id, "videos": entries(videos), "flow_images": entries(flows)}

    @app.get("/result/{job_id}/flow")
    def flow(job_id: str) -> Any:
        with jobs.lock:
            flows = jobs.flows.get(job_id, [])
        if not flows:
            return Response(b"Flow image not found", status_code=404, media_type="text/plain")
        return Response(flows[0][1], media_type="image/png")

    return app
