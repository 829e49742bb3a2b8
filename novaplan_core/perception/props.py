"""What the camera says about the fixed props a block is put into: containers and slots.

The simulated containers are pale tints of a colour (saturation between the table's
and the blocks'), so a block of the same colour stays separable; slot bases are
full-saturation prop colours that no block shares in their tasks; a white container is white
(the robot is white too, so only a low, prop-like region of the mask counts). All are located
from their mask's 3D points: the footprint centre from the rim's outline
(``cv2.minAreaRect`` of the top points in the table plane) and the opening's floor as
a low percentile of the points seen inside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.errors import PerceptionError
from novaplan_core.perception.observation_pass import observed_colour_mask, per_observation
from novaplan_core.perception.scene_state import mask_points_world
from novaplan_core.perception.segmentation import (
    HSV_RANGES,
    KNOWN_COLOURS,
    PROP_HSV_RANGES,
    HsvBox,
    colour_mask,
    colour_of,
)
from novaplan_core.types import Observation

PASTEL_S = (85, 128)
"""OpenCV saturation range of a pale container (blocks start at 130, the grey table is ~20)."""
PASTEL_MIN_V = 60
"""Least OpenCV value of a container pixel (darker: hue unreliable)."""
MIN_PROP_PIXELS = 150
"""Fewer mask pixels than this and the prop counts as not seen."""
RIM_BAND_M = 0.008
"""Points within this of the prop's top height outline its rim, metres."""
INSIDE_MARGIN_M = 0.008
"""Points this far inside the rim's outline count as seen through the opening, metres."""
FLOOR_PERCENTILE = 10
"""The opening's floor is this percentile of the heights seen inside it (robust to depth noise)."""
KINDS = ("cup", "container", "slot")
"""Nouns that name a prop something is put into."""


@dataclass(frozen=True)
class PerceivedReceptacle:
    """A container or slot as the camera sees it (world frame, metres)."""

    name: str
    centre: np.ndarray
    """(3,) centre of the opening at floor height."""
    yaw_rad: float
    """Turn of the rim's outline about world z (its edges' direction, modulo 90 degrees)."""
    half_extent: tuple[float, float]
    """Half sizes of the rim's outline along its edges."""
    rim_z: float
    floor_z: float
    floor_seen: bool
    """Whether the opening's floor was seen (False: something fills it; ``floor_z`` is then 0)."""
    points: np.ndarray
    """(N, 3) visible points of the prop."""


def pastel_boxes(colour: str) -> tuple[HsvBox, ...]:
    """HSV boxes of a pale tint of ``colour``: the block colour's hues at container saturation."""
    if colour in PROP_HSV_RANGES:
        return PROP_HSV_RANGES[colour]
    if colour not in HSV_RANGES:
        raise PerceptionError(f"unknown colour {colour!r}; known: {sorted(KNOWN_COLOURS)}")
    out = []
    for (h0, _, _), (h1, _, _) in HSV_RANGES[colour]:
        lo_h = max(0, h0 - 6) if colour == "red" else h0
        out.append(((lo_h, PASTEL_S[0], PASTEL_MIN_V), (h1, PASTEL_S[1], 255)))
    if colour == "red":  # a pale red renders pink: hue 165-172 as well
        out.append(((160, PASTEL_S[0], PASTEL_MIN_V), (180, PASTEL_S[1], 255)))
    return tuple(out)


def pastel_mask(rgb: np.ndarray, colour: str) -> np.ndarray:
    """(H, W) bool mask of a pale container of ``colour``."""
    if colour in PROP_HSV_RANGES:  # an achromatic prop is its colour, not a tint of it
        return colour_mask(rgb, colour)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    mask = np.zeros(rgb.shape[:2], np.uint8)
    for lo, hi in pastel_boxes(colour):
        mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    return cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


PROP_MAX_Z_M = 0.25
"""A prop on the table is lower than this (95th percentile of its points), metres; the arm, which may
share an achromatic prop's colour, reaches higher."""


def low_prop_mask(obs: Observation, mask: np.ndarray) -> np.ndarray:
    """``mask`` reduced to its largest connected part that lies low on the table like a prop.

    For a colour the robot shares (white): the arm's links form image regions that reach far above
    the table, a cup's does not.

    Args:
        obs: the observation the (H, W) bool ``mask`` was made from (its depth locates each part).
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    best, best_area = 0, 0
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < MIN_PROP_PIXELS or area <= best_area:
            continue
        pts = mask_points_world(obs, labels == k, MIN_PROP_PIXELS)
        if pts is not None and float(np.percentile(pts[:, 2], 95)) < PROP_MAX_Z_M:
            best, best_area = k, area
    return labels == best if best else np.zeros_like(mask, dtype=bool)


HOLE_GRID_M = 0.002
"""Cell size of the top-surface occupancy grid the slot's hole is found in, metres."""


