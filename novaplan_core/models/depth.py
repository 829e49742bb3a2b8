"""Metric monocular depth in-process through transformers (Depth Anything V2 metric), fed to the usual affine calibration.

Why this model: the paper takes depth from MoGe-2, which transformers does not carry (it is its
own package and code). Depth Anything V2's metric checkpoints (Metric-Indoor-Small/Base/Large-hf,
trained on Hypersim's indoor scenes, ``max_depth`` 20 m) are ``DepthAnythingForDepthEstimation``
in transformers, predict depth itself (not disparity, so one affine map in depth fits them, as it
fits MoGe-2's), and the Small one (25M parameters) runs on a CPU. The relative Depth Anything
predicts affine-invariant *inverse* depth, which an affine map in depth cannot calibrate, so it is
refused. Depth Pro (also in transformers) is metric too but a 1536 px ViT-L whose image processor
needs torchvision; it is not wired here.

The loop still fits D_metric = s * D + t against the frame-0 sensor depth (``perception.depth_calibration``):
a metric model should come out near s = 1, t = 0, and its errors are absorbed the same way.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from novaplan_core.backends.protocols import MetricDepth
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.config import LearnedModelsConfig
from novaplan_core.errors import ConfigError, PerceptionError
from novaplan_core.models.runtime import (
    MODEL_CACHE,
    Checkpoint,
    ModelCache,
    apply_threads,
    check_checkpoint,
    dtype_name,
    require_torch,
    resolve_device,
    resolve_dtype,
)
from novaplan_core.types import Observation, Rollout

DEPTH_TYPES = {"depth_anything": "Depth Anything (V2) with its metric head (DepthAnythingForDepthEstimation)"}
"""Checkpoint model types the depth estimator loads."""
DEPTH_EXPECTED = ("a metric Depth Anything V2 checkpoint directory (depth-anything/Depth-Anything-V2-Metric-"
                  "Indoor-Small-hf) with its preprocessor_config.json")
CEILING_FRACTION = 0.999
"""Depth at or above this fraction of the metric head's ``max_depth`` is its saturated ceiling, not an answer."""


@dataclass(frozen=True)
class _Loaded:
    model: Any
    processor: Any
    max_depth_m: float
    lock: Any


