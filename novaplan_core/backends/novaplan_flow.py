"""Adapter for NovaPlan's object-flow service: metric depth (MoGe2) and 3D tracks (TAPIP3D).

Contract section 2. Both operations are jobs: POST /jobs/<task> answers
``{"status": "queued", "job_id": <uuid4>}``; GET /status/{id} is ``queued`` until
``completed`` or ``failed`` (``processing`` is never set) and 404
``{"detail": "Job not found"}`` for an unknown id; artifacts are raw ``.npy`` at
GET /result/{id}/<name>. The service has no /health handler at the reference
commit, so none is required here.

Conventions: frames (T, H, W, 3) uint8 RGB; depth float32 metres; intrinsics
sent as [fx, fy, cx, cy] pixels; ``coords_3d`` (T, N, 3) metres in the camera
frame (X = (u - cx) Z / fx, Y = (v - cy) Z / fy).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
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
    request,
    require_job_id,
    server_detail,
)
from novaplan_core.backends.protocols import ProgressCallback
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import BackendError, BackendJobNotFound, BackendPayloadError, ConfigError

ENV_URL = "NOVAPLAN_OBJECT_FLOW_SERVER_URL"
DEFAULT_URL = "http://127.0.0.1:7001"
DEPTH_FACTOR_M = 0.001
"""Metres per unit of the uint16 depth-prior PNG (millimetres)."""
RUNNING_STATES = ("queued", "processing")
"""The reference server only sets ``queued``; ``processing`` is accepted should a later one set it."""
VISIBLE_THRESHOLD = 0.5
"""The planner counts a visibility above this as visible."""
_SERVICE = "novaplan object flow"


@dataclass(frozen=True)
class FlowResult:
    """3D point tracks of the tracked object.

    Attributes:
        coords_3d: (T, N, 3) float32, time-major, metres, camera frame of the static camera.
        visibilities: (T, N) float32 as served (> 0.5 counts as visible).
        object_flow_evaluation: the server's flow-switch evaluation (contract section 6), {} if absent.
        job_id: the flow-extraction job that produced it.
    """

    coords_3d: np.ndarray
    visibilities: np.ndarray
    object_flow_evaluation: dict[str, Any] = field(default_factory=dict)
    job_id: str = ""

    @property
    def visible(self) -> np.ndarray:
        """(T, N) bool, ``visibilities > 0.5``."""
        return self.visibilities > VISIBLE_THRESHOLD


@dataclass(frozen=True)
class NovaPlanObjectFlowClient(JobServicePolicies):
    """HTTP client of the NovaPlan object-flow service.

    Attributes:
        base_url: service root; None reads ``NOVAPLAN_OBJECT_FLOW_SERVER_URL``, else ``http://127.0.0.1:7001``.
        timeout_s: total budget of one HTTP request (connect, reads, retries), seconds.
        poll_initial_s: first sleep between status polls, seconds (grows x1.5).
        poll_max_s: largest sleep between status polls, seconds.
        max_wait_s: budget from submission to a terminal job status, seconds.
        retries: extra attempts on connection errors and HTTP 5xx.
        retry_backoff_s: sleep before the first retry, seconds (doubles per retry, capped at 4 s).
        fps: frame rate written into the MP4 sent to the service.
        name: backend name.
    """

    base_url: str | None = None
    timeout_s: float = 120.0
    poll_initial_s: float = 0.5
    poll_max_s: float = 1.0
    max_wait_s: float = 900.0
    retries: int = 2
    retry_backoff_s: float = 0.5
    fps: int = 16
    name: str = "novaplan-object-flow"

    def __post_init__(self) -> None:
        object.__setattr__(self, "base_url", (self.base_url or os.environ.get(ENV_URL) or DEFAULT_URL).rstrip("/"))
        check_timeout("timeout_s", self.timeout_s)
        if self.fps <= 0:
            raise ConfigError(f"fps={self.fps!r} must be > 0")
        self._poll_policy()
        self._retry_policy()

    def estimate_depth(self, frames: np.ndarray, depth_prior_m: np.ndarray, intrinsics: CameraIntrinsics,
                       progress: ProgressCallback | None = None) -> np.ndarray:
        """Metric depth of every frame, calibrated on frame 0 against the sensor prior.

        Args:
            frames: (T, H, W, 3) uint8 RGB.
            depth_prior_m: (H, W) sensor depth of frame 0, metres (sent as a uint16 millimetre PNG;
                non-finite or <= 0 means invalid).
            intrinsics: pinhole intrinsics of the frames, pixels.
            progress: optional ``(stage, fraction)`` callback.

        Returns:
            (T, H, W) float32 metres.

        Raises:
            BackendJobNotFound, BackendError, BackendTimeout, BackendUnavailable, BackendPayloadError:
                as for every job of this service (see module docstring).
        """
        video = media.check_rgb_video(frames, what="estimate_depth frames")
        prior = np.asarray(depth_prior_m)
        if prior.shape != video.shape[1:3]:
            raise BackendPayloadError(f"estimate_depth: depth_prior_m is {prior.shape}, expected the frames' "
                                      f"(H, W) = {video.shape[1:3]}")
        body = {
            "task": "depth_estimation",
            "video_mp4_base64": media.b64encode(media.encode_mp4(video, fps=self.fps)),
            "depth_prior_base64": media.b64encode(media.encode_depth_png_mm(prior, depth_factor=DEPTH_FACTOR_M)),
            "depth_factor": DEPTH_FACTOR_M,
            "intrinsics": _intrinsics_list(intrinsics),
        }
        with deadline_client() as http:
            job_id, _ = self._run_job(http, "depth_estimation", body, progress)
            depth = self._array(http, job_id, "depths")
        if depth.ndim == 4 and depth.shape[3] == 1:
            depth = depth[..., 0]
        if depth.shape != video.shape[:3]:
            raise BackendPayloadError(f"{_SERVICE}: /result/{job_id}/depths is {depth.shape}, expected (T, H, W) = "
                                      f"{video.shape[:3]}")
        report(progress, "done", 1.0)
        return depth.astype(np.float32, copy=False)

    def extract_flow(self, frames: np.ndarray, depth_m: np.ndarray, intrinsics: CameraIntrinsics, mask_prompt: str,
                     progress: ProgressCallback | None = None) -> FlowResult:
        """3D tracks of the object named by ``mask_prompt`` (SAM3 mask + TAPIP3D).

        Args:
            frames: (T, H, W, 3) uint8 RGB sub-video.
            depth_m: (T, H, W) metric depth matched frame by frame, metres (sent as ``depth_npy_base64``,
                the single depth source of the request).
            intrinsics: pinhole intrinsics, pixels.
            mask_prompt: non-empty text naming the object.
            progress: optional ``(stage, fraction)`` callback.

        Returns:
            ``FlowResult`` with (T, N, 3) coords and (T, N) visibilities.

        Raises:
            BackendJobNotFound, BackendError, BackendTimeout, BackendUnavailable, BackendPayloadError:
                as for every job of this service (see module docstring).
        """
        video = media.check_rgb_video(frames, what="extract_flow frames")
        depth = np.asarray(depth_m, dtype=np.float32)
        if depth.shape != video.shape[:3]:
            raise BackendPayloadError(f"extract_flow: depth_m is {depth.shape}, expected (T, H, W) = {video.shape[:3]}")
        if not isinstance(mask_prompt, str) or not mask_prompt.strip():
            raise BackendPayloadError(f"extract_flow: mask_prompt={mask_prompt!r}, expected non-empty text")
        body = {
            "video_mp4_base64": media.b64encode(media.encode_mp4(video, fps=self.fps)),
            "depth_npy_base64": media.b64encode(media.npy_bytes(depth)),
            "depth_scale": 1.0,
            "intrinsics": _intrinsics_list(intrinsics),
            "mask_prompt": mask_prompt,
        }
        with deadline_client() as http:
            job_id, record = self._run_job(http, "flow_extraction", body, progress)
            coords = self._array(http, job_id, "coords_3d")
            vis = self._array(http, job_id, "visibilities")
        if coords.ndim != 3 or coords.shape[2] != 3 or coords.shape[0] != len(video):
            raise BackendPayloadError(f"{_SERVICE}: /result/{job_id}/coords_3d is {coords.shape}, expected "
                                      f"(T, N, 3) with T = {len(video)} frames, time-major")
        if vis.shape != coords.shape[:2]:
            raise BackendPayloadError(f"{_SERVICE}: /result/{job_id}/visibilities is {vis.shape}, expected (T, N) = "
                                      f"{coords.shape[:2]} to match coords_3d")
        evaluation = record.get("object_flow_evaluation")
        report(progress, "done", 1.0)
        return FlowResult(coords_3d=coords.astype(np.float32, copy=False), visibilities=vis.astype(np.float32),
                          object_flow_evaluation=dict(evaluation) if isinstance(evaluation, dict) else {},
                          job_id=job_id)

    def _run_job(self, http: httpx.Client, task: str, body: dict[str, Any],
                 progress: ProgressCallback | None) -> tuple[str, dict[str, Any]]:
        """Submit ``body`` to /jobs/<task> and poll it to completion -> (job id, final status record)."""
        url = join_url(str(self.base_url), f"/jobs/{task}")
        report(progress, "submit", 0.0)
        response = request(http, "POST", url, service=_SERVICE, retry=self._retry_policy(),
                           timeout_s=self.timeout_s, json=body)
        if response.status_code == 422:
            raise BackendPayloadError(f"{_SERVICE}: POST {url} rejected the job (HTTP 422): {server_detail(response)}")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: POST {url} answered HTTP {response.status_code}: {server_detail(response)}")
        job_id = require_job_id(json_object(response, service=_SERVICE, what=f"POST {url}"), service=_SERVICE, url=url)
        report(progress, "submitted", 0.05)
        record = poll_job(lambda deadline: self._status(http, job_id, deadline), service=_SERVICE,
                          job=f"{job_id} ({task}) at {self.base_url}", running=RUNNING_STATES,
                          policy=self._poll_policy(), progress=progress, progress_span=(0.05, 0.9))
        report(progress, "downloading", 0.92)
        return job_id, record

    def _status(self, http: httpx.Client, job_id: str, deadline: float) -> dict[str, Any]:
        url = join_url(str(self.base_url), f"/status/{job_id}")
        response = request(http, "GET", url, service=_SERVICE, retry=self._retry_policy(),
                           timeout_s=self.timeout_s, deadline=deadline)
        if response.status_code == 404:
            raise BackendJobNotFound(f"{_SERVICE}: GET {url}: HTTP 404 ({server_detail(response)}); job {job_id} "
                                     "is unknown (job state is in memory only; was the server restarted?)")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: GET {url} answered HTTP {response.status_code}: {server_detail(response)}")
        return json_object(response, service=_SERVICE, what=f"GET {url}")

    def _array(self, http: httpx.Client, job_id: str, name: str) -> np.ndarray:
        """GET /result/{job_id}/{name} as a ``.npy`` array."""
        url = join_url(str(self.base_url), f"/result/{job_id}/{name}")
        response = request(http, "GET", url, service=_SERVICE, retry=self._retry_policy(), timeout_s=self.timeout_s)
        if response.status_code == 404:
            raise BackendPayloadError(f"{_SERVICE}: GET {url}: HTTP 404 ({server_detail(response)}); expected the "
                                      f"{name} .npy of completed job {job_id}")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: GET {url} answered HTTP {response.status_code}: {server_detail(response)}")
        return media.load_npy(response.content, what=f"GET {url}")


def _intrinsics_list(intrinsics: CameraIntrinsics) -> list[float]:
    """[fx, fy, cx, cy] as plain floats, checked finite with positive focal lengths."""
    values = [float(v) for v in intrinsics.as_list()]
    if not (all(np.isfinite(values)) and values[0] > 0.0 and values[1] > 0.0):
        raise BackendPayloadError(f"intrinsics [fx, fy, cx, cy] = {values}: need finite values and fx, fy > 0")
    return values
