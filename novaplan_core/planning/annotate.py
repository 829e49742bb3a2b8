"""The contact marker of non-prehensile recovery: a small solid red star on the observation."""

from __future__ import annotations

import math

import cv2
import numpy as np

from novaplan_core.errors import ConfigError

STAR_SIZE_PX = 15
"""Default tip-to-tip diameter of the star, pixels (a 5 cm block spans roughly 40-60 px in the 640x480 camera)."""
STAR_MIN_SIZE_PX = 5
"""Smaller stars do not rasterise as a recognisable star shape, pixels."""
STAR_INNER_RATIO = 0.382
"""Inner (notch) radius over outer (tip) radius: the regular pentagram's ratio, 1 / golden ratio squared."""
STAR_RED = (255, 0, 0)
"""Pure red in RGB."""
_SHIFT = 4
"""Fractional bits of the polygon vertices (1/16 px), so the star is centred on sub-pixel contact points."""


def star_polygon(center: tuple[float, float], size_px: float) -> np.ndarray:
    """(10, 2) float64 vertices (u, v) of a five-pointed star with one tip straight up, alternating tip/notch."""
    u, v = center
    r_out = size_px / 2.0
    r_in = r_out * STAR_INNER_RATIO
    angles = -math.pi / 2 + np.arange(10) * math.pi / 5
    radii = np.where(np.arange(10) % 2 == 0, r_out, r_in)
    return np.stack([u + radii * np.cos(angles), v + radii * np.sin(angles)], axis=1)


def draw_contact_star(image: np.ndarray, uv: tuple[float, float], size_px: int = STAR_SIZE_PX) -> np.ndarray:
    """A copy of ``image`` with a small solid pure-red star centred on the contact pixel.

    Args:
        image: (H, W, 3) uint8 RGB observation.
        uv: contact pixel (u right, v down), may be fractional; must lie inside the image.
        size_px: tip-to-tip diameter, pixels, at least ``STAR_MIN_SIZE_PX``.

    Returns:
        (H, W, 3) uint8 RGB; pixels inside the star are exactly ``STAR_RED`` (no anti-aliasing, so
        the marker's colour is unambiguous to the video model and to tests); the rest is unchanged.

    Raises:
        ConfigError: not an (H, W, 3) uint8 image, a contact pixel outside it or not finite, or a
            size below the minimum.
    """
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
        raise ConfigError(f"the image must be (H, W, 3) uint8 RGB, got shape {arr.shape} dtype {arr.dtype}")
    h, w = arr.shape[:2]
    if len(uv) != 2:
        raise ConfigError(f"the contact pixel must be (u, v), got {uv!r}")
    u, v = float(uv[0]), float(uv[1])
    if not (math.isfinite(u) and math.isfinite(v) and 0 <= u <= w - 1 and 0 <= v <= h - 1):
        raise ConfigError(f"contact pixel ({u:g}, {v:g}) lies outside the {w}x{h} image "
                          f"(u in [0, {w - 1}], v in [0, {h - 1}])")
    if isinstance(size_px, bool) or not isinstance(size_px, int | float) or not size_px >= STAR_MIN_SIZE_PX:
        raise ConfigError(f"size_px must be a number >= {STAR_MIN_SIZE_PX} pixels, got {size_px!r}")
    out = arr.copy()
    pts = np.rint(star_polygon((u, v), float(size_px)) * (1 << _SHIFT)).astype(np.int32)
    cv2.fillPoly(out, [pts.reshape(-1, 1, 2)], STAR_RED, lineType=cv2.LINE_8, shift=_SHIFT)
    return out
