"""Offline planning for drawer goals: open drawers, or search them for a hidden block.

Two goal shapes, both read from the goal's steps (``planning.goal_grammar``):

* **open**: "Grasp the green handle of the drawer and pull it ... open": every drawer the goal's open
  steps name is pulled open, in the order named.
* **search**: the goal also puts a block into a receptacle ("... open the drawer with
  the black handle first and look inside; if the red block is not there, open the drawer with the
  green handle. Then take the red block out ... into the white cup"). The block's drawer is unknown,
  so the plan is conditional and made one step at a time (greedy mode, paper Sec. 3.2: exploratory
  tasks under partial observability): after each drawer is opened the camera looks for the block; if
  it is seen, the next step puts it into the receptacle, else the next drawer in the goal's order is
  opened. When the block is seen inside the receptacle the task is done.

A drawer counts as opened once a step pulling it was verified or its handle is seen well out from where
it was first seen (the critic may misjudge a pull that did open it); whether the block is found and whether
it is in the receptacle come from the live observation (colour masks and depth), never from the
simulator's record of where the block was hidden.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from novaplan_core.backends.schemas import FINISH_ACTION
from novaplan_core.config import PlannerConfig
from novaplan_core.errors import PerceptionError
from novaplan_core.perception.props import perceive_receptacle
from novaplan_core.perception.scene_state import PerceivedObject, perceive_object
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.planning.goal_grammar import HANDLE_MIN_PIXELS, GoalPlan, parse_goal
from novaplan_core.planning.placement_rules import Placement, drawer_action, is_inside, placement_action
from novaplan_core.planning.postprocess import (
    ConstraintContext,
    ProposalSet,
    Subtask,
    TaskStructure,
    clamp_horizon,
    postprocess_proposals,
)
from novaplan_core.types import Observation, Proposal

FOUND_MIN_PIXELS = 120
"""The searched block counts as found when its colour mask has at least this many pixels (a block
in an opened drawer shows 300-900; a sliver seen through a gap does not count)."""
OPENED_SHIFT_M = 0.08
"""A drawer whose handle is seen this far from where it was first seen is open (whatever the critic
said of the step that pulled it), metres: two thirds of a 12 cm slide."""


def search_target(goal: str | GoalPlan) -> Placement | None:
    """The block a drawer goal puts into a receptacle ("... put the red block into the white cup"), or None."""
    plan = goal if isinstance(goal, GoalPlan) else parse_goal(goal)
    put = [s for s in plan.steps if s.verb == "place" and s.relation == "into" and s.target is not None
           and s.target.kind == "cup"]
    return Placement(put[0].obj.name, put[0].target.name) if put and put[0].target is not None else None


def drawers_to_open(plan: GoalPlan) -> list[str]:
    """The drawers the goal's open steps name, in order ("black drawer", ...)."""
    return [s.obj.name for s in plan.steps if s.verb == "open"]


@dataclass(frozen=True)
class SearchState:
    """What the camera and the verified history say about a drawer goal."""

    opened: tuple[str, ...]
    """Drawers pulled open by a verified step, in the goal's order."""
    closed: tuple[str, ...]
    """Drawers not opened yet, in the goal's order."""
    block: PerceivedObject | None
    """The searched block when it is in view (search goals only)."""
    placed: bool
    """The searched block is seen inside its receptacle."""


