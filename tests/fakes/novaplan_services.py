"""Fake NovaPlan video service (contract section 1) and ``serve``, which runs any fake app on 127.0.0.1.

The video fake renders real MP4s: the (resized) first frame with a filled square
of colour ``SQUARE_COLOURS[k - 1]`` moving along ``square_centre``; its flow image
is a PNG filled with ``flow_colour(k)``, k being the 1-based sub-job number.
Jobs go queued -> processing -> completed after ``delay_s``. ``VideoKnobs`` injects
the failure modes. The object-flow and hand-flow fakes live in ``novaplan_flow_hand``.
"""

from __future__ import annotations

import base64
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import imageio.v3 as iio
import numpy as np
import uvicorn
from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

SQUARE_COLOURS = ((255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0))
"""RGB colour of the moving square of sub-job k (index k - 1, cycling)."""
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0


@contextmanager
def serve(app: FastAPI) -> Iterator[str]:
    """Run ``app`` with uvicorn in a daemon thread on 127.0.0.1, on a free port.

    Yields:
        The base URL, e.g. ``http://127.0.0.1:54321``.

    Raises:
        RuntimeError: the server did not start within ``START_TIMEOUT_S``.
    """
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True, name=f"fake-{port}")
    thread.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        if not server.started:
            raise RuntimeError(f"fake server on port {port} did not start within {START_TIMEOUT_S} s")
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=STOP_TIMEOUT_S)
        sock.close()


def free_closed_port() -> int:
    """A port that was free a moment ago and has nothing listening on it (for 'unreachable' tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def count_requests_503(app: FastAPI, state: Any) -> None:
    """Make ``app`` answer 503 to its first ``state.knobs.unavailable_first`` requests.

    ``state.counter["requests"]`` counts every request since the last ``state.reset``.
    """

    @app.middleware("http")
    async def _unavailable(request: Request, call_next: Any) -> Any:
        state.counter["requests"] = state.counter.get("requests", 0) + 1
        if state.counter["requests"] <= state.knobs.unavailable_first:
            return JSONResponse({"detail": "service warming up"}, status_code=503)
        return await call_next(request)


def square_centre(t: int, num_frames: int, width: int, height: int) -> tuple[float, float]:
    """(x, y) pixel centre of the square in frame t: left to right and slightly downwards."""
    s = t / max(1, num_frames - 1)
    return 0.2 * width + 0.6 * width * s, 0.4 * height + 0.2 * height * s


def square_side(width: int, height: int) -> int:
    """Side of the rendered square, pixels."""
    return max(4, min(width, height) // 6)


def flow_colour(k: int) -> tuple[int, int, int]:
    """RGB fill of the flow image of sub-job k."""
    return (40 * k) % 256, 200, (255 - 40 * k) % 256


def render_video(background: np.ndarray, k: int, num_frames: int, width: int, height: int) -> np.ndarray:
    """(T, H, W, 3) uint8 RGB: ``background`` resized, with sub-job k's square along ``square_centre``."""
    base = cv2.resize(background, (width, height), interpolation=cv2.INTER_AREA)
    half = square_side(width, height) / 2.0
    frames = np.repeat(base[None], num_frames, axis=0)
    colour = SQUARE_COLOURS[(k - 1) % len(SQUARE_COLOURS)]
    for t in range(num_frames):
        x, y = square_centre(t, num_frames, width, height)
        x0, y0 = int(round(x - half)), int(round(y - half))
        x1, y1 = int(round(x + half)), int(round(y + half))
        frames[t, max(0, y0):y1, max(0, x0):x1] = colour
    return frames


def encode_video(frames: np.ndarray, fps: int) -> bytes:
    """H.264 MP4 bytes through imageio-ffmpeg (even sizes only, like Wan's outputs)."""
    return iio.imwrite("<bytes>", frames, extension=".mp4", plugin="FFMPEG", fps=fps, codec="libx264",
                       quality=8, macro_block_size=1)


def render_flow_png(k: int, width: int, height: int, num_frames: int) -> bytes:
    """PNG of sub-job k's flow overlay: filled with ``flow_colour(k)``, the square's path in white."""
    image = np.empty((height, width, 3), np.uint8)
    image[:] = flow_colour(k)
    pts = np.array([square_centre(t, num_frames, width, height) for t in range(num_frames)], np.int32)
    cv2.polylines(image, [pts.reshape(-1, 1, 2)], False, (255, 255, 255), 1)
    ok, buf = cv2.imencode(".png", image[..., ::-1])
    if not ok:
        raise RuntimeError("PNG encoding failed in the fake")
    return buf.tobytes()


