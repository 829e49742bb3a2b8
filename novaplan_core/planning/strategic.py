"""Strategic mode in the loop: Algorithm 1's beam search over imagined observations.

The search state is an observation (the live one at the root, an imagined one below it) plus,
for the simulated video model, the scene state its last frame shows, so the next depth can be
imagined from it. An imagined observation is the rollout's last frame with its calibrated metric
depth: what the planner and the offline ranker perceive is exactly what the video shows. The
search returns the best full plan; the loop then executes its actions one by one, each from fresh
rollouts of the live observation (``PlannerConfig.execution_rollouts``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, NovaPlanError
from novaplan_core.perception.rollout_analysis import RolloutAnalysis, analyze_rollout
from novaplan_core.planning.beam_search import (
    BeamSearchParams,
    BeamSearchResult,
    GridRanker,
    Imagined,
    SearchCandidate,
    beam_search,
)
from novaplan_core.planning.imagination import Imaginer
from novaplan_core.planning.planner import Planner, RankCandidate
from novaplan_core.planning.postprocess import ConstraintContext, ProposalSet
from novaplan_core.types import Observation, Proposal, Rollout


@dataclass(frozen=True)
class SearchState:
    """A node's state: what the camera shows (live or imagined) and the simulator state behind it."""

    obs: Observation
    qpos: np.ndarray | None
    """Scene qpos the observation shows (the simulated video model imagines from it); None for a
    real video model, which imagines from the image alone."""


@dataclass(frozen=True)
class ImaginedRollout:
    """What a search candidate refers to: the rollout and its measurements."""

    rollout: Rollout
    analysis: RolloutAnalysis | None
    error: str | None = None

    def __repr__(self) -> str:
        return f"rollout(seed={self.rollout.seed})"


def imagined_observation(start: Observation, rollout: Rollout, analysis: RolloutAnalysis | None) -> Observation:
    """The rollout's last frame as an observation (metric depth from its calibration; none if it failed)."""
    frame = rollout.frames[-1]
    depth = (analysis.depth_metric[-1].astype(np.float32) if analysis is not None
             else np.zeros(frame.shape[:2], np.float32))
    if depth.shape != frame.shape[:2]:
        raise ConfigError(f"rollout depth {depth.shape} does not match its frames {frame.shape[:2]}")
    return Observation(rgb=frame, depth=depth, intrinsics=start.intrinsics, T_world_cam=start.T_world_cam,
                       q=start.q, gripper=start.gripper, time_s=start.time_s)


class LoopSearchImaginer:
    """``SearchImaginer`` over the loop's imaginer: rollouts of one action from a ``SearchState``.

    Args:
        imaginer: the loop's video backend.
        cfg: frames, fps and the grounding settings (depth calibration and tracking of each rollout).
        make_data: ``make_data(qpos)`` -> an ``MjData`` at that scene state (the simulated model's input).
        on_rollout: called with each imagined rollout (progress for the console).
        segmenter: masks of the tracked object (a ``Segmenter``); None: the palette.
    """

    def __init__(self, imaginer: Imaginer, cfg: NovaPlanConfig, make_data: Callable[[np.ndarray | None], Any],
                 on_rollout: Callable[[int], None] | None = None, segmenter: Any = None):
        self.imaginer = imaginer
        self.segmenter = segmenter
        self.cfg = cfg
        self.make_data = make_data
        self.on_rollout = on_rollout or (lambda n: None)
        self.count = 0

    def imagine(self, state: SearchState, proposal: Proposal, seeds: Sequence[int]) -> list[Imagined[SearchState]]:
        out = []
        remember = getattr(self.imaginer, "target_state_for", None)
        for seed in seeds:
            r = self.imaginer.imagine(state.obs, self.make_data(state.qpos), proposal, int(seed),
                                      num_frames=self.cfg.planner.num_frames, fps=self.cfg.planner.fps,
                                      rollout_id=self.count)
            self.count += 1
            self.on_rollout(self.count)
            analysis, err = None, None
            try:
                analysis = analyze_rollout(r, state.obs, self.cfg, segmenter=self.segmenter)
            except NovaPlanError as exc:
                err = str(exc)
            qpos = None
            if callable(remember):
                try:
                    qpos = remember(r.frames[-1])
                except ConfigError:
                    qpos = None
            end = SearchState(imagined_observation(state.obs, r, analysis), qpos)
            out.append(Imagined(end, ImaginedRollout(r, analysis, err), int(seed)))
        return out


class _StateProposer:
    """The planner asked about a search state's observation (live or imagined)."""

    def __init__(self, planner: Planner):
        self.planner = planner

    def propose(self, state: SearchState, n: int, history: Sequence[Proposal] = (),
                constraint_context: ConstraintContext | None = None, remaining_horizon: int = 1) -> ProposalSet:
        return self.planner.propose(state.obs, n, history, constraint_context, remaining_horizon)


def _tile(c: SearchCandidate[SearchState]) -> tuple[np.ndarray, np.ndarray, RankCandidate]:
    ref: ImaginedRollout = c.rollout.ref
    r, a = ref.rollout, ref.analysis
    flow = a.flow_image if a is not None else r.frames[0]
    return flow, r.frames[-1], RankCandidate(c.candidate_id, c.proposal, r, a, c.start_state.obs, error=ref.error)


def plan_strategic(planner: Planner, imaginer: Imaginer, cfg: NovaPlanConfig, obs: Observation,
                   model: mujoco.MjModel, data: mujoco.MjData, horizon: int, *, seed: int,
                   on_rollout: Callable[[int], None] | None = None,
                   segmenter: Any = None) -> tuple[BeamSearchResult[SearchState], GridRanker]:
    """Algorithm 1 from the live observation: N_c beams, A actions each, K rollouts per action, ``horizon`` deep.

    Args:
        model, data: the scene and its live state (copied, never changed).
        segmenter: masks of the tracked object in each rollout (``Segmenter``); None: the palette.
    Returns:
        The search result (plan and tree) and the ranker (its ``last_grid`` is the deepest depth's grid).
    """
    base_qpos = np.array(data.qpos)

    def make_data(qpos: np.ndarray | None) -> mujoco.MjData:
        d = mujoco.MjData(model)
        d.qpos[:] = base_qpos if qpos is None else qpos
        mujoco.mj_forward(model, d)
        return d

    search_imaginer = LoopSearchImaginer(imaginer, cfg, make_data, on_rollout, segmenter)
    ranker: GridRanker[SearchState] = GridRanker(planner, _tile)
    params = BeamSearchParams.strategic(cfg.planner, max(1, horizon), seed=seed)
    result: BeamSearchResult[SearchState] = beam_search(SearchState(obs, base_qpos), _StateProposer(planner),
                                                        search_imaginer, ranker, params)
    return result, ranker


__all__ = ["ImaginedRollout", "LoopSearchImaginer", "SearchState", "imagined_observation", "plan_strategic"]
