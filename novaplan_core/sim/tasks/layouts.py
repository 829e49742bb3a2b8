"""Seeded, collision-free table layouts for the task suite.

Every object (prop or movable) has a footprint: an oriented rectangle on the table in its own
frame (``footprint_local``). ``place`` samples each object's origin and yaw uniformly within the
ranges a task gives and rejects samples whose footprint comes closer than a gap to one already
placed. The gap is measured along a separating axis of the two rectangles, which never exceeds
their true distance: a layout that passes is at least that far apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.sim.imagined_motion import quat_of, rot
from novaplan_core.sim.props import (
    PART_BOXES,
    Container,
    DrawerUnit,
    FmbBase,
    FmbPart,
    PlantPot,
    Prop,
    SlotBase,
    WateringCan,
)
from novaplan_core.sim.scene import BLOCK_SIZE

TABLE_BOUNDS = ((0.33, 0.65), (-0.27, 0.27))
"""((x_min, x_max), (y_min, y_max)) of the table workspace, world frame, metres: every object's origin
(a fixed prop's centre, a movable object's centre) is placed in it. The FR3 base is at the origin; the
front camera (x = 1.05 m) sees all of it."""
MOVABLE_GAP_M = 0.04
"""Least clearance between the footprint of a movable object (block, part, can) and any other
footprint, metres: room for a gripper finger (8 mm pad on a 12 mm link) on every side."""
FIXED_GAP_M = 0.02
"""Least clearance between the footprints of two fixed props, metres."""
DRAWER_PULL_ROOM_M = 0.04
"""A drawer unit's footprint reaches this far past its fully open handle, metres: the hand pulling it
needs the space clear."""
CAN_ROSE_RADIUS_M = 0.014
"""Radius of the watering can's rose at the spout tip (``WateringCan.build``), metres."""
PLACE_TRIES = 400
"""Samples tried for one object before the layout starts over."""
LAYOUT_RESTARTS = 50
"""Fresh starts of a layout before ``place`` gives up."""


@dataclass(frozen=True)
class Rect:
    """An oriented rectangle on the table, world frame."""

    cx: float
    """Centre x, metres."""
    cy: float
    """Centre y, metres."""
    hx: float
    """Half extent along the rectangle's own x axis, metres."""
    hy: float
    """Half extent along its own y axis, metres."""
    yaw_deg: float
    """Turn of its x axis from world x, degrees."""

    def axes(self) -> np.ndarray:
        """(2, 2) unit x and y axes of the rectangle (rows), world frame."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return np.array([[c, s], [-s, c]])

    def corners(self) -> np.ndarray:
        """(4, 2) corners, world frame, metres."""
        ax, ay = self.axes()
        c = np.array([self.cx, self.cy])
        return np.array([c + sx * self.hx * ax + sy * self.hy * ay for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def separation(a: Rect, b: Rect) -> float:
    """Largest gap between the projections of two rectangles on any of their edge normals, metres.

    Negative when they overlap; never more than their true (Euclidean) distance.
    """
    ca, cb = a.corners(), b.corners()
    best = -math.inf
    for n in (*a.axes(), *b.axes()):
        pa, pb = ca @ n, cb @ n
        best = max(best, float(max(pb.min() - pa.max(), pa.min() - pb.max())))
    return best


def footprint_local(obj: Prop | str) -> tuple[float, float, float, float]:
    """(ox, oy, hx, hy): centre offset and half extents of an object's footprint in its own frame, metres.

    Args:
        obj: a prop of ``sim.props`` or "block" (a 2-inch block).
    """
    if isinstance(obj, str):
        if obj != "block":
            raise ConfigError(f"unknown object {obj!r}; pass a prop of sim.props or 'block'")
        return (0.0, 0.0, BLOCK_SIZE / 2, BLOCK_SIZE / 2)
    if isinstance(obj, Container):
        h = obj.inner_half + obj.wall
        return (0.0, 0.0, h, h)
    if isinstance(obj, DrawerUnit):
        x0 = -obj.depth / 2
        x1 = (obj.depth / 2 + obj.travel + obj.HANDLE_STANDOFF + 2 * obj.HANDLE_HALF[0] + DRAWER_PULL_ROOM_M)
        return ((x0 + x1) / 2, 0.0, (x1 - x0) / 2, obj.width / 2)
    if isinstance(obj, SlotBase):
        return (0.0, 0.0, obj.size / 2, obj.size / 2)
    if isinstance(obj, FmbBase):
        return (0.0, 0.0, obj.size[0] / 2, obj.size[1] / 2)
    if isinstance(obj, FmbPart):
        boxes = PART_BOXES[obj.shape]
        x0, x1 = min(c[0] - h[0] for c, h in boxes), max(c[0] + h[0] for c, h in boxes)
        y0, y1 = min(c[1] - h[1] for c, h in boxes), max(c[1] + h[1] for c, h in boxes)
        return ((x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2)
    if isinstance(obj, WateringCan):
        x0 = obj.HANDLE_X - obj.HANDLE_RADIUS
        x1 = obj.SPOUT_TIP[0] + CAN_ROSE_RADIUS_M
        return ((x0 + x1) / 2, 0.0, (x1 - x0) / 2, obj.RADIUS)
    if isinstance(obj, PlantPot):
        return (0.0, 0.0, obj.radius, obj.radius)
    raise ConfigError(f"no footprint for {type(obj).__name__}; known: Container, DrawerUnit, SlotBase, FmbBase, "
                      f"FmbPart, WateringCan, PlantPot, 'block'")


def footprint(local: tuple[float, float, float, float], x: float, y: float, yaw_deg: float) -> Rect:
    """The world footprint of an object with footprint ``local`` at origin (x, y) and yaw."""
    ox, oy, hx, hy = local
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return Rect(x + c * ox - s * oy, y + s * ox + c * oy, hx, hy, yaw_deg)


@dataclass(frozen=True)
class Item:
    """One object to place and where it may go."""

    name: str
    """Object name (e.g. "cup_red", "block_red")."""
    local: tuple[float, float, float, float]
    """Its footprint in its own frame (``footprint_local``)."""
    x: tuple[float, float]
    """Range of its origin's x, world frame, metres."""
    y: tuple[float, float]
    """Range of its origin's y, world frame, metres."""
    yaw_deg: tuple[float, float] = (0.0, 0.0)
    """Range of its yaw, degrees."""
    movable: bool = False
    """Movable objects keep MOVABLE_GAP_M to everything, fixed props FIXED_GAP_M to each other."""


