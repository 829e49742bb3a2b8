"""Four-layer block stacking: three blocks onto a base block, in a given colour order."""

from __future__ import annotations

import numpy as np

from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.world import SimWorld, random_block_layout
from novaplan_core.tasks import declared

ORDER = ("red", "blue", "green", "yellow")
"""Bottom to top."""
XY_TOLERANCE_M = 0.025
"""A block counts as on another when their centres are this close in xy, metres."""
Z_TOLERANCE_M = 0.008
"""... and its centre is one block height above, within this, metres."""


def is_on(world: SimWorld, upper: str, lower: str) -> bool:
    """Ground truth: block ``upper`` rests on block ``lower``."""
    pu, _ = world.block_pose(f"block_{upper}")
    pl, _ = world.block_pose(f"block_{lower}")
    return bool(
        np.linalg.norm(pu[:2] - pl[:2]) < XY_TOLERANCE_M and abs((pu[2] - pl[2]) - BLOCK_SIZE) < Z_TOLERANCE_M
    )


class BlockStacking:
    """Stack blue on red, green on blue, yellow on green."""

    name = "block_stacking"
    steps_total = 3

    def __init__(self, seed: int):
        self.seed = seed
        self.goal = declared(self.name).goal

    def layout(self) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(10_000 + self.seed)
        return random_block_layout(tuple(f"block_{c}" for c in ORDER), rng, min_gap=0.11)

    def steps_succeeded(self, world: SimWorld) -> int:
        n = 0
        for lower, upper in zip(ORDER[:-1], ORDER[1:]):
            if not is_on(world, upper, lower):
                break
            n += 1
        return n
