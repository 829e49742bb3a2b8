"""``VideoModel`` adapter for NovaPlan's Wan 2.2 video-generation service (contract section 1).

One ``generate`` call is one ``mode="full"`` job (Wan video + inline CoTracker3
flow overlay): GET /health (contract_version >= 3 and wan_full_inline_flow),
POST /submit, poll GET /status/{id} (0.5 s growing x1.5 to 1 s), then
GET /result/{id}/binary (one ``video/mp4`` or a ``multipart/mixed`` of several)
and the flow PNG of each video. Videos without an inline flow image are dropped;
none having one is an error, as the contract requires for full mode.

Flow images of a multi-video job (``num_videos > 1``) come from
GET /result/{id}/all and are paired with the videos through the sub-job tag
``<id>_v<k>`` that both file names carry (listed in the status record's
``all_videos``); if no name carries a tag and the counts match, they are paired
in order. The reference planner itself only sends ``num_videos=1``, so this
pairing rests on the server's file naming (unverified against a live server).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

from novaplan_core.backends import media
from novaplan_core.backends._http import (
    JobServicePolicies,
    check_timeout,
    deadline_client,
    join_url,
    json_object,
    poll_job,
    report,
    require_job_id,
    server_detail,
)
from novaplan_core.backends._http import request as http_request
from novaplan_core.backends.protocols import GeneratedVideo, ProgressCallback, VideoRequest
from novaplan_core.errors import BackendContractError, BackendError, BackendJobNotFound, BackendPayloadError

ENV_URL = "NOVAPLAN_VIDEO_SERVER_URL"
DEFAULT_URL = "http://127.0.0.1:7000"
MIN_CONTRACT_VERSION = 3
HEALTH_TIMEOUT_MAX_S = 10.0
"""The contract check never waits longer than this for /health, seconds."""
RUNNING_STATES = ("queued", "processing")
_SERVICE = "novaplan video"


@dataclass(frozen=True)
class _Output:
    """One decoded video of a job before flow pairing: its sub-job number k (1-based) and frames."""

    k: int
    frames: np.ndarray
    name: str | None


@dataclass(frozen=True)
class NovaPlanVideoClient(JobServicePolicies):
    """HTTP client of the NovaPlan video service, implementing ``VideoModel``.

    Attributes:
        base_url: service root; None reads ``NOVAPLAN_VIDEO_SERVER_URL``, else ``http://127.0.0.1:7000``.
        timeout_s: total budget of one HTTP request (connect, reads, retries), seconds (the /health
            check uses at most 10 s).
        poll_initial_s: first sleep between status polls, seconds.
        poll_max_s: largest sleep between status polls, seconds.
        max_wait_s: budget from submission to a terminal job status, seconds.
        retries: extra attempts on connection errors and HTTP 5xx.
        retry_backoff_s: sleep before the first retry, seconds (doubles per retry, capped at 4 s).
        fast_mode: ``fast_mode`` of the job (4-step LoRA when true); None leaves the server default.
        mask_prompt: SAM3 text prompt of the inline flow; None leaves the server default ("object").
        name: backend name recorded in every ``GeneratedVideo``.
    """

    base_url: str | None = None
    timeout_s: float = 120.0
    poll_initial_s: float = 0.5
    poll_max_s: float = 1.0
    max_wait_s: float = 1800.0
    retries: int = 2
    retry_backoff_s: float = 0.5
    fast_mode: bool | None = None
    mask_prompt: str | None = None
    name: str = "novaplan"

    def __post_init__(self) -> None:
        object.__setattr__(self, "base_url", (self.base_url or os.environ.get(ENV_URL) or DEFAULT_URL).rstrip("/"))
        check_timeout("timeout_s", self.timeout_s)
        self._poll_policy()
        self._retry_policy()

    def _url(self, path: str) -> str:
        return join_url(str(self.base_url), path)

    def _get(self, http: httpx.Client, path: str, *, timeout_s: float | None = None,
             deadline: float | None = None) -> tuple[str, httpx.Response]:
        url = self._url(path)
        response = http_request(http, "GET", url, service=_SERVICE, retry=self._retry_policy(),
                           timeout_s=timeout_s or self.timeout_s, deadline=deadline)
        return url, response

    def check_health(self, http: httpx.Client | None = None) -> dict[str, Any]:
        """GET /health and check the full-mode contract.

        Returns:
            The health record.

        Raises:
            BackendUnavailable: the service cannot be reached.
            BackendContractError: ``contract_version`` < 3 or missing, or ``wan_full_inline_flow`` falsy.
        """
        if http is None:
            with deadline_client() as own:
                return self.check_health(own)
        url, response = self._get(http, "/health", timeout_s=min(self.timeout_s, HEALTH_TIMEOUT_MAX_S))
        if response.status_code != 200:
            raise BackendContractError(
                f"{_SERVICE}: GET {url} answered HTTP {response.status_code} ({server_detail(response)}); "
                f"expected 200 with contract_version >= {MIN_CONTRACT_VERSION}"
            )
        health = json_object(response, service=_SERVICE, what=f"GET {url}")
        version = health.get("contract_version")
        if isinstance(version, bool) or not isinstance(version, int) or version < MIN_CONTRACT_VERSION:
            raise BackendContractError(
                f"{_SERVICE}: {url} reports contract_version={version!r}; this client needs >= "
                f"{MIN_CONTRACT_VERSION} (redeploy the current video-generation server)"
            )
        if not health.get("wan_full_inline_flow"):
            raise BackendContractError(
                f"{_SERVICE}: {url} reports wan_full_inline_flow={health.get('wan_full_inline_flow')!r}; "
                "full mode needs the server to return the flow image with each video"
            )
        return health

    def worker_count(self) -> int | None:
        """How many jobs the service runs at once: ``worker_count`` of GET /health (None if absent).

        Raises:
            BackendUnavailable, BackendContractError: as ``check_health``.
            BackendPayloadError: ``worker_count`` is present but not an int >= 1.
        """
        count = self.check_health().get("worker_count")
        if count is None:
            return None
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise BackendPayloadError(f"{_SERVICE}: {self.base_url}/health reports worker_count={count!r}; "
                                      "expected an int >= 1")
        return count

    def payload(self, req: VideoRequest) -> dict[str, Any]:
        """The POST /submit JSON for ``req`` (first/last frames as JPEG q95 base64)."""
        first = media.check_rgb_image(req.first_frame, what="VideoRequest.first_frame")
        for field_name, value in (("num_videos", req.num_videos), ("num_frames", req.num_frames), ("fps", req.fps),
                                  ("width", req.width), ("height", req.height)):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
                raise BackendPayloadError(f"VideoRequest.{field_name}={value!r}: the service needs an int > 0")
        body: dict[str, Any] = {
            "mode": "full", "prompt": req.prompt, "first_frame_base64": media.b64encode(media.encode_jpeg(first)),
            "seed": int(req.seed), "width": int(req.width), "height": int(req.height),
            "frames": int(req.num_frames), "fps": int(req.fps), "num_videos": int(req.num_videos),
        }
        if req.last_frame is not None:
            last = media.check_rgb_image(req.last_frame, what="VideoRequest.last_frame")
            body["last_frame_base64"] = media.b64encode(media.encode_jpeg(last))
        if req.negative_prompt:
            body["negative_prompt"] = req.negative_prompt
        if self.fast_mode is not None:
            body["fast_mode"] = bool(self.fast_mode)
        if self.mask_prompt:
            body["mask_prompt"] = self.mask_prompt
        return body

    def generate(self, request: VideoRequest, progress: ProgressCallback | None = None) -> list[GeneratedVideo]:
        """Run one full-mode job and return its videos that have an inline flow image.

        Args:
            request: first frame (H, W, 3) uint8 RGB, prompt, seed, size, frame count, fps,
                ``num_videos`` (video k of a job uses seed + k - 1), optional last frame.
            progress: optional ``(stage, fraction)`` callback: health, submitted, the polled
                job states (queued/processing/completed), downloading, decoding, done.

        Returns:
            One ``GeneratedVideo`` per video with a flow image: frames (T, H, W, 3) uint8 RGB,
            ``flow_image`` (H, W, 3) uint8 RGB, seed, fps, ``backend=self.name``.

        Raises:
            BackendUnavailable, BackendContractError: from the /health check, or unreachable later.
            BackendJobNotFound: the server lost the job (status ``not_found``).
            BackendError: the job failed (server's error quoted), persistent 5xx, or no video has a flow image.
            BackendTimeout: the job did not finish within ``max_wait_s``.
            BackendPayloadError: an answer that does not match the contract.
        """
        body = self.payload(request)
        with deadline_client() as http:
            report(progress, "health", 0.0)
            self.check_health(http)
            submit_url = self._url("/submit")
            response = self._submit(http, submit_url, body)
            job_id = require_job_id(json_object(response, service=_SERVICE, what=f"POST {submit_url}"),
                                    service=_SERVICE, url=submit_url)
            report(progress, "submitted", 0.05)
            record = poll_job(lambda deadline: self._status(http, job_id, deadline), service=_SERVICE,
                              job=f"{job_id} at {self.base_url}", running=RUNNING_STATES,
                              policy=self._poll_policy(), progress=progress, progress_span=(0.05, 0.85))
            report(progress, "downloading", 0.88)
            outputs = self._videos(http, job_id, record, progress)
            flows = self._flows(http, job_id, outputs)
        kept = [GeneratedVideo(frames=out.frames, seed=int(request.seed) + out.k - 1, backend=self.name,
                               flow_image=flow, fps=int(request.fps))
                for out, flow in zip(outputs, flows, strict=True) if flow is not None]
        if not kept:
            raise BackendError(
                f"{_SERVICE}: full-mode job {job_id} at {self.base_url} returned {len(outputs)} video(s) but no "
                "inline flow image; the server must return both from the same full request"
            )
        report(progress, "done", 1.0)
        return kept

    def _submit(self, http: httpx.Client, url: str, body: dict[str, Any]) -> httpx.Response:
        """POST the job ``body``; any answer but 200 is a typed error naming the server's detail."""
        response = http_request(http, "POST", url, service=_SERVICE, retry=self._retry_policy(),
                           timeout_s=self.timeout_s, json=body)
        if response.status_code == 422:
            raise BackendPayloadError(f"{_SERVICE}: POST {url} rejected the job (HTTP 422): {server_detail(response)}")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: POST {url} answered HTTP {response.status_code}: {server_detail(response)}")
        return response

    def _status(self, http: httpx.Client, job_id: str, deadline: float) -> dict[str, Any]:
        url, response = self._get(http, f"/status/{job_id}", deadline=deadline)
        if response.status_code == 404:
            raise BackendJobNotFound(f"{_SERVICE}: GET {url}: HTTP 404 ({server_detail(response)})")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: GET {url} answered HTTP {response.status_code}: {server_detail(response)}")
        record = json_object(response, service=_SERVICE, what=f"GET {url}")
        if record.get("status") == "not_found":
            raise BackendJobNotFound(f"{_SERVICE}: {url} reports status 'not_found' for job {job_id} "
                                     "(job state is in memory only; was the server restarted?)")
        return record

    def _videos(self, http: httpx.Client, job_id: str, record: dict[str, Any],
                progress: ProgressCallback | None) -> list[_Output]:
        url, response = self._get(http, f"/result/{job_id}/binary")
        if response.status_code != 200:
            raise BackendPayloadError(f"{_SERVICE}: GET {url} answered HTTP {response.status_code} "
                                      f"({server_detail(response)}); expected the video(s) of completed job {job_id}")
        raw_ctype = response.headers.get("content-type", "")
        ctype = raw_ctype.lower()
        names = [str(n) for n in record.get("all_videos") or [] if isinstance(n, str)]
        report(progress, "decoding", 0.92)
        if ctype.startswith("multipart/mixed"):
            parts = media.parse_multipart_mixed(response.content, raw_ctype, what=f"GET {url}")
            indexed = sorted(((_part_index(p, i, url), p) for i, p in enumerate(parts)), key=lambda item: item[0])
            if len({i for i, _ in indexed}) != len(indexed):
                raise BackendPayloadError(f"{_SERVICE}: GET {url}: duplicate X-Video-Index values in {len(parts)} parts")
            outputs = []
            for i, part in indexed:
                part_type = part.headers.get("content-type", "").lower()
                if not part_type.startswith("video/mp4"):
                    raise BackendPayloadError(f"{_SERVICE}: GET {url}: part {i} is {part_type!r}, expected video/mp4")
                name = names[i] if i < len(names) else None
                frames = media.decode_mp4(part.content, what=f"GET {url} part {i}")
                outputs.append(_Output(k=_sub_job(name, job_id) or i + 1, frames=frames, name=name))
            return outputs
        if ctype.startswith("video/") or ctype.startswith("application/octet-stream"):
            frames = media.decode_mp4(response.content, what=f"GET {url}")
            return [_Output(k=1, frames=frames, name=names[0] if names else None)]
        raise BackendPayloadError(f"{_SERVICE}: GET {url} has Content-Type {ctype!r}; "
                                  "expected video/mp4 or multipart/mixed")

    def _flows(self, http: httpx.Client, job_id: str, outputs: list[_Output]) -> list[np.ndarray | None]:
        if len(outputs) == 1:
            url, response = self._get(http, f"/result/{job_id}/flow")
            if response.status_code == 404:
                return [None]
            if response.status_code != 200:
                raise BackendError(f"{_SERVICE}: GET {url} answered HTTP {response.status_code}: "
                                   f"{server_detail(response)}")
            return [media.decode_image_rgb(response.content, what=f"GET {url}")]
        url, response = self._get(http, f"/result/{job_id}/all")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: GET {url} answered HTTP {response.status_code}: {server_detail(response)}")
        entries = json_object(response, service=_SERVICE, what=f"GET {url}").get("flow_images") or []
        if not isinstance(entries, list):
            raise BackendPayloadError(f"{_SERVICE}: GET {url}: flow_images is {type(entries).__name__}, expected a list")
        flows: list[tuple[int | None, np.ndarray]] = []
        for j, entry in enumerate(entries):
            if not isinstance(entry, dict) or "data_base64" not in entry:
                raise BackendPayloadError(f"{_SERVICE}: GET {url}: flow_images[{j}] lacks data_base64")
            what = f"GET {url} flow_images[{j}]"
            image = media.decode_image_rgb(media.b64decode(entry["data_base64"], what=what), what=what)
            flows.append((_sub_job(str(entry.get("filename", "")), job_id), image))
        by_k = {k: image for k, image in flows if k is not None}
        if by_k:
            return [by_k.get(out.k) for out in outputs]
        if len(flows) == len(outputs):
            return [image for _, image in flows]
        return [None] * len(outputs)


def _part_index(part: media.MultipartPart, position: int, url: str) -> int:
    raw = part.headers.get("x-video-index")
    if raw is None:
        return position
    try:
        return int(raw)
    except ValueError as exc:
        raise BackendPayloadError(f"{_SERVICE}: GET {url}: part {position} has X-Video-Index {raw!r}, "
                                  "expected an integer") from exc


def _sub_job(name: str | None, job_id: str) -> int | None:
    """k of the sub-job tag ``<job_id>_v<k>`` in a file name, or None."""
    if not name:
        return None
    match = re.search(re.escape(job_id) + r"_v(\d+)(?!\d)", name)
    return int(match.group(1)) if match else None