class TransformersDepthEstimator:
    """Metric depth of RGB frames from a local Depth Anything V2 metric checkpoint.

    Args:
        weights: the checkpoint directory (``--depth-weights`` / ``$NOVAPLAN_DEPTH_WEIGHTS``).
        cfg: device, dtype, batch size and the valid-depth floor.
        cache: where loaded models are kept (default the process's ``MODEL_CACHE``).
        flag: the option the directory came from, for error messages.
    Raises:
        ConfigError: torch/transformers missing, or the directory is not a loadable metric checkpoint.
    """

    name = "transformers"

    def __init__(self, weights: str | Path, cfg: LearnedModelsConfig | None = None, *,
                 cache: ModelCache | None = None, flag: str = "--depth-weights"):
        self.cfg = cfg or LearnedModelsConfig()
        self.flag = flag
        self.checkpoint: Checkpoint = check_checkpoint(weights, flag=flag, allowed=DEPTH_TYPES, what=DEPTH_EXPECTED)
        kind = self.checkpoint.config.get("depth_estimation_type", "relative")
        if kind != "metric":
            raise ConfigError(f"{flag} {self.checkpoint.path}: depth_estimation_type {kind!r} predicts inverse depth "
                              f"(disparity), which one affine map in depth cannot calibrate; expected {DEPTH_EXPECTED}")
        if not (self.checkpoint.path / "preprocessor_config.json").is_file():
            raise ConfigError(f"{flag} {self.checkpoint.path}: no preprocessor_config.json; expected {DEPTH_EXPECTED}")
        self.torch, self.transformers = require_torch("--depth transformers")
        apply_threads(self.cfg)
        self.device = resolve_device(self.cfg.device)
        self.dtype = resolve_dtype(self.cfg.dtype, self.device)
        key = ("depth", str(self.checkpoint.path), self.device, dtype_name(self.dtype))
        self._m: _Loaded = (cache or MODEL_CACHE).get(key, self._load)

    def _load(self) -> _Loaded:
        tf, path = self.transformers, self.checkpoint.path
        try:
            processor = tf.AutoImageProcessor.from_pretrained(str(path), local_files_only=True)
            model = tf.AutoModelForDepthEstimation.from_pretrained(str(path), local_files_only=True,
                                                                   use_safetensors=True, dtype=self.dtype)
        except (OSError, ValueError, KeyError, RuntimeError, TypeError, ImportError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"{self.flag} {path}: could not load it ({first}); expected {DEPTH_EXPECTED}") from exc
        return _Loaded(model.to(self.device).eval(), processor, float(model.config.max_depth), threading.Lock())

    @property
    def max_depth_m(self) -> float:
        """The metric head's ceiling, metres."""
        return self._m.max_depth_m

    def predict(self, frames: np.ndarray, intrinsics: CameraIntrinsics | None = None) -> MetricDepth:
        """Metric depth of (T, H, W, 3) uint8 RGB frames at their own resolution (``depth_batch_frames`` per pass).

        ``intrinsics`` are not used: Depth Anything infers scale from the image alone (a model that
        takes the focal length would).
        """
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise PerceptionError(f"depth estimation needs (T, H, W, 3) uint8 RGB frames, got {frames.shape} {frames.dtype}")
        torch = self.torch
        T, H, W = frames.shape[:3]
        out = np.empty((T, H, W), np.float32)
        step = self.cfg.depth_batch_frames
        with self._m.lock, torch.inference_mode():
            for k in range(0, T, step):
                chunk = [f for f in frames[k:k + step]]
                pixels = self._m.processor(images=chunk, return_tensors="pt")["pixel_values"]
                pred = self._m.model(pixel_values=pixels.to(self.device, self.dtype)).predicted_depth
                up = torch.nn.functional.interpolate(pred.float()[:, None], size=(H, W), mode="bicubic",
                                                     align_corners=False)[:, 0]
                out[k:k + len(chunk)] = up.clamp_min(0.0).cpu().numpy()
        valid = np.isfinite(out) & (out >= self.cfg.depth_min_m) & (out < CEILING_FRACTION * self._m.max_depth_m)
        return MetricDepth(depth_m=np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0), valid=valid)

    def estimate(self, frames: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
        """(T, H, W) float32 metres, NaN where not valid (``DepthEstimator``)."""
        return self.predict(frames, intrinsics).with_holes()

    def estimate_depth(self, frames: np.ndarray, depth_prior_m: np.ndarray | None, intrinsics: CameraIntrinsics) -> np.ndarray:
        """What ``ServiceImaginer`` asks a depth service; the sensor prior is not an input of this model."""
        return self.estimate(frames, intrinsics)


class LearnedDepthImaginer:
    """An imaginer whose rollouts' depth comes from a monocular model instead of the backend's own.

    With the simulated video model it replaces the simulator's affine-distorted depth with what the
    model sees in the rendered frames, so the real depth path runs on the simulated world.
    """

    def __init__(self, inner: Any, estimator: Any):
        self.inner = inner
        self.estimator = estimator
        self.name = f"{inner.name}+{estimator.name}-depth"

    def max_workers(self) -> int | None:
        ask = getattr(self.inner, "max_workers", None)
        return ask() if callable(ask) else None

    def target_state_for(self, goal_frame: np.ndarray) -> np.ndarray:
        """The inner imaginer's scene state behind a goal frame (the simulated model's first-last-frame mode)."""
        ask = getattr(self.inner, "target_state_for", None)
        if not callable(ask):
            raise ConfigError(f"imaginer {self.inner.name!r} cannot condition on a goal frame it imagined")
        return ask(goal_frame)

    def imagine(self, obs: Observation, state: Any, proposal: Any, seed: int, *, num_frames: int, fps: int,
                rollout_id: int, progress: Any = None) -> Rollout:
        r = self.inner.imagine(obs, state, proposal, seed, num_frames=num_frames, fps=fps, rollout_id=rollout_id,
                               progress=progress)
        return dataclasses.replace(r, depth=self.estimator.estimate(r.frames, obs.intrinsics))
