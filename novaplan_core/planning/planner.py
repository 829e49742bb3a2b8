"""The high-level planner behind one Protocol: a VLM running the prompts, or an offline stand-in.

Both answer the same five questions (task structure and horizon, next actions,
rollout ranking, state verification, recovery mode) with the same typed values.
``VLMPlanner`` asks any ``VLM`` (e.g. ``OpenAICompatibleVLM``) with the prompts
of ``planning.prompts`` and post-processes its replies. ``OfflinePlanner``
answers from perception and the goal text only (colour masks, sensor and
calibrated generated depth, the geometric scorer and critic), never from the
simulator's ground truth; it covers block-stacking goals.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from novaplan_core.backends.protocols import VLM
from novaplan_core.backends.schemas import FINISH_ACTION, schema_for
from novaplan_core.config import PlannerConfig
from novaplan_core.errors import BackendPayloadError, ConfigError, PerceptionError
from novaplan_core.language import asks_alignment
from novaplan_core.perception.pointcloud import project
from novaplan_core.perception.props import receptacle_kind
from novaplan_core.perception.receptacle_map import ReceptacleMap
from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import PerceivedObject, perceive_blocks, perceive_object
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.planning.annotate import draw_contact_star
from novaplan_core.planning.assembly_plan import AssemblyPlan
from novaplan_core.planning.drawer_plan import DrawerPlan
from novaplan_core.planning.goal_grammar import offline_branch, parse_goal
from novaplan_core.planning.placement_rules import (
    Placement,
    is_inside,
    placement_action,
    pour_action,
)
from novaplan_core.planning.postprocess import (
    ConstraintContext,
    Ordering,
    ProposalSet,
    RecoveryPlan,
    Subtask,
    TaskStructure,
    clamp_horizon,
    postprocess_proposals,
    postprocess_rankings,
    postprocess_recovery,
    postprocess_task_structure,
    postprocess_verification,
)
from novaplan_core.planning.prompts import (
    PLANNER_SYSTEM,
    RANKER_SYSTEM,
    RECOVERY_SYSTEM,
    VERIFIER_SYSTEM,
    PushSpec,
    action_proposal_prompt,
    push_video_prompt,
    recovery_prompt,
    rollout_ranking_prompt,
    state_verification_prompt,
    task_structure_prompt,
)
from novaplan_core.planning.rule_planner import RulePlanner, action_text, stack_height
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.planning.verification import VERIFY_TOP_TOLERANCE_M, Verdict, verify_step
from novaplan_core.types import Observation, Proposal, Rollout, Score

PROPOSAL_RETRIES = 1
"""Extra asks when a proposal reply is unusable after post-processing (the VLM adapter retries bad JSON itself)."""
NUDGE_MAX_M = 0.04
"""Offline recovery: a block off its target by at most this, horizontally, is pushed back; farther is re-grasped, metres."""
NUDGE_Z_TOL_M = 0.015
"""... and only when it rests at the target height within this (else it fell or tipped), metres."""
NUDGE_MAX_BASE_Z_M = 0.06
"""... and only when it rests lower than this (its lowest visible point, metres above the table): on the
table or on one block. Higher, its support stands on another block and rocks under the push: a 22 mm
push of the third of three blocks moved it 2-12 mm in each of 5 directions (the second of two: 10-23 mm),
so it is re-grasped instead."""
NUDGE_MIN_PX = 2.0
"""... and only when the target is at least this far away in the image (else the push has no direction), pixels."""
NUDGE_FINGER = "index"
"""The finger of an offline push: a straight poke is an index-finger motion."""
DIAGONAL_SHARE = 0.4
"""A push's smaller image component above this share of the larger one is mentioned in its wording."""
VARIANTS = 3
"""Wordings of one placement the offline planner offers (how the block is held, not which block moves)."""
CONTACT_STEP_PX = 0.5
"""Step of the walk from the object's centre to its silhouette edge when placing the contact point, pixels."""


@dataclass(frozen=True)
class RankCandidate:
    """One tile of the ranking grid: the VLM reads the action, the offline scorer the rollout."""

    candidate_id: int
    """Zero-based grid id (the tile's label)."""
    proposal: Proposal
    rollout: Rollout | None = None
    analysis: RolloutAnalysis | None = None
    """Depth calibration and object flow of the rollout; None when grounding failed (see ``error``)."""
    start: Observation | None = None
    """The observation the rollout was imagined from."""
    error: str | None = None


