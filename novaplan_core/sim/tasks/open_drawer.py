"""Open drawer: pull a drawer out by its handle to at least 80% of its travel."""

from __future__ import annotations

from dataclasses import replace

from novaplan_core.sim.props import DrawerUnit
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks.layouts import TABLE_BOUNDS, Item, footprint_local, place, pose
from novaplan_core.sim.tasks.predicates import DRAWER_OPEN_FRACTION, drawer_open
from novaplan_core.sim.tasks.scene_task import PropTask, task_rng
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks import declared

DRAWER = "drawer_green"
"""The drawer to open."""
DISTRACTOR = "block_blue"
"""A block on the table the task does not involve (a scene always has a block; green would match the
handle's colour mask, so it is blue)."""
DRAWER_X = (0.40, 0.50)
"""Range of the cabinet's centre x, world frame, metres."""
DRAWER_BACK_Y = (0.02, 0.08)
"""Range of how far the cabinet's centre sits from y = 0 against its opening direction, metres: the
open drawer and the hand pulling it stay on the table's workspace."""
DRAWER_YAW_JITTER_DEG = 8.0
"""The opening direction (+-90 deg, toward image right or left) is turned by up to +- this, degrees."""


class OpenDrawer(PropTask):
    """Open the green-handled drawer."""

    name = "open_drawer"
    steps_total = 1

    def __init__(self, seed: int):
        rng = task_rng(self.name, seed)
        self.seed = seed
        self.goal = declared(self.name).goal
        side = float(rng.choice([-1.0, 1.0]))
        proto = DrawerUnit("green", (0.0, 0.0), yaw_deg=90.0 * side)
        y = (min(-side * a for a in DRAWER_BACK_Y), max(-side * a for a in DRAWER_BACK_Y))
        at = place([Item(DRAWER, footprint_local(proto), DRAWER_X, y,
                         (90.0 * side - DRAWER_YAW_JITTER_DEG, 90.0 * side + DRAWER_YAW_JITTER_DEG)),
                    Item(DISTRACTOR, footprint_local("block"), *TABLE_BOUNDS, (-45.0, 45.0), movable=True)], rng)
        self._blocks = ("blue",)
        self._props = (replace(proto, xy=at[DRAWER].xy, yaw_deg=at[DRAWER].yaw_deg),)
        self._layout = {DISTRACTOR: pose(*at[DISTRACTOR].xy, BLOCK_SIZE / 2, at[DISTRACTOR].yaw_deg)}

    def steps_succeeded(self, world: SimWorld) -> int:
        """1 when the drawer is open by DRAWER_OPEN_FRACTION of its travel or more."""
        return int(drawer_open(world, DRAWER, DRAWER_OPEN_FRACTION))