def _hole(local: np.ndarray, w: float, h: float) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """((x, y) centre, (w, h) size) of the largest empty region of top-surface points, base-local frame."""
    nx, ny = int(np.ceil(w / HOLE_GRID_M)) + 1, int(np.ceil(h / HOLE_GRID_M)) + 1
    ij = np.floor((local + [w / 2, h / 2]) / HOLE_GRID_M).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    occ = np.zeros((ny, nx), np.uint8)
    occ[ij[ok, 1], ij[ok, 0]] = 1
    occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))  # fill sampling gaps
    empty = (1 - occ).astype(np.uint8)
    empty[[0, -1], :] = 0
    empty[:, [0, -1]] = 0
    n, labels, stats, cents = cv2.connectedComponentsWithStats(empty, connectivity=4)
    if n < 2:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if stats[k, cv2.CC_STAT_AREA] < 25:
        return None
    x = (cents[k, 0] + 0.5) * HOLE_GRID_M - w / 2
    y = (cents[k, 1] + 0.5) * HOLE_GRID_M - h / 2
    return (float(x), float(y)), (stats[k, cv2.CC_STAT_WIDTH] * HOLE_GRID_M, stats[k, cv2.CC_STAT_HEIGHT] * HOLE_GRID_M)


def receptacle_kind(name: str) -> str | None:
    """"cup", "container" or "slot" when ``name`` names one, else None."""
    words = name.lower().replace("_", " ").split()
    return next((w for w in words if w in KINDS), None)


@per_observation
def perceive_receptacle(obs: Observation, name: str) -> PerceivedReceptacle | None:
    """Locate the container or slot called ``name`` (e.g. "red cup", "blue slot"), or None if unseen
    (once per observation, ``observation_pass``).

    Raises:
        PerceptionError: ``name`` names no colour or no receptacle kind.
    """
    kind = receptacle_kind(name)
    if kind is None:
        raise PerceptionError(f"{name!r} names no receptacle; expected one of {list(KINDS)}")
    colour = colour_of(name)
    mask = observed_colour_mask(obs, colour) if kind == "slot" else pastel_mask(obs.rgb, colour)
    if colour in PROP_HSV_RANGES:
        mask = low_prop_mask(obs, mask)
    pts = mask_points_world(obs, mask, MIN_PROP_PIXELS)
    if pts is None:
        return None
    med = np.median(pts, axis=0)
    pts = pts[np.linalg.norm(pts[:, :2] - med[:2], axis=1) < 0.15]
    rim_z = float(np.percentile(pts[:, 2], 95))
    rim = pts[pts[:, 2] > rim_z - RIM_BAND_M][:, :2]
    if len(rim) < 10:
        return None
    (cx, cy), (w, h), ang = cv2.minAreaRect(rim.astype(np.float32))
    yaw = float(np.radians(ang))
    R = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    local = (pts[:, :2] - [cx, cy]) @ R.T
    inside = (np.abs(local[:, 0]) < w / 2 - INSIDE_MARGIN_M) & (np.abs(local[:, 1]) < h / 2 - INSIDE_MARGIN_M)
    low = pts[inside & (pts[:, 2] < rim_z - RIM_BAND_M)]
    floor_z = float(np.percentile(low[:, 2], FLOOR_PERCENTILE)) if len(low) >= 10 else 0.0
    if kind == "slot":  # the opening is the hole in the top surface (its floor is partly hidden by the near wall)
        hole = _hole(rim @ R.T - np.array([cx, cy]) @ R.T, w, h)
        if hole is None:
            return None
        (hx, hy), (hw, hh) = hole
        cx, cy = np.array([cx, cy]) + np.array([hx, hy]) @ R
        w, h = hw, hh
    return PerceivedReceptacle(name=name, centre=np.array([cx, cy, floor_z]), yaw_rad=yaw,
                               half_extent=(float(w / 2), float(h / 2)), rim_z=rim_z, floor_z=floor_z,
                               floor_seen=len(low) >= 10, points=pts)