@dataclass(frozen=True)
class StepTarget:
    """The planned outcome of a step: the last generated frame, and its measurements when available."""

    frame: np.ndarray
    """(H, W, 3) uint8 RGB last frame of the executed step's video."""
    analysis: RolloutAnalysis | None = None
    """Measurements of that video (needed by the offline critic)."""


@runtime_checkable
class Planner(Protocol):
    """What the loop and the beam search ask of a high-level planner.

    Its capabilities are declared here, not sniffed: whether it ranks the loop's candidates itself
    (``ranks_candidates``), its task-specific refinement of a rubric score (``refine``), and the
    scene memory grounding may use (``receptacles``, ``assembly``; None when it keeps none).
    """

    name: str
    goal: str
    ranks_candidates: bool
    """True: the loop's candidates are ranked by ``rank`` over the grid image (a VLM); False: by the
    geometric rubric (``planning.scorer``), then ``refine``."""

    @property
    def receptacles(self) -> ReceptacleMap | None:
        """The receptacles' poses from their last clear views, for seating a block in one a block now covers."""
        ...

    @property
    def assembly(self) -> AssemblyPlan | None:
        """The FMB assembly steps and the parts' places, when the planner reads the goal as an assembly."""
        ...

    def structure(self, obs: Observation, history: Sequence[Proposal] = ()) -> TaskStructure:
        """Task decomposition, coupling and horizon (greedy h = 1 or strategic h = N)."""
        ...

    def propose(self, obs: Observation, n: int, history: Sequence[Proposal] = (),
                constraint_context: ConstraintContext | None = None, remaining_horizon: int = 1) -> ProposalSet:
        """Exactly ``n`` next actions from ``obs`` (observed or imagined)."""
        ...

    def rank(self, grid: np.ndarray, candidates: Sequence[RankCandidate]) -> list[Score]:
        """One score per candidate (in order), all in one call over the grid image."""
        ...

    def verify(self, start: Observation, current: Observation, target: StepTarget, proposal: Proposal) -> Verdict:
        """Did the executed step reach its planned state?"""
        ...

    def recovery_mode(self, current: Observation, target: StepTarget, proposal: Proposal) -> RecoveryPlan:
        """Re-grasp, or one push at one contact point (with the annotated image and prompt P)."""
        ...

    def refine(self, score: Score, rollout: Rollout, analysis: RolloutAnalysis | None, start: Observation) -> Score:
        """The rubric's ``score`` of ``rollout`` with the planner's task-specific check (identity if it has none)."""
        ...


def _check_goal(goal: str) -> str:
    if not isinstance(goal, str) or not goal.strip():
        raise ConfigError(f"the planner needs a non-empty goal text, got {goal!r}")
    return goal.strip()


def _check_candidates(candidates: Sequence[RankCandidate]) -> list[int]:
    ids = [c.candidate_id for c in candidates]
    if not ids or len(set(ids)) != len(ids):
        raise ConfigError(f"rank needs at least one candidate with distinct ids, got ids {ids}")
    return ids


