"""Tasks of the simulated suite: goal text, initial layouts, ground-truth success.

``block_stacking`` uses the original four-block scene; the others build their own scene per seed
(``SceneTask.build_scene``: props placed by ``tasks.layouts``) and score it with ``tasks.predicates``.
``water_plant`` and ``hidden_object_search`` also watch the execution (``WatchingTask.watch``).
"""

from __future__ import annotations

from collections.abc import Callable

from novaplan_core.errors import ConfigError
from novaplan_core.sim.scene import BLOCK_COLORS
from novaplan_core.sim.tasks.base import SceneTask, Task, WatchingTask
from novaplan_core.sim.tasks.block_insertion import BlockInsertion
from novaplan_core.sim.tasks.block_stacking import BlockStacking
from novaplan_core.sim.tasks.color_sorting import ColorSorting
from novaplan_core.sim.tasks.fmb_assembly import FmbAssembly
from novaplan_core.sim.tasks.hidden_object_search import HiddenObjectSearch
from novaplan_core.sim.tasks.open_drawer import OpenDrawer
from novaplan_core.sim.tasks.water_plant import WaterPlant
from novaplan_core.sim.world import SimWorld

TASKS: dict[str, Callable[[int], Task]] = {
    "block_stacking": BlockStacking,
    "color_sorting": ColorSorting,
    "hidden_object_search": HiddenObjectSearch,
    "block_insertion": BlockInsertion,
    "open_drawer": OpenDrawer,
    "water_plant": WaterPlant,
    "fmb_assembly": FmbAssembly,
}
"""Task name -> class (called with the seed)."""


def make_world(task: Task, seed: int) -> SimWorld:
    """A simulated world with the task's scene (its props, if it has any), reset for ``seed`` to the
    task's layout and drawer openings."""
    build = getattr(task, "build_scene", None)
    openings = getattr(task, "drawer_openings", None)
    return SimWorld(seed, scene=build() if build is not None else None, layout=task.layout(),
                    drawer_openings=openings() if openings is not None else None)


def world_for(task: Task, seed: int, world: SimWorld | None = None) -> SimWorld:
    """``world`` when its scene is the one ``task`` needs (same blocks and props), else a new ``make_world``.

    Prop tasks place their props per seed, so an episode loop over seeds must not reuse one world:
    this reuses it only when the scene matches (always for ``block_stacking``) and otherwise builds anew.
    """
    if world is not None:
        props = tuple(getattr(task, "props", tuple)())
        colors = getattr(task, "block_colors", None)
        blocks = tuple(f"block_{c}" for c in (colors() if colors is not None else BLOCK_COLORS))
        if tuple(world.scene.props.values()) == props and world.scene.info.block_names == blocks:
            return world
    return make_world(task, seed)


def make_task(name: str, seed: int) -> Task:
    """Build a task by name; raises ConfigError naming the known tasks."""
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known tasks: {sorted(TASKS)}")
    return TASKS[name](seed)


__all__ = ["TASKS", "SceneTask", "Task", "WatchingTask", "make_task", "make_world", "world_for"]
