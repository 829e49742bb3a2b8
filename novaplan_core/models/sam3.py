"""SAM3 in-process through transformers: text prompt -> instance masks, and masks propagated over a video.

The paper segments the tracked object with SAM3 from the VLM's words. A ``sam3_video``
checkpoint (facebook/sam3) holds the detector and the tracker: ``track`` runs
``Sam3VideoModel`` over a rollout's frames (detect on each frame, propagate the masklets,
associate detections with tracks), ``segment`` runs its detector on single images. A ``sam3``
(detector-only) checkpoint segments frame by frame; ``track`` then takes each frame's best
instance as the one track.

Pre- and post-processing are done here in torch, not by transformers' SAM3 processors, because
those need torchvision, which the models extra does not carry: frames are resized (bilinear,
antialiased) to the model's square input, rescaled to [0, 1] and normalised with the
checkpoint's ``image_mean``/``image_std`` (0.5 by default, as ``Sam3ImageProcessor``); scores
are sigmoid(query logit) x sigmoid(presence logit); masks are the upsampled mask logits
thresholded at ``sam3_mask_threshold``. The video model's post-processing kernels (mask NMS and
connected components) normally come from the Hugging Face hub at run time; here they are a
local implementation instead (``LocalCvUtils``), so nothing is downloaded.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from novaplan_core.backends.protocols import InstanceMasks, TrackedMasks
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

SAM3_TYPES = {
    "sam3_video": "SAM3 with its video tracker (Sam3VideoModel): masks propagated over the frames",
    "sam3": "the SAM3 detector alone (Sam3Model): masks frame by frame",
}
"""Checkpoint model types the SAM3 segmenter loads."""
SAM3_EXPECTED = "a SAM3 checkpoint directory (facebook/sam3), with its tokenizer files"
TOKENIZER_FILES = ("tokenizer.json", "vocab.json")
"""One of these must be in the checkpoint directory (the CLIP tokenizer's files)."""
TEXT_TOKENS = 32
"""Prompt tokens SAM3's text encoder takes (padded to this length, as its processor does)."""
DEFAULT_MEAN = (0.5, 0.5, 0.5)
DEFAULT_STD = (0.5, 0.5, 0.5)
MAX_TRACKS = 16
"""Tracks kept by ``track`` (best scores first); a random or confused model may start hundreds."""


def _check_images(images: np.ndarray, what: str) -> None:
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise PerceptionError(f"{what} needs (B, H, W, 3) uint8 RGB images, got {images.shape} {images.dtype}")


def _normalisation(path: Path) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """image_mean and image_std of the checkpoint's image processor (SAM3's defaults when it names none)."""
    for name, key in (("preprocessor_config.json", None), ("processor_config.json", "image_processor")):
        f = path / name
        if not f.is_file():
            continue
        try:
            data = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"--segmenter-weights {path}: {name} is not readable JSON ({exc})") from exc
        block = data.get(key, {}) if key else data
        if isinstance(block, dict) and "image_mean" in block and "image_std" in block:
            return tuple(float(v) for v in block["image_mean"]), tuple(float(v) for v in block["image_std"])
    return DEFAULT_MEAN, DEFAULT_STD


def boxes_of(masks: np.ndarray) -> np.ndarray:
    """(N, 4) float32 pixel boxes (x0, y0, x1, y1) of (N, H, W) bool masks; zeros for an empty mask."""
    out = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if len(xs):
            out[i] = (xs.min(), ys.min(), xs.max(), ys.max())
    return out