class VLMPlanner:
    """The planner prompts through any ``VLM.complete_json``, replies post-processed to typed values.

    Proposals are requested without a count in the schema (the prompt asks for exactly N), so a
    reply with too few or too many is still used: ``postprocess_proposals`` truncates or repeats.
    """

    name = "vlm"
    ranks_candidates = True
    receptacles: ReceptacleMap | None = None
    """A VLM keeps no scene memory between calls."""
    assembly: AssemblyPlan | None = None

    def __init__(self, vlm: VLM, goal: str, cfg: PlannerConfig | None = None):
        self.vlm = vlm
        self.goal = _check_goal(goal)
        self.cfg = cfg or PlannerConfig()

    def refine(self, score: Score, rollout: Rollout, analysis: RolloutAnalysis | None, start: Observation) -> Score:
        """The VLM's ranking is its whole judgement: ``score`` unchanged."""
        return score

    def structure(self, obs: Observation, history: Sequence[Proposal] = ()) -> TaskStructure:
        cfg = self.cfg
        prompt = task_structure_prompt(self.goal, history, min_horizon=cfg.min_horizon, max_horizon=cfg.max_horizon)
        reply = self.vlm.complete_json(prompt, [obs.rgb], schema_for("task_structure"), system=PLANNER_SYSTEM)
        return postprocess_task_structure(reply, min_horizon=cfg.min_horizon, max_horizon=cfg.max_horizon)

    def propose(self, obs: Observation, n: int, history: Sequence[Proposal] = (),
                constraint_context: ConstraintContext | None = None, remaining_horizon: int = 1) -> ProposalSet:
        """Ask for ``n`` actions; an unusable reply (e.g. every proposal breaks an ordering) is asked again once.

        Raises:
            BackendPayloadError: still no usable proposal after ``PROPOSAL_RETRIES`` corrective asks.
        """
        prompt = action_proposal_prompt(self.goal, n, history, constraint_context, remaining_horizon)
        schema = schema_for("action_proposals")
        correction = ""
        for attempt in range(PROPOSAL_RETRIES + 1):
            reply = self.vlm.complete_json(prompt + correction, [obs.rgb], schema, system=PLANNER_SYSTEM)
            try:
                return postprocess_proposals(reply, n, history=history, carried=constraint_context)
            except BackendPayloadError as exc:
                if attempt == PROPOSAL_RETRIES:
                    raise
                correction = (f"\n\nYOUR PREVIOUS ANSWER COULD NOT BE USED: {exc}. Answer again and follow every "
                              "rule above.")
        raise BackendPayloadError("unreachable")  # pragma: no cover  (the loop returns or raises)

    def rank(self, grid: np.ndarray, candidates: Sequence[RankCandidate]) -> list[Score]:
        """One VLM call over the grid; candidates the reply leaves out score ``UNRANKED_SCORE``."""
        ids = _check_candidates(candidates)
        prompt = rollout_ranking_prompt(self.goal, [(c.candidate_id, c.proposal.action) for c in candidates])
        reply = self.vlm.complete_json(prompt, [grid], schema_for("rollout_ranking"), system=RANKER_SYSTEM)
        return postprocess_rankings(reply, ids)

    def verify(self, start: Observation, current: Observation, target: StepTarget, proposal: Proposal) -> Verdict:
        prompt = state_verification_prompt(proposal.action, self.goal)
        reply = self.vlm.complete_json(prompt, [start.rgb, current.rgb, target.frame],
                                       schema_for("state_verification"), system=VERIFIER_SYSTEM)
        success, reason = postprocess_verification(reply)
        return Verdict(success, reason)

    def recovery_mode(self, current: Observation, target: StepTarget, proposal: Proposal) -> RecoveryPlan:
        """The VLM's recovery; for a push, the red star is drawn here on the pixel it chose."""
        h, w = current.rgb.shape[:2]
        reply = self.vlm.complete_json(recovery_prompt(self.goal, proposal.action, (w, h)),
                                       [current.rgb, target.frame], schema_for("recovery"), system=RECOVERY_SYSTEM)
        plan = postprocess_recovery(reply, (w, h))
        if plan.contact_px is not None:
            plan = dataclasses.replace(plan, annotated=draw_contact_star(current.rgb, plan.contact_px))
        return plan


def _block(colour: str) -> str:
    return f"{colour} block"


def _variants(upper: str, lower: str) -> tuple[str, ...]:
    """Ways to do one placement; they differ in how the block is held, never in which block moves."""
    return (
        action_text(upper, lower),
        f"Reach to the {upper} block, grasp it by its side faces, lift it clear of the table, carry it over the "
        f"{lower} block, line its edges up with the {lower} block, and lower it until it rests flat.",
        f"Reach to the {upper} block, pinch it near its top edges, lift it higher than the {lower} block, move it "
        f"straight over the {lower} block, and set it down gently, centred.",
    )


def _image_direction(d: np.ndarray) -> tuple[str, str, str]:
    """(push direction, side of the object the finger touches, side the hand enters from) for image vector d.

    d is (du, dv) in pixels, u right and v down; the touched side faces away from the push.
    """
    du, dv = float(d[0]), float(d[1])
    # (full wording, short wording for a secondary component, touched side, entry side)
    horiz = (("from camera-left toward camera-right", "toward camera-right", "camera-left", "left") if du > 0 else
             ("from camera-right toward camera-left", "toward camera-left", "camera-right", "right"))
    vert = (("toward the camera (down in the image)", "toward the camera", "far", "top") if dv > 0 else
            ("away from the camera (up in the image)", "away from the camera", "near", "bottom"))
    major, minor = (horiz, vert) if abs(du) >= abs(dv) else (vert, horiz)
    minor_share = min(abs(du), abs(dv)) / max(abs(du), abs(dv), 1e-9)
    text = major[0] + (f", slightly {minor[1]}" if minor_share > DIAGONAL_SHARE else "")
    return text, major[2], major[3]


