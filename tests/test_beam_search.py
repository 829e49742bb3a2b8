"""Algorithm 1 on a toy two-part assembly whose best plan is known.

The kit has a peg that goes into a hole and a bar that lies across the base. Once the
bar is down it covers the hole, so the peg can no longer go in: only peg-then-bar
reaches the goal. The bar looks like the better first move (its rollouts are
cleaner), which is exactly what makes a greedy planner fail here.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pytest

from novaplan_core.backends.schemas import FINISH_ACTION
from novaplan_core.config import PlannerConfig
from novaplan_core.errors import ConfigError, PlanningError
from novaplan_core.planning.beam_search import (
    BeamSearchParams,
    BeamSearchResult,
    GridRanker,
    Imagined,
    SearchCandidate,
    beam_search,
)
from novaplan_core.planning.planner import RankCandidate
from novaplan_core.planning.postprocess import ConstraintContext, ProposalSet, postprocess_proposals
from novaplan_core.types import Proposal, Score

PEG, BAR = "blue peg", "red bar"
LOOKS = {BAR: 0.9, PEG: 0.7}
"""How good a successful rollout of each part looks to the ranker (the bar is the easy, greedy-looking move)."""
BLOCKED_SCORE = 0.1
"""A rollout in which nothing gets placed (blocked, or the video drops the part) fails the result check."""


@dataclass(frozen=True)
class Kit:
    placed: tuple[str, ...] = ()

    @property
    def done(self) -> bool:
        return set(self.placed) == {PEG, BAR}


def act(state: Kit, part: str) -> Kit:
    """The kit's true dynamics: the peg cannot go in once the bar covers its hole."""
    if part in state.placed or (part == PEG and BAR in state.placed):
        return state
    return Kit(state.placed + (part,))


def is_goal(state: Kit) -> bool:
    return state.done


@dataclass
class ToyVLM:
    """Proposes placements of the parts still out, the easy-looking bar first, through the real post-processing.

    With ``learns_order`` it states the ordering once, at its first call (as if its order-of-operations
    test found it), and never again: only the carried constraint context keeps it in force.
    """

    learns_order: bool = False
    calls: list[dict] = field(default_factory=list)

    def propose(self, state: Kit, n: int, history: Sequence[Proposal] = (),
                constraint_context: ConstraintContext | None = None, remaining_horizon: int = 1) -> ProposalSet:
        todo = [p for p in (BAR, PEG) if p not in state.placed]
        if self.learns_order and not self.calls:
            analysis = f"ORDER: {PEG} before {BAR} because the bar covers the peg's hole"
        else:
            analysis = f"scene: {', '.join(state.placed) or 'nothing placed'}"
        raw = [{"action": f"The robot grasps the {p} and puts it into place.", "track_object": p,
                "reasoning": "it is still out"} for p in todo] or [
            {"action": FINISH_ACTION, "track_object": "none", "reasoning": "the kit is assembled"}]
        reply = {"phase": "assembling", "dependency_analysis": analysis, "valid_objects": todo, "proposals": raw}
        out = postprocess_proposals(reply, n, history=history, carried=constraint_context)
        self.calls.append({"state": state, "history": tuple(history), "context": constraint_context,
                           "remaining": remaining_horizon, "raw_objects": [r["track_object"] for r in raw],
                           "out": out})
        return out


class ToyVideo:
    """One rollout per seed; the video model drops the part in one rollout of four."""

    def imagine(self, state: Kit, proposal: Proposal, seeds: Sequence[int]) -> list[Imagined[Kit]]:
        out = []
        for s in seeds:
            dropped = s % 4 == 3
            out.append(Imagined(state if dropped else act(state, proposal.track_object),
                                ref=f"{proposal.track_object}@{s}", seed=s))
        return out


