"""The palette ``Segmenter``: the simulated world's coloured objects by their HSV colour (the default).

Its ``masks`` is exactly ``segmentation.masks_video`` (what the loop always used); ``segment`` and
``track`` give the same colour masks the shape of the ``Segmenter`` protocol, one instance per
connected component, score 1. The learned segmenter (SAM3) is ``novaplan_core.models.sam3``.
"""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.backends.protocols import InstanceMasks, TrackedMasks
from novaplan_core.errors import PerceptionError
from novaplan_core.perception.segmentation import colour_mask, colour_of, masks_video

MIN_INSTANCE_PX = 20
"""Connected components of a colour mask smaller than this are not instances, pixels."""


def _check_images(images: np.ndarray, what: str) -> None:
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise PerceptionError(f"{what} needs (B, H, W, 3) uint8 RGB images, got {images.shape} {images.dtype}")


def components(mask: np.ndarray, prompt: str, min_px: int = MIN_INSTANCE_PX) -> InstanceMasks:
    """One instance per connected component of an (H, W) bool mask, largest first, score 1."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= min_px]
    keep.sort(key=lambda k: -int(stats[k, cv2.CC_STAT_AREA]))
    masks = np.stack([labels == k for k in keep]) if keep else np.zeros((0, *mask.shape), dtype=bool)
    boxes = np.array([[stats[k, cv2.CC_STAT_LEFT], stats[k, cv2.CC_STAT_TOP],
                       stats[k, cv2.CC_STAT_LEFT] + stats[k, cv2.CC_STAT_WIDTH] - 1,
                       stats[k, cv2.CC_STAT_TOP] + stats[k, cv2.CC_STAT_HEIGHT] - 1] for k in keep],
                     dtype=np.float32).reshape(-1, 4)
    return InstanceMasks(prompt=prompt, masks=masks, scores=np.ones(len(keep), np.float32), boxes_xyxy=boxes)


class PaletteSegmenter:
    """HSV colour masks of the object named by its colour word ("red block"); unchanged pipeline behaviour.

    A name without a known colour raises ``PerceptionError`` naming the known colours, as before.
    """

    name = "palette"

    def segment(self, images: np.ndarray, prompt: str) -> list[InstanceMasks]:
        _check_images(images, "PaletteSegmenter.segment")
        colour = colour_of(prompt)
        return [components(colour_mask(im, colour), prompt) for im in images]

    def track(self, frames: np.ndarray, prompt: str) -> TrackedMasks:
        """The colour's pixels of every frame as one track (the palette cannot tell two same-coloured objects apart)."""
        _check_images(frames, "PaletteSegmenter.track")
        masks = masks_video(frames, prompt)
        seen = bool(masks.any())
        return TrackedMasks(prompt=prompt, object_ids=np.arange(int(seen), dtype=np.int64),
                            scores=np.ones(int(seen), np.float32),
                            masks=masks[:, None] if seen else np.zeros((len(frames), 0, *frames.shape[1:3]), bool))

    def masks(self, frames: np.ndarray, object_name: str) -> np.ndarray:
        return masks_video(frames, object_name)
