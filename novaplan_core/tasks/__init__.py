"""Tasks of the simulated suite: goal text, initial layouts, ground-truth success."""

from __future__ import annotations

from novaplan_core.errors import ConfigError
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks.base import Task
from novaplan_core.tasks.block_stacking import BlockStacking

TASKS: dict[str, type[BlockStacking]] = {"block_stacking": BlockStacking}
"""Task name -> class."""


def make_world(task: Task, seed: int) -> SimWorld:
    """A simulated world with the task's scene (its props, if it has any), reset for ``seed``."""
    build = getattr(task, "build_scene", None)
    world = SimWorld(seed, scene=build() if build is not None else None)
    return world


def make_task(name: str, seed: int) -> Task:
    """Build a task by name; raises ConfigError naming the known tasks."""
    if name not in TASKS:
        raise ConfigError(f"unknown task {name!r}; known tasks: {sorted(TASKS)}")
    return TASKS[name](seed)


__all__ = ["TASKS", "Task", "make_task", "make_world"]