class LocalCvUtils:
    """The two post-processing kernels ``Sam3VideoModel`` fetches from the hub, computed locally.

    ``generic_nms``: greedy non-maximum suppression on a mask-IoU matrix; ``cc_2d``: per pixel, the
    area of its 8-connected component (OpenCV, on the CPU).
    """

    def generic_nms(self, ious: Any, probs: Any, iou_threshold: float, use_iou_matrix: bool = True) -> Any:
        torch, _ = require_torch("SAM3 post-processing")
        iou = ious.float().cpu().numpy()
        order = np.argsort(-probs.float().cpu().numpy(), kind="stable")
        kept: list[int] = []
        for i in order:
            if all(iou[i, k] <= iou_threshold for k in kept):
                kept.append(int(i))
        return torch.tensor(kept, dtype=torch.int64, device=probs.device)

    def cc_2d(self, mask: Any, get_counts: bool = True) -> tuple[Any, Any]:
        torch, _ = require_torch("SAM3 post-processing")
        m = mask.cpu().numpy().astype(np.uint8)
        labels = np.zeros(m.shape, np.int32)
        counts = np.zeros(m.shape, np.int32)
        for idx in np.ndindex(*m.shape[:-2]):
            _, lab, stats, _ = cv2.connectedComponentsWithStats(m[idx], connectivity=8)
            labels[idx] = lab
            counts[idx] = np.where(m[idx] > 0, stats[lab, cv2.CC_STAT_AREA], 0)
        return torch.from_numpy(labels).to(mask.device), torch.from_numpy(counts).to(mask.device)


def _use_local_kernels() -> None:
    """Point the video model's post-processing at ``LocalCvUtils`` before it tries the hub."""
    from transformers.models.sam3_video import modeling_sam3_video as video_module

    if not isinstance(getattr(video_module, "cv_utils_kernel", None), LocalCvUtils):
        setattr(video_module, "cv_utils_kernel", LocalCvUtils())  # noqa: B010  (its declared type is None)


@dataclass(frozen=True)
class _Loaded:
    """What one SAM3 checkpoint loads to (shared through the model cache)."""

    model: Any
    """Sam3VideoModel or Sam3Model, in eval mode on its device and dtype."""
    detector: Any
    """The Sam3Model that answers single images (the video model's ``detector_model``)."""
    tokenizer: Any
    image_size: int
    """Square input side of the vision encoder, pixels."""
    mean: tuple[float, ...]
    std: tuple[float, ...]
    lock: Any
    """Serialises forward passes of this model (sessions hold per-call state)."""


