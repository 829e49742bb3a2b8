"""Colour sorting: three blocks into the containers of their colours; the yellow one is a tight fit."""

from __future__ import annotations

from dataclasses import replace

from novaplan_core.sim.props import Container
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks.layouts import Item, footprint_local, place, pose
from novaplan_core.sim.tasks.predicates import block_in_container
from novaplan_core.sim.tasks.scene_task import PropTask, task_rng
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks import declared

ORDER = ("red", "blue", "yellow")
"""The order the blocks are sorted in (the goal says so); the tight yellow cup comes last."""
CUP_REGION = ((0.53, 0.64), (-0.24, 0.24))
"""((x range), (y range)) of the containers' centres, world frame, metres: the far half of the table."""
BLOCK_REGION = ((0.34, 0.47), (-0.25, 0.25))
"""((x range), (y range)) of the blocks' centres, world frame, metres: the near half."""
CUP_YAW_DEG = 15.0
"""Containers are turned by up to +- this, degrees."""
BLOCK_YAW_DEG = 30.0
"""Blocks are turned by up to +- this, degrees (the tight cup needs the block squared to it)."""


class ColorSorting(PropTask):
    """Put the red, blue and yellow blocks into the red, blue and (tight) yellow containers."""

    name = "color_sorting"
    steps_total = 3

    def __init__(self, seed: int):
        rng = task_rng(self.name, seed)
        self.seed = seed
        self.goal = declared(self.name).goal
        protos = {c: Container.tight(c, (0.0, 0.0)) if c == "yellow" else Container(c, (0.0, 0.0)) for c in ORDER}
        items = [Item(p.name, footprint_local(p), *CUP_REGION, (-CUP_YAW_DEG, CUP_YAW_DEG)) for p in protos.values()]
        items += [Item(f"block_{c}", footprint_local("block"), *BLOCK_REGION, (-BLOCK_YAW_DEG, BLOCK_YAW_DEG),
                       movable=True) for c in ORDER]
        at = place(items, rng)
        self._blocks = ORDER
        self._props = tuple(replace(p, xy=at[p.name].xy, yaw_deg=at[p.name].yaw_deg) for p in protos.values())
        self._layout = {f"block_{c}": pose(*at[f"block_{c}"].xy, BLOCK_SIZE / 2, at[f"block_{c}"].yaw_deg)
                        for c in ORDER}

    def steps_succeeded(self, world: SimWorld) -> int:
        """Blocks in their containers, counted in ORDER up to the first that is not."""
        n = 0
        for c in ORDER:
            if not block_in_container(world, f"block_{c}", f"cup_{c}"):
                break
            n += 1
        return n
