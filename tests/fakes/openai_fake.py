"""An in-process OpenAI-compatible server: ``/v1/chat/completions`` and the ``/v1/videos`` job API.

``FakeOpenAI`` holds the knobs and records every request; ``running(fake)`` serves its
FastAPI app with uvicorn on a daemon thread at 127.0.0.1 on a free port and yields the
``.../v1`` base URL. Knobs can be changed while the server runs.

Chat: replies come from ``chat_script`` (consumed in order) and then ``chat_default``.
An entry is a dict (sent as its JSON text), a str (sent verbatim, e.g. malformed JSON),
or ``Status(code)`` (an OpenAI-style error; 5xx carry ``retry-after-ms`` so the client's
retries are quick). ``chat_delay_s`` delays every answer; a model not in ``models`` gets
404 ``model_not_found``; the key ``"bad-key"`` gets 401.

Videos: ``video_mode`` is "ok" (completed after ``polls_to_complete`` polls; the MP4 is a
red square moving left to right over the input reference), "fail" (status failed with
``FAIL_MESSAGE``), "stuck" (in_progress forever), "lost" (the job is forgotten right after
creation, as after a restart) or "sync" (the POST answers ``{"data": [{"b64_json": ...}]}``).
Unknown ids get 404. Multipart bodies are parsed with the standard library (no
python-multipart needed); JSON bodies are accepted too.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import email.parser
import email.policy
import itertools
import json
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import imageio_ffmpeg
import numpy as np
import uvicorn
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

FAIL_MESSAGE = "fake: CUDA out of memory while denoising"
SQUARE_PX = 16
VIDEO_MODES = ("ok", "fail", "stuck", "lost", "sync")


@dataclass(frozen=True)
class Status:
    """A scripted HTTP error answer."""

    code: int
    message: str = "fake server error"


def _error(code: int, message: str, err_type: str, err_code: str | None = None, headers: dict | None = None):
    body = {"error": {"message": message, "type": err_type, "param": None, "code": err_code}}
    return JSONResponse(body, status_code=code, headers=headers)


def decode_data_url(url: str) -> np.ndarray:
    """(H, W, 3) RGB uint8 of a ``data:image/...;base64,`` URL."""
    head, _, b64 = url.partition(",")
    if not head.startswith("data:image/") or ";base64" not in head:
        raise ValueError(f"not a base64 image data URL: {url[:40]!r}")
    return _decode_image(base64.b64decode(b64))


def _decode_image(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{len(data)} bytes are not a decodable image")
    return bgr[:, :, ::-1].copy()


def moving_square_mp4(background: np.ndarray | None, width: int, height: int, frames: int, fps: int) -> bytes:
    """H.264 MP4 bytes: a red SQUARE_PX square crossing the frame left to right at mid height."""
    if background is None:
        base = np.full((height, width, 3), 60, np.uint8)
    else:
        base = cv2.resize(background, (width, height), interpolation=cv2.INTER_AREA)
    y0 = (height - SQUARE_PX) // 2
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "fake.mp4")
        writer = imageio_ffmpeg.write_frames(path, (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                             macro_block_size=1, output_params=["-preset", "ultrafast", "-crf", "18"])
        writer.send(None)
        for t in range(frames):
            x0 = round(t * (width - SQUARE_PX) / max(frames - 1, 1))
            frame = base.copy()
            frame[y0:y0 + SQUARE_PX, x0:x0 + SQUARE_PX] = (255, 0, 0)
            writer.send(np.ascontiguousarray(frame))
        writer.close()
        return Path(path).read_bytes()


def _parse_multipart(content_type: str, body: bytes) -> tuple[dict[str, str], dict[str, bytes]]:
    msg = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(
        f"Content-Type: {content_type}\r\nMIME-Version: 1.0\r\n\r\n".encode() + body)
    fields: dict[str, str] = {}
    files: dict[str, bytes] = {}
    for part in msg.iter_parts():
        name = str(part.get_param("name", header="content-disposition"))
        payload = part.get_payload(decode=True)
        data = payload if isinstance(payload, bytes) else b""
        if part.get_filename() is not None:
            files[name] = data
        else:
            fields[name] = data.decode()
    return fields, files


class FakeOpenAI:
    """State and FastAPI app of the fake server (see the module docstring for the knobs)."""

    def __init__(self, models: tuple[str, ...] = ("fake-vlm",), video_models: tuple[str, ...] = ("fake-wan",)):
        self.models = set(models) | set(video_models)
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self.reset()
        self.app = self._build()

    def reset(self) -> None:
        """Default knobs, empty records and no jobs (to reuse one running server across tests)."""
        self.chat_script: list[Any] = []
        self.chat_default: Any = {"success": True, "reason": "default fake answer"}
        self.chat_delay_s = 0.0
        self.chat_requests: list[dict] = []
        """Request bodies as received, plus ``_images``: decoded (H, W, 3) arrays of the image parts."""
        self.video_mode = "ok"
        self.polls_to_complete = 2
        self.video_requests: list[dict] = []
        """Form fields of each POST /v1/videos, plus ``_image``: the decoded input_reference (or None)."""
        self.jobs: dict[str, dict] = {}

    # ---- chat -------------------------------------------------------------------------------------------
    def _next_chat(self) -> Any:
        with self._lock:
            return self.chat_script.pop(0) if self.chat_script else self.chat_default

    async def _chat(self, request: Request) -> Response:
        body = await request.json()
        images = [decode_data_url(part["image_url"]["url"])
                  for msg in body.get("messages", []) if isinstance(msg.get("content"), list)
                  for part in msg["content"] if part.get("type") == "image_url"]
        with self._lock:
            self.chat_requests.append({**body, "_images": images})
        if request.headers.get("authorization") == "Bearer bad-key":
            return _error(401, "Incorrect API key provided: bad-key", "invalid_request_error", "invalid_api_key")
        if body.get("model") not in self.models:
            return _error(404, f"The model `{body.get('model')}` does not exist.", "invalid_request_error",
                          "model_not_found")
        answer = self._next_chat()
        if self.chat_delay_s:
            await asyncio.sleep(self.chat_delay_s)
        if isinstance(answer, Status):
            return _error(answer.code, answer.message, "server_error" if answer.code >= 500 else "invalid_request_error",
                          headers={"retry-after-ms": "20"} if answer.code >= 500 else None)
        content = answer if isinstance(answer, str) else json.dumps(answer)
        return JSONResponse({
            "id": f"chatcmpl-fake-{next(self._ids)}", "object": "chat.completion", "created": int(time.time()),
            "model": body["model"],
            "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
        })

    # ---- videos -----------------------------------------------------------------------------------------
    def _record(self, job: dict) -> dict:
        keys = ("id", "object", "model", "status", "progress", "created_at", "size", "seconds", "prompt", "error")
        return {k: job.get(k) for k in keys}

    async def _create_video(self, request: Request) -> Response:
        ctype = request.headers.get("content-type", "")
        raw = await request.body()
        if ctype.startswith("multipart/form-data"):
            fields, files = _parse_multipart(ctype, raw)
        else:
            fields, files = {k: str(v) for k, v in json.loads(raw or b"{}").items()}, {}
        image = _decode_image(files["input_reference"]) if "input_reference" in files else None
        with self._lock:
            self.video_requests.append({**fields, "_image": image})
        if fields.get("model") not in self.models:
            return _error(404, f"The model `{fields.get('model')}` does not exist.", "invalid_request_error",
                          "model_not_found")
        width, height = (int(v) for v in fields.get("size", "160x128").split("x"))
        fps = int(fields.get("fps", 16))
        frames = int(fields.get("num_frames") or int(fields.get("seconds", 2)) * fps)
        job = {"id": f"video_fake_{next(self._ids)}", "object": "video", "model": fields["model"], "status": "queued",
               "progress": 0, "created_at": int(time.time()), "size": fields.get("size"),
               "seconds": fields.get("seconds", "4"), "prompt": fields.get("prompt"), "error": None, "polls": 0,
               "mp4": None}
        render = (image, width, height, frames, fps)
        if self.video_mode == "sync":
            mp4 = moving_square_mp4(*render)
            return JSONResponse({"created": job["created_at"], "data": [{"b64_json": base64.b64encode(mp4).decode()}]})
        job["render"] = render
        if self.video_mode != "lost":
            with self._lock:
                self.jobs[str(job["id"])] = job
        return JSONResponse(self._record(job))

    def _job_or_404(self, video_id: str) -> dict | Response:
        job = self.jobs.get(video_id)
        if job is None:
            return _error(404, f"Video '{video_id}' not found", "invalid_request_error", "not_found")
        return job

    async def _get_video(self, video_id: str) -> Response:
        job = self._job_or_404(video_id)
        if isinstance(job, Response):
            return job
        job["polls"] += 1
        if job["status"] in ("queued", "in_progress"):
            if self.video_mode == "fail":
                job.update(status="failed", error={"code": "generation_failed", "message": FAIL_MESSAGE})
            elif self.video_mode == "stuck" or job["polls"] < self.polls_to_complete:
                job.update(status="in_progress", progress=min(95, 100 * job["polls"] // max(self.polls_to_complete, 1)))
            else:
                job["mp4"] = await asyncio.to_thread(moving_square_mp4, *job["render"])
                job.update(status="completed", progress=100)
        return JSONResponse(self._record(job))

    async def _video_content(self, video_id: str) -> Response:
        job = self._job_or_404(video_id)
        if isinstance(job, Response):
            return job
        if job["mp4"] is None:
            return _error(404, f"Video '{video_id}' is not ready (status {job['status']})", "invalid_request_error")
        return Response(job["mp4"], media_type="video/mp4")

    def _build(self) -> FastAPI:
        app = FastAPI(title="fake-openai")
        app.add_api_route("/v1/chat/completions", self._chat, methods=["POST"])
        app.add_api_route("/v1/videos", self._create_video, methods=["POST"])
        app.add_api_route("/v1/videos/{video_id}", self._get_video, methods=["GET"])
        app.add_api_route("/v1/videos/{video_id}/content", self._video_content, methods=["GET"])
        return app


@contextlib.contextmanager
def serve(app: FastAPI, *, start_timeout_s: float = 10.0, stop_timeout_s: float = 5.0) -> Iterator[str]:
    """Serve ``app`` on 127.0.0.1 (free port) in a daemon thread; yield ``http://127.0.0.1:<port>``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(app, log_level="warning", lifespan="off", timeout_graceful_shutdown=1)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name=f"fake-openai-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            sock.close()
            raise RuntimeError(f"fake server on port {port} did not start within {start_timeout_s} s")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(stop_timeout_s)
        if thread.is_alive():
            server.force_exit = True
            thread.join(stop_timeout_s)
        sock.close()


@contextlib.contextmanager
def running(fake: FakeOpenAI | None = None) -> Iterator[tuple[FakeOpenAI, str]]:
    """(fake, ``http://127.0.0.1:<port>/v1``) while the fake serves."""
    fake = fake or FakeOpenAI()
    with serve(fake.app) as root:
        yield fake, root + "/v1"


def closed_port_url() -> str:
    """A ``/v1`` URL on 127.0.0.1 where nothing listens (the port was free a moment ago)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/v1"
