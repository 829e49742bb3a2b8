"""Loop stage: imagine the candidates of a step, score them, publish the grid and let the supervisor choose."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from novaplan_core.errors import (
    ConfigError,
    EpisodeAborted,
    NovaPlanError,
)
from novaplan_core.perception.rollout_analysis import RolloutAnalysis, analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning import decisions
from novaplan_core.planning.images import grid_image
from novaplan_core.planning.loop_base import MAX_REGENERATIONS, LoopBase
from novaplan_core.planning.planner import RankCandidate
from novaplan_core.planning.rollout_pool import generate_rollouts, resolve_max_workers
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.supervisor import Decision, DecisionRequest
from novaplan_core.types import Observation, Proposal, Rollout, Score


@dataclass
class _Candidates:
    rollouts: list[Rollout]
    analyses: list[RolloutAnalysis | None]
    scores: list[Score]


def _check_more(decision: Decision) -> None:
    """``more`` carries ``data["count"]``: 1..MAX_MORE_ROLLOUTS new candidates (default L)."""
    if decision.action != "more" or "count" not in decision.data:
        return
    n = decision.data["count"]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= decisions.MAX_MORE_ROLLOUTS:
        raise ConfigError(f"count={n!r} must be an int in 1..{decisions.MAX_MORE_ROLLOUTS}")



class CandidateStage(LoopBase):
    """``_imagine`` / ``_publish_candidates`` / ``_choose`` / ``_rescore`` of ``EpisodeRunner``."""

    def _refined(self, score: Score, rollout: Rollout, analysis: RolloutAnalysis | None, obs: Observation) -> Score:
        """The planner's task-specific refinement of a rubric score (``Planner.refine``)."""
        return self.planner.refine(score, rollout, analysis, obs)

    def _imagine(self, step: int, obs: Observation, proposal: Proposal, first_seed: int, count: int | None = None,
                 first_id: int = 0) -> _Candidates:
        """Generate ``count`` (default L) candidates (``rollout_pool``: several at once if allowed), scoring
        each as it arrives; their grid IDs start at ``first_id``."""
        L = count or (self.cfg.planner.execution_rollouts if self._planned else self.cfg.planner.rollouts_per_proposal)
        self._check_stop()
        state = self.world.copy_data()
        blocks = perceive_blocks(obs)
        workers = resolve_max_workers(self.cfg.planner.max_concurrent_rollouts, self.imaginer, L)
        self.progress(f"step {step}: generating {L} rollouts, {workers} at a time")
        analyses: list[RolloutAnalysis | None] = [None] * L
        scores: list[Score | None] = [None] * L
        score_s = 0.0

        def score(i: int, r: Rollout) -> None:  # runs on this thread, in finishing order
            nonlocal score_s
            if first_id:
                r = dataclasses.replace(r, rollout_id=first_id + i)
            self._emit("rollout_generated", step, None, index=i, total=L)
            t = time.perf_counter()
            err = None
            try:
                analyses[i] = analyze_rollout(r, obs, self.cfg, segmenter=self.segmenter)
            except NovaPlanError as exc:
                err = str(exc)
            scores[i] = self._refined(score_rollout(r, analyses[i], obs, blocks, error=err), r, analyses[i], obs)
            score_s += time.perf_counter() - t

        batch = generate_rollouts(
            self.imaginer, obs, state, proposal, [first_seed + i for i in range(L)],
            num_frames=self.cfg.planner.num_frames, fps=self.cfg.planner.fps, max_workers=workers,
            stop_event=self.stop_event, on_rollout=score,
            on_progress=lambda p: self._emit("rollout_progress", step, None, progress=p),
        )
        self._stage_s["generate_s"] += batch.generate_s  # wall time with at least one rollout generating
        self._stage_s["score_s"] += score_s
        rollouts = [dataclasses.replace(r, rollout_id=first_id + i) for i, r in enumerate(batch.rollouts)]
        return _Candidates(rollouts, analyses, [s for s in scores if s is not None])

    def _publish_candidates(self, step: int, obs: Observation, cands: _Candidates, proposal: Proposal,
                            rank: bool = True) -> np.ndarray:
        flows = [a.flow_image if a is not None else r.frames[0] for r, a in zip(cands.rollouts, cands.analyses)]
        ids = [r.rollout_id for r in cands.rollouts]
        grid = grid_image(flows, [r.frames[-1] for r in cands.rollouts], ids)
        geometric = None
        if rank and self.planner.ranks_candidates:  # the VLM ranks from the grid image
            geometric = [s.__dict__ for s in cands.scores]
            cands.scores = self.planner.rank(grid, [
                RankCandidate(r.rollout_id, proposal, r, a, obs) for r, a in zip(cands.rollouts, cands.analyses)])
        shown = grid_image(flows, [r.frames[-1] for r in cands.rollouts], ids,
                           captions=[f"score {s.score:.2f}" for s in cands.scores])
        self.log.write_image(step, "grid.png", grid)
        self.log.write_image(step, "grid_scored.png", shown)
        sd = self.log.step_dir(step)
        self.log.write_json(sd / "sidecar_truth.json", [r.sidecar for r in cands.rollouts])
        scores = [s.__dict__ for s in cands.scores]
        self._emit("rollouts_scored", step, {"scores": scores, "proposal": proposal.record(),
                                             "ranked_by": self.planner.name,
                                             "geometric_scores": geometric},
                   grid_image=shown, flow_images=flows, scores=cands.scores, proposal=proposal)
        return grid

    def _choose(
        self, step: int, obs: Observation, proposal: Proposal, rejected: set[int], cands: _Candidates | None,
    ) -> tuple[Rollout, _Candidates]:
        """Ask for a rollout; ``rejected`` holds seeds whose motion was refused (not offered by default)."""
        base_seed = self.seed * 100_000 + step * 1_000
        first_seed = base_seed if cands is None else cands.rollouts[0].seed
        L = self.cfg.planner.rollouts_per_proposal
        while True:
            if cands is None:
                cands = self._imagine(step, obs, proposal, first_seed)
                self._publish_candidates(step, obs, cands, proposal)
            open_scores = [s for s, r in zip(cands.scores, cands.rollouts) if r.seed not in rejected]
            best = max(open_scores, key=lambda s: s.score) if open_scores else None
            req = DecisionRequest(
                kind="choose_rollout", step=step,
                summary=f"step {step}: choose a rollout for '{proposal.action}'"
                        + (f" (top: ID {best.rollout_id}, score {best.score:.2f})" if best else ""),
                default=Decision("approve", rollout_id=best.rollout_id, note="auto: top score")
                if best is not None and best.success else Decision("regenerate", note="auto: no candidate passed"),
                payload={
                    "rollout_ids": [r.rollout_id for r in cands.rollouts],
                    "scores": [{"rollout_id": s.rollout_id, "score": s.score, "success": s.success,
                                "reason": s.reason} for s in cands.scores],
                    "rejected_ids": [r.rollout_id for r in cands.rollouts if r.seed in rejected],
                    "action": proposal.action, "max_more": decisions.MAX_MORE_ROLLOUTS,
                },
                check=_check_more,
            )
            decision = self._decide(req)
            if decision.action == "rescore":
                k = next(i for i, r in enumerate(cands.rollouts) if r.rollout_id == decision.rollout_id)
                self._rescore(step, obs, cands, k, proposal)
                continue
            if decision.action == "more":
                n = int(decision.data.get("count", L))
                extra = self._imagine(step, obs, proposal, first_seed + 50_000 + len(cands.rollouts), count=n,
                                      first_id=len(cands.rollouts))
                cands = _Candidates(cands.rollouts + extra.rollouts, cands.analyses + extra.analyses,
                                    cands.scores + extra.scores)
                self._publish_candidates(step, obs, cands, proposal)
                continue
            if decision.action == "regenerate":
                first_seed += L
                cands = None
                if first_seed - base_seed > MAX_REGENERATIONS * L:
                    raise EpisodeAborted(f"step {step}: no acceptable rollout after {MAX_REGENERATIONS} regenerations")
                continue
            rid = decision.rollout_id if decision.action == "pick" else (best.rollout_id if best else None)
            chosen = next(r for r in cands.rollouts if r.rollout_id == rid)
            return chosen, cands

    def _rescore(self, step: int, obs: Observation, cands: _Candidates, k: int, proposal: Proposal) -> None:
        """Score candidate ``k`` again (tracking and the rubric, or the VLM on the grid) and publish the grid."""
        r = cands.rollouts[k]
        err = None
        try:
            cands.analyses[k] = analyze_rollout(r, obs, self.cfg, segmenter=self.segmenter)
        except NovaPlanError as exc:
            err = str(exc)
        if self.planner.ranks_candidates:
            a = cands.analyses[k]
            tile = grid_image([a.flow_image if a is not None else r.frames[0]], [r.frames[-1]], [r.rollout_id])
            new = self.planner.rank(tile, [RankCandidate(0, proposal, r, a, obs, error=err)])[0]
        else:
            new = self._refined(score_rollout(r, cands.analyses[k], obs, perceive_blocks(obs), error=err), r,
                                cands.analyses[k], obs)
        old = cands.scores[k]
        cands.scores[k] = dataclasses.replace(new, rollout_id=r.rollout_id)
        self.log.event("rescored", step, rollout_id=r.rollout_id, before=old.__dict__, after=cands.scores[k].__dict__)
        self._publish_candidates(step, obs, cands, proposal, rank=False)

