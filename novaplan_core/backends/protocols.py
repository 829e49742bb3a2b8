"""One Protocol per model role, with the plain values that cross them.

The simulated world implements every role offline; the adapters in this package
implement them against real services (NovaPlan's reference services, any
OpenAI-compatible VLM, the OpenAI Videos API, GraspGen's ZMQ server, NovaPlan's
file handoff to a robot controller). Images are RGB uint8 (H, W, 3); depth is
float32 metres (H, W); intrinsics are ``CameraIntrinsics``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import BackendPayloadError

ProgressCallback = Callable[[str, float], None]
"""progress(stage, fraction in [0, 1]) for long-running backend calls."""


@dataclass(frozen=True)
class VideoRequest:
    """What a video model is asked for."""

    first_frame: np.ndarray
    """(H, W, 3) uint8 RGB: the current observation."""
    prompt: str
    num_videos: int = 1
    seed: int = 0
    num_frames: int = 41
    fps: int = 16
    width: int = 640
    height: int = 480
    last_frame: np.ndarray | None = None
    """Optional (H, W, 3) uint8 goal image: first-last-frame conditioning (recovery)."""
    negative_prompt: str | None = None
    context: Any = None
    """Backend-specific extra input (the simulated model takes the scene state here)."""


@dataclass(frozen=True)
class GeneratedVideo:
    """One generated video."""

    frames: np.ndarray
    """(T, H, W, 3) uint8 RGB."""
    seed: int
    backend: str
    depth: np.ndarray | None = None
    """(T, H, W) float32 relative depth if the backend produced it."""
    flow_image: np.ndarray | None = None
    """(H, W, 3) uint8 flow overlay if the backend drew one (NovaPlan's 'full' mode)."""
    fps: int = 16
    sidecar: dict | None = field(default=None, repr=False, compare=False)
    """Simulator ground truth, simulated backends only; never read by the pipeline."""


@runtime_checkable
class VideoModel(Protocol):
    """Image (+ text, + optional last frame) to videos."""

    name: str

    def generate(self, request: VideoRequest, progress: ProgressCallback | None = None) -> list[GeneratedVideo]: ...


@runtime_checkable
class VLM(Protocol):
    """Images + text -> one JSON object validated against ``schema`` (a JSON-schema dict)."""

    name: str

    def complete_json(self, prompt: str, images: list[np.ndarray], schema: dict, *, system: str | None = None) -> dict: ...


@runtime_checkable
class DepthEstimator(Protocol):
    """Per-frame relative depth of a video (metric only up to an affine map)."""

    name: str

    def estimate(self, frames: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
        """(T, H, W) float32 depth of (T, H, W, 3) uint8 RGB frames; NaN where the model has no answer."""
        ...


@dataclass(frozen=True)
class MetricDepth:
    """Metric depth of a batch of frames, as a monocular model predicts it (camera frame, along the optical axis)."""

    depth_m: np.ndarray
    """(T, H, W) float32 metres; finite everywhere (see ``valid``)."""
    valid: np.ndarray
    """(T, H, W) bool: where the depth is an answer (not the head's floor or ceiling, finite)."""

    def __post_init__(self) -> None:
        if self.depth_m.ndim != 3 or self.depth_m.dtype != np.float32:
            raise BackendPayloadError(f"MetricDepth.depth_m must be (T, H, W) float32, got {self.depth_m.shape} {self.depth_m.dtype}")
        if self.valid.shape != self.depth_m.shape or self.valid.dtype != np.bool_:
            raise BackendPayloadError(f"MetricDepth.valid must be {self.depth_m.shape} bool, got {self.valid.shape} {self.valid.dtype}")

    def with_holes(self) -> np.ndarray:
        """(T, H, W) float32 metres with NaN where not valid: what ``DepthEstimator.estimate`` returns."""
        return np.where(self.valid, self.depth_m, np.float32(np.nan)).astype(np.float32)


@runtime_checkable
class MetricDepthEstimator(DepthEstimator, Protocol):
    """A monocular model whose depth is metric (still calibrated against the sensor by one affine map)."""

    def predict(self, frames: np.ndarray, intrinsics: CameraIntrinsics | None = None) -> MetricDepth: ...


@dataclass(frozen=True)
class InstanceMasks:
    """The instances a text prompt found in one image, best score first (N may be 0)."""

    prompt: str
    masks: np.ndarray
    """(N, H, W) bool, one mask per instance."""
    scores: np.ndarray
    """(N,) float32 in [0, 1], descending."""
    boxes_xyxy: np.ndarray
    """(N, 4) float32 pixels (x0, y0, x1, y1) of each mask's box."""

    def __post_init__(self) -> None:
        n = len(self.scores)
        if self.masks.ndim != 3 or self.masks.dtype != np.bool_ or self.masks.shape[0] != n:
            raise BackendPayloadError(f"InstanceMasks.masks must be ({n}, H, W) bool, got {self.masks.shape} {self.masks.dtype}")
        if self.scores.dtype != np.float32 or self.boxes_xyxy.shape != (n, 4):
            raise BackendPayloadError(f"InstanceMasks needs ({n},) float32 scores and ({n}, 4) boxes, got "
                             f"{self.scores.shape} {self.scores.dtype} and {self.boxes_xyxy.shape}")

    def __len__(self) -> int:
        return len(self.scores)


@dataclass(frozen=True)
class TrackedMasks:
    """The instances a text prompt found in a video, each followed through every frame."""

    prompt: str
    object_ids: np.ndarray
    """(N,) int64 track ids."""
    scores: np.ndarray
    """(N,) float32 in [0, 1]: each track's detection score, descending."""
    masks: np.ndarray
    """(T, N, H, W) bool; a track's mask is empty in frames where it is not seen."""

    def __post_init__(self) -> None:
        n = len(self.object_ids)
        if self.masks.ndim != 4 or self.masks.shape[1] != n or self.masks.dtype != np.bool_:
            raise BackendPayloadError(f"TrackedMasks.masks must be (T, {n}, H, W) bool, got {self.masks.shape} {self.masks.dtype}")
        if self.scores.shape != (n,) or self.scores.dtype != np.float32:
            raise BackendPayloadError(f"TrackedMasks.scores must be ({n},) float32, got {self.scores.shape} {self.scores.dtype}")

    def __len__(self) -> int:
        return len(self.object_ids)

    def best(self) -> np.ndarray:
        """(T, H, W) bool masks of the best-scored track; all False when nothing was found."""
        if len(self) == 0:
            return np.zeros((self.masks.shape[0], *self.masks.shape[2:]), dtype=bool)
        return self.masks[:, 0]


@runtime_checkable
class Segmenter(Protocol):
    """Text-prompted masks: instances per image, instances tracked through a video, and the loop's per-frame masks.

    A prompt that matches nothing gives an empty result (N = 0, or all-False masks), not an error.
    """

    name: str

    def segment(self, images: np.ndarray, prompt: str) -> list[InstanceMasks]:
        """Instances in each of (B, H, W, 3) uint8 RGB images."""
        ...

    def track(self, frames: np.ndarray, prompt: str) -> TrackedMasks:
        """Instances of (T, H, W, 3) uint8 RGB frames, followed from frame to frame."""
        ...

    def masks(self, frames: np.ndarray, object_name: str) -> np.ndarray:
        """(T, H, W) bool masks of the one named object the loop tracks through a rollout."""
        ...


@dataclass(frozen=True)
class PointTracks:
    """2D (and optionally 3D) point tracks."""

    uv: np.ndarray
    """(T, N, 2) float32 pixels."""
    visible: np.ndarray
    """(T, N) bool."""
    xyz: np.ndarray | None = None
    """(T, N, 3) camera-frame metres, when the tracker lifts to 3D (e.g. TAPIP3D)."""


@runtime_checkable
class PointTracker(Protocol):
    """Track query points through a video."""

    name: str

    def track(self, frames: np.ndarray, queries: np.ndarray) -> PointTracks: ...


@dataclass(frozen=True)
class HandFrame:
    """One detected hand in one frame, HaMeR-like, camera frame at an unknown scale."""

    frame_idx: int
    joints: np.ndarray
    """(21, 3) OpenPose order."""
    vertices: np.ndarray | None
    """(V, 3) mesh vertices, same frame and scale."""
    faces: np.ndarray | None
    is_right: bool = True


@runtime_checkable
class HandEstimator(Protocol):
    """Per-frame hands of a video."""

    name: str

    def estimate(self, frames: np.ndarray, intrinsics: CameraIntrinsics) -> list[HandFrame]: ...


@runtime_checkable
class GraspProposer(Protocol):
    """Grasp candidates (GraspGen convention: +Z approach, +X closing, TCP 0.13 m past the flange)."""

    name: str

    def propose(self, object_points: np.ndarray, num_candidates: int) -> Any: ...


@runtime_checkable
class Robot(Protocol):
    """Executes one step's motion and returns a fresh observation."""

    name: str

    def execute(self, step: int, relative_ee_transforms: np.ndarray, frame_indices: np.ndarray) -> Any: ...