@dataclass(frozen=True)
class Placed:
    """Where ``place`` put an object."""

    x: float
    """Origin x, world frame, metres."""
    y: float
    """Origin y, world frame, metres."""
    yaw_deg: float
    """Yaw, degrees."""

    @property
    def xy(self) -> tuple[float, float]:
        return (self.x, self.y)


def place(items: list[Item], rng: np.random.Generator) -> dict[str, Placed]:
    """Sample a collision-free layout of ``items``, in order; raises RuntimeError if none is found.

    Ranges are checked against TABLE_BOUNDS (ConfigError naming the item and the bounds).
    """
    (bx0, bx1), (by0, by1) = TABLE_BOUNDS
    for it in items:
        if not (bx0 <= it.x[0] <= it.x[1] <= bx1 and by0 <= it.y[0] <= it.y[1] <= by1):
            raise ConfigError(f"{it.name}: x range {it.x}, y range {it.y} must lie within TABLE_BOUNDS "
                              f"{TABLE_BOUNDS} (low <= high)")
    for _ in range(LAYOUT_RESTARTS):
        out: dict[str, Placed] = {}
        rects: list[tuple[Rect, bool]] = []
        for it in items:
            for _ in range(PLACE_TRIES):
                p = Placed(float(rng.uniform(*it.x)), float(rng.uniform(*it.y)), float(rng.uniform(*it.yaw_deg)))
                r = footprint(it.local, p.x, p.y, p.yaw_deg)
                if all(separation(r, q) >= (MOVABLE_GAP_M if it.movable or mov else FIXED_GAP_M)
                       for q, mov in rects):
                    out[it.name] = p
                    rects.append((r, it.movable))
                    break
            else:
                break
        else:
            return out
    raise RuntimeError(f"no collision-free layout of {[it.name for it in items]} in {LAYOUT_RESTARTS} tries; "
                       f"widen the items' ranges")


def yaw_quat(yaw_deg: float) -> np.ndarray:
    """(4,) wxyz quaternion of a turn about world z."""
    return quat_of(rot([0.0, 0.0, 1.0], math.radians(yaw_deg)))


def pose(x: float, y: float, z: float, yaw_deg: float) -> np.ndarray:
    """(7,) pose (position, quat wxyz) of an upright object, world frame, metres."""
    return np.concatenate([[x, y, z], yaw_quat(yaw_deg)])


__all__ = ["TABLE_BOUNDS", "Item", "Placed", "Rect", "footprint", "footprint_local", "place", "pose",
           "separation", "yaw_quat"]
