"""Block insertion: one block into the square slot of a slot base (3 mm play per side)."""

from __future__ import annotations

from dataclasses import replace

from novaplan_core.sim.props import SlotBase
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks.layouts import TABLE_BOUNDS, Item, footprint_local, place, pose
from novaplan_core.sim.tasks.predicates import block_in_slot
from novaplan_core.sim.tasks.scene_task import PropTask, task_rng
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks import declared

BLOCK = "block_red"
"""The block to insert. The slot base is blue (inside the blue block mask), so the block is red."""
SLOT = "slot_blue"
"""The slot base."""
SLOT_REGION = ((0.50, 0.60), (-0.16, 0.16))
"""((x range), (y range)) of the slot base's centre, world frame, metres."""
SLOT_YAW_DEG = 30.0
"""The slot base is turned by up to +- this, degrees."""
BLOCK_YAW_DEG = 40.0
"""The block is turned by up to +- this, degrees."""


class BlockInsertion(PropTask):
    """Insert the red block into the blue slot base."""

    name = "block_insertion"
    steps_total = 1

    def __init__(self, seed: int):
        rng = task_rng(self.name, seed)
        self.seed = seed
        self.goal = declared(self.name).goal
        proto = SlotBase("blue", (0.0, 0.0))
        at = place([Item(SLOT, footprint_local(proto), *SLOT_REGION, (-SLOT_YAW_DEG, SLOT_YAW_DEG)),
                    Item(BLOCK, footprint_local("block"), *TABLE_BOUNDS, (-BLOCK_YAW_DEG, BLOCK_YAW_DEG),
                         movable=True)], rng)
        self._blocks = ("red",)
        self._props = (replace(proto, xy=at[SLOT].xy, yaw_deg=at[SLOT].yaw_deg),)
        self._layout = {BLOCK: pose(*at[BLOCK].xy, BLOCK_SIZE / 2, at[BLOCK].yaw_deg)}

    def steps_succeeded(self, world: SimWorld) -> int:
        """1 when the block is seated in the slot."""
        return int(block_in_slot(world, BLOCK, SLOT))
