"""What every task provides."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from novaplan_core.sim.props import Prop
from novaplan_core.sim.scene import SceneModel
from novaplan_core.sim.world import SimWorld


class Task(Protocol):
    """A task: goal text for the planner, a seeded layout, and ground-truth checks.

    The success checks read the simulator's ground truth; they score episodes and
    never feed a decision.
    """

    name: str
    goal: str
    steps_total: int
    seed: int

    def layout(self) -> dict[str, np.ndarray]:
        """Initial block positions (world frame, metres) for this seed."""
        ...

    def steps_succeeded(self, world: SimWorld) -> int:
        """How many of the task's steps hold in the current ground-truth state."""
        ...


class SceneTask(Task, Protocol):
    """A task with its own scene: props placed per seed, and optionally drawers opened.

    ``tasks.make_world`` compiles ``build_scene()`` and resets it to ``layout()`` and
    ``drawer_openings()``. Blocks-only tasks (``BlockStacking``) need none of this.
    """

    def props(self) -> tuple[Prop, ...]:
        """The props of this seed's scene, placed (world frame), in build order."""
        ...

    def build_scene(self) -> SceneModel:
        """Compile this seed's scene: its blocks and ``props()``."""
        ...

    def drawer_openings(self) -> dict[str, float]:
        """Initial opening of each drawer, metres."""
        ...


class WatchingTask(Task, Protocol):
    """A task whose success depends on what happens during a step, not only on its end state.

    The loop calls ``watch(world)`` on every physics tick (or every controller tick: any rate of
    10 Hz or more resolves a pour) while a step executes; ``steps_succeeded`` then also counts
    what was seen. ``reset_watch`` forgets it (a new episode on the same task object).
    """

    def watch(self, world: SimWorld) -> None:
        """Record what the success check needs from the current ground-truth state."""
        ...

    def reset_watch(self) -> None:
        """Forget everything ``watch`` recorded."""
        ...
