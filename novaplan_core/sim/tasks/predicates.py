"""Ground-truth success predicates of the task suite: pure functions of the simulator state.

Each reads object poses (``SimWorld.object_pose``) and drawer openings from the live state and the
props' geometry from the scene; none changes anything. They score episodes and never feed a decision.
Names are scene object names ("block_red", "cup_yellow", "drawer_green", "u_purple", ...).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.sim.imagined_motion import mat_of, tilt_deg, yaw_of
from novaplan_core.sim.props import (
    PART_BOXES,
    PART_HEIGHT,
    Container,
    DrawerUnit,
    FmbBase,
    PlantPot,
    SlotBase,
    WateringCan,
    part_bottom,
)
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.world import SimWorld

HALF = BLOCK_SIZE / 2

SEAT_XY_SLACK_M = 0.002
"""A seated object's centre may stray this far past where the walls stop it, metres (contact
softness and the corner play of a slightly tilted block)."""
SEAT_Z_TOLERANCE_M = 0.004
"""A seated object's origin is within this of its seated height, metres. Resting on a rim or wall top
instead puts it 15 mm (a socket's depth) or more higher; a block tilted 10 deg on a floor rises 4 mm."""
UPRIGHT_TILT_DEG = 10.0
"""An object resting flat (on a floor, the table, a socket bottom) is tilted less than this, degrees."""
SEATED_TILT_DEG = 5.0
"""A part seated in a low-clearance socket or slot is tilted less than this, degrees (a 1.5-3 mm play
over the part's 30-50 mm width allows 3-6 deg)."""
SEATED_YAW_DEG = 5.0
"""A part seated in an FMB socket is turned less than this from the socket (modulo its symmetry), degrees."""
SHAPE_TURNS: dict[str, int] = {"u": 1, "bar": 2, "arch": 2, "block": 4}
"""How many turns about z (over 360 deg) map each part shape onto its own socket footprint."""
ACROSS_XY_TOLERANCE_M = 0.008
"""The bar lies across the U when its centre is within this of the arms' top centre (xy, U frame),
metres: the 30 mm bar then still rests on both 20 x 40 mm arm tops."""
ACROSS_YAW_DEG = 10.0
"""... and its long axis is within this of the U's (modulo 180 deg), degrees."""
DRAWER_OPEN_FRACTION = 0.8
"""A drawer counts as open at this fraction of its travel or more (96 mm of the default 120 mm): a
block anywhere in its front two thirds is then clear of the cabinet top for a top-down grasp."""
POUR_TILT_DEG = 45.0
"""The watering can pours once tilted this far from upright, degrees (with its spout tip lower than the
spout's root: the spout rises 40 deg in the can's frame, so only a forward tilt lets water out)."""
POT_WALL_M = 0.008
"""Wall thickness of the plant pot (``PlantPot.build``), metres: the spout tip must be inside the rim."""
SOIL_BELOW_RIM_M = 0.02
"""The soil surface lies this far below the pot's rim (``PlantPot.build``), metres: the spout tip
stays above it."""
TABLE_Z_TOLERANCE_M = 0.005
"""An object standing on the table has its base within this of z = 0, metres."""

P = TypeVar("P")


def prop_spec(world: SimWorld, name: str, cls: type[P]) -> P:
    """The scene's spec of prop ``name``, checked to be a ``cls``; ConfigError listing those there are."""
    spec = world.scene.props.get(name)
    if not isinstance(spec, cls):
        known = sorted(n for n, p in world.scene.props.items() if isinstance(p, cls))
        raise ConfigError(f"{name!r} is not a {cls.__name__} of this scene; {cls.__name__}s here: {known}")
    return spec


def _check_object(world: SimWorld, name: str, kinds: tuple[str, ...]) -> None:
    kind = world.scene.object_kinds.get(name)
    if kind not in kinds:
        known = sorted(n for n, k in world.scene.object_kinds.items() if k in kinds)
        raise ConfigError(f"{name!r} is not a {'/'.join(kinds)} of this scene; those here: {known}")


def pose_in(world: SimWorld, name: str, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), rotation (3, 3)) of object ``name`` in the body frame of object ``frame``, metres."""
    p, q = world.object_pose(name)
    pf, qf = world.object_pose(frame)
    Rf = mat_of(qf)
    return Rf.T @ (p - pf), Rf.T @ mat_of(q)


def cube_tilt_deg(R: np.ndarray) -> float:
    """Tilt of a cube from resting flat on any face: angle between world up and the nearest of its
    six face normals, degrees (0 for a block rolled onto another face)."""
    return float(np.degrees(np.arccos(np.clip(np.abs(R[2, :]).max(), -1.0, 1.0))))


def yaw_error_deg(R: np.ndarray, turns: int) -> float:
    """Smallest turn about z (degrees) from R's yaw to one of ``turns`` equally spaced yaws from 0."""
    step = 360.0 / turns
    y = math.degrees(yaw_of(R)) % step
    return min(y, step - y)


