"""VideoModel role over the OpenAI Videos API, as vLLM-Omni serves it for Wan 2.2 image-to-video.

Per requested video: ``POST /videos`` (multipart: ``prompt``, ``model``, ``size`` "WxH",
``seconds``, the first frame as the ``input_reference`` PNG file, and vLLM-Omni's
extension fields ``width``, ``height``, ``num_frames``, ``fps``, ``seed``,
``negative_prompt``), then ``GET /videos/{id}`` until ``completed`` or ``failed``,
then ``GET /videos/{id}/content`` for the MP4, decoded to (T, H, W, 3) RGB uint8.
All jobs of one call are submitted first and polled together. A server that
answers the POST synchronously with ``{"data": [{"b64_json": <mp4>}]}`` (older
vLLM-Omni) is accepted as well.

Transport: the ``openai`` client's ``videos`` resource when the installed package
has one, else plain ``httpx``. Configuration falls back to ``NOVAPLAN_VIDEOS_BASE_URL``
(required), ``NOVAPLAN_VIDEOS_MODEL`` and ``NOVAPLAN_VIDEOS_API_KEY`` / ``OPENAI_API_KEY``.
"""

from __future__ import annotations

import base64
import logging
import math
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import cv2
import httpx
import numpy as np
import openai

from novaplan_core.backends._http import call_deadline, deadline_client, first_env, openai_http_client
from novaplan_core.backends.openai_vlm import map_openai_error
from novaplan_core.backends.protocols import GeneratedVideo, ProgressCallback, VideoRequest
from novaplan_core.errors import (
    BackendError,
    BackendJobNotFound,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
)

_log = logging.getLogger(__name__)
DEFAULT_MODEL = "Wan-AI/Wan2.2-TI2V-5B-Diffusers"
_WAITING = {"queued", "in_progress", "processing", "pending", "running"}
_DONE = {"completed", "succeeded"}
_FAILED = {"failed", "cancelled", "canceled", "error", "expired"}


@dataclass(frozen=True)
class OpenAIVideosConfig:
    """Resolved settings of one Videos API endpoint."""

    base_url: str
    """Server root including ``/v1``, e.g. ``http://127.0.0.1:8091/v1``."""
    model: str = DEFAULT_MODEL
    api_key: str = field(default="EMPTY", repr=False)
    poll_interval_s: float = 1.0
    """First wait between status polls, seconds; grows x1.5 up to ``max_poll_interval_s``."""
    max_poll_interval_s: float = 5.0
    max_wait_s: float = 900.0
    """Bound on one ``generate`` call from submission to the last finished job, seconds."""
    request_timeout_s: float = 60.0
    """Total budget of each HTTP request (submit, poll, download) with its retries, seconds."""
    max_retries: int = 2
    send_extensions: bool = True
    """Send vLLM-Omni's width/height/num_frames/fps/seed/negative_prompt fields (off for OpenAI's own API)."""
    ignore_last_frame: bool = False
    """The Videos API has no last-frame input: False raises on a request with one, True drops it."""
    allow_partial: bool = False
    """With several videos, return the ones that finished when others failed (at least one)."""
    use_openai_client: bool | None = None
    """Transport: True the openai ``videos`` resource, False httpx, None the first available."""


