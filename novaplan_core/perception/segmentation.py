"""Object masks by colour (HSV thresholds), for the coloured blocks of the simulated world."""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.errors import PerceptionError

# OpenCV HSV: H in [0, 180), S and V in [0, 255].
HsvBox = tuple[tuple[int, int, int], tuple[int, int, int]]
WHITE_MAX_S = 10
"""Most OpenCV saturation of a white pixel."""
HSV_RANGES: dict[str, tuple[HsvBox, ...]] = {
    "red": (((0, 130, 50), (7, 255, 255)), ((172, 130, 50), (180, 255, 255))),
    "yellow": (((18, 130, 60), (34, 255, 255)),),
    "green": (((45, 130, 40), (85, 255, 255)),),
    "blue": (((100, 130, 40), (130, 255, 255)),),
    "cyan": (((86, 130, 40), (99, 255, 255)),),
    "purple": (((131, 130, 40), (160, 255, 255)),),
    "black": (((0, 0, 3), (180, 100, 30)),),
}
"""Hue/saturation/value boxes per colour name: the colours of the objects ``perceive_blocks`` looks for
(blocks, handles, parts). Skin (S ~ 100, V > 60) and the grey table fall outside. Black is the
darkest surfaces (a drawer handle renders at V 5-20, S 28-73); the pixels beyond the table are V 0
and have no depth; the cabinet's dark speckles (V ~ 80) stay out."""
PROP_HSV_RANGES: dict[str, tuple[HsvBox, ...]] = {
    "white": (((0, 0, 150), (180, WHITE_MAX_S, 255)),),
}
"""Colours of props that are not looked for as objects: white is also the robot's colour (its links
render at S 0, V 220-250), so a white prop is found with its 3D context (``perception.props``). The
white cup renders at S 0-3; the table (S ~ 19) and the cabinets (S ~ 17) stay out."""
KNOWN_COLOURS: dict[str, tuple[HsvBox, ...]] = {**HSV_RANGES, **PROP_HSV_RANGES}
"""Every colour name a mask can be made for."""


def colour_of(name: str) -> str:
    """The colour word in an object name like "blue block" or "white cup"."""
    for word in name.lower().replace("_", " ").split():
        if word in KNOWN_COLOURS:
            return word
    raise PerceptionError(f"object name {name!r} has no known colour; known: {sorted(KNOWN_COLOURS)}")


def colour_mask(rgb: np.ndarray, colour: str, *, clean_px: int = 2) -> np.ndarray:
    """(H, W) bool mask of pixels of the given colour, with specks removed."""
    if colour not in KNOWN_COLOURS:
        raise PerceptionError(f"unknown colour {colour!r}; known: {sorted(KNOWN_COLOURS)}")
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    mask = np.zeros(rgb.shape[:2], dtype=np.uint8)
    for lo, hi in KNOWN_COLOURS[colour]:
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


def in_hsv_box(rgb: np.ndarray, box: HsvBox, what: str) -> np.ndarray:
    """(H, W) uint8 mask (255 inside) of the pixels of an (H, W, 3) uint8 RGB image whose OpenCV HSV lies
    in ``box``; PerceptionError naming ``what`` for any other image."""
    lo, hi = box
    return cv2.inRange(_hsv(rgb, what), np.array(lo, np.uint8), np.array(hi, np.uint8))


def skin_mask(rgb: np.ndarray) -> np.ndarray:
    """(H, W) bool mask of skin-coloured pixels (a hand), thin boundary blends removed.

    Args:
        rgb: (H, W, 3) uint8 RGB image.
    """
    mask = in_hsv_box(rgb, SKIN_HSV, "skin_mask")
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