def block_in_container(world: SimWorld, block: str, cup: str) -> bool:
    """Ground truth: ``block`` rests flat on the floor of container ``cup``, inside its walls.

    Tolerances: the centre within the walls' limit (inner half width - half the block) plus
    SEAT_XY_SLACK_M, at floor + half a block within SEAT_Z_TOLERANCE_M, off flat on any face
    (``cube_tilt_deg``) by less than UPRIGHT_TILT_DEG. A block jammed on a tight cup's rim sits 29 mm
    too high.
    """
    _check_object(world, block, ("block",))
    spec = prop_spec(world, cup, Container)
    p, R = pose_in(world, block, cup)
    lim = spec.inner_half - HALF + SEAT_XY_SLACK_M
    return bool(np.all(np.abs(p[:2]) <= lim) and abs(p[2] - (spec.floor + HALF)) <= SEAT_Z_TOLERANCE_M
                and cube_tilt_deg(R) < UPRIGHT_TILT_DEG)


def block_in_slot(world: SimWorld, block: str, slot: str) -> bool:
    """Ground truth: ``block`` is inserted all the way into slot base ``slot``.

    Tolerances: centre within the slot's play (slot width / 2 - half the block) plus SEAT_XY_SLACK_M,
    at the slot bottom + half a block within SEAT_Z_TOLERANCE_M, off flat on any face by less than
    SEATED_TILT_DEG (a block leaning 6 deg in the slot rises only 2.5 mm).
    """
    _check_object(world, block, ("block",))
    spec = prop_spec(world, slot, SlotBase)
    p, R = pose_in(world, block, slot)
    lim = spec.slot_width / 2 - HALF + SEAT_XY_SLACK_M
    return bool(np.all(np.abs(p[:2]) <= lim) and abs(p[2] - (spec.slot_bottom_z + HALF)) <= SEAT_Z_TOLERANCE_M
                and cube_tilt_deg(R) < SEATED_TILT_DEG)


def drawer_open(world: SimWorld, drawer: str, fraction: float = DRAWER_OPEN_FRACTION) -> bool:
    """Ground truth: ``drawer`` is open by at least ``fraction`` (in (0, 1]) of its travel."""
    if not 0.0 < fraction <= 1.0:
        raise ConfigError(f"drawer open fraction={fraction} must be in (0, 1]")
    spec = prop_spec(world, drawer, DrawerUnit)
    return world.drawer_opening(drawer) >= fraction * spec.travel - 1e-9


def part_seated(world: SimWorld, part: str, base: str, socket: str | None = None) -> bool:
    """Ground truth: FMB ``part`` sits all the way down in ``socket`` of board ``base``.

    Args:
        socket: socket shape (default: the part's own shape). A part never seats in a socket of
            another shape: that is False, not an error.

    Tolerances: origin within the socket clearance + SEAT_XY_SLACK_M of the socket centre (board
    frame), at its seated height within SEAT_Z_TOLERANCE_M, turned from the board by less than
    SEATED_YAW_DEG modulo the shape's symmetry (SHAPE_TURNS), tilted less than SEATED_TILT_DEG.
    """
    _check_object(world, part, tuple(SHAPE_TURNS))
    spec = prop_spec(world, base, FmbBase)
    shape = world.scene.object_kinds[part]
    sx, sy = spec.socket_xy(socket or shape)
    if (socket or shape) != shape:
        return False
    p, R = pose_in(world, part, base)
    z = spec.socket_bottom_z - part_bottom(shape)
    return bool(np.hypot(p[0] - sx, p[1] - sy) <= spec.clearance + SEAT_XY_SLACK_M
                and abs(p[2] - z) <= SEAT_Z_TOLERANCE_M and yaw_error_deg(R, SHAPE_TURNS[shape]) < SEATED_YAW_DEG
                and tilt_deg(R) < SEATED_TILT_DEG)


