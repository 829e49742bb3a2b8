"""Offline planning for FMB-like assembly goals: which part goes where, in which order, and is it there.

The goal's steps (``planning.goal_grammar``) name a board ("the red board") and coloured parts
("the purple U-shaped part", "the yellow bar", "the green arch"); each part is either inserted
into its socket on the board or laid across the U's two arms. The orderings are the
physical one (a part laid across the U needs the U seated under it: across an empty
socket it would rest 20 mm lower and block the U's way in) and, when the goal's words give an
order ("first / then / finally / in this order"), the order of mention. They become ``ORDER:``
lines of the constraint context, so proposals that break them are dropped by the same
filter as the VLM's.

Whether a step is done is read from the camera only (``perception.fmb``): the part's
top outline centred on its socket (or on the U's arms) at the seated height, flat and
turned like the socket. The board is fixed to the table, so its socket map is
perceived once and kept; later views refresh it whenever every socket is seen again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from novaplan_core.backends.schemas import FINISH_ACTION
from novaplan_core.errors import ConfigError, GoalError, PerceptionError
from novaplan_core.perception.fmb import (
    FLAT_SPREAD_M,
    PART_HEIGHTS_M,
    PerceivedBoard,
    PerceivedPart,
    perceive_board,
    perceive_part,
    yaw_gap_deg,
)
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.planning.goal_grammar import GoalPlan, parse_goal
from novaplan_core.planning.part_seating import PartPlace
from novaplan_core.planning.postprocess import (
    ConstraintContext,
    Ordering,
    ProposalSet,
    Subtask,
    TaskStructure,
    clamp_horizon,
    postprocess_proposals,
)
from novaplan_core.planning.verification import Verdict
from novaplan_core.types import Observation, Proposal, Score

SEAT_XY_M = 0.006
"""A part counts as seated when its top outline's centre is this close to the socket's, metres."""
SEAT_TOP_M = 0.006
"""... its top within this of the socket floor plus the part's height, metres (resting on the rim: +15 mm) ..."""
SEAT_YAW_DEG = 8.0
"""... turned like the socket within this (modulo the shape's symmetry), degrees ..."""
ACROSS_XY_M = 0.010
"""The bar lies across the U when its centre is this close to the U arms' top centre, metres."""
ACROSS_YAW_DEG = 12.0
"""... its long axis along the U's within this (modulo 180 deg), degrees."""
U_ARMS_CENTRE_Y_M = 0.01
"""Centre of the U's two arm tops along the U's own y (from its bounding-box centre), metres (the kit's CAD)."""
PUSH_MIN_M = 0.012
"""A flat part at its height is pushed back only when at least this far off (a shorter push is not
controllable), metres."""
TURNS = {"u": 1, "bar": 2, "arch": 2}
"""Turns about z that map each part onto its socket footprint."""
PART_KINDS = ("u", "bar", "arch")
"""The grammar's kinds of FMB parts (``goal_grammar.ObjectRef.kind``)."""

@dataclass(frozen=True)
class AssemblyStep:
    """One step of the assembly: a part into its socket, or the bar across the U."""

    part: str
    """Name of the moved part as the goal words it, e.g. "purple U-shaped part"."""
    shape: str
    """"u", "bar" or "arch"."""
    colour: str
    relation: str
    """"seat" (into the board's socket of its shape) or "across" (across the U's arms)."""
    onto: str
    """What it goes into or onto: the board ("red board") or the U ("purple U-shaped part")."""

    @property
    def description(self) -> str:
        if self.relation == "across":
            return f"lay the {self.part} across the arms of the {self.onto}"
        return f"insert the {self.part} into its socket on the {self.onto}"


def assembly_steps(plan: GoalPlan) -> tuple[str, list[AssemblyStep]] | None:
    """(board, steps in the order named) of a plan that assembles parts; None when it moves no part.

    Raises:
        GoalError: the plan also has steps that are not part of an assembly, or names no board.
    """
    parts = [s for s in plan.steps if s.obj.kind in PART_KINDS]
    if not parts:
        return None
    others = [s.description for s in plan.steps if s.obj.kind not in PART_KINDS]
    if others:
        raise GoalError(f"goal {plan.text!r}: an assembly goal moves parts only; cannot also {'; '.join(others)}")
    board = next((s.target for s in parts if s.target is not None and s.target.kind == "board"), None)
    if board is None:
        raise GoalError(f"goal {plan.text!r} names no board whose sockets the parts go into")
    steps: list[AssemblyStep] = []
    for s in parts:
        name = s.obj.name
        if any(a.part == name for a in steps):
            continue  # a part placed twice: its first step counts
        if s.relation == "across" and s.target is not None:
            steps.append(AssemblyStep(name, s.obj.kind, str(s.obj.colour), "across", s.target.name))
        else:
            steps.append(AssemblyStep(name, s.obj.kind, str(s.obj.colour), "seat", board.name))
    return board.name, steps


