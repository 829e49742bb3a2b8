"""What an operator declares for each task of the suite: the goal text the planner reads and the
object priors the task relies on.

The simulator's tasks (``sim.tasks``: seeded layouts, scene building, ground-truth predicates)
take their goal from here; on a real cell the operator declares the same. Nothing here knows
where the objects are.
"""

from __future__ import annotations

from dataclasses import dataclass

from novaplan_core.errors import ConfigError
from novaplan_core.priors.blocks import BLOCK_SIZE


@dataclass(frozen=True)
class TaskDeclaration:
    """One task as its operator states it."""

    name: str
    goal: str
    """The goal text the planner reads."""
    block_size_m: float = BLOCK_SIZE
    """Edge of the task's blocks, metres (``priors.blocks``)."""
    uses_fmb_kit: bool = False
    """The task's parts are the FMB kit, whose CAD is ``priors.fmb_kit``."""
    steps_total: int = 1
    """How many placements (steps) the goal takes."""
    objects: tuple[str, ...] = ()
    """The objects in the cell, as ``<kind>_<colour>`` ("block_red", "cup_white", "fmb_base_red"): the names
    the planner and the operator may use. Where they are is perception's business."""

    @property
    def object_kinds(self) -> dict[str, str]:
        """Object name -> kind ("block", "cup", "drawer", "slot", "fmb_base", "u", "bar", "arch", "can", "pot")."""
        return {n: n.rsplit("_", 1)[0] for n in self.objects}

    @property
    def object_colors(self) -> dict[str, str]:
        """Object name -> colour word."""
        return {n: n.rsplit("_", 1)[1] for n in self.objects}


DECLARATIONS: dict[str, TaskDeclaration] = {
    "block_stacking": TaskDeclaration("block_stacking", (
        "Stack the blocks into a four-layer tower: the red block at the bottom, "
        "then the blue block, then the green block, and the yellow block on top."
    ), steps_total=3, objects=("block_red", "block_blue", "block_green", "block_yellow")),
    "color_sorting": TaskDeclaration("color_sorting", (
        "Sort the blocks by colour into the matching containers: first put the red block into the red "
        "container, then the blue block into the blue container, and last the yellow block into the "
        "yellow container. The yellow container is a tight fit: turn the yellow block square to it "
        "before lowering it in."
    ), steps_total=3, objects=("block_red", "block_blue", "block_yellow", "cup_red", "cup_blue", "cup_yellow")),
    "hidden_object_search": TaskDeclaration("hidden_object_search", (
        "A red block is hidden in one of the two closed drawers. Open the drawer with the black handle "
        "first and look inside; if the red block is not there, open the drawer with the green handle. "
        "Then take the red block out of the drawer and put it into the white cup."
    ), steps_total=2, objects=("block_red", "drawer_black", "drawer_green", "cup_white")),
    "block_insertion": TaskDeclaration("block_insertion", (
        "Pick up the red block and insert it all the way into the square slot of the blue base. "
        "The slot leaves only a few millimetres of play: turn the block square to the slot and lower "
        "it straight down."
    ), objects=("block_red", "slot_blue")),
    "open_drawer": TaskDeclaration("open_drawer", (
        "Grasp the green handle of the drawer and pull the drawer straight out until it is almost fully "
        "open."
    ), objects=("block_blue", "drawer_green")),
    "water_plant": TaskDeclaration("water_plant", (
        "Water the plant: pick up the cyan watering can by its handle, carry it over the white plant pot, "
        "tilt it so that water pours from the spout onto the plant, then set the can back down upright on "
        "the table."
    ), objects=("block_yellow", "can_cyan", "pot_white")),
    "fmb_assembly": TaskDeclaration("fmb_assembly", (
        "Assemble the parts on the red board in this order: first insert the purple U-shaped part into "
        "its U-shaped socket, then lay the yellow bar across the two arms of the U so that it rests on "
        "them, and finally insert the green arch into its arch-shaped socket."
    ), uses_fmb_kit=True, steps_total=3,
        objects=("block_blue", "fmb_base_red", "u_purple", "bar_yellow", "arch_green")),
}
"""Task name -> its declaration (the seven tasks of the simulated suite)."""


def declared(name: str) -> TaskDeclaration:
    """The declaration of task ``name``; ConfigError naming the known tasks otherwise."""
    if name not in DECLARATIONS:
        raise ConfigError(f"no task declared as {name!r}; declared: {sorted(DECLARATIONS)}")
    return DECLARATIONS[name]


__all__ = ["DECLARATIONS", "TaskDeclaration", "declared"]
