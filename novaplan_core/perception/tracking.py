"""2D point tracking with OpenCV pyramidal Lucas-Kanade and forward-backward checks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.config import ObjectFlowConfig
from novaplan_core.errors import TrackingError


@dataclass(frozen=True)
class Tracks2D:
    """Point tracks through a video."""

    uv: np.ndarray
    """(T, N, 2) float32 pixel positions (u right, v down); last good position where lost."""
    visible: np.ndarray
    """(T, N) bool: tracked and consistent at that frame."""


def sample_keypoints(mask: np.ndarray, k: int, rng: np.random.Generator, erode_px: int = 3) -> np.ndarray:
    """(<=k, 2) float32 pixels drawn from the (eroded) mask, preferring textured pixels."""
    m = mask.astype(np.uint8)
    if erode_px > 0:
        eroded = cv2.erode(m, np.ones((2 * erode_px + 1,) * 2, np.uint8))
        if eroded.sum() >= 10:
            m = eroded
    v, u = np.nonzero(m)
    if len(u) == 0:
        raise TrackingError("the first-frame object mask is empty: nothing to track")
    pick = rng.choice(len(u), size=min(k, len(u)), replace=False)
    return np.stack([u[pick], v[pick]], axis=1).astype(np.float32)


def lk_params(cfg: ObjectFlowConfig) -> dict:
    return dict(
        winSize=(cfg.lk_window_px, cfg.lk_window_px), maxLevel=cfg.lk_pyramid_levels,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 12, 0.02),
    )


def lk_step(gray0: np.ndarray, gray1: np.ndarray, p0: np.ndarray, cfg: ObjectFlowConfig) -> tuple[np.ndarray, np.ndarray]:
    """Track (N, 2) points from gray0 to gray1: ((N, 2) new positions, (N,) forward-backward-consistent)."""
    if len(p0) == 0:
        return p0.copy(), np.zeros(0, dtype=bool)
    lk = lk_params(cfg)
    q0 = p0.reshape(-1, 1, 2).astype(np.float32)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, q0, None, **lk)
    pb, stb, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, p1, None, **lk)
    fb = np.linalg.norm(pb.reshape(-1, 2) - q0.reshape(-1, 2), axis=1)
    p1 = p1.reshape(-1, 2)
    h, w = gray0.shape
    ok = (st.ravel() == 1) & (stb.ravel() == 1) & (fb < cfg.fb_max_error_px)
    ok &= (p1[:, 0] >= 0) & (p1[:, 0] < w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] < h - 1)
    return p1, ok


def on_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) bool: the nearest pixel of each (N, 2) position is in the mask (False outside the image)."""
    h, w = mask.shape
    u = np.rint(uv[:, 0]).astype(int)
    v = np.rint(uv[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(uv), dtype=bool)
    out[inside] = mask[v[inside], u[inside]]
    return out