class Sam3Segmenter:
    """SAM3 from a local checkpoint: instance masks of a text prompt, tracked over a rollout when the checkpoint has the tracker.

    Args:
        weights: the checkpoint directory (``--segmenter-weights`` / ``$NOVAPLAN_SAM3_WEIGHTS``).
        cfg: device, dtype, thresholds and batch size.
        cache: where loaded models are kept (default the process's ``MODEL_CACHE``): a second
            segmenter on the same directory, device and dtype reuses the first one's model.
        flag: the option the directory came from, for error messages.
    Raises:
        ConfigError: torch/transformers missing, or the directory is not a loadable SAM3 checkpoint.
    """

    name = "sam3"

    def __init__(self, weights: str | Path, cfg: LearnedModelsConfig | None = None, *,
                 cache: ModelCache | None = None, flag: str = "--segmenter-weights"):
        self.cfg = cfg or LearnedModelsConfig()
        self.flag = flag
        self.checkpoint: Checkpoint = check_checkpoint(weights, flag=flag, allowed=SAM3_TYPES, what=SAM3_EXPECTED)
        if not any((self.checkpoint.path / f).is_file() for f in TOKENIZER_FILES):
            raise ConfigError(f"{flag} {self.checkpoint.path}: no tokenizer ({' or '.join(TOKENIZER_FILES)}); "
                              f"expected {SAM3_EXPECTED}")
        self.torch, self.transformers = require_torch("--segmenter sam3")
        apply_threads(self.cfg)
        self.device = resolve_device(self.cfg.device)
        self.dtype = resolve_dtype(self.cfg.dtype, self.device)
        self.is_video = self.checkpoint.model_type == "sam3_video"
        key = ("sam3", str(self.checkpoint.path), self.device, dtype_name(self.dtype))
        self._m: _Loaded = (cache or MODEL_CACHE).get(key, self._load)

    # -- loading -------------------------------------------------------------------------------

    def _load(self) -> _Loaded:
        tf, path = self.transformers, self.checkpoint.path
        cls = tf.Sam3VideoModel if self.is_video else tf.Sam3Model
        try:
            tokenizer = tf.AutoTokenizer.from_pretrained(str(path), local_files_only=True)
            model = cls.from_pretrained(str(path), local_files_only=True, use_safetensors=True, dtype=self.dtype)
        except (OSError, ValueError, KeyError, RuntimeError, TypeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"{self.flag} {path}: {cls.__name__} could not load it ({first}); "
                              f"expected {SAM3_EXPECTED}") from exc
        model = model.to(self.device).eval()
        if self.is_video:
            _use_local_kernels()
        detector = model.detector_model if self.is_video else model
        image_size = int(detector.config.vision_config.backbone_config.image_size)
        mean, std = _normalisation(path)
        return _Loaded(model, detector, tokenizer, image_size, mean, std, threading.Lock())

    @property
    def image_size(self) -> int:
        """The model's square input side, pixels."""
        return self._m.image_size

    # -- shared pieces --------------------------------------------------------------------------

    def _pixels(self, images: np.ndarray) -> Any:
        """(B, 3, S, S) normalised pixel values on the model's device and dtype for (B, H, W, 3) uint8 images."""
        torch = self.torch
        s = self._m.image_size
        x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
        x = torch.nn.functional.interpolate(x, size=(s, s), mode="bilinear", align_corners=False, antialias=True)
        mean = torch.tensor(self._m.mean).view(1, 3, 1, 1)
        std = torch.tensor(self._m.std).view(1, 3, 1, 1)
        x = (x / 255.0 - mean) / std
        return x.to(self.device, self.dtype)

    def _tokens(self, prompt: str, batch: int) -> tuple[Any, Any]:
        enc = self._m.tokenizer([prompt] * batch, padding="max_length", max_length=TEXT_TOKENS, truncation=True,
                                return_tensors="pt")
        return enc["input_ids"].to(self.device), enc["attention_mask"].to(self.device)

    def _upsample(self, logits: Any, size: tuple[int, int]) -> np.ndarray:
        """(N, H, W) bool of (N, h, w) mask logits: bilinear to ``size``, sigmoid above the mask threshold."""
        torch = self.torch
        if logits.shape[0] == 0:
            return np.zeros((0, *size), dtype=bool)
        up = torch.nn.functional.interpolate(logits.float()[:, None], size=size, mode="bilinear", align_corners=False)
        return (up[:, 0].sigmoid() > self.cfg.sam3_mask_threshold).cpu().numpy()

    # -- Segmenter -------------------------------------------------------------------------------

    def segment(self, images: np.ndarray, prompt: str) -> list[InstanceMasks]:
        """Instances of ``prompt`` in each of (B, H, W, 3) uint8 RGB images (``sam3_batch_frames`` per forward pass)."""
        _check_images(images, "Sam3Segmenter.segment")
        if not prompt.strip():
            raise PerceptionError("Sam3Segmenter.segment needs a non-empty text prompt")
        torch = self.torch
        size = images.shape[1:3]
        out: list[InstanceMasks] = []
        step = self.cfg.sam3_batch_frames
        with self._m.lock, torch.inference_mode():
            for k in range(0, len(images), step):
                chunk = images[k:k + step]
                ids, att = self._tokens(prompt, len(chunk))
                res = self._m.detector(pixel_values=self._pixels(chunk), input_ids=ids, attention_mask=att)
                scores = res.pred_logits.float().sigmoid()
                if res.presence_logits is not None:
                    scores = scores * res.presence_logits.float().sigmoid()
                for b in range(len(chunk)):
                    keep = torch.nonzero(scores[b] > self.cfg.sam3_score_threshold).flatten()
                    keep = keep[torch.argsort(scores[b][keep], descending=True)]
                    masks = self._upsample(res.pred_masks[b][keep], size)
                    s = scores[b][keep].cpu().numpy().astype(np.float32)
                    nonempty = masks.any(axis=(1, 2))
                    masks, s = masks[nonempty], s[nonempty]
                    out.append(InstanceMasks(prompt=prompt, masks=masks, scores=s, boxes_xyxy=boxes_of(masks)))
        return out

    def track(self, frames: np.ndarray, prompt: str) -> TrackedMasks:
        """Instances of ``prompt`` followed through (T, H, W, 3) uint8 frames, best ``MAX_TRACKS`` tracks kept.

        A track is kept when its best detection score reaches ``sam3_score_threshold`` (the video model
        also applies its checkpoint's own detection and new-track thresholds).
        """
        _check_images(frames, "Sam3Segmenter.track")
        if not prompt.strip():
            raise PerceptionError("Sam3Segmenter.track needs a non-empty text prompt")
        if not self.is_video:
            return self._track_per_frame(frames, prompt)
        return self._track_video(frames, prompt)

    def _track_per_frame(self, frames: np.ndarray, prompt: str) -> TrackedMasks:
        """Without the tracker: each frame's best instance is the one track (no identity across frames)."""
        per = self.segment(frames, prompt)
        if not any(len(p) for p in per):
            return TrackedMasks(prompt, np.zeros(0, np.int64), np.zeros(0, np.float32),
                                np.zeros((len(frames), 0, *frames.shape[1:3]), bool))
        masks = np.stack([p.masks[0] if len(p) else np.zeros(frames.shape[1:3], bool) for p in per])
        score = float(max(p.scores[0] for p in per if len(p)))
        return TrackedMasks(prompt, np.zeros(1, np.int64), np.array([score], np.float32), masks[:, None])

    def _track_video(self, frames: np.ndarray, prompt: str) -> TrackedMasks:
        from transformers.models.sam3_video.modeling_sam3_video import Sam3VideoInferenceSession

        torch = self.torch
        T, H, W = frames.shape[:3]
        step = self.cfg.sam3_batch_frames
        low: dict[int, dict[int, Any]] = {}
        """track id -> frame -> (h, w) mask logits on the CPU."""
        best: dict[int, float] = {}
        with self._m.lock, torch.inference_mode():
            video = torch.cat([self._pixels(frames[k:k + step]).cpu() for k in range(0, T, step)])
            session = Sam3VideoInferenceSession(
                video=video, video_height=H, video_width=W, inference_device=self.device,
                inference_state_device=self.device, video_storage_device="cpu", dtype=self.dtype)
            pid = session.add_prompt(prompt)
            ids, att = self._tokens(prompt, 1)
            session.prompt_input_ids[pid] = ids
            session.prompt_attention_masks[pid] = att
            for out in self._m.model.propagate_in_video_iterator(inference_session=session):
                hidden = set(out.suppressed_obj_ids or ()) | set(session.hotstart_removed_obj_ids)
                for oid, logits in out.obj_id_to_mask.items():
                    if oid in hidden:
                        continue
                    low.setdefault(int(oid), {})[int(out.frame_idx)] = logits.reshape(logits.shape[-2:]).float().cpu()
                    s = float(out.obj_id_to_score.get(oid, 0.0))
                    best[int(oid)] = max(best.get(int(oid), 0.0), min(1.0, max(0.0, s)))
            removed = set(session.hotstart_removed_obj_ids)
        ids_sorted = sorted((o for o in low if o not in removed), key=lambda o: (-best[o], o))[:MAX_TRACKS]
        masks = np.zeros((T, len(ids_sorted), H, W), dtype=bool)
        for j, oid in enumerate(ids_sorted):
            ts = sorted(low[oid])
            up = self._upsample(torch.stack([low[oid][t] for t in ts]), (H, W))
            masks[ts, j] = up
        thr = self.cfg.sam3_score_threshold  # the tracker starts tracks by its own thresholds; ours applies on top
        keep = [j for j in range(len(ids_sorted)) if masks[:, j].any() and best[ids_sorted[j]] >= thr]
        return TrackedMasks(prompt=prompt, object_ids=np.array([ids_sorted[j] for j in keep], np.int64),
                            scores=np.array([best[ids_sorted[j]] for j in keep], np.float32), masks=masks[:, keep])

    def masks(self, frames: np.ndarray, object_name: str) -> np.ndarray:
        """(T, H, W) bool masks of the object: the best track seen in frame 0 (else the best track); all False if none."""
        tracked = self.track(frames, object_name)
        if len(tracked) == 0:
            return np.zeros(frames.shape[:3], dtype=bool)
        at_start = [j for j in range(len(tracked)) if tracked.masks[0, j].any()]
        return tracked.masks[:, at_start[0] if at_start else 0]
