"""A task's ground-truth predicates as the episode's ``planning.roles.Evaluator``: it reports, never decides."""

from __future__ import annotations

from novaplan_core.sim.tasks.base import Task
from novaplan_core.sim.world import SimWorld


class TaskEvaluator:
    """Scores ``task`` on ``world``'s true state; watches it during execution when the task watches."""

    def __init__(self, task: Task, world: SimWorld):
        self.task = task
        self.world = world

    def reset(self) -> None:
        """Forget what the task watched (a new episode)."""
        reset_watch = getattr(self.task, "reset_watch", None)  # only a WatchingTask watches
        if reset_watch is not None:
            reset_watch()

    def watch(self) -> None:
        """Let a watching task record the current true state (every controller tick)."""
        watch = getattr(self.task, "watch", None)
        if watch is not None:
            watch(self.world)

    def steps_succeeded(self) -> int:
        """The task's steps that hold in the true state now."""
        return self.task.steps_succeeded(self.world)


__all__ = ["TaskEvaluator"]