@dataclass(frozen=True)
class DrawerPlan:
    """The drawers of a goal and, for a search, the block to find and where it goes."""

    drawers: tuple[str, ...]
    """E.g. ("black drawer", "green drawer"), in the order the goal names their handles."""
    target: Placement | None = None
    """The block to find and the receptacle to put it into; None for a plain opening goal."""
    first_seen: dict[str, np.ndarray] = field(default_factory=dict, compare=False, repr=False)
    """Drawer -> (3,) handle centroid when first seen, world frame (filled as the episode goes)."""

    @classmethod
    def from_plan(cls, plan: GoalPlan) -> DrawerPlan:
        """The drawers to open and, when the goal also puts a block into a receptacle, the search for it."""
        drawers = tuple(drawers_to_open(plan))
        return cls(drawers, search_target(plan) if drawers else None)

    @property
    def searching(self) -> bool:
        return self.target is not None

    # -- state ------------------------------------------------------------------------------------
    def state(self, obs: Observation, history: Sequence[Proposal]) -> SearchState:
        """Opened drawers from the history; the block and its placement from the observation."""
        pulled = {p.track_object for p in history} | {d for d in self.drawers if self._seen_pulled(obs, d)}
        opened = tuple(d for d in self.drawers if d in pulled)
        closed = tuple(d for d in self.drawers if d not in pulled)
        if self.target is None:
            return SearchState(opened, closed, None, False)
        block = perceive_object(obs, self.target.block, colour_of(self.target.block))
        if block is not None and block.num_pixels < FOUND_MIN_PIXELS:
            block = None
        placed = False
        if block is not None:
            rec = perceive_receptacle(obs, self.target.into)
            placed = rec is not None and is_inside(block, rec)
        return SearchState(opened, closed, block, placed)

    def _seen_pulled(self, obs: Observation, drawer: str) -> bool:
        """The drawer's handle is seen ``OPENED_SHIFT_M`` or more from where it was first seen."""
        handle = perceive_object(obs, drawer, colour_of(drawer))
        if handle is None:
            return False
        start = self.first_seen.setdefault(drawer, handle.centroid)
        return float(np.linalg.norm(handle.centroid[:2] - start[:2])) >= OPENED_SHIFT_M

    # -- the planner's questions -------------------------------------------------------------------
    def structure(self, obs: Observation, history: Sequence[Proposal], cfg: PlannerConfig) -> TaskStructure:
        """The steps left: drawers to open and, for a search, the conditional search and the placement."""
        s = self.state(obs, history)
        opened = tuple(f"pull the {d} open" for d in s.opened)
        if self.target is None:
            pending = tuple(f"pull the {d} open" for d in s.closed)
            return TaskStructure(
                subtasks=tuple(Subtask(i, f"pull the {d} open", d) for i, d in enumerate(s.closed)),
                completed=opened, pending=pending, ordering_dependencies=(), is_coupled=False,
                plan_in_advance_allowed=True, horizon=clamp_horizon(len(pending), cfg.min_horizon, cfg.max_horizon),
                reasoning=f"{len(s.opened)} of {len(self.drawers)} drawers opened",
                coupling_reason="independent drawers")
        block, into = self.target.block, self.target.into
        place = f"put the {block} into the {into}"
        if s.placed:
            return TaskStructure(subtasks=(), completed=(*opened, place), pending=(), ordering_dependencies=(),
                                 is_coupled=False, plan_in_advance_allowed=True, horizon=0,
                                 reasoning=f"the {block} is seen inside the {into}", coupling_reason="done")
        if s.block is not None:
            todo = [(place, into)]
            why = f"the {block} is in view after opening {len(s.opened)} drawer(s)"
        else:
            todo = [(f"pull the {d} open and look inside for the {block}" if i == 0 else
                     f"if the {block} is still not seen, pull the {d} open", d) for i, d in enumerate(s.closed)]
            todo.append((place, into))
            why = (f"the {block} is not in view; {len(s.closed)} drawer(s) left to search" if s.closed else
                   f"every drawer is open and the {block} is not in view")
        deps = tuple(f"the {block} must be found before it can go into the {into}" for _ in todo[1:2])
        return TaskStructure(
            subtasks=tuple(Subtask(i, d, t) for i, (d, t) in enumerate(todo)), completed=opened,
            pending=tuple(d for d, _ in todo), ordering_dependencies=deps, is_coupled=bool(deps),
            # What the next drawer holds is seen only once it is open: no plan can be made in advance.
            plan_in_advance_allowed=s.block is not None, horizon=clamp_horizon(len(todo), cfg.min_horizon,
                                                                                   cfg.max_horizon),
            reasoning=why, coupling_reason="the search order and the placement depend on what each drawer reveals")

    def propose(self, obs: Observation, n: int, history: Sequence[Proposal],
                constraint_context: ConstraintContext | None) -> ProposalSet:
        """The next step: open the next drawer, or (block found) put the block away, or FINISH.

        Raises:
            PerceptionError: the next drawer's handle is not visible, or every drawer is open and the
                block is nowhere in view.
        """
        s = self.state(obs, history)
        done = list(s.opened)
        if self.target is not None and s.placed:
            return self._finish(n, history, constraint_context, done, f"the {self.target.block} is in the "
                                f"{self.target.into}")
        if self.target is not None and s.block is not None:
            block, into = self.target.block, self.target.into
            where = f"after opening the {s.opened[-1]}" if s.opened else "without opening a drawer"
            reply = {"phase": "transporting", "dependency_analysis": "no ordering is left",
                     "valid_objects": [block],
                     "proposals": [{"action": placement_action(block, into), "track_object": block,
                                    "reasoning": f"the {block} is in view {where}; put it into the {into}"}]}
            return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=done,
                                         target_objects={block: into})
        if not s.closed:
            if self.target is None:
                return self._finish(n, history, constraint_context, done, "every drawer is open")
            raise PerceptionError(f"every drawer ({', '.join(self.drawers)}) is open and the {self.target.block} "
                                  "is nowhere in view")
        d = s.closed[0]
        if int(colour_mask(obs.rgb, colour_of(d)).sum()) < HANDLE_MIN_PIXELS:
            raise PerceptionError(f"cannot see the handle of the {d}")
        why = (f"{len(s.opened)} of {len(self.drawers)} drawers open; next the {d}" if self.target is None else
               f"the {self.target.block} is not in view" + (f" after opening the {', '.join(s.opened)}"
                                                            if s.opened else "") + f"; look inside the {d}")
        reply = {"phase": "approaching", "dependency_analysis": "no ordering is needed", "valid_objects": [d],
                 "proposals": [{"action": drawer_action(d), "track_object": d, "reasoning": why}]}
        return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=done)

    @staticmethod
    def _finish(n: int, history: Sequence[Proposal], constraint_context: ConstraintContext | None,
                done: list[str], why: str) -> ProposalSet:
        reply = {"phase": "finishing", "dependency_analysis": why, "valid_objects": [],
                 "proposals": [{"action": FINISH_ACTION, "track_object": "none", "reasoning": why}]}
        return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=done)
