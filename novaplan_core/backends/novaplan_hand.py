"""``HandEstimator`` adapter for NovaPlan's HaMeR hand-flow service (contract section 3).

One synchronous POST /predict per call. Frames go as base64 ``numpy.save`` bytes
of a (T, H, W, 3) uint8 array in **BGR** order: the server hands them unchanged
to an OpenCV (BGR) detector, and the reference client sends BGR, whatever the
README says. Intrinsics go as [fx, fy, cx, cy] pixels.

Each ``real_meshes`` record becomes a ``HandFrame``: ``frame_idx`` (an index into
the submitted frames), ``is_right``, ``vertices`` (V, 3) camera frame,
``faces`` (F, 3), and ``joints`` = ``semantic_xyz.keypoints_3d`` (21, 3), OpenPose
order, in HaMeR/MANO units of roughly a metre (not metrically calibrated).

Errors: 400 (undecodable/misshaped array, bad intrinsics) and 422 (validation)
-> ``BackendPayloadError``; 409 (body detector differs from the loaded one) ->
``BackendContractError``; 5xx (e.g. ``HaMeR prediction failed``) is retried, then
``BackendError``. Every message quotes the server's ``detail``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from novaplan_core.backends import media
from novaplan_core.backends._http import (
    RetryPolicy,
    check_timeout,
    deadline_client,
    json_object,
    request,
    server_detail,
)
from novaplan_core.backends.protocols import HandFrame
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import BackendContractError, BackendError, BackendPayloadError, ConfigError

ENV_URL = "NOVAPLAN_HAND_FLOW_SERVER_URL"
DEFAULT_URL = "http://127.0.0.1:8080/predict"
NUM_JOINTS = 21
_SERVICE = "novaplan hand flow"


def _predict_url(url: str) -> str:
    """The /predict endpoint of ``url`` (the env variable holds the full endpoint; a bare root is accepted)."""
    url = url.rstrip("/")
    return url if url.endswith("/predict") else url + "/predict"


@dataclass(frozen=True)
class NovaPlanHandFlowClient:
    """HTTP client of the NovaPlan hand-flow service, implementing ``HandEstimator``.

    Attributes:
        url: the /predict endpoint; None reads ``NOVAPLAN_HAND_FLOW_SERVER_URL``, else
            ``http://127.0.0.1:8080/predict``; a URL without ``/predict`` gets it appended.
        timeout_s: total budget of the (synchronous) prediction request: connect, reads, retries, seconds.
        retries: extra attempts on connection errors and HTTP 5xx.
        retry_backoff_s: sleep before the first retry, seconds (doubles per retry, capped at 4 s).
        batch_size: HaMeR batch size (>= 1); None leaves the server default (8).
        stride: frame stride (>= 1); None leaves the server default (1). ``frame_idx`` stays an
            index into the submitted frames.
        body_detector: ``"vitdet"`` or ``"regnety"``; None leaves the server's loaded detector.
        name: backend name.
    """

    url: str | None = None
    timeout_s: float = 600.0
    retries: int = 2
    retry_backoff_s: float = 0.5
    batch_size: int | None = None
    stride: int | None = None
    body_detector: str | None = None
    name: str = "novaplan-hand-flow"

    def __post_init__(self) -> None:
        object.__setattr__(self, "url", _predict_url(self.url or os.environ.get(ENV_URL) or DEFAULT_URL))
        check_timeout("timeout_s", self.timeout_s)
        for field_name, value in (("batch_size", self.batch_size), ("stride", self.stride)):
            if value is not None and value < 1:
                raise ConfigError(f"{field_name}={value!r} must be >= 1 (or None for the server default)")
        if self.body_detector not in (None, "vitdet", "regnety"):
            raise ConfigError(f"body_detector={self.body_detector!r}; allowed: 'vitdet', 'regnety' or None")
        RetryPolicy(retries=self.retries, backoff_s=self.retry_backoff_s, backoff_max_s=max(4.0, self.retry_backoff_s))

    def payload(self, frames: np.ndarray, intrinsics: CameraIntrinsics) -> dict[str, Any]:
        """The POST /predict JSON: frames RGB -> BGR uint8 (T, H, W, 3) as base64 ``.npy``, [fx, fy, cx, cy]."""
        video = media.check_rgb_video(frames, what="hand estimate frames")
        bgr = np.ascontiguousarray(video[..., ::-1])
        values = [float(v) for v in intrinsics.as_list()]
        if not (all(np.isfinite(values)) and values[0] > 0.0 and values[1] > 0.0):
            raise BackendPayloadError(f"intrinsics [fx, fy, cx, cy] = {values}: need finite values and fx, fy > 0")
        body: dict[str, Any] = {"rgb_videob64": media.b64encode(media.npy_bytes(bgr)), "camera_intrinsics": values,
                                "return_mesh_arrays": True}
        if self.batch_size is not None:
            body["batch_size"] = int(self.batch_size)
        if self.stride is not None:
            body["stride"] = int(self.stride)
        if self.body_detector is not None:
            body["body_detector"] = self.body_detector
        return body

    def estimate(self, frames: np.ndarray, intrinsics: CameraIntrinsics) -> list[HandFrame]:
        """Per-frame hands of a video.

        Args:
            frames: (T, H, W, 3) uint8 RGB (converted to BGR for the wire).
            intrinsics: pinhole intrinsics of the frames, pixels.

        Returns:
            One ``HandFrame`` per detected hand, in the server's order; frames without a hand have none.

        Raises:
            BackendPayloadError: 400/422 from the server, or a response that breaks the contract.
            BackendContractError: 409 (body detector mismatch).
            BackendError: 5xx after retries, or any other non-200 answer.
            BackendTimeout, BackendUnavailable: no answer in ``timeout_s`` / server unreachable.
        """
        body = self.payload(frames, intrinsics)
        num_frames = int(np.asarray(frames).shape[0])
        url = str(self.url)
        retry = RetryPolicy(retries=self.retries, backoff_s=self.retry_backoff_s,
                            backoff_max_s=max(4.0, self.retry_backoff_s))
        with deadline_client() as http:
            response = request(http, "POST", url, service=_SERVICE, retry=retry, timeout_s=self.timeout_s, json=body)
        detail = f"POST {url} answered HTTP {response.status_code}: {server_detail(response)}"
        if response.status_code in (400, 422):
            raise BackendPayloadError(f"{_SERVICE}: {detail}")
        if response.status_code == 409:
            raise BackendContractError(f"{_SERVICE}: {detail} (body_detector={self.body_detector!r})")
        if response.status_code != 200:
            raise BackendError(f"{_SERVICE}: {detail}")
        result = json_object(response, service=_SERVICE, what=f"POST {url}")
        if result.get("ok") is not True:
            raise BackendPayloadError(f"{_SERVICE}: POST {url} answered ok={result.get('ok')!r}, expected true")
        meshes = result.get("real_meshes")
        if not isinstance(meshes, list):
            raise BackendPayloadError(f"{_SERVICE}: POST {url}: real_meshes is {type(meshes).__name__}, expected a list")
        return [parse_mesh_record(m, i, num_frames=num_frames, where=f"POST {url}") for i, m in enumerate(meshes)]


def parse_mesh_record(record: object, index: int, *, num_frames: int, where: str) -> HandFrame:
    """One ``real_meshes`` record -> ``HandFrame``.

    Args:
        record: the JSON record.
        index: its position in ``real_meshes``, for error messages.
        num_frames: T of the submitted video; ``frame_idx`` must be in [0, T).
        where: the request, for error messages.

    Raises:
        BackendPayloadError: a missing field, a wrong shape (keypoints 21x3, vertices Vx3,
            faces Fx3 indexing the vertices), non-finite numbers or a frame index out of range.
    """
    prefix = f"{_SERVICE}: {where}: real_meshes[{index}]"
    if not isinstance(record, dict):
        raise BackendPayloadError(f"{prefix} is {type(record).__name__}, expected an object")
    frame_idx = record.get("frame_idx")
    if isinstance(frame_idx, bool) or not isinstance(frame_idx, int) or not 0 <= frame_idx < num_frames:
        raise BackendPayloadError(f"{prefix}.frame_idx={frame_idx!r}, expected an int in [0, {num_frames})")
    is_right = record.get("is_right")
    if not isinstance(is_right, bool):
        raise BackendPayloadError(f"{prefix}.is_right={is_right!r}, expected a bool")
    semantic = record.get("semantic_xyz")
    keypoints = semantic.get("keypoints_3d") if isinstance(semantic, dict) else None
    joints = _float_array(keypoints, f"{prefix}.semantic_xyz.keypoints_3d", (NUM_JOINTS, 3))
    vertices = faces = None
    if record.get("vertices") is not None:
        vertices = _float_array(record["vertices"], f"{prefix}.vertices", (None, 3))
    if record.get("faces") is not None:
        if vertices is None:
            raise BackendPayloadError(f"{prefix} has faces but no vertices")
        try:
            faces = np.asarray(record["faces"], dtype=np.int64)
        except (TypeError, ValueError) as exc:
            raise BackendPayloadError(f"{prefix}.faces is not an integer array ({exc})") from exc
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and not 0 <= faces.min() <= faces.max() < len(vertices)):
            raise BackendPayloadError(f"{prefix}.faces is {faces.shape}; expected (F, 3) indices into "
                                      f"{len(vertices)} vertices")
    return HandFrame(frame_idx=frame_idx, joints=joints, vertices=vertices, faces=faces, is_right=is_right)


def _float_array(value: object, what: str, shape: tuple[int | None, int]) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (None = any length >= 1)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BackendPayloadError(f"{what} is not a numeric array ({exc})") from exc
    rows, cols = shape
    if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows) or arr.shape[0] < 1:
        expected = f"({rows if rows is not None else 'V'}, {cols})"
        raise BackendPayloadError(f"{what} has shape {arr.shape}, expected {expected}")
    if not np.all(np.isfinite(arr)):
        raise BackendPayloadError(f"{what} has non-finite values")
    return arr
