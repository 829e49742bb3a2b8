"""What the simulated services remember of the videos they rendered, found again from pixels.

A client of the real services sends back what it was given after a lossy round trip:
the video service's MP4 is decoded and re-encoded before it reaches the depth or hand
service, and a recovery's goal frame comes back as a JPEG. The simulated depth and hand
estimators need the rollout behind such a video (its relative depth, its hand), so the
server keeps the rollouts it rendered and finds one again by its look: each video is
reduced to small grey thumbnails of a few frames, and a query matches the stored video
whose thumbnails differ least, if that mean absolute difference is under
``MATCH_MAX_GREY``. Frames of two different rollouts of the same scene differ by the hand
and the object's motion, far more than a compression round trip changes them.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.types import Rollout

THUMB_SIZE = (32, 24)
"""Thumbnail width, height, pixels."""
MATCH_MAX_GREY = 6.0
"""Largest mean absolute grey difference (0-255) of two thumbnails of the same frame."""
CAPACITY = 256
"""Rollouts remembered (oldest dropped first)."""


def thumbnail(frame: np.ndarray) -> np.ndarray:
    """(24, 32) float32 grey thumbnail of an (H, W, 3) uint8 RGB frame."""
    grey = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    return cv2.resize(grey, THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float32)


def _key_frames(num_frames: int) -> list[int]:
    return sorted({0, num_frames // 4, num_frames // 2, (3 * num_frames) // 4, num_frames - 1})


def video_signature(frames: np.ndarray) -> np.ndarray:
    """(K, 24, 32) thumbnails of the video's key frames (first, quarters, last)."""
    return np.stack([thumbnail(frames[t]) for t in _key_frames(len(frames))])


@dataclass(frozen=True)
class Remembered:
    """One rendered rollout and the scene state its last frame shows."""

    rollout: Rollout
    last_qpos: np.ndarray
    """(nq,) the simulated scene state of the last frame (first-last-frame conditioning)."""


class RolloutMemory:
    """Thread-safe store of rendered rollouts, looked up by video or by last frame."""

    def __init__(self, capacity: int = CAPACITY):
        self._lock = threading.Lock()
        self._items: OrderedDict[int, tuple[np.ndarray, Remembered]] = OrderedDict()
        self._next = 0
        self.capacity = capacity

    def add(self, rollout: Rollout, last_qpos: np.ndarray) -> None:
        sig = video_signature(rollout.frames)
        with self._lock:
            self._items[self._next] = (sig, Remembered(rollout, np.asarray(last_qpos, dtype=float).copy()))
            self._next += 1
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def find_video(self, frames: np.ndarray) -> Remembered | None:
        """The stored rollout this (T, H, W, 3) video is a copy of, or None."""
        sig = video_signature(frames)
        best, best_err = None, np.inf
        with self._lock:
            items = list(self._items.values())
        for stored, item in items:
            if stored.shape != sig.shape:
                continue
            err = float(np.abs(stored - sig).mean())
            if err < best_err:
                best, best_err = item, err
        return best if best_err <= MATCH_MAX_GREY else None

    def find_last_frame(self, frame: np.ndarray) -> Remembered | None:
        """The stored rollout whose last frame this (H, W, 3) image is, or None."""
        thumb = thumbnail(frame)
        best, best_err = None, np.inf
        with self._lock:
            items = list(self._items.values())
        for stored, item in items:
            err = float(np.abs(stored[-1] - thumb).mean())
            if err < best_err:
                best, best_err = item, err
        return best if best_err <= MATCH_MAX_GREY else None