def encode_png(image: np.ndarray, width: int, height: int) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB frame, resized (area filter) to width x height if needed.

    Raises:
        ConfigError: not an (H, W, 3) uint8 array.
    """
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
        raise ConfigError(f"first_frame must be (H, W, 3) uint8 RGB, got shape {arr.shape} dtype {arr.dtype}")
    if arr.shape[:2] != (height, width):
        arr = cv2.resize(arr, (width, height), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr[:, :, ::-1]))
    if not ok:
        raise ConfigError(f"PNG encoding failed for a frame of shape {arr.shape}")
    return buf.tobytes()


def decode_mp4(data: bytes) -> tuple[np.ndarray, float | None]:
    """Frames (T, H, W, 3) RGB uint8 and fps (None if unknown) of an MP4 file's bytes.

    Raises:
        BackendPayloadError: the bytes do not decode to at least one frame.
    """
    with tempfile.NamedTemporaryFile(suffix=".mp4") as f:
        f.write(data)
        f.flush()
        cap = cv2.VideoCapture(f.name)
        frames: list[np.ndarray] = []
        try:
            fps = float(cap.get(cv2.CAP_PROP_FPS)) if cap.isOpened() else 0.0
            while cap.isOpened():
                ok, bgr = cap.read()
                if not ok:
                    break
                frames.append(bgr[:, :, ::-1])
        finally:
            cap.release()
    if not frames:
        raise BackendPayloadError(f"video content ({len(data)} bytes, starting {data[:12]!r}) is not a "
                                  "decodable MP4; expected H.264 video")
    return np.ascontiguousarray(np.stack(frames)), (fps if fps > 0 else None)


class _OpenAITransport:
    """The openai package's ``client.videos`` (its Sora deprecation warnings silenced)."""

    def __init__(self, cfg: OpenAIVideosConfig):
        self.cfg = cfg
        self.client = openai.OpenAI(base_url=cfg.base_url, api_key=cfg.api_key,
                                    timeout=cfg.request_timeout_s, max_retries=cfg.max_retries,
                                    http_client=openai_http_client(timeout=cfg.request_timeout_s))

    def _call(self, what: str, fn: Any, *args: Any, job: bool = True, **kwargs: Any) -> Any:
        try:
            with call_deadline(self.cfg.request_timeout_s), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                # vLLM-Omni sends integer error codes where the Sora types say str: pydantic complains.
                warnings.filterwarnings("ignore", message="Pydantic serializer warnings", category=UserWarning)
                result = fn(*args, **kwargs)
                return result.to_dict() if hasattr(result, "to_dict") else result
        except openai.NotFoundError as exc:
            if job:
                raise BackendJobNotFound(f"{what}: HTTP 404 ({exc.message[:200]})") from exc
            raise map_openai_error(exc, what, self.cfg.model, self.cfg.request_timeout_s, 0) from exc
        except openai.OpenAIError as exc:
            raise map_openai_error(exc, what, self.cfg.model, self.cfg.request_timeout_s,
                                   self.cfg.max_retries) from exc
        except (ValueError, TypeError) as exc:  # a 200 whose body is not JSON (or not UTF-8)
            raise BackendPayloadError(f"{what} answered with a body that is not the JSON the Videos API "
                                      f"promises ({type(exc).__name__}: {str(exc)[:120]})") from exc

    def create(self, fields: dict, png: bytes, extra: dict, what: str) -> dict:
        return self._call(what, self.client.videos.create, **fields, job=False,
                          input_reference=("first_frame.png", png, "image/png"), extra_body=extra or None)

    def retrieve(self, job_id: str, what: str) -> dict:
        return self._call(what, self.client.videos.retrieve, job_id)

    def content(self, job_id: str, what: str) -> bytes:
        return self._call(what, self.client.videos.download_content, job_id).read()


class _HttpxTransport:
    """Plain httpx, for openai packages without a ``videos`` resource."""

    def __init__(self, cfg: OpenAIVideosConfig):
        self.cfg = cfg
        self.client = deadline_client(base_url=cfg.base_url.rstrip("/") + "/", timeout=cfg.request_timeout_s,
                                      headers={"Authorization": f"Bearer {cfg.api_key}"})

    def _send(self, what: str, method: str, path: str, job: bool = True, **kwargs: Any) -> httpx.Response:
        with call_deadline(self.cfg.request_timeout_s):
            return self._send_once(what, method, path, job, **kwargs)

    def _send_once(self, what: str, method: str, path: str, job: bool, **kwargs: Any) -> httpx.Response:
        """``_send`` under its deadline: bounded retries, then the answer mapped to our errors."""
        for attempt in range(self.cfg.max_retries + 1):
            try:
                resp = self.client.request(method, path, **kwargs)
            except httpx.TimeoutException as exc:
                if attempt == self.cfg.max_retries:
                    raise BackendTimeout(f"{what} did not answer within {self.cfg.request_timeout_s:g} s") from exc
                continue
            except httpx.TransportError as exc:
                if attempt == self.cfg.max_retries:
                    raise BackendUnavailable(f"{what} is unreachable: {exc}; is the server running?") from exc
                continue
            if resp.status_code < 500 or attempt == self.cfg.max_retries:
                break
            time.sleep(0.5 * 2**attempt)
        if resp.status_code == 404 and job:
            raise BackendJobNotFound(f"{what}: HTTP 404 ({resp.text[:200]})")
        if resp.status_code == 404:
            raise BackendError(f"{what}: HTTP 404 ({resp.text[:200]}); check that the server serves model "
                               f"{self.cfg.model!r} and that the base URL ends with /v1")
        if resp.status_code == 401:
            raise BackendError(f"{what} rejected the request (HTTP 401); check the API key")
        if resp.status_code >= 400:
            raise BackendError(f"{what} failed with HTTP {resp.status_code}: {resp.text[:300]}")
        return resp

    def _json(self, resp: httpx.Response, what: str) -> dict:
        try:
            body = resp.json()
        except ValueError:
            body = None
        if not isinstance(body, dict):
            raise BackendPayloadError(f"{what} answered {resp.text[:120]!r}; expected a JSON object")
        return body

    def create(self, fields: dict, png: bytes, extra: dict, what: str) -> dict:
        data = {k: str(v) for k, v in {**fields, **extra}.items()}
        files = {"input_reference": ("first_frame.png", png, "image/png")}
        return self._json(self._send(what, "POST", "videos", job=False, data=data, files=files), what)

    def retrieve(self, job_id: str, what: str) -> dict:
        return self._json(self._send(what, "GET", f"videos/{job_id}"), what)

    def content(self, job_id: str, what: str) -> bytes:
        return self._send(what, "GET", f"videos/{job_id}/content").content