@dataclass(frozen=True)
class VideoKnobs:
    """Behaviour of the fake video service.

    Attributes:
        contract_version: reported by /health (the client needs >= 3).
        wan_full_inline_flow: reported by /health.
        delay_s: a job is queued for the first half of this, then processing, then done, seconds.
        fail_with: if set, jobs end ``failed`` with this error.
        never_complete: jobs stay ``processing`` forever.
        unavailable_first: the first N requests (any endpoint) get HTTP 503.
        malformed: endpoint whose answer is garbage: health, submit, status or binary.
        forget_jobs: /status answers ``not_found`` (as after a server restart).
        no_flow_for: sub-job numbers k (1-based) that produce no flow image.
    """

    contract_version: int = 3
    wan_full_inline_flow: bool = True
    delay_s: float = 0.3
    fail_with: str | None = None
    never_complete: bool = False
    unavailable_first: int = 0
    malformed: Literal["health", "submit", "status", "binary"] | None = None
    forget_jobs: bool = False
    no_flow_for: frozenset[int] = frozenset()


class JobRequest(BaseModel):
    """POST /submit body (the contract's fields; unknown fields are ignored like the real server)."""

    mode: Literal["full", "generate_only", "flow_only"] = "full"
    prompt: str | None = "A single human right hand performs the requested action."
    negative_prompt: str | None = None
    first_frame_base64: str | None = None
    last_frame_base64: str | None = None
    fast_mode: bool = True
    seed: int = 0
    width: int = Field(default=1280, gt=0)
    height: int = Field(default=720, gt=0)
    frames: int = Field(default=41, gt=0)
    fps: int = Field(default=16, gt=0)
    num_videos: int = Field(default=1, gt=0)
    mask_prompt: str = Field(default="object", min_length=1)


@dataclass
class FakeVideoState:
    """What the fake saw and holds: its knobs, submitted bodies, jobs by id, a request counter."""

    knobs: VideoKnobs = field(default_factory=VideoKnobs)
    submissions: list[dict[str, Any]] = field(default_factory=list)
    jobs: dict[str, dict[str, Any]] = field(default_factory=dict)
    counter: dict[str, int] = field(default_factory=dict)

    def reset(self, knobs: VideoKnobs) -> None:
        """Forget everything and behave as ``knobs`` says from the next request on."""
        self.knobs = knobs
        self.submissions.clear()
        self.jobs.clear()
        self.counter.clear()


def _decode_image(b64: str, field_name: str) -> np.ndarray:
    try:
        data = base64.b64decode(b64, validate=True)
    except ValueError:
        raise HTTPException(422, f"{field_name} is not base64") from None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise HTTPException(422, f"{field_name} is not a decodable image")
    return bgr[..., ::-1]


def _complete(job_id: str, job: dict[str, Any], knobs: VideoKnobs) -> None:
    """Render the job's outputs and fill its completed status record."""
    req: JobRequest = job["request"]
    multi = req.num_videos > 1
    videos, flows, names, flow_names = {}, {}, [], []
    for k in range(1, req.num_videos + 1):
        tag = f"{job_id}_v{k}" if multi else job_id
        name = f"wan_{tag}_00001_.mp4"
        frames = render_video(job["first_frame"], k, req.frames, req.width, req.height)
        videos[name] = encode_video(frames, req.fps)
        names.append(name)
        if k not in knobs.no_flow_for:
            flow_names.append(f"flow_{tag}_00001_.png")
            flows[flow_names[-1]] = render_flow_png(k, req.width, req.height, req.frames)
    job.update(videos=videos, flows=flows)
    job["record"] = {
        "status": "completed", "timing": {"prepare_s": 0.0, "comfy_processing_s": knobs.delay_s,
                                          "total_s": knobs.delay_s, "node_breakdown": []},
        "wan_video": names[0], "all_videos": names,
        "video_outputs": [{"filename": n, "subfolder": "", "type": "output"} for n in names],
        "flow_images": [{"filename": n, "subfolder": "", "type": "output"} for n in flow_names],
    }
    if multi:
        job["record"].update(generated_videos=len(names), num_videos_generated=len(names))