def assembly_goal(goal: str) -> tuple[str, list[AssemblyStep]] | None:
    """(board, steps in the order named) of an FMB assembly goal; None when the goal is not one."""
    return assembly_steps(parse_goal(goal))


def assembly_orderings(goal: str | GoalPlan, steps: Sequence[AssemblyStep]) -> ConstraintContext:
    """The orderings of the assembly: the U under the bar (physics), and the goal's order when it states one."""
    plan = goal if isinstance(goal, GoalPlan) else parse_goal(goal)
    out: list[Ordering] = []
    for s in steps:
        if s.relation == "across":
            out.append(Ordering(s.onto, s.part, f"the {s.part} rests on the arms of the seated {s.onto}"))
    if plan.ordered:
        for a, b in zip(steps[:-1], steps[1:]):
            if not any(o.first == a.part and o.then == b.part for o in out):
                out.append(Ordering(a.part, b.part, "the goal names this order"))
    return ConstraintContext(tuple(out))


def step_action(step: AssemblyStep, variant: int = 0) -> str:
    """The action text of one step (a human hand), in one of three wordings of how the part is held."""
    hold = ("Grasp the {p} by its sides", "Pinch the {p} near its middle", "Grip the {p} firmly from above")[variant % 3]
    hold = hold.format(p=step.part)
    if step.relation == "across":
        return (f"{hold}, lift it, carry it over the {step.onto} seated in the board, line it up with the "
                f"base of the U, and lower it until it rests across the two arms of the U.")
    socket = "U-shaped" if step.shape == "u" else f"{step.shape}-shaped"
    return (f"{hold}, lift it, carry it above the {socket} socket of the {step.onto}, turn it to line up with "
            f"the socket, and insert it straight down until it sits flat in the socket.")


@dataclass(frozen=True)
class StepCheck:
    """What the camera says about one step."""

    done: bool
    seen: bool
    """The part (and what it goes to) is visible."""
    reason: str
    offset_m: float | None = None
    """Horizontal distance of the part's centre from where the step puts it, metres."""
    height_m: float | None = None
    """Height of the part's top above where the step puts it, metres."""
    part: PerceivedPart | None = None