class OpenAIVideosClient:
    """VideoModel protocol over ``/v1/videos``.

    Args:
        base_url: server root with ``/v1``; default ``NOVAPLAN_VIDEOS_BASE_URL``.
        model: default ``NOVAPLAN_VIDEOS_MODEL``, else ``DEFAULT_MODEL``.
        api_key: default ``NOVAPLAN_VIDEOS_API_KEY`` / ``OPENAI_API_KEY``, else ``EMPTY``.
        poll_interval_s, max_wait_s, **settings: see ``OpenAIVideosConfig``.

    Raises:
        ConfigError: no base URL, or a non-positive interval/timeout.
    """

    name = "openai"

    def __init__(self, base_url: str | None = None, model: str | None = None, api_key: str | None = None,
                 poll_interval_s: float = 1.0, max_wait_s: float = 900.0, **settings: Any):
        url = base_url or first_env("NOVAPLAN_VIDEOS_BASE_URL")
        if not url:
            raise ConfigError("no Videos API URL: pass base_url= or set NOVAPLAN_VIDEOS_BASE_URL "
                              "(e.g. http://127.0.0.1:8091/v1 for vLLM-Omni)")
        self.config = OpenAIVideosConfig(
            base_url=url.rstrip("/"), model=model or first_env("NOVAPLAN_VIDEOS_MODEL") or DEFAULT_MODEL,
            api_key=api_key or first_env("NOVAPLAN_VIDEOS_API_KEY", "OPENAI_API_KEY") or "EMPTY",
            poll_interval_s=float(poll_interval_s), max_wait_s=float(max_wait_s), **settings)
        cfg = self.config
        for key in ("poll_interval_s", "max_poll_interval_s", "max_wait_s", "request_timeout_s"):
            if not getattr(cfg, key) > 0:
                raise ConfigError(f"Videos {key} must be > 0 seconds, got {getattr(cfg, key)!r}")
        use_openai = cfg.use_openai_client
        if use_openai is None:
            use_openai = hasattr(openai.OpenAI, "videos") or hasattr(openai.resources, "Videos")
        self._transport = _OpenAITransport(cfg) if use_openai else _HttpxTransport(cfg)
        self.transport = "openai" if use_openai else "httpx"

    def __repr__(self) -> str:
        return f"OpenAIVideosClient(model={self.config.model!r}, url={self.config.base_url!r}, via={self.transport})"

    def status(self, job_id: str) -> dict:
        """The server's record of job ``job_id`` (``status``, ``progress``, ``error``, ...).

        Raises:
            BackendJobNotFound: the server does not know the id (HTTP 404).
        """
        return self._transport.retrieve(job_id, self._what(job_id))

    def _what(self, job_id: str | None = None) -> str:
        where = f"{self.config.base_url}/videos" + (f"/{job_id}" if job_id else "")
        return f"Videos API {where} (model {self.config.model!r})"

    def generate(self, request: VideoRequest, progress: ProgressCallback | None = None) -> list[GeneratedVideo]:
        """``request.num_videos`` videos from the first frame and prompt; video i uses seed ``request.seed + i``.

        Returns:
            GeneratedVideo per job in seed order: frames (T, H, W, 3) RGB uint8 as decoded (the server
            decides the exact T and size), ``backend="openai"``.

        Raises:
            BackendTimeout: not all jobs finished within ``max_wait_s``.
            BackendError: a job failed (its error message included), or an HTTP failure.
            BackendJobNotFound: the server forgot a job (e.g. restarted).
            BackendPayloadError: a reply without a job id or with undecodable video bytes.
            ConfigError: a bad request (sizes, frames) or a last frame the API cannot take.
        """
        cfg, req = self.config, request
        for key in ("num_videos", "num_frames", "fps", "width", "height"):
            if not getattr(req, key) >= 1:
                raise ConfigError(f"VideoRequest.{key} must be >= 1, got {getattr(req, key)!r}")
        if req.last_frame is not None and not cfg.ignore_last_frame:
            raise ConfigError("the Videos API has no last-frame input (first-last-frame conditioning); "
                              "use a backend that supports it or set ignore_last_frame=True")
        png = encode_png(req.first_frame, req.width, req.height)
        fields = {"prompt": req.prompt, "model": cfg.model, "size": f"{req.width}x{req.height}",
                  "seconds": str(max(1, math.ceil(req.num_frames / req.fps)))}
        report = progress or (lambda stage, frac: None)
        start = time.monotonic()
        pending: dict[int, str] = {}
        results: dict[int, GeneratedVideo] = {}
        for i in range(req.num_videos):
            seed = req.seed + i
            extra: dict[str, Any] = {}
            if cfg.send_extensions:
                extra = {"width": req.width, "height": req.height, "num_frames": req.num_frames, "fps": req.fps,
                         "seed": seed}
                if req.negative_prompt:
                    extra["negative_prompt"] = req.negative_prompt
            record = self._transport.create(fields, png, extra, self._what())
            inline = _inline_video(record)
            if inline is not None:
                results[i] = self._video(inline, seed, req, "inline reply")
            elif isinstance(record.get("id"), str) and record["id"]:
                pending[i] = record["id"]
            else:
                raise BackendPayloadError(f"{self._what()} answered the submission without a job id: "
                                          f"{str(record)[:200]}; expected {{'id': ..., 'status': ...}}")
            report(f"submitted video {i + 1}/{req.num_videos}", 0.0)
        failures = self._poll(pending, results, req, report, start)
        if failures and (not cfg.allow_partial or not results):
            raise BackendError("; ".join(failures))
        for text in failures:
            _log.warning("returning %d of %d videos; %s", len(results), req.num_videos, text)
        report("videos ready", 1.0)
        return [results[i] for i in sorted(results)]

    def _poll(self, pending: dict[int, str], results: dict[int, GeneratedVideo], req: VideoRequest,
              report: ProgressCallback, start: float) -> list[str]:
        """Poll ``pending`` (index -> job id) until each finished; fill ``results``; return failure texts."""
        cfg, n = self.config, req.num_videos
        interval, failures = cfg.poll_interval_s, []
        last: dict[int, str] = {}
        fraction: dict[int, float] = {i: 1.0 for i in results}
        while pending:
            for i, job_id in list(pending.items()):
                record = self.status(job_id)
                state = str(record.get("status", "")).lower()
                last[i] = state
                if state in _DONE:
                    data = self._transport.content(job_id, self._what(job_id) + " content")
                    results[i] = self._video(data, req.seed + i, req, f"job {job_id}")
                    fraction[i] = 1.0
                    del pending[i]
                elif state in _FAILED:
                    err = record.get("error") or {}
                    msg = err.get("message", err) if isinstance(err, dict) else err
                    code = f" [{err.get('code')}]" if isinstance(err, dict) and err.get("code") else ""
                    failures.append(f"{self._what(job_id)}: video job {state}{code}: {msg or 'no error message'}")
                    fraction[i] = 1.0
                    del pending[i]
                elif state in _WAITING:
                    pct = record.get("progress")
                    fraction[i] = min(float(pct), 100.0) / 100.0 if isinstance(pct, int | float) else 0.0
                else:
                    raise BackendPayloadError(f"{self._what(job_id)} reported status {state!r}; expected one of "
                                              f"{sorted(_WAITING | _DONE | _FAILED)}")
                report(f"video {i + 1}/{n}: {state}", min(0.99, sum(fraction.values()) / n))
            if not pending:
                break
            elapsed = time.monotonic() - start
            if elapsed >= cfg.max_wait_s:
                states = ", ".join(f"{pending[i]} {last.get(i, '?')}" for i in sorted(pending))
                raise BackendTimeout(f"{self._what()}: {len(pending)} of {n} video jobs not finished after "
                                     f"{elapsed:.1f} s (max_wait_s={cfg.max_wait_s:g}): {states}")
            time.sleep(min(interval, cfg.max_wait_s - elapsed))
            interval = min(interval * 1.5, cfg.max_poll_interval_s)
        return failures

    def _video(self, data: bytes, seed: int, req: VideoRequest, source: str) -> GeneratedVideo:
        try:
            frames, fps = decode_mp4(data)
        except BackendPayloadError as exc:
            raise BackendPayloadError(f"{self._what()} {source}: {exc}") from None
        return GeneratedVideo(frames=frames, seed=seed, backend="openai",
                              fps=int(round(fps)) if fps else req.fps)


def _inline_video(record: dict) -> bytes | None:
    """MP4 bytes of a synchronous ``{"data": [{"b64_json": ...}]}`` reply, else None."""
    data = record.get("data")
    if isinstance(data, list) and data and isinstance(data[0], dict) and isinstance(data[0].get("b64_json"), str):
        try:
            return base64.b64decode(data[0]["b64_json"], validate=False)
        except ValueError as exc:
            raise BackendPayloadError(f"data[0].b64_json of the Videos API reply is not base64: {exc}") from None
    return None
