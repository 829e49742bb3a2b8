"""Object masks by colour (HSV thresholds), for the coloured blocks of the simulated world."""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.errors import PerceptionError

# OpenCV HSV: H in [0, 180), S and V in [0, 255].
HsvBox = tuple[tuple[int, int, int], tuple[int, int, int]]
HSV_RANGES: dict[str, tuple[HsvBox, ...]] = {
    "red": (((0, 130, 50), (7, 255, 255)), ((172, 130, 50), (180, 255, 255))),
    "yellow": (((18, 130, 60), (34, 255, 255)),),
    "green": (((45, 130, 40), (85, 255, 255)),),
    "blue": (((100, 130, 40), (130, 255, 255)),),
    "cyan": (((86, 130, 40), (99, 255, 255)),),
    "purple": (((131, 130, 40), (160, 255, 255)),),
}
"""Hue/saturation/value boxes per colour name. Skin (S ~ 100) and the grey table fall outside."""


def colour_of(name: str) -> str:
    """The colour word in an object name like "blue block"."""
    for word in name.lower().replace("_", " ").split():
        if word in HSV_RANGES:
            return word
    raise PerceptionError(f"object name {name!r} has no known colour; known: {sorted(HSV_RANGES)}")


def colour_mask(rgb: np.ndarray, colour: str, *, clean_px: int = 2) -> np.ndarray:
    """(H, W) bool mask of pixels of the given colour, with specks removed."""
    if colour not in HSV_RANGES:
        raise PerceptionError(f"unknown colour {colour!r}; known: {sorted(HSV_RANGES)}")
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    mask = np.zeros(rgb.shape[:2], dtype=np.uint8)
    for lo, hi in HSV_RANGES[colour]:
        mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    if clean_px > 0:
        k = np.ones((2 * clean_px + 1, 2 * clean_px + 1), np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    return mask > 0


def masks_video(frames: np.ndarray, name: str) -> np.ndarray:
    """(T, H, W) bool masks of the named object in every frame."""
    c = colour_of(name)
    return np.stack([colour_mask(f, c) for f in frames])


def _hsv(rgb: np.ndarray, what: str) -> np.ndarray:
    """OpenCV HSV of an (H, W, 3) uint8 RGB image; PerceptionError naming ``what`` otherwise."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise PerceptionError(f"{what} needs an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)


SKIN_HSV: HsvBox = ((0, 45, 60), (25, 125, 255))
"""OpenCV HSV box of (lit or shaded) skin: orange hue, saturation between the grey table (S ~ 20)
and the coloured blocks (S >= 130). Measured on the simulated hand: 99% of its pixels fall inside,
none of the hand-free scene does."""


def skin_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool mask of skin-coloured pixels (a hand), thin boundary blends removed.

    Args:
        rgb: (H, W, 3) uint8 RGB image.
    """
    hsv = _hsv(rgb, "skin_mask")
    lo, hi = SKIN_HSV
    mask = cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    # A red or yellow block's anti-aliased edge against the table blends to skin-like
    # saturation, but only one pixel wide: an opening removes it and keeps fingers.
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


SATURATED_MIN_S = 130
"""Least OpenCV saturation of a strongly coloured object pixel (every block colour box starts here;
skin, the table and the robot stay below)."""
SATURATED_MIN_V = 40
"""Least OpenCV value of a strongly coloured object pixel (darker pixels have unreliable hue/saturation)."""


def saturated_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool mask of strongly coloured pixels, of any hue: the coloured objects, known or not.

    Args:
        rgb: (H, W, 3) uint8 RGB image.
    """
    hsv = _hsv(rgb, "saturated_mask")
    mask = ((hsv[..., 1] >= SATURATED_MIN_S) & (hsv[..., 2] >= SATURATED_MIN_V)).astype(np.uint8)
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
