"""``novaplan bench models``: per-frame latency of each in-process model, with a same-run reference.

The models are timed on frames of one rendered 41-frame 640x480 rollout of the simulated world:
the tiny random checkpoints of ``models.tiny`` (the test configurations; what they measure is the
adapters' overhead and the classes' fixed costs, not a real model's speed), and the real
checkpoints given by ``--segmenter-weights`` / ``--depth-weights``. The reference, measured in the
same run on the same frames, is the palette segmenter (HSV colour masks) per frame. Every number
is a median over ``repeats`` runs; the video tracker and real checkpoints, much slower, are run
fewer times over fewer frames (``video_repeats``, ``real_video_frames``), reported beside them.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

from novaplan_core.bench.machine import machine_record
from novaplan_core.bench.timing import median_seconds
from novaplan_core.config import LearnedModelsConfig
from novaplan_core.models.runtime import ModelCache, require_torch
from novaplan_core.perception.segmentation import masks_video

A = TypeVar("A")

PROMPT = "blue block"
"""What the segmenters are asked for (the rollout's tracked block)."""


def _render(seed: int) -> np.ndarray:
    """(41, 480, 640, 3) uint8 frames of one clean simulated rollout."""
    from novaplan_core.sim.video_model import FlawRates, SimVideoModel
    from novaplan_core.sim.world import SimWorld
    from novaplan_core.types import Proposal

    world = SimWorld(seed)
    proposal = Proposal(action="Pick up the blue block and place it on the red block.", track_object=PROMPT,
                        target_object="red block")
    return SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), proposal, seed=seed).frames


def _timed_load(factory: Callable[[ModelCache], A]) -> tuple[A, float, float]:
    """(adapter, first load s, cached re-open s) with a fresh cache."""
    cache = ModelCache()
    t = time.perf_counter()
    adapter = factory(cache)
    load_s = time.perf_counter() - t
    t = time.perf_counter()
    factory(cache)
    return adapter, load_s, time.perf_counter() - t


def _sam3(path: str | Path, cfg: LearnedModelsConfig, frames: np.ndarray, repeats: int, video_repeats: int,
          video_frames: int, palette_s: float) -> dict:
    from novaplan_core.models.sam3 import Sam3Segmenter

    seg, load_s, cached_s = _timed_load(lambda c: Sam3Segmenter(path, cfg, cache=c))
    b = cfg.sam3_batch_frames
    one, _ = median_seconds(lambda: seg.segment(frames[:1], PROMPT), repeats)
    batch, found = median_seconds(lambda: seg.segment(frames[:b], PROMPT), repeats)
    out = {"dir": str(seg.checkpoint.path), "model_type": seg.checkpoint.model_type, "input_px": seg.image_size,
           "load_s": round(load_s, 3), "cached_open_s": round(cached_s, 4),
           "segment_per_frame_s": {"batch_1": round(one, 4), f"batch_{b}": round(batch / b, 4)},
           "segment_ratio_vs_palette": round(one / palette_s, 1), "instances_frame0": len(found[0])}
    if seg.is_video:
        clip = frames[:video_frames]
        track_s, tracked = median_seconds(lambda: seg.track(clip, PROMPT), video_repeats, warmup=0)
        out["track"] = {"frames": len(clip), "repeats": video_repeats, "per_frame_s": round(track_s / len(clip), 4),
                        "ratio_vs_palette": round(track_s / len(clip) / palette_s, 1), "tracks": len(tracked)}
    return out


def _depth(path: str | Path, cfg: LearnedModelsConfig, frames: np.ndarray, repeats: int) -> dict:
    from novaplan_core.models.depth import TransformersDepthEstimator

    est, load_s, cached_s = _timed_load(lambda c: TransformersDepthEstimator(path, cfg, cache=c))
    b = cfg.depth_batch_frames
    one, _ = median_seconds(lambda: est.predict(frames[:1]), repeats)
    batch, d = median_seconds(lambda: est.predict(frames[:b]), repeats)
    return {"dir": str(est.checkpoint.path), "model_type": est.checkpoint.model_type,
            "load_s": round(load_s, 3), "cached_open_s": round(cached_s, 4),
            "predict_per_frame_s": {"batch_1": round(one, 4), f"batch_{b}": round(batch / b, 4)},
            "valid_fraction": round(float(d.valid.mean()), 3),
            "median_depth_m": round(float(np.median(d.depth_m[d.valid])), 3) if d.valid.any() else None}


def run_models_benchmark(repeats: int = 5, seed: int = 0, models: LearnedModelsConfig | None = None, *,
                         sam3_weights: str | None = None, depth_weights: str | None = None,
                         video_repeats: int = 1, real_video_frames: int = 8,
                         progress: Callable[[str], None] | None = None) -> dict:
    """Time the in-process models (tiny checkpoints, and real ones when given); returns the JSON-ready result."""
    say = progress or (lambda _m: None)
    machine = machine_record()
    torch, transformers = require_torch("bench models")
    cfg = models or LearnedModelsConfig()
    if cfg.torch_threads is not None:
        torch.set_num_threads(cfg.torch_threads)
    say("rendering one 41-frame rollout")
    frames = _render(seed)
    palette_s, _ = median_seconds(lambda: masks_video(frames[:1], PROMPT), repeats)
    from novaplan_core.models.runtime import resolve_device, resolve_dtype

    device = resolve_device(cfg.device)
    out: dict = {"machine": machine, "repeats": repeats, "seed": seed, "image": [int(frames.shape[2]), int(frames.shape[1])],
                 "frames": len(frames), "torch": torch.__version__, "transformers": transformers.__version__,
                 "device": device, "dtype": str(resolve_dtype(cfg.dtype, device)).removeprefix("torch."),
                 "torch_threads": torch.get_num_threads(),
                 "reference": {"palette_per_frame_s": round(palette_s, 5)}, "tiny": {}, "weights": {}}
    from novaplan_core.models.tiny import save_tiny_depth_anything, save_tiny_sam3

    with tempfile.TemporaryDirectory(prefix="novaplan_tiny_") as tmp:
        say("tiny SAM3 (video tracker)")
        out["tiny"]["sam3_video"] = _sam3(save_tiny_sam3(Path(tmp) / "sam3_video"), cfg, frames, repeats,
                                          video_repeats, len(frames), palette_s)
        say("tiny SAM3 (detector only)")
        out["tiny"]["sam3"] = _sam3(save_tiny_sam3(Path(tmp) / "sam3", video=False), cfg, frames, repeats,
                                    video_repeats, len(frames), palette_s)
        say("tiny Depth Anything (metric)")
        out["tiny"]["depth_anything"] = _depth(save_tiny_depth_anything(Path(tmp) / "depth"), cfg, frames, repeats)
    if sam3_weights:
        say(f"SAM3 from {sam3_weights}")
        out["weights"]["sam3"] = _sam3(sam3_weights, cfg, frames, repeats, video_repeats, real_video_frames, palette_s)
    if depth_weights:
        say(f"depth from {depth_weights}")
        out["weights"]["depth"] = _depth(depth_weights, cfg, frames, repeats)
    return out
