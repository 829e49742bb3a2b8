"""Water the plant: pick the watering can up by its handle, pour over the pot, set the can back upright.

Success needs something the end state cannot show (that water went into the pot), so the task
watches: the loop calls ``watch(world)`` on every physics tick while a step executes (any rate of
10 Hz or more resolves a pour, which lasts a second or so). ``steps_succeeded`` also watches the state
it is called on. The one step holds when a pour into the pot was seen (``predicates.can_pouring``:
tilted >= 45 deg toward the spout with the tip over the soil) and the can now stands upright on the
table. Without the watch hook wired, the task cannot succeed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from novaplan_core.sim.imagined_motion import mat_of, tilt_deg
from novaplan_core.sim.props import PlantPot, WateringCan
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks.layouts import TABLE_BOUNDS, Item, footprint_local, place, pose
from novaplan_core.sim.tasks.predicates import POT_WALL_M, can_pouring, prop_spec, spout_tip, upright_on_table
from novaplan_core.sim.tasks.scene_task import PropTask, task_rng
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks import declared

CAN = "can_cyan"
"""The watering can."""
POT = "pot_white"
"""The plant pot."""
DISTRACTOR = "block_yellow"
"""A block on the table the task does not involve (a scene always has a block)."""
X_RANGE = (0.40, 0.56)
"""Range of the can's and the pot's x, world frame, metres."""
ABS_Y = (0.08, 0.20)
"""Range of |y| of the can and of the pot, metres: they stand on opposite sides of y = 0."""
CAN_YAW_JITTER_DEG = 20.0
"""The spout points across toward the pot's side (yaw +-90 deg) turned by up to +- this, degrees."""


class WaterPlant(PropTask):
    """Water the plant in the white pot with the cyan watering can."""

    name = "water_plant"
    steps_total = 1

    def __init__(self, seed: int):
        rng = task_rng(self.name, seed)
        self.seed = seed
        self.goal = declared(self.name).goal
        s = float(rng.choice([-1.0, 1.0]))  # the can's side; the pot stands on the other
        can, pot = WateringCan("cyan", (0.0, 0.0), yaw_deg=-90.0 * s), PlantPot("white", (0.0, 0.0))
        at = place([
            Item(POT, footprint_local(pot), X_RANGE, (min(-s * a for a in ABS_Y), max(-s * a for a in ABS_Y))),
            Item(CAN, footprint_local(can), X_RANGE, (min(s * a for a in ABS_Y), max(s * a for a in ABS_Y)),
                 (-90.0 * s - CAN_YAW_JITTER_DEG, -90.0 * s + CAN_YAW_JITTER_DEG), movable=True),
            Item(DISTRACTOR, footprint_local("block"), *TABLE_BOUNDS, (-45.0, 45.0), movable=True),
        ], rng)
        self._blocks = ("yellow",)
        self._props = (replace(can, xy=at[CAN].xy, yaw_deg=at[CAN].yaw_deg), replace(pot, xy=at[POT].xy))
        self._layout = {CAN: pose(*at[CAN].xy, 0.0, at[CAN].yaw_deg),
                        DISTRACTOR: pose(*at[DISTRACTOR].xy, BLOCK_SIZE / 2, at[DISTRACTOR].yaw_deg)}
        self.poured = False
        """A pour into the pot was seen (``can_pouring``)."""
        self.max_tilt_over_pot_deg = 0.0
        """Largest tilt of the can seen while its spout tip was inside the pot's rim (any direction), degrees."""

    def watch(self, world: SimWorld) -> None:
        """Record whether the can pours into the pot now, and its tilt while the spout is over the pot."""
        if can_pouring(world, CAN, POT):
            self.poured = True
        tip = spout_tip(world, CAN)
        centre, _ = world.object_pose(POT)
        if np.hypot(*(tip[:2] - centre[:2])) <= prop_spec(world, POT, PlantPot).radius - POT_WALL_M:
            self.max_tilt_over_pot_deg = max(self.max_tilt_over_pot_deg, tilt_deg(mat_of(world.object_pose(CAN)[1])))

    def reset_watch(self) -> None:
        """Forget what was seen (a new episode)."""
        self.poured = False
        self.max_tilt_over_pot_deg = 0.0

    def steps_succeeded(self, world: SimWorld) -> int:
        """1 when a pour into the pot was seen and the can stands upright on the table now."""
        self.watch(world)
        return int(self.poured and upright_on_table(world, CAN))
