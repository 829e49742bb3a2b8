"""Offline planner (greedy, h = 1): proposes the next sub-goal from the goal text and the camera.

It reads the stacking order from the goal's placements (``planning.goal_grammar``: "put the
green block on the red block, then ...", or a tower named bottom first), perceives which blocks
already stand on which (colour masks + depth, never simulator state), and proposes the next
placement, worded as the paper words its actions.
"""

from __future__ import annotations

import numpy as np

from novaplan_core.errors import GoalError, PerceptionError
from novaplan_core.perception.scene_state import PerceivedObject, perceive_blocks
from novaplan_core.planning.goal_grammar import GoalPlan, parse_goal, understood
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


def tower_order(plan: GoalPlan) -> list[str]:
    """Block colours of one tower, bottom first, from a plan of block-on-block placements.

    Raises:
        GoalError: a step that is not a block put on a block, or placements that do not make one
            tower (two blocks on one, one block on two, a loop).
    """
    on: dict[str, str] = {}
    for s in plan.steps:
        if s.verb != "place" or s.relation != "on" or s.obj.kind != "block" or s.target is None \
                or s.target.kind != "block":
            raise GoalError(f"goal {plan.text!r}: {s.description!r} is not a block put on a block; {understood()}")
        upper, lower = str(s.obj.colour), str(s.target.colour)
        if upper in on or lower in on.values() or upper == lower:
            raise GoalError(f"goal {plan.text!r}: the placements do not make one tower (the {upper} block on "
                            f"the {lower} block conflicts with another placement); give one tower at a time")
        on[upper] = lower
    bases = [lo for lo in on.values() if lo not in on]
    if len(bases) != 1:
        raise GoalError(f"goal {plan.text!r}: the placements make {len(bases)} towers or a loop; "
                        "give one tower at a time")
    order = [bases[0]]
    above = {lo: up for up, lo in on.items()}
    while order[-1] in above:
        order.append(above[order[-1]])
    return order


def stacking_order(goal: str) -> list[str]:
    """Colours of the goal's tower, bottom first (``tower_order`` of ``parse_goal(goal)``)."""
    return tower_order(parse_goal(goal))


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

    def __init__(self, goal: str, plan: GoalPlan | None = None):
        self.goal = goal
        self.order = tower_order(plan if plan is not None else parse_goal(goal))
        if len(self.order) < 2:
            raise GoalError(f"goal {goal!r} names fewer than two block colours; cannot plan a stack")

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
