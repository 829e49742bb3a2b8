"""FMB-like assembly: a U part into its socket, a bar across the U, then the arch into its socket.

The board (``FmbBase``) has four sockets (U, bar, arch, block); this assembly uses two of them and
builds on the U. Dependencies, which fix the order of the three steps:

1. the U part seated in the board's U socket;
2. the bar lying across the U's two arms (``bar_across_u``) - it needs the U seated under it: laid
   across the empty socket first, the bar rests on the board 20 mm lower and blocks the U's way in;
3. the arch seated in the arch socket - the last step by the blueprint, counted only after 2.

The bar's own socket and the block socket stay empty: a bar put into its socket is the classic wrong
socket here, and the blue block on the table is a distractor.
"""

from __future__ import annotations

from dataclasses import replace

from novaplan_core.sim.props import FmbBase, FmbPart, part_bottom
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks.layouts import TABLE_BOUNDS, Item, footprint_local, place, pose
from novaplan_core.sim.tasks.predicates import bar_across_u, part_seated
from novaplan_core.sim.tasks.scene_task import PropTask, task_rng
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks import declared

BASE = "fmb_base_red"
"""The board (red: inside the red block mask, so no red block)."""
U, BAR, ARCH = "u_purple", "bar_yellow", "arch_green"
"""The three parts (yellow and green are block colours: no yellow or green block)."""
DISTRACTOR = "block_blue"
"""A block on the table the assembly does not use (a scene always has a block)."""
BASE_REGION = ((0.48, 0.54), (-0.03, 0.03))
"""((x range), (y range)) of the board's centre, world frame, metres: the middle of the workspace, so
the parts fit beside it on both sides."""
BASE_YAW_DEG = 8.0
"""The board is turned by up to +- this, degrees."""
PART_YAW_DEG = 20.0
"""The parts and the block are turned by up to +- this, degrees."""


class FmbAssembly(PropTask):
    """Seat the purple U, lay the yellow bar across it, seat the green arch."""

    name = "fmb_assembly"
    steps_total = 3

    def __init__(self, seed: int):
        rng = task_rng(self.name, seed)
        self.seed = seed
        self.goal = declared(self.name).goal
        board = FmbBase("red", (0.0, 0.0))
        parts = [FmbPart("u", "purple", (0.0, 0.0)), FmbPart("bar", "yellow", (0.0, 0.0)),
                 FmbPart("arch", "green", (0.0, 0.0))]
        items = [Item(BASE, footprint_local(board), *BASE_REGION, (-BASE_YAW_DEG, BASE_YAW_DEG))]
        items += [Item(p.name, footprint_local(p), *TABLE_BOUNDS, (-PART_YAW_DEG, PART_YAW_DEG), movable=True)
                  for p in parts]
        items.append(Item(DISTRACTOR, footprint_local("block"), *TABLE_BOUNDS, (-PART_YAW_DEG, PART_YAW_DEG),
                          movable=True))
        at = place(items, rng)
        placed = [replace(p, xy=at[p.name].xy, yaw_deg=at[p.name].yaw_deg) for p in parts]
        self._blocks = ("blue",)
        self._props = (replace(board, xy=at[BASE].xy, yaw_deg=at[BASE].yaw_deg), *placed)
        self._layout = {p.name: pose(*p.xy, -part_bottom(p.shape), p.yaw_deg) for p in placed}
        self._layout[DISTRACTOR] = pose(*at[DISTRACTOR].xy, BLOCK_SIZE / 2, at[DISTRACTOR].yaw_deg)

    def steps_succeeded(self, world: SimWorld) -> int:
        """Steps 1-3 of the module docstring that hold, counted in order up to the first that does not."""
        checks = (lambda: part_seated(world, U, BASE), lambda: bar_across_u(world, BAR, U),
                  lambda: part_seated(world, ARCH, BASE))
        n = 0
        for check in checks:
            if not check():
                break
            n += 1
        return n