class AssemblyPlan:
    """The offline planner's assembly branch: structure, proposals and the critic's check, from the camera."""

    def __init__(self, goal: str | GoalPlan, board: str, steps: Sequence[AssemblyStep], min_horizon: int = 1,
                 max_horizon: int = 6):
        if not steps:
            raise ConfigError(f"goal {goal!r} names no part to assemble")
        self.goal = goal.text if isinstance(goal, GoalPlan) else goal
        self.board = board
        self.steps = tuple(steps)
        self.orderings = assembly_orderings(goal, self.steps)
        self.min_horizon, self.max_horizon = min_horizon, max_horizon
        self._board: PerceivedBoard | None = None

    @classmethod
    def from_goal(cls, goal: str | GoalPlan, min_horizon: int = 1, max_horizon: int = 6) -> AssemblyPlan | None:
        """The assembly of a goal text or plan; None when it moves no FMB part."""
        plan = goal if isinstance(goal, GoalPlan) else parse_goal(goal)
        parsed = assembly_steps(plan)
        return None if parsed is None else cls(plan, parsed[0], parsed[1], min_horizon, max_horizon)

    # -------------------------------------------------------------- perception

    def board_map(self, obs: Observation, keep: bool = True) -> PerceivedBoard | None:
        """The board and its sockets: this view's when it shows every socket the steps need, else the kept one.

        ``keep=False`` (an imagined frame) reads the kept map only: generated frames never update it.
        """
        if not keep and self._board is not None:
            return self._board
        need = {s.shape for s in self.steps if s.relation == "seat"} | (
            {"u"} if any(s.relation == "across" for s in self.steps) else set())
        seen = perceive_board(obs, self.board.split()[0])
        if seen is not None and need <= set(seen.sockets) and seen.floor_z > 0:
            if self._board is None or all(np.linalg.norm(seen.sockets[k].centre[:2] - self._board.sockets[k].centre[:2])
                                          < 0.01 for k in need if k in self._board.sockets):
                self._board = seen
        return self._board

    def check(self, obs: Observation, step: AssemblyStep, imagined: bool = False) -> StepCheck:
        """Is ``step`` done in ``obs``? (camera only; ``imagined``: a generated frame with its calibrated depth)"""
        board = self.board_map(obs, keep=not imagined)
        part = perceive_part(obs, step.shape, step.colour)
        if board is None or part is None:
            what = f"the {self.board}'s sockets" if board is None else f"the {step.part}"
            return StepCheck(False, False, f"cannot see {what}")
        if step.relation == "seat":
            sock = board.sockets[step.shape]
            want_xy, yaw, turns = sock.centre[:2], sock.yaw_rad, TURNS[step.shape]
            want_top = board.floor_z + PART_HEIGHTS_M[step.shape]
            xy_tol, yaw_tol = SEAT_XY_M, SEAT_YAW_DEG
        else:
            sock = board.sockets["u"]
            c, s = np.cos(sock.yaw_rad), np.sin(sock.yaw_rad)
            want_xy = sock.centre[:2] + U_ARMS_CENTRE_Y_M * np.array([-s, c])
            yaw, turns = sock.yaw_rad, 2
            want_top = board.floor_z + PART_HEIGHTS_M["u"] + PART_HEIGHTS_M[step.shape]
            xy_tol, yaw_tol = ACROSS_XY_M, ACROSS_YAW_DEG
        off = float(np.linalg.norm(part.centre[:2] - want_xy))
        dz = part.top_z - want_top
        dyaw = yaw_gap_deg(part.yaw_rad, yaw, turns)
        flat = part.tilt_spread_m < FLAT_SPREAD_M
        done = off <= xy_tol and abs(dz) <= SEAT_TOP_M and dyaw <= yaw_tol and flat
        reason = (f"the {step.part} is {off * 1000:.0f} mm from its place, its top {dz * 1000:+.0f} mm from the "
                  f"seated height, turned {dyaw:.0f} deg off" + ("" if flat else ", tilted"))
        return StepCheck(bool(done), True, reason, off, dz, part)

    def state(self, obs: Observation) -> tuple[list[AssemblyStep], list[AssemblyStep]]:
        """(done, pending) steps. A part laid across the U at its height also shows the U seated under it."""
        checks = {s.part: self.check(obs, s).done for s in self.steps}
        for s in self.steps:
            if s.relation == "across" and checks[s.part]:
                checks[s.onto] = True
        return [s for s in self.steps if checks[s.part]], [s for s in self.steps if not checks[s.part]]

    # -------------------------------------------------------------- planner questions

    def structure(self, obs: Observation) -> TaskStructure:
        done, pending = self.state(obs)
        deps = tuple(o.line() for o in self.orderings.orderings
                     if any(s.part == o.then for s in pending))
        seen = [s for s in pending if self.check(obs, s).seen]
        return TaskStructure(
            subtasks=tuple(Subtask(i, s.description, s.onto) for i, s in enumerate(pending)),
            completed=tuple(s.description for s in done), pending=tuple(s.description for s in pending),
            ordering_dependencies=deps, is_coupled=True, plan_in_advance_allowed=len(seen) == len(pending),
            horizon=clamp_horizon(len(pending), self.min_horizon, self.max_horizon),
            reasoning=f"{len(done)} of {len(self.steps)} assembly steps are seen done",
            coupling_reason="each part rests on or next to the ones before it, in a fixed order")

    def propose(self, obs: Observation, n: int, history: Sequence[Proposal],
                constraint_context: ConstraintContext | None, variants: int = 3) -> ProposalSet:
        """Every pending step in every wording; the ordering filter keeps those whose prerequisites are done."""
        done, pending = self.state(obs)
        in_place = [s.part for s in done]
        if not pending:
            reply = {"phase": "finishing", "dependency_analysis": "every assembly step is seen done",
                     "valid_objects": [], "proposals": [
                         {"action": FINISH_ACTION, "track_object": "none", "reasoning": "assembled"}]}
            return postprocess_proposals(reply, n, history=(), carried=constraint_context, done=in_place)
        visible = [s for s in pending if self.check(obs, s).seen]
        if not visible:
            raise PerceptionError(f"cannot see the part or the board of any pending step (next: "
                                  f"{pending[0].description})")
        proposals = [{"action": step_action(s, k), "track_object": s.part,
                      "reasoning": f"{len(done)} of {len(self.steps)} steps done; {s.description}"}
                     for k in range(variants) for s in visible]
        reply = {"phase": "approaching" if not done else "transporting",
                 "dependency_analysis": "\n".join(o.line() for o in self.orderings.orderings)
                                        or "no ordering is needed",
                 "valid_objects": [s.part for s in visible], "proposals": proposals}
        # done comes from the camera only: a step verified earlier but knocked loose later is pending again
        # the U for the bar; a seat names no target object (the generic rubric would read "red board" as a
        # red block to stack on): the assembly's own check judges where a seated part ends
        targets = {s.part.lower(): s.onto for s in visible if s.relation == "across"}
        return postprocess_proposals(reply, n, history=(), carried=constraint_context, done=in_place,
                                     target_objects=targets)

    def step_of(self, proposal: Proposal) -> AssemblyStep | None:
        return next((s for s in self.steps if s.part.lower() == proposal.track_object.lower()), None)

    def verify(self, current: Observation, proposal: Proposal, generic: Verdict) -> Verdict:
        """The generic critic's verdict, and the part seen seated (or across the U) from the camera."""
        step = self.step_of(proposal)
        if step is None:
            return generic
        c = self.check(current, step)
        if not c.done:
            return Verdict(False, f"{c.reason} (not {'across the U' if step.relation == 'across' else 'seated'})",
                           c.offset_m)
        return Verdict(generic.success, f"{c.reason}; {generic.reason}", generic.error_m)


    def rescore(self, score: Score, proposal: Proposal, start: Observation, frame: np.ndarray,
                depth_m: np.ndarray) -> Score:
        """The rubric's score with the result check the rubric cannot do here: does the imagined end show the step done?

        The generic rubric has no destination for a socket (it scores every clean motion 0.3); the
        rollout's last frame and its calibrated metric depth are read like a camera view instead.
        """
        step = self.step_of(proposal)
        if step is None or not score.success:
            return score
        end = dataclasses.replace(start, rgb=frame, depth=depth_m.astype(np.float32))
        c = self.check(end, step, imagined=True)
        details = {**score.details, "assembly_check": c.reason, "assembly_offset_m": c.offset_m}
        if not c.done:
            return dataclasses.replace(score, score=0.2, success=False, failed_check="result", details=details,
                                       reason=f"result: the imagined end does not show it in place ({c.reason})")
        tol = ACROSS_XY_M if step.relation == "across" else SEAT_XY_M
        value = 0.9 + 0.1 * max(0.0, 1.0 - (c.offset_m or 0.0) / tol)
        return dataclasses.replace(score, score=round(value, 3), details=details,
                                   reason=f"result: the imagined end shows it in place ({c.reason})")

    def place_for(self, obs: Observation, proposal: Proposal) -> PartPlace | None:
        """Where the part ``proposal`` moves ends (for ``part_seating.seat_part``), from the camera; None if unseen.

        A seat: the kept socket map's socket of the part's shape, floor at the socket floor. Across:
        the U's two arm tops as the live view shows the U.
        """
        step = self.step_of(proposal)
        if step is None:
            return None
        board = self.board_map(obs)
        if step.relation == "seat":
            if board is None or step.shape not in board.sockets:
                return None
            sock = board.sockets[step.shape]
            return PartPlace(sock.centre[:2].copy(), sock.yaw_rad, TURNS[step.shape], board.floor_z)
        u = perceive_part(obs, "u", colour_of(step.onto))
        if u is None:
            return None
        c, s = np.cos(u.yaw_rad), np.sin(u.yaw_rad)
        return PartPlace(u.centre[:2] + U_ARMS_CENTRE_Y_M * np.array([-s, c]), u.yaw_rad, 2, u.top_z)

    def regrasp_reason(self, current: Observation, proposal: Proposal) -> str | None:
        """Why a push cannot fix the failed step (the part is tilted, off its height or far off), or None.

        A part in a 1.5 mm-clearance socket that is tilted on the socket's edge or resting on the
        board's top is lifted and inserted again; only a flat part at its planned height a few
        centimetres off (the bar slid along the U's arms) is left to the push.
        """
        step = self.step_of(proposal)
        if step is None:
            return None
        c = self.check(current, step)
        if not c.seen or c.part is None:
            return f"{c.reason}; plan the step again"
        if c.part.tilt_spread_m >= FLAT_SPREAD_M:
            return f"{c.reason}; a tilted part is lifted and inserted again"
        if c.height_m is not None and abs(c.height_m) > SEAT_TOP_M:
            return f"{c.reason}; it is not at its seated height, so it is lifted and placed again"
        if step.relation == "seat":
            return f"{c.reason}; a socket's 1.5 mm clearance needs a fresh insertion, not a push"
        turns = 2
        board = self.board_map(current)
        if board is not None and "u" in board.sockets and \
                yaw_gap_deg(c.part.yaw_rad, board.sockets["u"].yaw_rad, turns) > ACROSS_YAW_DEG:
            return f"{c.reason}; a push does not turn it back, so it is placed again"
        if (c.offset_m or 0.0) < PUSH_MIN_M:
            return f"{c.reason}; under {PUSH_MIN_M * 1000:.0f} mm off is too little for a controlled push"
        return None


__all__ = ["AssemblyPlan", "AssemblyStep", "StepCheck", "assembly_goal", "assembly_orderings", "assembly_steps",
           "step_action"]
