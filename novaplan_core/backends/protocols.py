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

    def estimate(self, frames: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray: ...


@runtime_checkable
class Segmenter(Protocol):
    """Per-frame masks of a named object."""

    name: str

    def masks(self, frames: np.ndarray, object_name: str) -> np.ndarray: ...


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
