"""Strategic mode: the tree search of the paper's Algorithm 1, over small protocols.

Each beam holds a state (the frame the next step starts from), its action
history, its per-step records (action, tracked object, candidate id, constraint
context) and a score. At each depth every live beam asks the proposer for A
actions (with its own history, the remaining horizon and its own latest
constraint context), the imaginer makes K rollouts of each, and all the depth's
candidates are scored in ONE batched ranking call. Every candidate becomes a
child beam scored by its rollout; the best N_c are kept. After H depths the
best beam's history is the plan.

Deliberate details, beyond the pseudo-code:

* A beam whose proposer answers FINISH, or whose state passes the optional
  ``terminal`` test, is complete: it is not expanded again but keeps competing
  for the N_c places with its score.
* With ``distinct_histories`` (default) beams with the same action history are
  one plan, and only the best-scored of them is kept; otherwise the K rollouts
  of one strong action can take every place and the search degenerates to
  greedy.
* Ties are broken by the mean score along the beam's path, then by candidate
  order (the proposer's preference), so the search is deterministic.

The protocols are generic in the state type: a toy symbolic world in tests, the
live or imagined ``Observation`` with a video model for the real planner
(``Planner`` satisfies ``SearchProposer`` for ``Observation`` states and
``GridRanker`` turns ``Planner.rank`` into a batched ranker).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from novaplan_core.backends.schemas import is_finish
from novaplan_core.config import PlannerConfig
from novaplan_core.errors import ConfigError, PlanningError
from novaplan_core.planning.images import grid_image
from novaplan_core.planning.planner import RankCandidate
from novaplan_core.planning.postprocess import UNRANKED_SCORE, ConstraintContext, ProposalSet, object_key
from novaplan_core.types import Proposal, Score

S = TypeVar("S")
S_in = TypeVar("S_in", contravariant=True)
SEED_STRIDE = 10_000
"""Rollout seeds of depth t are ``seed + t * SEED_STRIDE + candidate id``; a depth may hold fewer candidates."""


@dataclass(frozen=True)
class Imagined(Generic[S]):
    """One imagined rollout of an action: the state it ends in and a reference to it."""

    end_state: S
    """The state the next step would start from (Algorithm 1's LastFrame)."""
    ref: Any = None
    """Whatever identifies the rollout for the UI and the executor (a Rollout, a path, an id)."""
    seed: int = 0


@dataclass(frozen=True)
class SearchCandidate(Generic[S]):
    """One rollout candidate of a depth, as the batched ranker sees it."""

    candidate_id: int
    """Zero-based id over all of this depth's candidates (the grid label)."""
    depth: int
    parent_node: int
    start_state: S
    proposal: Proposal
    rollout: Imagined[S]
    history: tuple[Proposal, ...]
    """The parent beam's actions before this one."""
    context: ConstraintContext
    """The constraint context of the proposal set this action came from (carried to the child)."""


class SearchProposer(Protocol[S_in]):
    """Proposes exactly n actions from a state (a ``Planner`` is one for ``Observation`` states)."""

    def propose(self, state: S_in, n: int, history: Sequence[Proposal] = (),
                constraint_context: ConstraintContext | None = None, remaining_horizon: int = 1) -> ProposalSet: ...


class SearchImaginer(Protocol[S]):
    """Imagines one rollout of ``proposal`` from ``state`` per seed."""

    def imagine(self, state: S, proposal: Proposal, seeds: Sequence[int]) -> Sequence[Imagined[S]]: ...


class BatchRanker(Protocol[S]):
    """Scores all of a depth's candidates in one call; ``Score.rollout_id`` is the candidate id."""

    def rank_batch(self, candidates: Sequence[SearchCandidate[S]]) -> Sequence[Score]: ...


@dataclass(frozen=True)
class StepRecord:
    """Algorithm 1's per-step metadata entry of a beam."""

    action: str
    track_object: str
    candidate_id: int
    context: ConstraintContext
    rollout_ref: Any
    score: float
    node_id: int


@dataclass(frozen=True)
class BeamNode:
    """One node of the search tree, for a UI to draw."""

    node_id: int
    parent_id: int | None
    depth: int
    action: str | None
    """None for the root."""
    track_object: str | None
    candidate_id: int | None
    """Grid id at its depth; None for the root and FINISH nodes."""
    score: float
    reason: str
    rollout_ref: Any
    status: str
    """``root``, ``kept`` (among the N_c beams after its depth) or ``pruned``."""
    terminal: bool = False
    """The beam is complete here (FINISH or a terminal state)."""
    best: bool = False
    """On the path of the returned plan."""

    def to_json(self) -> dict:
        """Plain-JSON view (the rollout reference as text unless it already is JSON-native)."""
        ref = self.rollout_ref if isinstance(self.rollout_ref, str | int | float | type(None)) else repr(self.rollout_ref)
        return {"id": self.node_id, "parent": self.parent_id, "depth": self.depth, "action": self.action,
                "track_object": self.track_object, "candidate_id": self.candidate_id, "score": self.score,
                "reason": self.reason, "rollout_ref": ref, "status": self.status, "terminal": self.terminal,
                "best": self.best}


def _positive_int(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be an int >= 1, got {value!r}")


@dataclass(frozen=True)
class BeamSearchParams:
    """Sizes of one search; ``from_config`` takes the paper's values from ``PlannerConfig``."""

    beam_width: int = 2
    """N_c: beams kept after each depth."""
    actions_per_beam: int = 2
    """A: actions proposed per beam per depth."""
    rollouts_per_action: int = 4
    """K: rollouts imagined per action."""
    horizon: int = 1
    """H: depths searched (the planning horizon h)."""
    seed: int = 0
    """Base of the rollout seeds (see ``SEED_STRIDE``)."""

    def __post_init__(self) -> None:
        for name in ("beam_width", "actions_per_beam", "rollouts_per_action", "horizon"):
            _positive_int(name, getattr(self, name))
        per_depth = self.beam_width * self.actions_per_beam * self.rollouts_per_action
        if per_depth >= SEED_STRIDE:
            raise ConfigError(f"{per_depth} candidates per depth (N_c * A * K) must stay below {SEED_STRIDE}")

    @classmethod
    def strategic(cls, cfg: PlannerConfig, horizon: int, seed: int = 0) -> BeamSearchParams:
        """Strategic mode: N_c beams, A actions each, L rollouts per action, ``horizon`` depths."""
        return cls(cfg.num_candidates, cfg.actions_per_beam, cfg.rollouts_per_proposal, horizon, seed)

    @classmethod
    def greedy(cls, cfg: PlannerConfig, seed: int = 0) -> BeamSearchParams:
        """Greedy mode (h = 1): one proposal, L rollouts of it, one depth."""
        return cls(1, 1, cfg.rollouts_per_proposal, 1, seed)


@dataclass(frozen=True)
class BeamSearchResult(Generic[S]):
    """The best full plan and the whole search tree."""

    plan: tuple[Proposal, ...]
    """The best beam's actions, first to last (FINISH excluded)."""
    steps: tuple[StepRecord, ...]
    """Their records: candidate ids, rollout references, scores, contexts."""
    score: float
    """The best beam's score (its last rollout's)."""
    final_state: S
    finished: bool
    """The best beam ended complete (FINISH or a terminal state)."""
    nodes: tuple[BeamNode, ...]
    best_node_id: int
    rank_calls: int
    depth_reached: int

    def tree_json(self) -> list[dict]:
        """Every node as plain JSON (for the event log and the console)."""
        return [n.to_json() for n in self.nodes]


@dataclass(frozen=True)
class _Beam(Generic[S]):
    state: S
    history: tuple[Proposal, ...]
    steps: tuple[StepRecord, ...]
    score: float
    node_id: int
    order: int
    """Position among its depth's candidates (tie-break: the proposer's preference)."""
    done: bool = False

    @property
    def context(self) -> ConstraintContext | None:
        """Algorithm 1's GetContext: the most recent step's constraint context."""
        return self.steps[-1].context if self.steps else None

    def key(self) -> tuple[float, float, int]:
        mean = float(np.mean([s.score for s in self.steps])) if self.steps else 0.0
        return (self.score, mean, -self.order)


def _history_key(history: Sequence[Proposal]) -> tuple[tuple[str, str], ...]:
    return tuple((p.action.strip().lower(), object_key(p.track_object)) for p in history)


def _top(pool: list[_Beam], width: int, distinct: bool) -> list[_Beam]:
    out: list[_Beam] = []
    seen: set[tuple] = set()
    for b in sorted(pool, key=lambda b: b.key(), reverse=True):
        hk = _history_key(b.history)
        if distinct and hk in seen:
            continue
        seen.add(hk)
        out.append(b)
        if len(out) == width:
            break
    return out


def _scores_by_id(scores: Sequence[Score], n: int) -> dict[int, Score]:
    by_id: dict[int, Score] = {}
    for s in scores:
        if not 0 <= s.rollout_id < n:
            raise PlanningError(f"the ranker scored candidate {s.rollout_id}; this depth has ids 0..{n - 1}")
        if s.rollout_id in by_id:
            raise PlanningError(f"the ranker scored candidate {s.rollout_id} twice")
        by_id[s.rollout_id] = s
    return by_id


def beam_search(
    start: S, proposer: SearchProposer[S], imaginer: SearchImaginer[S], ranker: BatchRanker[S],
    params: BeamSearchParams, *, terminal: Callable[[S], bool] | None = None, distinct_histories: bool = True,
) -> BeamSearchResult[S]:
    """Algorithm 1: the best plan of up to ``params.horizon`` actions from ``start``.

    Args:
        start: the state the plan starts from (I_0).
        proposer: exactly A actions per call (``ProposalSet``; all FINISH means the beam is complete).
        imaginer: one ``Imagined`` per seed.
        ranker: one call per depth with every candidate of that depth.
        params: N_c, A, K, H and the seed base.
        terminal: optional test of a goal state (a beam reaching one is complete).
        distinct_histories: keep only the best beam of each action history (module docstring).

    Raises:
        PlanningError: a proposer returned other than A proposals, an imaginer other than K
            rollouts, or a ranker scored ids that are not candidates.
    """
    A, K, H = params.actions_per_beam, params.rollouts_per_action, params.horizon
    nodes: list[BeamNode] = [BeamNode(0, None, 0, None, None, None, 0.0, "start", None, "root")]
    root_done = bool(terminal is not None and terminal(start))
    beams: list[_Beam[S]] = [_Beam(start, (), (), 0.0, 0, 0, root_done)]
    rank_calls, depth = 0, 0
    for t in range(1, H + 1):
        live = [b for b in beams if not b.done]
        if not live:
            break
        depth = t
        cands: list[SearchCandidate[S]] = []
        parents: list[_Beam[S]] = []
        finished: list[tuple[_Beam[S], str]] = []
        for b in live:
            pset = proposer.propose(b.state, A, b.history, b.context, H - t + 1)
            if len(pset.proposals) != A:
                raise PlanningError(f"the proposer returned {len(pset.proposals)} proposals at depth {t}; expected A={A}")
            if pset.finished:
                finished.append((b, pset.proposals[0].action))
                continue
            for p in pset.proposals:
                if is_finish(p.action):
                    continue
                seeds = [params.seed + t * SEED_STRIDE + len(cands) + k for k in range(K)]
                rollouts = list(imaginer.imagine(b.state, p, seeds))
                if len(rollouts) != K:
                    raise PlanningError(f"the imaginer returned {len(rollouts)} rollouts of {p.action!r} at depth {t}; "
                                        f"expected K={K}")
                for im in rollouts:
                    cands.append(SearchCandidate(len(cands), t, b.node_id, b.state, p, im, b.history,
                                                 pset.constraint))
                    parents.append(b)
        by_id: dict[int, Score] = {}
        if cands:
            by_id = _scores_by_id(ranker.rank_batch(cands), len(cands))
            rank_calls += 1
        pool: list[_Beam[S]] = [b for b in beams if b.done]
        pending: dict[int, BeamNode] = {}
        for c, parent in zip(cands, parents):
            s = by_id.get(c.candidate_id) or Score(c.candidate_id, UNRANKED_SCORE, False, "not ranked")
            nid = len(nodes) + len(pending)
            is_terminal = bool(terminal is not None and terminal(c.rollout.end_state))
            pending[nid] = BeamNode(nid, parent.node_id, t, c.proposal.action, c.proposal.track_object,
                                    c.candidate_id, float(s.score), s.reason, c.rollout.ref, "pending", is_terminal)
            record = StepRecord(c.proposal.action, c.proposal.track_object, c.candidate_id, c.context,
                                c.rollout.ref, float(s.score), nid)
            pool.append(_Beam(c.rollout.end_state, parent.history + (c.proposal,), parent.steps + (record,),
                              float(s.score), nid, c.candidate_id, is_terminal))
        for b, action in finished:
            nid = len(nodes) + len(pending)
            pending[nid] = BeamNode(nid, b.node_id, t, action, None, None, b.score,
                                    "the planner says the goal is reached", None, "pending", terminal=True)
            pool.append(_Beam(b.state, b.history, b.steps, b.score, nid, len(cands) + len(pending), True))
        beams = _top(pool, params.beam_width, distinct_histories)
        kept = {b.node_id for b in beams}
        for nid in sorted(pending):
            nodes.append(_with(pending[nid], status="kept" if nid in kept else "pruned"))
    best = max(beams, key=lambda b: (*b.key()[:2], b.done, b.key()[2]))  # a complete plan wins a tie
    on_path: set[int] = set()
    walk: int | None = best.node_id
    while walk is not None:
        on_path.add(walk)
        walk = nodes[walk].parent_id
    nodes = [_with(n, best=n.node_id in on_path) for n in nodes]
    return BeamSearchResult(plan=best.history, steps=best.steps, score=best.score, final_state=best.state,
                            finished=best.done, nodes=tuple(nodes), best_node_id=best.node_id,
                            rank_calls=rank_calls, depth_reached=depth)


def _with(node: BeamNode, **changes: Any) -> BeamNode:
    return dataclasses.replace(node, **changes)


class RanksGrid(Protocol):
    """What ``GridRanker`` needs of a planner: ``Planner.rank``."""

    def rank(self, grid: np.ndarray, candidates: Sequence[RankCandidate]) -> list[Score]: ...


class GridRanker(Generic[S]):
    """``BatchRanker`` over a ``Planner``: every candidate of a depth in one grid image, one ``rank`` call.

    Args:
        planner: any ``Planner`` (VLM or offline), or anything else with its ``rank``.
        tile: per candidate, (flow image, last frame, ``RankCandidate``); the tile images are
            (H, W, 3) uint8 and the ``RankCandidate`` carries what an offline ranker reads.
        columns: tiles per grid row.
    """

    def __init__(self, planner: RanksGrid,
                 tile: Callable[[SearchCandidate[S]], tuple[np.ndarray, np.ndarray, RankCandidate]], *,
                 columns: int = 4):
        _positive_int("columns", columns)
        self.planner = planner
        self.tile = tile
        self.columns = columns
        self.last_grid: np.ndarray | None = None
        """The most recent grid image (for the log and the console)."""

    def rank_batch(self, candidates: Sequence[SearchCandidate[S]]) -> Sequence[Score]:
        tiles = [self.tile(c) for c in candidates]
        # the grid label is the candidate id, whatever id the tile function gave its RankCandidate
        rcs = [rc if rc.candidate_id == c.candidate_id else dataclasses.replace(rc, candidate_id=c.candidate_id)
               for (_, _, rc), c in zip(tiles, candidates)]
        grid = grid_image([f for f, _, _ in tiles], [last for _, last, _ in tiles], [c.candidate_id for c in candidates],
                          columns=self.columns)
        self.last_grid = grid
        return self.planner.rank(grid, rcs)

