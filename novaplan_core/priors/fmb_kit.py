"""The FMB-like assembly kit's CAD: what an operator knows of the parts before the episode.

The model of the kit, not its state: part shapes as boxes in each part's body frame, where a
hand wraps each part, and the heights that follow. Perception fits these shapes to what it
sees (``perception.fmb``), grasping builds the part grasps on them (``grasping.part_grasp``),
and the simulator builds its parts from the same numbers (``sim.props``).
"""

from __future__ import annotations

from novaplan_core.priors.blocks import BLOCK_SIZE

PART_HEIGHT = 0.06
"""Height of the flat FMB parts (U and bar), metres. A seated part stands 45 mm out of its 15 mm socket,
so a side grasp's finger tips (20 mm below the TCP) stay clear of the board while inserting it."""
PART_BOXES: dict[str, tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...]] = {
    "bar": (((0.0, 0.0, 0.0), (0.05, 0.015, PART_HEIGHT / 2)),),
    "u": (
        ((0.0, -0.02, 0.0), (0.04, 0.01, PART_HEIGHT / 2)),
        ((-0.03, 0.01, 0.0), (0.01, 0.02, PART_HEIGHT / 2)),
        ((0.03, 0.01, 0.0), (0.01, 0.02, PART_HEIGHT / 2)),
    ),
    # an upright arch: two legs that go into the socket, a beam across their tops
    "arch": (
        ((0.0, 0.0, 0.02), (0.04, 0.015, 0.01)),
        ((-0.03, 0.0, -0.005), (0.01, 0.015, 0.025)),
        ((0.03, 0.0, -0.005), (0.01, 0.015, 0.025)),
    ),
    "block": (((0.0, 0.0, 0.0), (BLOCK_SIZE / 2,) * 3),),
}
"""Boxes (centre, half extents) of each FMB part shape in its body frame, metres. The frame origin is
the centre of the part's bounding box; its bottom is where the lowest boxes end. "block" is the
2-inch block (the fourth socket takes one)."""
PART_GRASP_FACE: dict[str, tuple[tuple[float, float, float], float]] = {
    "bar": ((0.0, -0.015, 0.008), 0.015),
    "u": ((0.0, -0.03, 0.008), 0.01),
    "arch": ((0.0, -0.015, 0.02), 0.015),
}
"""Where a hand wraps each part: (point on the outer -y face, body frame; half the part's
thickness there along y), metres. All are thinner than the 85 mm gripper stroke."""


def part_bottom(shape: str) -> float:
    """z of a part's lowest point in its body frame, metres."""
    return min(c[2] - h[2] for c, h in PART_BOXES[shape])


def part_footprint(shape: str, grow: float = 0.0) -> list[tuple[float, float, float, float]]:
    """(x0, x1, y0, y1) rectangles of the boxes that reach the part's bottom, grown by ``grow``."""
    zb = part_bottom(shape)
    return [(c[0] - h[0] - grow, c[0] + h[0] + grow, c[1] - h[1] - grow, c[1] + h[1] + grow)
            for c, h in PART_BOXES[shape] if abs(c[2] - h[2] - zb) < 1e-9]