def judge(c: SearchCandidate[Kit]) -> Score:
    """What a ranker sees in the rollout: the part placed (and how cleanly), or nothing happening."""
    if c.rollout.end_state == c.start_state:
        return Score(c.candidate_id, BLOCKED_SCORE, False, "physics: nothing was placed", "physics")
    score = LOOKS[c.proposal.track_object] - 0.01 * (c.rollout.seed % 3)
    return Score(c.candidate_id, score, True, f"{c.proposal.track_object} placed")


@dataclass
class ToyRanker:
    calls: list[list[int]] = field(default_factory=list)

    def rank_batch(self, candidates: Sequence[SearchCandidate[Kit]]) -> list[Score]:
        self.calls.append([c.candidate_id for c in candidates])
        return [judge(c) for c in candidates]


CFG = PlannerConfig()


def _execute(plan: Sequence[Proposal], state: Kit = Kit()) -> Kit:
    for p in plan:
        state = act(state, p.track_object)
    return state


def _greedy_episode(params: BeamSearchParams, max_steps: int = 4) -> Kit:
    """h = 1: plan one step, execute it in the real kit, observe, repeat."""
    state = Kit()
    for _ in range(max_steps):
        result = beam_search(state, ToyVLM(), ToyVideo(), ToyRanker(), params, terminal=is_goal)
        if result.finished and not result.plan:
            break
        state = act(state, result.plan[0].track_object)
    return state


@pytest.mark.parametrize("params", [BeamSearchParams.greedy(CFG), BeamSearchParams(1, 2, 4, 1)],
                         ids=["greedy-one-proposal", "greedy-best-of-two"])
def test_greedy_takes_the_bar_first_and_never_finishes(params):
    final = _greedy_episode(params)
    assert final.placed == (BAR,) and not final.done


def test_strategic_search_finds_the_only_working_order():
    ranker = ToyRanker()
    params = BeamSearchParams.strategic(CFG, horizon=2)
    assert (params.beam_width, params.actions_per_beam, params.rollouts_per_action) == (2, 2, 4)
    result = beam_search(Kit(), ToyVLM(), ToyVideo(), ranker, params, terminal=is_goal)
    assert [p.track_object for p in result.plan] == [PEG, BAR]
    assert result.finished and _execute(result.plan).done
    assert result.score == pytest.approx(max(LOOKS[BAR] - 0.01 * k for k in range(3)))
    # one batched ranking per depth, over every candidate of that depth (N_c beams x A actions x K rollouts)
    assert result.rank_calls == len(ranker.calls) == 2
    assert ranker.calls == [list(range(1 * 2 * 4)), list(range(2 * 2 * 4))]
    assert [s.candidate_id for s in result.steps] == [result.steps[0].candidate_id, result.steps[1].candidate_id]
    assert all(s.rollout_ref.startswith(p.track_object) for s, p in zip(result.steps, result.plan))


def test_paper_literal_top_b_lets_one_action_fill_every_beam():
    """Without keeping histories distinct, the bar's rollouts take both places and the search is greedy."""
    result = beam_search(Kit(), ToyVLM(), ToyVideo(), ToyRanker(), BeamSearchParams.strategic(CFG, 2),
                         terminal=is_goal, distinct_histories=False)
    assert result.plan[0].track_object == BAR and not _execute(result.plan).done


def test_tree_records_every_candidate_and_the_best_path():
    result = beam_search(Kit(), ToyVLM(), ToyVideo(), ToyRanker(), BeamSearchParams.strategic(CFG, 2),
                         terminal=is_goal)
    nodes = {n.node_id: n for n in result.nodes}
    assert len(nodes) == 1 + 8 + 16 and [n.node_id for n in result.nodes] == list(range(25))
    assert nodes[0].status == "root" and nodes[0].parent_id is None
    for n in result.nodes[1:]:
        assert nodes[n.parent_id].depth == n.depth - 1
        assert n.status in ("kept", "pruned") and (n.parent_id == 0) == (n.depth == 1)
        assert nodes[n.parent_id].status in ("root", "kept")  # only kept beams are expanded
    for depth in (1, 2):
        assert sum(n.status == "kept" for n in result.nodes if n.depth == depth) == 2
    best = [n for n in result.nodes if n.best]
    assert [n.action for n in best[1:]] == [p.action for p in result.plan] and best[-1].node_id == result.best_node_id
    assert best[-1].terminal and best[-1].rollout_ref == result.steps[-1].rollout_ref
    json.dumps(result.tree_json())


