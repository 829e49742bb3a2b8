"""What the camera says about an FMB-like assembly: the board's sockets and the parts.

The board is one full-saturation colour that no part shares. Its top surface is found
as the highest band of the board mask's 3D points; the board outline is that band's
``cv2.minAreaRect`` (long side = board x). Sockets are the holes in the top band: a
2 mm occupancy grid of the top points in the board frame, whose empty connected
regions (away from the board edge) are matched to the part footprints of the kit (the
parts' CAD boxes, ``priors.fmb_kit.PART_BOXES``: the model of the kit, not its state). The
arch socket is the pair of leg holes; the U socket's turn (the U has no symmetry) is
read from where the hole is closed across its middle (the U's base).

Parts are located from their own colour masks: the top face of a flat part (U, bar) or
the beam of the arch gives the outline, so the part's centre and turn come from the
top band like the board's, and its height from the top band's height.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.errors import PerceptionError
from novaplan_core.perception.observation_pass import observed_colour_mask, per_observation
from novaplan_core.perception.scene_state import mask_points_world
from novaplan_core.priors.fmb_kit import PART_BOXES, part_footprint
from novaplan_core.types import Observation

GRID_M = 0.002
"""Cell size of the board-frame occupancy grid the sockets are found in, metres."""
TOP_BAND_M = 0.006
"""Points within this of the top height make up a top surface, metres."""
EDGE_MARGIN_M = 0.006
"""Empty cells this close to the board outline are ignored (the outline's own sampling), metres."""
MIN_BOARD_POINTS = 300
"""Fewer board points than this and the board counts as not seen."""
MIN_PART_POINTS = 40
"""Fewer part points than this and the part counts as not seen."""
MIN_HOLE_CELLS = 40
"""Smaller empty regions (occlusion slivers, noise) are not sockets, grid cells."""
SHAPE_MATCH_M = 0.008
"""A hole matches a socket footprint when both outline sides are within this of it, metres."""
ARCH_LEG_SPACING_M = 0.06
"""Centre distance of the arch's two legs (``PART_BOXES['arch']``), metres; pairs leg holes."""
PART_SHAPE_WORDS = {"u": r"u-shaped(?: part| piece| block)?|u(?: part| piece)", "bar": r"bar", "arch": r"arch"}
"""Regular expressions of the words that name each part shape in a goal or a track object's name."""
FLAT_SPREAD_M = 0.008
"""A part lies flat when its top band's height spread (``PerceivedPart.tilt_spread_m``) is below this,
metres (a 20 deg tilt spreads 15-30 mm); the pose of a part that does not is only its top's."""
U_OUTLINE_SHARE = 0.7
"""A U's top outline narrower than this share of its footprint (on either side) is a strip of it, not
its whole top: too little to tell its base from its open side."""
PART_HEIGHTS_M = {s: max(c[2] + h[2] for c, h in boxes) - min(c[2] - h[2] for c, h in boxes)
                  for s, boxes in PART_BOXES.items()}
"""Height of each part shape from its lowest to its highest point, metres."""


@dataclass(frozen=True)
class PerceivedSocket:
    """One socket of the board, world frame, metres."""

    shape: str
    """Part shape it takes: "u", "bar", "arch" or "block"."""
    centre: np.ndarray
    """(3,) centre of the socket's outline (the seated part's bounding-box centre in xy) at floor height."""
    yaw_rad: float
    """Turn of the socket about world z: exact for the U; modulo 180 deg (bar, arch) or 90 deg (block)."""
    size: tuple[float, float]
    """Outline extent along its own x (long side for bar and arch) and y, metres."""


@dataclass(frozen=True)
class PerceivedBoard:
    """The board as the camera sees it (world frame, metres)."""

    centre: np.ndarray
    """(3,) centre of the top outline at top height."""
    yaw_rad: float
    """Turn of the long side about world z (modulo 180 deg)."""
    size: tuple[float, float]
    top_z: float
    floor_z: float
    """Height of the socket floors (low percentile of the points seen inside the holes; 0 if none)."""
    sockets: dict[str, PerceivedSocket]


@dataclass(frozen=True)
class PerceivedPart:
    """One FMB part as the camera sees it (world frame, metres)."""

    shape: str
    centre: np.ndarray
    """(3,) centre of the top outline in xy, at the top's height."""
    yaw_rad: float
    """Turn of the outline's long side (x for all shapes) about world z, modulo 180 deg."""
    size: tuple[float, float]
    top_z: float
    tilt_spread_m: float
    """Spread (90th - 10th percentile) of the top band's heights across it; a tilted part's is large."""
    points: np.ndarray
    yaw_ambiguous: bool = False
    """A U whose base and open side the top face cannot tell apart (tilted, or only a strip of its top
    in view): its yaw is known modulo 180 deg only."""


def _rect(xy: np.ndarray) -> tuple[np.ndarray, float, tuple[float, float]]:
    """(centre, yaw of the long side, (long, short)) of the min-area rectangle of (N, 2) points."""
    (cx, cy), (w, h), ang = cv2.minAreaRect(xy.astype(np.float32))
    yaw = float(np.radians(ang))
    if w < h:
        w, h, yaw = h, w, yaw + np.pi / 2
    yaw = float((yaw + np.pi / 2) % np.pi - np.pi / 2)
    return np.array([cx, cy]), yaw, (float(w), float(h))


def _to_local(xy: np.ndarray, centre: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    d = xy - centre
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _to_world(local: np.ndarray, centre: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], axis=1) + centre


def _footprint_size(shape: str) -> tuple[float, float]:
    """(long, short) outline of the socket of ``shape`` (without clearance); one leg for the arch."""
    rects = part_footprint(shape)
    if shape == "arch":
        rects = rects[:1]
    xs = [v for r in rects for v in r[:2]]
    ys = [v for r in rects for v in r[2:]]
    a, b = max(xs) - min(xs), max(ys) - min(ys)
    return (max(a, b), min(a, b))


def _holes(top_local: np.ndarray, size: tuple[float, float]) -> list[np.ndarray]:
    """(M, 2) board-local cell centres of each empty region of the top surface, largest first."""
    w, h = size
    nx, ny = int(np.ceil(w / GRID_M)) + 1, int(np.ceil(h / GRID_M)) + 1
    ij = np.floor((top_local + [w / 2, h / 2]) / GRID_M).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    occ = np.zeros((ny, nx), np.uint8)
    occ[ij[ok, 1], ij[ok, 0]] = 1
    occ = cv2.morphologyEx(occ, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    empty = (1 - occ).astype(np.uint8)
    m = int(np.ceil(EDGE_MARGIN_M / GRID_M))
    empty[:m, :] = 0
    empty[-m:, :] = 0
    empty[:, :m] = 0
    empty[:, -m:] = 0
    n, labels, stats, _ = cv2.connectedComponentsWithStats(empty, connectivity=4)
    out = []
    for k in np.argsort(-stats[1:, cv2.CC_STAT_AREA]) + 1:
        if stats[k, cv2.CC_STAT_AREA] < MIN_HOLE_CELLS:
            break
        v, u = np.nonzero(labels == k)
        out.append(np.stack([(u + 0.5) * GRID_M - w / 2, (v + 0.5) * GRID_M - h / 2], axis=1))
    return out


def _u_yaw(cells_world: np.ndarray, centre: np.ndarray, yaw: float) -> float:
    """Exact turn of a U outline: the U's base (local -y) is the side closed across the middle."""
    local = _to_local(cells_world, centre, yaw)
    mid = local[np.abs(local[:, 0]) < 0.012]
    base_side = float(np.mean(mid[:, 1])) if len(mid) else float(np.mean(local[:, 1]))
    # the part's -y points to the base: if the base lies on local +y the part is turned by 180 deg
    return float(yaw + np.pi) if base_side > 0 else float(yaw)


@per_observation
def perceive_board(obs: Observation, colour: str) -> PerceivedBoard | None:
    """Locate the FMB board of ``colour`` and its sockets, or None when it is not seen.

    Raises:
        PerceptionError: unknown colour.
    """
    pts = mask_points_world(obs, observed_colour_mask(obs, colour), MIN_BOARD_POINTS)
    if pts is None:
        return None
    med = np.median(pts, axis=0)
    pts = pts[np.linalg.norm(pts[:, :2] - med[:2], axis=1) < 0.25]
    top_z = float(np.percentile(pts[:, 2], 95))
    top = pts[pts[:, 2] > top_z - TOP_BAND_M]
    if len(top) < MIN_BOARD_POINTS:
        return None
    centre, yaw, size = _rect(top[:, :2])
    top_local = _to_local(top[:, :2], centre, yaw)
    holes = [_to_world(c, centre, yaw) for c in _holes(top_local, size)]
    low = pts[pts[:, 2] < top_z - 2 * TOP_BAND_M]
    sockets: dict[str, PerceivedSocket] = {}
    legs: list[tuple[np.ndarray, float]] = []
    floors: list[np.ndarray] = []
    for cells in holes:
        c, y, (a, b) = _rect(cells)
        grown = (a + GRID_M, b + GRID_M)  # cell centres sit half a cell inside the hole's edge
        inside = low[np.all(np.abs(_to_local(low[:, :2], c, y)) < [grown[0] / 2, grown[1] / 2], axis=1)]
        if len(inside):
            floors.append(inside[:, 2])
        for shape in ("u", "bar", "block", "arch"):
            fa, fb = _footprint_size(shape)
            if abs(grown[0] - fa) > SHAPE_MATCH_M or abs(grown[1] - fb) > SHAPE_MATCH_M:
                continue
            if shape == "arch":
                legs.append((c, len(cells)))
            elif shape not in sockets:
                yaw_s = _u_yaw(cells, c, y) if shape == "u" else y
                sockets[shape] = PerceivedSocket(shape, np.array([c[0], c[1], 0.0]), yaw_s, grown)
            break
    floor_z = float(np.percentile(np.concatenate(floors), 10)) if floors else 0.0
    pair = _leg_pair([c for c, _ in legs])
    if pair is not None:
        leg_a, leg_b = pair
        mid = 0.5 * (leg_a + leg_b)
        d = leg_b - leg_a
        yaw_a = float((np.arctan2(d[1], d[0]) + np.pi / 2) % np.pi - np.pi / 2)
        fa, fb = _footprint_size("arch")
        sockets["arch"] = PerceivedSocket("arch", np.array([mid[0], mid[1], 0.0]), yaw_a,
                                          (float(np.linalg.norm(d)) + fb, fa))
    sockets = {k: PerceivedSocket(s.shape, np.array([s.centre[0], s.centre[1], floor_z]), s.yaw_rad, s.size)
               for k, s in sockets.items()}
    return PerceivedBoard(centre=np.array([centre[0], centre[1], top_z]), yaw_rad=yaw, size=size, top_z=top_z,
                          floor_z=floor_z, sockets=sockets)


def _leg_pair(centres: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """The two leg holes whose spacing is closest to the arch's legs (within 1 cm), or None."""
    best, out = 0.01, None
    for i in range(len(centres)):
        for j in range(i + 1, len(centres)):
            e = abs(float(np.linalg.norm(centres[i] - centres[j])) - ARCH_LEG_SPACING_M)
            if e < best:
                best, out = e, (centres[i], centres[j])
    return out


@per_observation
def perceive_part(obs: Observation, shape: str, colour: str) -> PerceivedPart | None:
    """Locate the FMB part of ``shape`` and ``colour``, or None when it is not seen.

    Raises:
        PerceptionError: unknown shape or colour.
    """
    if shape not in PART_HEIGHTS_M or shape == "block":
        raise PerceptionError(f"unknown FMB part shape {shape!r}; known: u, bar, arch")
    pts = mask_points_world(obs, observed_colour_mask(obs, colour), MIN_PART_POINTS)
    if pts is None:
        return None
    med = np.median(pts, axis=0)
    pts = pts[np.linalg.norm(pts - med, axis=1) < 0.08]
    if len(pts) < MIN_PART_POINTS:
        return None
    top_z = float(np.percentile(pts[:, 2], 95))
    top = pts[pts[:, 2] > top_z - TOP_BAND_M]
    if len(top) < 10:
        top = pts
    centre, yaw, size = _rect(top[:, :2])
    spread = float(np.percentile(top[:, 2], 90) - np.percentile(top[:, 2], 10))
    # the height spread of the whole upper part is what a tilt raises
    upper = pts[pts[:, 2] > top_z - 0.02]
    spread = max(spread, float(np.percentile(upper[:, 2], 95) - np.percentile(upper[:, 2], 50)) - TOP_BAND_M)
    # a part standing on an edge shows a strip of top and reaches higher above its lowest point than it is tall
    spread = max(spread, float(np.percentile(pts[:, 2], 99) - np.percentile(pts[:, 2], 1)) - PART_HEIGHTS_M[shape])
    ambiguous = False
    if shape == "u":
        yaw = _u_yaw(top[:, :2], centre, yaw)
        full = _footprint_size("u")
        ambiguous = spread >= FLAT_SPREAD_M or min(size[0] / full[0], size[1] / full[1]) < U_OUTLINE_SHARE
    return PerceivedPart(shape=shape, centre=np.array([centre[0], centre[1], top_z]), yaw_rad=float(yaw),
                         size=size, top_z=top_z, tilt_spread_m=spread, points=pts, yaw_ambiguous=ambiguous)


def yaw_gap_deg(a_rad: float, b_rad: float, turns: int) -> float:
    """Smallest turn between two yaws modulo 360/turns degrees, degrees."""
    period = 2 * np.pi / turns
    d = (a_rad - b_rad) % period
    return float(np.degrees(min(d, period - d)))


__all__ = ["FLAT_SPREAD_M", "PART_HEIGHTS_M", "PART_SHAPE_WORDS", "PerceivedBoard", "PerceivedPart", "PerceivedSocket", "perceive_board", "perceive_part",
           "yaw_gap_deg"]
