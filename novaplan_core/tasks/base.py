"""What every task provides."""

from __future__ import annotations

from typing import Protocol

import numpy as np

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