def _relevel(proposal: Proposal) -> str:
    """The step's action again, asking to set the object down square to its target: a block that fell
    or tipped is turned back flat on the way, and the rollout ranking must not read that turn as unasked."""
    if not proposal.target_object or asks_alignment(proposal.action):
        return proposal.action
    return f"{proposal.action.rstrip('. ')}, and set it down square to the {proposal.target_object}."


class OfflinePlanner:
    """The planner from perception and the goal text: stacking goals, no simulator ground truth.

    Ordering: the goal names the tower bottom first, and by the rule that the lowest part of a
    structure goes first, each block is a prerequisite of the one above it. These orderings are
    written into the constraint context (``ORDER:`` lines) and merged with the carried one, and
    the proposals, which cover every pending placement in every variant, go through the same
    ordering filter as the VLM's; only placements that honour every active ordering remain.
    """

    name = "offline"
    ranks_candidates = False

    def __init__(self, goal: str, cfg: PlannerConfig | None = None):
        self.goal = _check_goal(goal)
        self.cfg = cfg or PlannerConfig()
        self.plan = parse_goal(self.goal)
        """The goal's steps, read by the goal grammar (``planning.goal_grammar``; GoalError if it cannot)."""
        branch = offline_branch(self.plan)
        self.receptacle_goal = [Placement(s.obj.name, s.target.name) for s in self.plan.steps
                                if s.target is not None] if branch == "receptacle" else []
        """Block -> container/slot pairs when the goal puts blocks into things (else a stacking goal)."""
        self.receptacles = ReceptacleMap()
        """The receptacles' poses from their last clear views: a block over one hides its outline."""
        self.can = self.plan.steps[0].obj.name if branch == "pour" else None
        """The watering can to pour with, when the goal is watering."""
        self.drawer_plan = DrawerPlan.from_plan(self.plan) if branch == "drawer" else DrawerPlan(())
        """The drawers' plan: open them all, or search them for the block the goal names (``drawer_plan``)."""
        self.drawers = list(self.drawer_plan.drawers)
        """Drawers to pull open, in order, when the goal is about drawers."""
        self.assembly = (AssemblyPlan.from_goal(self.plan, self.cfg.min_horizon, self.cfg.max_horizon)
                         if branch == "assembly" else None)
        """The FMB assembly steps and orderings, when the goal assembles parts on a board."""
        self.order: list[str] = []
        if branch == "stack":
            self.rules = RulePlanner(self.goal, self.plan)
            self.order = list(self.rules.order)

    def _receptacle_state(self, obs: Observation) -> tuple[list[Placement], list[Placement], dict[str, PerceivedObject]]:
        """(done, pending) placements of a receptacle goal, from the camera, and the blocks seen."""
        blocks = perceive_blocks(obs)
        done: list[Placement] = []
        pending: list[Placement] = []
        for p in self.receptacle_goal:
            b, r = blocks.get(colour_of(p.block)), self.receptacles.see(obs, p.into, blocks)
            (done if b is not None and r is not None and is_inside(b, r) else pending).append(p)
        return done, pending, blocks

    def _pour_propose(self, obs: Observation, n: int, history: Sequence[Proposal],
                      constraint_context: ConstraintContext | None) -> ProposalSet:
        if self.can is None:
            raise ConfigError(f"goal {self.goal!r} names no watering can to pour with")
        if any(p.track_object == self.can for p in history):
            reply = {"phase": "finishing", "dependency_analysis": "the plant was watered", "valid_objects": [],
                     "proposals": [{"action": FINISH_ACTION, "track_object": "none", "reasoning": "watered"}]}
            return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=[self.can])
        if int(colour_mask(obs.rgb, colour_of(self.can)).sum()) < 40:
            raise PerceptionError(f"cannot see the {self.can}")
        reply = {"phase": "approaching", "dependency_analysis": "no ordering is needed", "valid_objects": [self.can],
                 "proposals": [{"action": pour_action(self.can), "track_object": self.can,
                                "reasoning": "water the plant, then put the can back upright"}]}
        return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=[])

    def _drawer_structure(self, obs: Observation, history: Sequence[Proposal]) -> TaskStructure:
        """Drawers left to open; for a search goal, the conditional search seen from ``obs`` (``drawer_plan``)."""
        return self.drawer_plan.structure(obs, history, self.cfg)

    def _drawer_propose(self, obs: Observation, n: int, history: Sequence[Proposal],
                        constraint_context: ConstraintContext | None) -> ProposalSet:
        """The next drawer to open, or (a search whose block is in view) the block into its receptacle."""
        return self.drawer_plan.propose(obs, n, history, constraint_context)

    def _receptacle_structure(self, obs: Observation) -> TaskStructure:
        done, pending, _ = self._receptacle_state(obs)
        names = {p: f"put the {p.block} into the {p.into}" for p in self.receptacle_goal}
        horizon = clamp_horizon(len(pending), self.cfg.min_horizon, self.cfg.max_horizon)
        return TaskStructure(
            subtasks=tuple(Subtask(i, names[p], p.into) for i, p in enumerate(pending)),
            completed=tuple(names[p] for p in done), pending=tuple(names[p] for p in pending),
            ordering_dependencies=(), is_coupled=False, plan_in_advance_allowed=True, horizon=horizon,
            reasoning=f"{len(done)} of {len(names)} placements are seen done",
            coupling_reason="each placement is independent of the others",
        )

    def _receptacle_propose(self, obs: Observation, n: int, history: Sequence[Proposal],
                            constraint_context: ConstraintContext | None) -> ProposalSet:
        done, pending, blocks = self._receptacle_state(obs)
        in_place = [p.block for p in done]
        if not pending:
            reply = {"phase": "finishing", "dependency_analysis": "every placement is seen done", "valid_objects": [],
                     "proposals": [{"action": FINISH_ACTION, "track_object": "none", "reasoning": "all placed"}]}
            return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=in_place)
        moves = [p for p in pending
                 if colour_of(p.block) in blocks and self.receptacles.see(obs, p.into, blocks) is not None]
        if not moves:
            raise PerceptionError(f"cannot see the block and the receptacle of any pending placement (next: "
                                  f"{pending[0].block} into the {pending[0].into}); blocks seen: {sorted(blocks)}")
        reply = {
            "phase": "approaching" if not done else "transporting", "dependency_analysis": "no ordering is needed",
            "valid_objects": [p.block for p in moves],
            "proposals": [{"action": placement_action(p.block, p.into), "track_object": p.block,
                           "reasoning": f"{len(done)} of {len(self.receptacle_goal)} placements done; "
                                        f"{p.block} into the {p.into}"} for p in moves],
        }
        return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=in_place,
                                     target_objects={p.block: p.into for p in moves})

    def _placements(self) -> list[tuple[str, str]]:
        return list(zip(self.order[1:], self.order[:-1]))

    def structure(self, obs: Observation, history: Sequence[Proposal] = ()) -> TaskStructure:
        if self.assembly is not None:
            return self.assembly.structure(obs)
        if self.receptacle_goal:
            return self._receptacle_structure(obs)
        if self.drawers:
            return self._drawer_structure(obs, history)
        if self.can:
            watered = any(p.track_object == self.can for p in history)
            todo_pour = () if watered else (f"water the plant with the {self.can}",)
            return TaskStructure(
                subtasks=tuple(Subtask(0, d, "plant pot") for d in todo_pour),
                completed=() if todo_pour else (f"water the plant with the {self.can}",), pending=todo_pour,
                ordering_dependencies=(), is_coupled=False,
                plan_in_advance_allowed=True, horizon=clamp_horizon(len(todo_pour), self.cfg.min_horizon,
                                                                    self.cfg.max_horizon),
                reasoning="one pour", coupling_reason="a single step")
        blocks = perceive_blocks(obs)
        done = stack_height(self.order, blocks)
        names = [f"put the {u} block on the {lo} block" for u, lo in self._placements()]
        pending = names[done:]
        todo = self._placements()[done:]
        deps = tuple(f"the {u} block must sit on the {lo} block before the {nxt} block goes on top of it"
                     for (u, lo), (nxt, _) in zip(todo[:-1], todo[1:]))
        missing = [c for c in self.order if c not in blocks]
        horizon = clamp_horizon(len(pending), self.cfg.min_horizon, self.cfg.max_horizon)
        return TaskStructure(
            subtasks=tuple(Subtask(i, d, _block(lo)) for i, (d, (_, lo)) in enumerate(zip(pending, todo))),
            completed=tuple(names[:done]), pending=tuple(pending), ordering_dependencies=deps,
            # The goal names the whole order, so each step has one admissible placement: looking ahead
            # cannot change what to do now, and the greedy step is the strategic plan's first action.
            is_coupled=False, plan_in_advance_allowed=not missing, horizon=horizon,
            reasoning=f"{done} of {len(names)} placements are seen done"
                      + (f"; cannot see the {', '.join(missing)} block(s)" if missing else ""),
            coupling_reason="the goal fixes the order (each block goes in place before the one on it), so no "
                            "choice now limits a later step" if deps else "at most one placement is left",
        )

    def goal_orderings(self, done: int) -> ConstraintContext:
        """``lower block before upper block`` for the tracked blocks of the pending placements."""
        movers = self.order[done + 1:]
        return ConstraintContext(tuple(
            Ordering(_block(a), _block(b), f"the {a} block goes under the {b} block")
            for a, b in zip(movers[:-1], movers[1:])))

    def propose(self, obs: Observation, n: int, history: Sequence[Proposal] = (),
                constraint_context: ConstraintContext | None = None, remaining_horizon: int = 1) -> ProposalSet:
        """``n`` variants of the placements allowed by the orderings (FINISH when the tower stands).

        ``remaining_horizon`` is checked but does not change the offline wording (the VLM's urgency
        note has no geometric counterpart here).

        Raises:
            PerceptionError: none of the pending placements has both blocks in view.
            BackendPayloadError: the carried constraints rule out every pending placement.
            PlanningError: contradictory orderings.
        """
        if isinstance(remaining_horizon, bool) or not isinstance(remaining_horizon, int) or remaining_horizon < 1:
            raise ConfigError(f"remaining_horizon must be an int >= 1, got {remaining_horizon!r}")
        if self.assembly is not None:
            return self.assembly.propose(obs, n, history, constraint_context, VARIANTS)
        if self.receptacle_goal:
            return self._receptacle_propose(obs, n, history, constraint_context)
        if self.drawers:
            return self._drawer_propose(obs, n, history, constraint_context)
        if self.can:
            return self._pour_propose(obs, n, history, constraint_context)
        blocks = perceive_blocks(obs)
        done = stack_height(self.order, blocks)
        in_place = [_block(c) for c in self.order[:done + 1]]
        if done >= len(self.order) - 1:
            reply = {"phase": "finishing", "dependency_analysis": "every placement is seen done",
                     "valid_objects": [], "proposals": [
                         {"action": FINISH_ACTION, "track_object": "none", "reasoning": "the tower stands"}]}
            return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=in_place)
        moves = [(u, lo) for u, lo in self._placements()[done:] if u in blocks and lo in blocks]
        if not moves:
            u, lo = self._placements()[done]
            raise PerceptionError(f"cannot see the blocks of any pending placement (next: {u} onto {lo}); "
                                  f"visible: {sorted(blocks)}")
        learned = self.goal_orderings(done)
        proposals = []
        for k in range(VARIANTS):  # variant-major: with several placements allowed, each gets its first variant first
            for u, lo in moves:
                proposals.append({"action": _variants(u, lo)[k], "track_object": _block(u),
                                  "reasoning": f"{done} of {len(self.order) - 1} placements done; {u} onto {lo}"})
        reply = {
            "phase": "approaching" if done == 0 else "transporting",
            "dependency_analysis": "\n".join(o.line() for o in learned.orderings) or "no ordering is left",
            "valid_objects": [_block(u) for u, _ in moves], "proposals": proposals,
        }
        return postprocess_proposals(reply, n, history=history, carried=constraint_context, done=in_place,
                                     target_objects={_block(u): _block(lo) for u, lo in moves})

    def rank(self, grid: np.ndarray, candidates: Sequence[RankCandidate]) -> list[Score]:
        """The geometric rubric on each candidate's rollout (the grid is the VLM's view; unused here).

        Raises:
            ConfigError: a candidate without its rollout or start observation.
        """
        _check_candidates(candidates)
        scenes: dict[int, dict[str, PerceivedObject]] = {}
        out = []
        for c in candidates:
            if c.rollout is None or c.start is None:
                raise ConfigError(f"candidate {c.candidate_id}: the offline ranker needs its rollout and start "
                                  "observation, got " + ("no rollout" if c.rollout is None else "no start"))
            scene = scenes.setdefault(id(c.start), perceive_blocks(c.start))
            s = self.refine(score_rollout(c.rollout, c.analysis, c.start, scene, error=c.error,
                                          receptacles=self.receptacles), c.rollout, c.analysis, c.start)
            out.append(dataclasses.replace(s, rollout_id=c.candidate_id))
        return out

    def refine(self, score: Score, rollout: Rollout, analysis: RolloutAnalysis | None, start: Observation) -> Score:
        """The rubric's score with the task's own result check where the rubric has none (an FMB socket).

        The loop scores each rollout as it arrives with the rubric (live views only) and then asks
        this. Into a receptacle a block covers in ``start`` (one wedged on a slot's rim), the rubric
        is run again against the receptacle's remembered pose (``ReceptacleMap``).
        """
        target = rollout.proposal.target_object
        if analysis is not None and target is not None and receptacle_kind(target) is not None:
            blocks = perceive_blocks(start)
            self.receptacles.see(start, target, blocks)
            if self.receptacles.remembered(target):
                return score_rollout(rollout, analysis, start, blocks, receptacles=self.receptacles)
            return score
        if self.assembly is None or analysis is None:
            return score
        return self.assembly.rescore(score, rollout.proposal, start, rollout.frames[-1], analysis.depth_metric[-1])

    def verify(self, start: Observation, current: Observation, target: StepTarget, proposal: Proposal) -> Verdict:
        """The geometric critic: the tracked object's observed position against the planned last frame.

        Raises:
            ConfigError: ``target.analysis`` is missing.
        """
        if target.analysis is None:
            raise ConfigError("the offline critic compares 3D positions and needs target.analysis, got None")
        verdict = verify_step(current, proposal, target.analysis, start)
        return verdict if self.assembly is None else self.assembly.verify(current, proposal, verdict)

    def _target_position(self, current: Observation, target: StepTarget) -> np.ndarray | None:
        if target.analysis is None:
            raise ConfigError("offline recovery needs target.analysis to locate the planned position, got None")
        last = len(target.analysis.masks) - 1
        return target.analysis.object_surface_centroid(last, current.T_world_cam, current.intrinsics)

    def recovery_mode(self, current: Observation, target: StepTarget, proposal: Proposal) -> RecoveryPlan:
        """A push when the block rests at the right height close to its target, else a re-grasp.

        The contact point is where the line from the target through the block's centre leaves the
        block's silhouette on the far side, so a finger pushing along that line moves the block toward
        the target.

        Raises:
            ConfigError: ``target.analysis`` is missing.
        """
        why = self.assembly.regrasp_reason(current, proposal) if self.assembly is not None else None
        if why is not None:
            return RecoveryPlan("grasp", proposal.action, f"the {proposal.track_object} is not in place", why)
        if proposal.track_object in self.drawers:  # a drawer only slides: pull it again by its handle
            return RecoveryPlan("grasp", proposal.action, f"the {proposal.track_object} is not as far open as "
                                "planned", "a drawer moves along its slide only; no push helps, pull it again")
        want = self._target_position(current, target)
        obj = proposal.track_object
        got = perceive_object(current, obj, colour_of(obj))
        if want is None or got is None:
            seen = "the target frame" if want is None else "the current observation"
            return RecoveryPlan("grasp", proposal.action, f"the {obj} is not visible in {seen}",
                                "without both positions no push can be aimed; plan the step again")
        err = want - got.centroid
        dxy, dz = float(np.linalg.norm(err[:2])), float(err[2])
        summary = (f"the {obj} is {dxy * 100:.1f} cm from its planned place and {abs(dz) * 100:.1f} cm "
                   f"{'below' if dz > 0 else 'above'} it")
        analysis = target.analysis
        top = (analysis.object_top_z(len(analysis.masks) - 1, current.T_world_cam, current.intrinsics)
               if analysis is not None else None)
        if top is not None and got.top_z - top > VERIFY_TOP_TOLERANCE_M:
            # tilted on a rim or jammed: a sideways push cannot level it; lift it and set it in again
            return RecoveryPlan("grasp", _relevel(proposal), summary + f"; its top stands {(got.top_z - top) * 100:.1f} "
                                "cm higher than planned", "it is tilted or jammed, not just off its place: a "
                                "sideways push cannot level it, re-grasp it and set it in again")
        if abs(dz) > NUDGE_Z_TOL_M or dxy > NUDGE_MAX_M:
            why = ("it is not at the planned height (fell or tipped)" if abs(dz) > NUDGE_Z_TOL_M
                   else f"it is more than {NUDGE_MAX_M * 100:.0f} cm away")
            return RecoveryPlan("grasp", _relevel(proposal) if abs(dz) > NUDGE_Z_TOL_M else proposal.action, summary,
                                f"{why}; a push cannot fix that, re-grasp")
        if float(np.percentile(got.points[:, 2], 2)) > NUDGE_MAX_BASE_Z_M:
            return RecoveryPlan("grasp", proposal.action, summary, "it rests on a stack of two or more, which rocks "
                                "under a push; re-grasp it and set it down again")
        T_cam_world = np.linalg.inv(current.T_world_cam)
        pts = (T_cam_world @ np.c_[np.stack([got.centroid, want]), np.ones(2)].T).T[:, :3]
        c_px, t_px = project(pts, current.intrinsics)
        d = t_px - c_px
        if float(np.linalg.norm(d)) < NUDGE_MIN_PX:
            return RecoveryPlan("grasp", proposal.action, summary,
                                f"the target is under {NUDGE_MIN_PX:g} px away in the image; no push direction")
        contact = self._contact_pixel(colour_mask(current.rgb, colour_of(obj)), c_px, d / np.linalg.norm(d))
        direction, side, entry = _image_direction(d)
        others = tuple(_block(c) for c in perceive_blocks(current) if c != colour_of(obj))
        goal = (f"the {obj} sits centred on the {proposal.target_object}" if proposal.target_object
                else f"the {obj} ends where the goal image shows it")
        location = f"the {side} side of the {obj}, where a push {direction} moves it toward its place"
        spec = PushSpec(object_name=obj, contact_location=location, push_direction=direction, goal_state=goal,
                        finger=NUDGE_FINGER, still_objects=others, entry_side=entry)
        u, v = contact
        return RecoveryPlan(
            mode="non_prehensile", action=f"Push the {obj} with the {NUDGE_FINGER} finger {direction} until {goal}.",
            discrepancy_summary=summary,
            why_this_mode=f"it rests at the planned height within {NUDGE_MAX_M * 100:.0f} cm of its place; one push "
                          "closes the gap",
            object_name=obj, contact_px=(float(u), float(v)),
            contact_definition=f"{location}, PIXEL: [{int(round(u))}, {int(round(v))}]", finger=NUDGE_FINGER,
            video_prompt=push_video_prompt(spec), title=f"push the {obj} into place",
            annotated=draw_contact_star(current.rgb, (float(u), float(v))),
        )

    @staticmethod
    def _contact_pixel(mask: np.ndarray, center: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
        """Last silhouette pixel on the ray from ``center`` against ``direction`` (the far side from the target)."""
        h, w = mask.shape
        if not mask.any():
            raise PerceptionError("the object's mask is empty in the current observation; no contact point")
        p = np.asarray(center, float)
        iu, iv = int(round(p[0])), int(round(p[1]))
        if not (0 <= iu < w and 0 <= iv < h and mask[iv, iu]):
            vs, us = np.nonzero(mask)
            p = np.array([us.mean(), vs.mean()])
        last = p.copy()
        for _ in range(int(np.hypot(h, w) / CONTACT_STEP_PX)):
            q = last - CONTACT_STEP_PX * direction
            iu, iv = int(round(q[0])), int(round(q[1]))
            if not (0 <= iu < w and 0 <= iv < h and mask[iv, iu]):
                break
            last = q
        return float(np.clip(round(last[0]), 0, w - 1)), float(np.clip(round(last[1]), 0, h - 1))

