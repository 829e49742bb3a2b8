"""A suite scene with the operator's own goal, judged on ground truth by the goal's steps.

``GoalTask`` keeps a suite task's scene, layout and drawer openings and replaces its goal text;
its success check reads the goal by the planner's grammar (``planning.goal_grammar``) and tests
each step with the suite's predicates (``predicates``): a block on a block (``block_stacking.is_on``),
into a container or a slot, a part seated or laid across the U, a drawer open or closed, a pour seen
while the step ran, a push (the object's shift from its layout position along the asked direction),
a block next to another (both on the table, side by side). A goal outside the grammar (a VLM's
free text) cannot be judged: it counts no step done. Like every task check, it scores episodes
and never feeds a decision.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from novaplan_core.errors import ConfigError, GoalError
from novaplan_core.planning.goal_grammar import GoalPlan, GoalStep, parse_goal
from novaplan_core.priors.blocks import BLOCK_SIZE
from novaplan_core.sim.props import DrawerUnit
from novaplan_core.sim.tasks.base import Task
from novaplan_core.sim.tasks.block_stacking import is_on
from novaplan_core.sim.tasks.predicates import (
    bar_across_u,
    block_in_container,
    block_in_slot,
    can_pouring,
    drawer_open,
    part_seated,
    prop_spec,
)
from novaplan_core.sim.world import SimWorld

CLOSED_FRACTION = 0.1
"""A drawer counts as closed at most this fraction of its travel open."""
DEFAULT_PUSH_M = 0.05
"""Push length of a push step that states none, metres (the simulated hand's default poke)."""
PUSH_SHARE = 0.5
"""A push holds when the object moved at least this share of the asked length along the asked direction,
and strayed sideways by at most this share of it."""
NEXT_TO_MAX_GAP_M = 0.05
"""Two blocks are next to each other when the gap between their sides is at most this, metres ..."""
ON_TABLE_Z_TOL_M = 0.008
"""... and both rest on the table (centre half a block up within this), metres."""
PUSH_UNITS: dict[str, tuple[float, float]] = {
    "left": (0.0, -1.0), "right": (0.0, 1.0), "away": (-1.0, 0.0), "toward the camera": (1.0, 0.0),
}
"""World xy unit of each push direction as the front camera sees it (``sim.action_text``)."""


def _xy(world: SimWorld, name: str) -> np.ndarray:
    return np.asarray(world.object_pose(name)[0], float)


def _on_table(p: np.ndarray) -> bool:
    return abs(float(p[2]) - BLOCK_SIZE / 2) <= ON_TABLE_Z_TOL_M


class GoalTask:
    """``base``'s scene with ``goal`` as the goal; ``steps_succeeded`` judges the goal's own steps.

    A goal that hides an object to search for (drawers looked into) is judged by the steps that
    move that object only: which drawers had to be opened depends on where it was.
    """

    def __init__(self, base: Task, goal: str):
        if not isinstance(goal, str) or not goal.strip():
            raise ConfigError(f"a goal task needs a non-empty goal text, got {goal!r}")
        self._base = base
        self.name = base.name
        self.seed = base.seed
        self.goal = goal.strip()
        try:
            self.plan: GoalPlan | None = parse_goal(self.goal)
        except GoalError:
            self.plan = None  # a VLM's goal: run it, but no step can be judged
        self.judged: tuple[GoalStep, ...] = () if self.plan is None else tuple(
            s for s in self.plan.steps if self.plan.searched is None or s.obj == self.plan.searched)
        """The steps ``steps_succeeded`` tests."""
        self.steps_total = max(1, len(self.judged))
        self._start: dict[str, np.ndarray] = {}
        self._poured: set[str] = set()

    def __getattr__(self, name: str) -> Any:
        # the scene's parts (build_scene, props, block_colors, drawer_openings) are the base task's
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self._base, name)

    def layout(self) -> dict[str, np.ndarray]:
        """The base task's layout; its positions are where pushes are measured from."""
        out = self._base.layout()
        self._start = {k: np.asarray(v, float)[:3].copy() for k, v in out.items()}
        return out

    def watch(self, world: SimWorld) -> None:
        """Record a pour of the goal's watering can into its pot (and whatever the base task watches)."""
        base_watch = getattr(self._base, "watch", None)
        if base_watch is not None:
            base_watch(world)
        for s in self.judged:
            if s.verb == "pour" and s.target is not None and s.target.scene_name in world.scene.props \
                    and can_pouring(world, s.obj.scene_name, s.target.scene_name):
                self._poured.add(s.obj.scene_name)

    def reset_watch(self) -> None:
        base_reset = getattr(self._base, "reset_watch", None)
        if base_reset is not None:
            base_reset()
        self._poured.clear()

    def step_holds(self, world: SimWorld, step: GoalStep) -> bool:
        """Ground truth: ``step`` holds in the current state (pours: was seen during the episode)."""
        obj = step.obj.scene_name
        tgt = step.target.scene_name if step.target is not None else ""
        kinds = world.scene.object_kinds
        if obj not in kinds or (tgt and tgt not in kinds):
            return False  # the goal names an object this scene lacks
        if step.verb == "place" and step.relation == "on":
            return kinds[obj] == kinds[tgt] == "block" and is_on(world, str(step.obj.colour),
                                                                   str(step.target.colour if step.target else ""))
        if step.verb == "place" and step.relation == "into":
            return kinds[tgt] == "cup" and block_in_container(world, obj, tgt)
        if step.verb == "place" and step.relation == "across":
            return bar_across_u(world, obj, tgt)
        if step.verb == "place" and step.relation == "next_to":
            a, b = _xy(world, obj), _xy(world, tgt)
            d = float(np.linalg.norm(a[:2] - b[:2]))
            return _on_table(a) and _on_table(b) and 0.9 * BLOCK_SIZE <= d <= BLOCK_SIZE + NEXT_TO_MAX_GAP_M
        if step.verb == "insert":
            return block_in_slot(world, obj, tgt) if kinds[obj] == "block" else part_seated(world, obj, tgt)
        if step.verb == "open":
            return drawer_open(world, obj)
        if step.verb == "close":
            return world.drawer_opening(obj) <= CLOSED_FRACTION * prop_spec(world, obj, DrawerUnit).travel
        if step.verb == "pour":
            return obj in self._poured
        if step.verb == "push":
            return self._pushed(world, step, obj, tgt)
        return False

    def _pushed(self, world: SimWorld, step: GoalStep, obj: str, tgt: str) -> bool:
        start = self._start.get(obj)
        if start is None:
            return False
        now = _xy(world, obj)
        want = step.distance_m or DEFAULT_PUSH_M
        if step.direction == "toward" and tgt:
            v = _xy(world, tgt)[:2] - start[:2]
            u = v / max(float(np.linalg.norm(v)), 1e-9)
        elif step.direction in PUSH_UNITS:
            u = np.array(PUSH_UNITS[step.direction])
        else:
            return False
        d = now[:2] - start[:2]
        along = float(d @ u)
        side = float(np.linalg.norm(d - along * u))
        return along >= PUSH_SHARE * want and side <= PUSH_SHARE * want

    def steps_succeeded(self, world: SimWorld) -> int:
        """How many of the judged steps hold now."""
        return sum(self.step_holds(world, s) for s in self.judged)


def check_goal_in_scene(task: Task, world: SimWorld, seed: int) -> GoalPlan:
    """Refuse ``task``'s goal before anything moves: parse it and check its objects in the first view.

    Resets ``world`` to the task's layout for ``seed`` (as the episode will) and reads one observation.

    Raises:
        GoalError: the goal is outside the grammar or names an object the camera does not see.
    """
    from novaplan_core.planning.goal_grammar import understand_goal

    openings = getattr(task, "drawer_openings", None)
    world.reset(seed, layout=task.layout(), drawer_openings=openings() if openings is not None else None)
    return understand_goal(task.goal, world.observe())


__all__ = ["GoalTask", "check_goal_in_scene"]