def test_ordering_rule_after_learning_every_proposal_starts_with_the_peg():
    vlm = ToyVLM(learns_order=True)
    result = beam_search(Kit(), vlm, ToyVideo(), ToyRanker(), BeamSearchParams.strategic(CFG, 2), terminal=is_goal)
    first = vlm.calls[0]
    assert first["raw_objects"] == [BAR, PEG]  # the model itself still offered the bar first ...
    assert [p.track_object for p in first["out"].proposals] == [PEG, PEG]  # ... the learned rule removed it
    for call in vlm.calls:
        peg_done = any(p.track_object == PEG for p in call["history"])
        objects = {p.track_object for p in call["out"].proposals}
        assert objects == ({BAR} if peg_done else {PEG})
        if call is not first:  # the model never restated the rule; the carried context holds it
            assert call["context"] is not None and [o.first for o in call["context"].orderings] == [PEG]
    assert [p.track_object for p in result.plan] == [PEG, BAR]


def test_naive_model_without_the_rule_offers_the_blocking_order():
    vlm = ToyVLM()
    beam_search(Kit(), vlm, ToyVideo(), ToyRanker(), BeamSearchParams.strategic(CFG, 1), terminal=is_goal)
    assert [p.track_object for p in vlm.calls[0]["out"].proposals] == [BAR, PEG]


def test_beams_keep_their_own_history_and_context():
    vlm = ToyVLM()
    H = 3
    result = beam_search(Kit(), vlm, ToyVideo(), ToyRanker(), BeamSearchParams.strategic(CFG, H))
    produced = {call["history"]: call["out"] for call in vlm.calls}
    assert len(produced) == len(vlm.calls)  # one call per distinct beam history: beams never share a call
    for call in vlm.calls:
        history = call["history"]
        assert call["remaining"] == H - len(history)
        assert call["state"] == _imagined_state(history)
        if history:
            parent_out = produced[history[:-1]]
            assert call["context"] == parent_out.constraint  # the context of the proposal set it came from
            assert history[-1] in parent_out.proposals
        else:
            assert call["context"] is None
    depth3 = [c for c in vlm.calls if len(c["history"]) == 2]
    assert len({c["context"].notes for c in depth3}) == len(depth3) == 2  # each beam carries its own notes
    # with no terminal test, the assembled beam ends on FINISH at depth 3 and still wins
    assert [p.track_object for p in result.plan] == [PEG, BAR] and result.finished
    finish = [n for n in result.nodes if n.action == FINISH_ACTION]
    assert finish and all(n.terminal for n in finish) and result.nodes[result.best_node_id].action == FINISH_ACTION
    assert result.rank_calls == 3 and result.depth_reached == 3


def _imagined_state(history: Sequence[Proposal]) -> Kit:
    """The state a beam with this history was imagined into (the kept rollouts placed their part or were blocked)."""
    return _execute(history)


def test_search_stops_when_every_beam_is_complete():
    ranker = ToyRanker()
    result = beam_search(Kit(), ToyVLM(), ToyVideo(), ranker, BeamSearchParams.strategic(CFG, 5), terminal=is_goal)
    assert [p.track_object for p in result.plan] == [PEG, BAR]
    # depth 3 expands only the beam that is still incomplete; depth 4 expands it again, and so on
    assert result.rank_calls == len(ranker.calls) and all(len(c) == 8 for c in ranker.calls[2:])
    done = beam_search(Kit((PEG, BAR)), ToyVLM(), ToyVideo(), ranker, BeamSearchParams.strategic(CFG, 2),
                       terminal=is_goal)
    assert done.plan == () and done.finished and done.rank_calls == 0 and done.depth_reached == 0


