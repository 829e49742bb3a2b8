"""Offline planner (greedy, h = 1): proposes the next sub-goal from the goal text and the camera.

It reads the stacking order from the goal (colour words, bottom first), perceives
which blocks already stand on which (colour masks + depth, never simulator
state), and proposes the next placement, worded as the paper words its actions.
"""

from __future__ import annotations

import re

import numpy as np

from novaplan_core.errors import PerceptionError
from novaplan_core.perception.scene_state import PerceivedObject, perceive_blocks
from novaplan_core.perception.segmentation import HSV_RANGES
from novaplan_core.priors.blocks import BLOCK_SIZE
from novaplan_core.types import Observation, Proposal

FINISH = "FINISH: Hold position"
STACK_XY_TOL_M = 0.035
"""Perceived (visible-surface) centroids this close in xy may be stacked, metres."""
STACK_OVERLAP = 0.6
"""... when the silhouettes overlap over this share of the narrower one's width ..."""
STACK_TOUCH_PX = 8
"""... and the upper one's bottom edge is at most this far above the lower one's top edge, pixels."""
STACK_Z_TOL_M = 0.015
"""... when their tops differ by one block height within this, metres."""


def stacking_order(goal: str) -> list[str]:
    """Colours in the order the goal names them (bottom first)."""
    words = re.findall(r"[a-z]+", goal.lower())
    order: list[str] = []
    for w in words:
        if w in HSV_RANGES and w not in order:
            order.append(w)
    return order


def perceived_on(upper: PerceivedObject, lower: PerceivedObject) -> bool:
    """The camera sees ``upper`` standing on ``lower``.

    A block under another shows only its front, so its surface centroid shifts toward
    the camera; the test therefore combines a loose 3D check (tops one block apart,
    centroids close) with the image: the upper silhouette sits on the lower one, over
    most of the lower one's width.
    """
    dxy = np.linalg.norm(upper.centroid[:2] - lower.centroid[:2])
    dz = upper.top_z - lower.top_z
    if not (dxy < STACK_XY_TOL_M and abs(dz - BLOCK_SIZE) < STACK_Z_TOL_M):
        return False
    uu0, _, uu1, uv1 = upper.bbox_px
    lu0, lv0, lu1, lv1 = lower.bbox_px
    overlap = max(0, min(uu1, lu1) - max(uu0, lu0)) / max(1, min(uu1 - uu0, lu1 - lu0))
    # the upper silhouette ends over the lower one, above its bottom quarter (a block set
    # down toward the camera hides more of the one below it)
    touching = lv0 - STACK_TOUCH_PX <= uv1 <= lv0 + 0.75 * (lv1 - lv0)
    return bool(overlap >= STACK_OVERLAP and touching)


def stack_height(order: list[str], blocks: dict[str, PerceivedObject]) -> int:
    """How many of the goal's placements the camera sees done, counted from the bottom."""
    n = 0
    for lower, upper in zip(order[:-1], order[1:]):
        if lower not in blocks or upper not in blocks or not perceived_on(blocks[upper], blocks[lower]):
            break
        n += 1
    return n


def action_text(obj: str, target: str) -> str:
    return (
        f"Reach to the {obj} block, grasp it from the top, lift it, move it above the {target} block, "
        f"center it, and lower until seated."
    )


class RulePlanner:
    """Greedy next-step proposer for stacking goals."""

    def __init__(self, goal: str):
        self.goal = goal
        self.order = stacking_order(goal)
        if len(self.order) < 2:
            raise PerceptionError(f"goal {goal!r} names fewer than two block colours; cannot plan a stack")

    def propose(self, obs: Observation) -> Proposal:
        """The next placement, or the FINISH action when the tower stands."""
        blocks = perceive_blocks(obs)
        done = stack_height(self.order, blocks)
        if done >= len(self.order) - 1:
            return Proposal(action=FINISH, track_object="none", reasoning="every placement is seen done")
        lower, upper = self.order[done], self.order[done + 1]
        missing = [c for c in (lower, upper) if c not in blocks]
        if missing:
            raise PerceptionError(f"cannot see the {' and '.join(missing)} block(s) needed for the next placement")
        return Proposal(
            action=action_text(upper, lower), track_object=f"{upper} block", target_object=f"{lower} block",
            reasoning=f"{done} of {len(self.order) - 1} placements done; next: {upper} onto {lower}",
        )