def u_arms_top_local() -> np.ndarray:
    """(3,) centre of the top of a U part's two arms, U body frame, metres: where a bar across it rests."""
    arms = [(c, h) for c, h in PART_BOXES["u"] if abs(c[0]) > 1e-9]
    y = float(np.mean([c[1] for c, _ in arms]))
    top = max(c[2] + h[2] for c, h in arms)
    return np.array([0.0, y, top])


def bar_across_u(world: SimWorld, bar: str, u: str) -> bool:
    """Ground truth: ``bar`` lies across the two arms of U part ``u``, resting on them.

    Tolerances: bar centre within ACROSS_XY_TOLERANCE_M of the arms' top centre (U frame, xy), its
    bottom on the arm tops within SEAT_Z_TOLERANCE_M, long axis along the U's within ACROSS_YAW_DEG
    (modulo 180), tilted less than SEATED_TILT_DEG from the U.
    """
    _check_object(world, bar, ("bar",))
    _check_object(world, u, ("u",))
    p, R = pose_in(world, bar, u)
    top = u_arms_top_local()
    return bool(np.hypot(*(p[:2] - top[:2])) <= ACROSS_XY_TOLERANCE_M
                and abs(p[2] - (top[2] + PART_HEIGHT / 2)) <= SEAT_Z_TOLERANCE_M
                and yaw_error_deg(R, 2) < ACROSS_YAW_DEG and tilt_deg(R) < SEATED_TILT_DEG)


def spout_tip(world: SimWorld, can: str) -> np.ndarray:
    """(3,) world position of the watering can's spout tip, metres."""
    spec = prop_spec(world, can, WateringCan)
    p, q = world.object_pose(can)
    return p + mat_of(q) @ np.array(spec.SPOUT_TIP)


def can_pouring(world: SimWorld, can: str, pot: str) -> bool:
    """Ground truth: the watering can is pouring into the pot right now.

    Tilted at least POUR_TILT_DEG, its spout tip lower than the spout's root (water runs out), and
    the tip over the soil: horizontally inside the pot's rim (radius - POT_WALL_M) and above the
    soil surface (rim - SOIL_BELOW_RIM_M).
    """
    spec = prop_spec(world, can, WateringCan)
    pot_spec = prop_spec(world, pot, PlantPot)
    p, q = world.object_pose(can)
    R = mat_of(q)
    tip = p + R @ np.array(spec.SPOUT_TIP)
    root = p + R @ np.array(spec.SPOUT_BASE)
    centre, _ = world.object_pose(pot)
    return bool(tilt_deg(R) >= POUR_TILT_DEG and tip[2] < root[2]
                and np.hypot(*(tip[:2] - centre[:2])) <= pot_spec.radius - POT_WALL_M
                and tip[2] >= pot_spec.height - SOIL_BELOW_RIM_M)


def upright_on_table(world: SimWorld, name: str) -> bool:
    """Ground truth: object ``name`` (its origin at its base, like the can's) stands upright on the table.

    Tolerances: base within TABLE_Z_TOLERANCE_M of z = 0, tilted less than UPRIGHT_TILT_DEG.
    """
    p, q = world.object_pose(name)
    return bool(abs(p[2]) <= TABLE_Z_TOLERANCE_M and tilt_deg(mat_of(q)) < UPRIGHT_TILT_DEG)


__all__ = [
    "DRAWER_OPEN_FRACTION", "POUR_TILT_DEG", "bar_across_u", "block_in_container", "block_in_slot", "can_pouring",
    "cube_tilt_deg", "drawer_open", "part_seated", "pose_in", "prop_spec", "spout_tip", "u_arms_top_local", "upright_on_table",
    "yaw_error_deg",
]