class _FakePlanner:
    """Planner stand-in for GridRanker: ranks with the toy judge, records each grid and its ids."""

    name = "fake"
    goal = "assemble the kit"

    def __init__(self):
        self.calls: list[tuple[tuple[int, ...], list[int]]] = []
        self.by_id: dict[int, SearchCandidate[Kit]] = {}

    def rank(self, grid: np.ndarray, candidates: Sequence[RankCandidate]) -> list[Score]:
        self.calls.append((grid.shape, [c.candidate_id for c in candidates]))
        return [judge(self.by_id[c.candidate_id]) for c in candidates]


def test_grid_ranker_makes_one_grid_and_one_rank_call_per_depth() -> None:
    planner = _FakePlanner()

    def tile(c: SearchCandidate[Kit]) -> tuple[np.ndarray, np.ndarray, RankCandidate]:
        planner.by_id[c.candidate_id] = c
        flow = np.full((24, 32, 3), 40 * len(c.start_state.placed), np.uint8)
        last = np.full((24, 32, 3), 40 * len(c.rollout.end_state.placed), np.uint8)
        return flow, last, RankCandidate(99, c.proposal)  # a wrong id: the ranker relabels it with the grid id

    ranker: GridRanker[Kit] = GridRanker(planner, tile, columns=4)
    result = beam_search(Kit(), ToyVLM(), ToyVideo(), ranker, BeamSearchParams.strategic(CFG, 2), terminal=is_goal)
    assert [p.track_object for p in result.plan] == [PEG, BAR]
    assert [ids for _, ids in planner.calls] == [list(range(8)), list(range(16))]
    (h1, w1, _), (h2, w2, _) = (shape for shape, _ in planner.calls)
    assert w1 == w2 and h2 > h1  # 4 columns; 2 rows of tiles, then 4
    assert ranker.last_grid is not None and ranker.last_grid.shape[:2] == (h2, w2)


class _CountingVLM(ToyVLM):
    def propose(self, state, n, history=(), constraint_context=None, remaining_horizon=1):
        out = super().propose(state, n, history, constraint_context, remaining_horizon)
        return ProposalSet(out.proposals[:1], out.phase, out.dependency_analysis, out.valid_objects, out.constraint)


class _ShortVideo(ToyVideo):
    def imagine(self, state, proposal, seeds):
        return super().imagine(state, proposal, seeds)[:-1]


class _BadRanker(ToyRanker):
    def rank_batch(self, candidates):
        scores = super().rank_batch(candidates)
        return [*scores, Score(len(scores), 0.5, True, "a tile that does not exist")]


def test_protocol_violations_raise_planning_errors():
    params = BeamSearchParams.strategic(CFG, 1)
    with pytest.raises(PlanningError, match="returned 1 proposals at depth 1; expected A=2"):
        beam_search(Kit(), _CountingVLM(), ToyVideo(), ToyRanker(), params)
    with pytest.raises(PlanningError, match="returned 3 rollouts .* expected K=4"):
        beam_search(Kit(), ToyVLM(), _ShortVideo(), ToyRanker(), params)
    with pytest.raises(PlanningError, match="scored candidate 8; this depth has ids 0..7"):
        beam_search(Kit(), ToyVLM(), ToyVideo(), _BadRanker(), params)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"beam_width": 0}, "beam_width must be an int >= 1, got 0"),
    ({"horizon": 1.5}, "horizon must be an int >= 1"),
    ({"rollouts_per_action": True}, "rollouts_per_action must be an int >= 1"),
    ({"beam_width": 100, "actions_per_beam": 10, "rollouts_per_action": 10}, "must stay below"),
])
def test_bad_parameters_are_rejected(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        BeamSearchParams(**kwargs)


def test_result_type_is_generic_over_the_state():
    result: BeamSearchResult[Kit] = beam_search(Kit(), ToyVLM(), ToyVideo(), ToyRanker(),
                                                BeamSearchParams.strategic(CFG, 2), terminal=is_goal)
    assert isinstance(result.final_state, Kit) and result.final_state.done