def make_video_app(knobs: VideoKnobs = VideoKnobs()) -> tuple[FastAPI, FakeVideoState]:
    """The fake video service and its state (``state.reset(knobs)`` reconfigures a running server)."""
    app, state = FastAPI(title="fake NovaPlan video"), FakeVideoState(knobs=knobs)
    count_requests_503(app, state)
    garbage = Response(b"{not json", media_type="application/json")

    @app.get("/health")
    def health() -> Any:
        if state.knobs.malformed == "health":
            return garbage
        return {"status": "ok", "contract_version": state.knobs.contract_version,
                "wan_full_inline_flow": state.knobs.wan_full_inline_flow, "flow_only_available": True,
                "worker_count": 1, "mode_aware_worker_affinity": True,
                "workers": [{"worker": "fake", "busy": False, "estimated_residency": "cold",
                             "completed_jobs": 0, "last_mode": None}]}

    @app.post("/submit")
    def submit(req: JobRequest) -> Any:
        if req.mode in ("full", "generate_only") and not req.first_frame_base64:
            raise HTTPException(422, "first_frame_base64 is required for video generation")
        first = _decode_image(req.first_frame_base64 or "", "first_frame_base64")
        if req.last_frame_base64:
            _decode_image(req.last_frame_base64, "last_frame_base64")
        state.submissions.append(req.model_dump())
        if state.knobs.malformed == "submit":
            return {"id": "missing-job_id-field"}
        job_id = uuid.uuid4().hex
        state.jobs[job_id] = {"request": req, "first_frame": first, "t0": time.monotonic(),
                              "record": {"status": "queued"}}
        return {"job_id": job_id}

    @app.get("/status/{job_id}")
    def status(job_id: str) -> Any:
        if state.knobs.malformed == "status":
            return garbage
        job = state.jobs.get(job_id)
        if job is None or state.knobs.forget_jobs:
            return {"status": "not_found"}
        elapsed = time.monotonic() - job["t0"]
        if job["record"]["status"] in ("queued", "processing"):
            if state.knobs.never_complete or elapsed < state.knobs.delay_s:
                job["record"] = {"status": "queued" if elapsed < state.knobs.delay_s / 2 and not state.knobs.never_complete
                                 else "processing"}
            elif state.knobs.fail_with:
                job["record"] = {"status": "failed", "error": state.knobs.fail_with, "timing": {"total_s": elapsed}}
            else:
                _complete(job_id, job, state.knobs)
        return job["record"]

    @app.get("/result/{job_id}/binary")
    def binary(job_id: str) -> Any:
        job = state.jobs.get(job_id)
        if job is None or "videos" not in job:
            return Response(b"No video found", status_code=404, media_type="text/plain")
        if state.knobs.malformed == "binary":
            return Response(b"this is not an mp4", media_type="video/mp4")
        blobs = list(job["videos"].values())
        if len(blobs) == 1:
            return Response(blobs[0], media_type="video/mp4")
        boundary = f"----VideoBoundary{job_id}"
        chunks = []
        for i, blob in enumerate(blobs):
            chunks += [f"--{boundary}\r\nContent-Type: video/mp4\r\nContent-Disposition: inline; "
                       f"filename=video_{i + 1}.mp4\r\nX-Video-Index: {i}\r\n\r\n".encode(), blob, b"\r\n"]
        chunks.append(f"--{boundary}--\r\n".encode())
        return Response(b"".join(chunks), media_type=f"multipart/mixed; boundary={boundary}")

    @app.get("/result/{job_id}/all")
    def all_results(job_id: str) -> Any:
        job = state.jobs.get(job_id, {})

        def entries(blobs: dict[str, bytes]) -> list[dict[str, Any]]:
            return [{"filename": n, "subfolder": "", "size_bytes": len(b), "data_base64": base64.b64encode(b).decode()}
                    for n, b in blobs.items()]
        return {"job_id": job_id, "videos": entries(job.get("videos", {})), "flow_images": entries(job.get("flows", {}))}

    @app.get("/result/{job_id}/flow")
    def flow(job_id: str) -> Any:
        flows = list(state.jobs.get(job_id, {}).get("flows", {}).values())
        if not flows:
            return Response(b"Flow image not found", status_code=404, media_type="text/plain")
        return Response(flows[0], media_type="image/png")

    return app, state
