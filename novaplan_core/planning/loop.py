"""The closed loop of one episode: propose, imagine, score, decide, ground, plan, decide, execute, verify.

Every decision point goes through the ``Supervisor``; every stage is written to
the episode's append-only event log before the next one starts, and a failure
anywhere ends the episode with its log intact and an ``error`` event.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from novaplan_core.backends.media import encode_mp4
from novaplan_core.config import NovaPlanConfig
from novaplan_core.episode import EpisodeLog, new_episode_id
from novaplan_core.errors import (
    CalibrationError,
    ConfigError,
    EpisodeAborted,
    GraspError,
    IKError,
    NovaPlanError,
    PerceptionError,
    PlanningError,
    TrackingError,
    UnsafeTrajectory,
)
from novaplan_core.perception.hand_flow import HandFlowResult, HandTrack, calibrate_hand_flow
from novaplan_core.perception.hand_frames import hand_track_from_frames
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.props import perceive_receptacle, receptacle_kind
from novaplan_core.perception.rollout_analysis import RolloutAnalysis, analyze_rollout
from novaplan_core.perception.scene_state import PerceivedObject, perceive_blocks
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.planning import decisions
from novaplan_core.planning.grasp_choice import GraspChoice, choose_grasp, operator_grasp
from novaplan_core.planning.grounding import GroundedMotion, ground_object_flow
from novaplan_core.planning.hand_grounding import contact_points_world, ground_hand_flow, motion_onset
from novaplan_core.planning.images import grid_image
from novaplan_core.planning.imagination import Imaginer, SimImaginer
from novaplan_core.planning.outputs import write_execution_step
from novaplan_core.planning.planner import OfflinePlanner, Planner, RankCandidate, StepTarget
from novaplan_core.planning.poke_grounding import ground_poke
from novaplan_core.planning.rollout_pool import generate_rollouts, resolve_max_workers
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.planning.strategic import plan_strategic
from novaplan_core.planning.switching import flow_switch_record, object_flow_evaluation
from novaplan_core.planning.verification import Verdict
from novaplan_core.recording_artifacts import write_grounding, write_observation
from novaplan_core.robot.controller import SimArmController
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.safety import CarriedObject, SafetyReport, check_trajectory
from novaplan_core.robot.trajectory import JointTrajectory, plan_joint_trajectory
from novaplan_core.sim.fr3 import HOME_QPOS
from novaplan_core.sim.hand_estimator import SimHandEstimator
from novaplan_core.sim.injection import Injection, Injector
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import Decision, DecisionRequest, Supervisor
from novaplan_core.tasks.base import Task
from novaplan_core.types import Observation, Proposal, Rollout, Score

Listener = Callable[["EpisodeEvent"], None]
VIEWER_TICK_S = 1.0 / 60.0
"""Simulated time between listener ticks while a paced (watched) step executes, s: a viewer redraws at
up to 60 Hz."""
HEADLESS_TICK_S = 0.05
"""The same when nobody watches (``realtime_factor`` 0): enough for the task's watch hook (>= 10 Hz)."""
MAX_REGENERATIONS = 6
"""Fresh candidate batches per step before the episode gives up."""


def scene_body(name: str) -> str:
    """The simulated cell's body for an object name: "red block" -> block_red, "blue cup" -> cup_blue.

    The safety layer's model of the cell uses it (the decision path never reads poses from it).
    """
    words = name.lower().replace("_", " ").replace("-", " ").split()
    kind = receptacle_kind(name) or next((k for w, k in _BODY_KINDS if w in words), "block")
    return f"{'cup' if kind == 'container' else kind}_{colour_of(name)}"


_BODY_KINDS = (("drawer", "drawer"), ("can", "can"), ("u", "u"), ("bar", "bar"), ("arch", "arch"))
"""Name word -> body kind of the simulated cell (``sim.props`` names bodies ``<kind>_<colour>``)."""


def _check_more(decision: Decision) -> None:
    """``more`` carries ``data["count"]``: 1..MAX_MORE_ROLLOUTS new candidates (default L)."""
    if decision.action != "more" or "count" not in decision.data:
        return
    n = decision.data["count"]
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= decisions.MAX_MORE_ROLLOUTS:
        raise ConfigError(f"count={n!r} must be an int in 1..{decisions.MAX_MORE_ROLLOUTS}")


def _support(obs: Observation, blocks: dict[str, PerceivedObject], target: str | None) -> PerceivedObject | None:
    """What the carried object is set on: the named block, or a container's / slot's floor."""
    if not target:
        return None
    if receptacle_kind(target) is None:
        return blocks.get(colour_of(target))
    rec = perceive_receptacle(obs, target)
    if rec is None:
        raise PerceptionError(f"the {target} is not visible in the live observation")
    floor = rec.points[rec.points[:, 2] < rec.floor_z + 0.005]
    return PerceivedObject(name=target, centroid=rec.centre, top_z=rec.floor_z, num_pixels=len(rec.points),
                           points=floor if len(floor) else rec.points)


@dataclass(frozen=True)
class EpisodeEvent:
    """What listeners (the console) receive; ``data`` may hold numpy arrays."""

    kind: str
    step: int
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StepTiming:
    """Wall-clock seconds of one step's stages."""

    generate_s: float = 0.0
    """Imagining the L candidate rollouts."""
    score_s: float = 0.0
    """Depth calibration, tracking and scoring of the candidates."""
    regenerate_s: float = 0.0
    """Re-imagining the chosen rollout from the live observation."""
    ground_s: float = 0.0
    """Grounding the re-imagined rollout (depth, flow, grasp, EE path)."""
    plan_s: float = 0.0
    execute_s: float = 0.0
    verify_s: float = 0.0


@dataclass(frozen=True)
class EpisodeResult:
    """Summary of one episode (the headless JSON's per-episode entry)."""

    episode_id: str
    success: bool
    steps_completed: int
    steps_total: int
    recoveries: int
    wall_s: float
    dir: str
    error: str | None = None
    timings: tuple[StepTiming, ...] = ()
    recoveries_succeeded: int = 0
    """Recovery steps (a step after a failed one) whose verification passed."""
    executed_steps: int = 0
    """Steps executed, recoveries included."""

    def to_json(self) -> dict:
        return {
            "episode_id": self.episode_id, "success": self.success, "steps_completed": self.steps_completed,
            "steps_total": self.steps_total, "recoveries": self.recoveries,
            "recoveries_succeeded": self.recoveries_succeeded, "executed_steps": self.executed_steps,
            "wall_s": round(self.wall_s, 2), "dir": self.dir,
        }


@dataclass
class _Candidates:
    rollouts: list[Rollout]
    analyses: list[RolloutAnalysis | None]
    scores: list[Score]


class EpisodeRunner:
    """Runs one episode of a task on the simulated world under a supervisor."""

    def __init__(
        self, world: SimWorld, task: Task, supervisor: Supervisor, cfg: NovaPlanConfig, *,
        runs_root: Path, seed: int, listeners: Sequence[Listener] = (),
        progress: Callable[[str], None] | None = None, realtime_factor: float = 0.0,
        grasp_proposer: Any = None, imaginer: Imaginer | None = None,
        hand_estimator: Any = None, robot_factory: Callable[[Path], Any] | None = None,
        injections: tuple[Injection, ...] = (), planner: Planner | None = None,
    ):
        """Args:
            realtime_factor: 0 runs the physics as fast as it goes (headless); 1 paces execution
                to wall-clock time so an operator can watch and stop it (the console).
            grasp_proposer: grasp backend (see ``backends.registry``); default the built-in sampler.
            imaginer: where rollouts come from (see ``planning.imagination``); default the
                simulated video model.
            hand_estimator: a ``HandEstimator`` backend (NovaPlan's hand-flow service) for hand
                flow; None uses the simulated estimator on simulated videos.
            robot_factory: ``factory(run_dir) -> robot`` for an external robot (the file handoff):
                each validated step is mirrored on the simulated FR3 and handed to that robot,
                whose returned RGB-D observation is what the loop perceives next. None: the
                simulated FR3 alone.
            planner: proposes, ranks, verifies and picks recoveries (``planning.planner``): the
                VLM planner, or by default the offline one (perception and the goal text).
            injections: failures to inject into the simulated world (``sim.injection``), for
                recovery demos; the critic has to notice them from the camera.
        """
        self.world = world
        self.task = task
        self.supervisor = supervisor
        self.cfg = cfg
        self.seed = seed
        self.listeners = list(listeners)
        self.progress = progress or (lambda msg: None)
        self.stop_event = threading.Event()
        self.realtime_factor = realtime_factor
        self.kin = Fr3Kinematics(world.model)
        self.controller = SimArmController(world.scene, world.data, self.kin)
        self.imaginer: Imaginer = imaginer or SimImaginer(SimVideoModel(world))
        self.hand_estimator = SimHandEstimator()
        self.grasp_proposer = grasp_proposer
        self.hand_backend = hand_estimator
        self.planner: Planner = planner or OfflinePlanner(task.goal, cfg.planner)
        self.episode_id = new_episode_id(task.name, seed)
        self.log = EpisodeLog(Path(runs_root), self.episode_id)
        self.robot = robot_factory(self.log.dir) if robot_factory is not None else None
        self._external_obs: Observation | None = None
        self.injector = Injector(world, tuple(injections), seed=seed) if injections else None
        self.timings: list[StepTiming] = []
        self._plan: list[Proposal] = []
        """Strategic mode: the best plan's actions not yet executed (the first is the current step's)."""
        self._planned = False
        """The current step executes an action of a strategic plan (8 fresh rollouts, not L)."""
        self._stage_s: dict[str, float] = {"generate_s": 0.0, "score_s": 0.0}

    # -- plumbing -----------------------------------------------------------------------------
    def _emit(self, kind: str, step: int, log: dict | None = None, **data) -> None:
        if log is not None:
            self.log.event(kind, step, **log)
        ev = EpisodeEvent(kind, step, data)
        for cb in list(self.listeners):
            try:
                cb(ev)
            except Exception:  # a viewer must never break the robot loop
                traceback.print_exc()

    def _decide(self, request: DecisionRequest) -> Decision:
        self.log.event("decision_pending", request.step, kind_=request.kind, summary=request.summary,
                       payload=request.payload)
        decision = request.validate(self.supervisor.decide(request))
        self.log.event("decision_made", request.step, kind_=request.kind, action=decision.action,
                       rollout_id=decision.rollout_id, note=decision.note)
        if decision.action == "abort":
            raise EpisodeAborted(f"step {request.step}: aborted at {request.kind} ({decision.note or 'no note'})")
        return decision

    def _pacer(self, step: int) -> Callable[[float], None]:
        """Tick callback: tell listeners the world moved, and keep sim time near wall time if asked."""
        t_wall0, t_sim0 = time.monotonic(), None

        watch = getattr(self.task, "watch", None)

        def tick(t_sim: float) -> None:
            nonlocal t_sim0
            if t_sim0 is None:
                t_sim0 = t_sim
            if watch is not None:  # ground-truth bookkeeping of the task's success check (never a decision)
                watch(self.world)
            self._emit("tick", step)
            if self.realtime_factor > 0:
                ahead = (t_sim - t_sim0) / self.realtime_factor - (time.monotonic() - t_wall0)
                if ahead > 0:
                    self.stop_event.wait(ahead)
        return tick

    def _known_object(self, name: str) -> bool:
        return scene_body(name) in self.world.scene.object_kinds

    def _review_proposal(self, step: int, obs: Observation, structure: Any, pset: Any,
                         history: Sequence[Proposal], remaining: int) -> Proposal:
        """The operator approves or edits the next action; strategic mode searches a full plan first."""
        mode = structure.mode if structure.mode in decisions.PLAN_MODES else "greedy"
        if self._plan:  # a strategic plan is being executed: its next action, unless the operator changes it
            mode = "strategic"
        objects = sorted(self.world.scene.object_kinds)
        while True:
            if mode == "strategic" and not self._plan:
                self._plan = self._search(step, obs, max(structure.planning_horizon, remaining, 1))
            proposals = list(self._plan) if mode == "strategic" else list(pset.proposals)
            d = self._decide(decisions.proposal_request(step, proposals, mode, objects, self._known_object,
                                                        notes=list(pset.notes)))
            new, new_mode = decisions.edited_proposals(d, proposals, mode, self._known_object)
            if d.action == "edit" and new_mode == "strategic" and mode != "strategic" and "proposals" not in d.data:
                mode = new_mode  # search, then ask again with the plan
                continue
            if new_mode == "strategic":
                self._plan = list(new)
            else:
                self._plan = []
            self._planned = new_mode == "strategic"
            return new[0]

    def _search(self, step: int, obs: Observation, horizon: int) -> list[Proposal]:
        """Algorithm 1 from the live observation; the best plan's actions (logged with the whole tree)."""
        pc = self.cfg.planner
        total = horizon * pc.num_candidates * pc.actions_per_beam * pc.rollouts_per_proposal
        self.progress(f"step {step}: strategic search over {horizon} steps (up to {total} rollouts)")
        t0 = time.perf_counter()
        result, ranker = plan_strategic(
            self.planner, self.imaginer, self.cfg, obs, self.world.model, self.world.copy_data(), horizon,
            seed=self.seed * 100_000 + step * 1_000 + 500,
            on_rollout=lambda n: self._emit("search_progress", step, None, done=n, total=total))
        tree = result.tree_json()
        record = {"horizon": horizon, "plan": [p.record() for p in result.plan], "score": result.score,
                  "finished": result.finished, "rank_calls": result.rank_calls, "depth_reached": result.depth_reached,
                  "wall_s": time.perf_counter() - t0}
        self.log.write_json(self.log.step_dir(step) / "beam_tree.json", {**record, "tree": tree})
        if ranker.last_grid is not None:
            self.log.write_image(step, "beam_grid.png", ranker.last_grid)
        self._emit("beam_tree", step, record, tree=tree, plan=result.plan)
        if not result.plan:
            raise PlanningError(f"step {step}: the strategic search found no plan ({len(tree)} nodes)")
        return list(result.plan)

    def _check_stop(self) -> None:
        if self.stop_event.is_set():
            raise EpisodeAborted("E-STOP")

    # -- stages -------------------------------------------------------------------------------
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
                analyses[i] = analyze_rollout(r, obs, self.cfg)
            except NovaPlanError as exc:
                err = str(exc)
            scores[i] = score_rollout(r, analyses[i], obs, blocks, error=err)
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
        if rank and getattr(self.planner, "name", "offline") != "offline":  # the VLM ranks from the grid image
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
                                             "ranked_by": getattr(self.planner, "name", "offline"),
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

    def _ground(self, step: int, obs: Observation, proposal: Proposal, chosen: Rollout) -> tuple[RolloutAnalysis, GroundedMotion]:
        """Re-ground: imagine the chosen rollout again from the live observation, then ground it."""
        t0 = time.perf_counter()
        live = self.imaginer.imagine(
            obs, self.world.copy_data(), proposal, chosen.seed, num_frames=self.cfg.planner.num_frames,
            fps=self.cfg.planner.fps, rollout_id=chosen.rollout_id,
        )
        self._stage_s["regenerate_s"] = time.perf_counter() - t0
        analysis = analyze_rollout(live, obs, self.cfg)
        self._write_selected(step, live, analysis)
        blocks = perceive_blocks(obs)
        target = blocks.get(colour_of(proposal.track_object))
        if target is None:
            raise PerceptionError(f"the {proposal.track_object} is not visible in the live observation")
        support = _support(obs, blocks, proposal.target_object)
        theta = self.cfg.switch.theta_max_deg
        evaluation = object_flow_evaluation(analysis.flow, theta)
        hand: HandFlowResult | None = None
        track: HandTrack | None = None
        simulated_hand = live.sidecar is not None and live.sidecar.get("hand_joints_world") is not None
        poke = proposal.mode == "non_prehensile"
        if poke and not (simulated_hand or self.hand_backend is not None):
            raise TrackingError("a push is grounded through hand flow, and no hand estimator is available")
        hand_possible = simulated_hand or self.hand_backend is not None
        if poke or ((evaluation["should_switch_to_hand"] or not evaluation["valid"]) and hand_possible):
            track, hand = self._hand_flow(live, obs, analysis, proposal, chosen.seed)
        record = flow_switch_record(analysis.flow, theta, hand.record() if hand is not None else None)
        if not poke:  # the operator may override the switch (a push is hand flow by definition)
            d = self._decide(decisions.flow_request(step, chosen.rollout_id, record, hand_possible=hand_possible))
            if d.action == "force_hand":
                if hand is None:
                    track, hand = self._hand_flow(live, obs, analysis, proposal, chosen.seed)
                if not hand.valid:
                    raise TrackingError(f"rollout {chosen.rollout_id}: hand flow was forced but is rejected: "
                                        f"{hand.rejection_reason}")
                record = {**record, "hand_flow": hand.record(), "selected_flow": "hand", "selected_is_hand": True,
                          "selected_is_object": False, "forced_by_operator": True,
                          "reason": f"operator forced hand flow ({d.note or 'no note'})"}
            elif d.action == "force_object":
                record = {**record, "selected_flow": "object", "selected_is_hand": False, "selected_is_object": True,
                          "forced_by_operator": True, "reason": f"operator forced object flow ({d.note or 'no note'})"}
        if poke:  # non-prehensile mode: the pushing fingertip is the motion, whatever the object flow says
            if hand is None or not hand.valid:
                why = hand.rejection_reason if hand is not None else "no hand estimate"
                raise TrackingError(f"push rollout {chosen.rollout_id}: hand flow rejected: {why}")
            record = {**record, "selected_flow": "hand", "selected_is_hand": True, "selected_is_object": False,
                      "reason": "non-prehensile recovery: the contact finger's calibrated path is the push"}
        selected = record["selected_flow"]
        self.log.event("flow_switch", step, rollout_id=chosen.rollout_id, **record)
        if selected == "none":
            raise TrackingError(f"no usable flow for rollout {chosen.rollout_id}: {record['reason']}"
                                + (f"; hand flow: {hand.rejection_reason}" if hand is not None else ""))
        # Prefer the grasp yaw that leaves the wrist (joint 7) mid-range, away from its limits.
        q_mid = obs.q.copy()
        q_mid[6] = 0.5 * (self.kin.lower[6] + self.kin.upper[6])
        x_ref = self.kin.fk(q_mid)[:3, 0]
        park = self.kin.fk(HOME_QPOS)
        if poke and hand is not None:  # (a push without valid hand flow was refused above)
            shift = None
            c0 = analysis.object_surface_centroid(0, obs.T_world_cam, obs.intrinsics)
            c1 = analysis.object_surface_centroid(len(analysis.masks) - 1, obs.T_world_cam, obs.intrinsics)
            if analysis.flow.valid and c0 is not None and c1 is not None:
                shift = c1 - c0
            grounded = ground_poke(hand, obs, target, self.cfg, record, T_world_park=park, x_ref=x_ref,
                                   object_shift=shift)
            self.log.write_image(step, "flow.png", analysis.flow_image)
            self._emit("grounded", step,
                       {"flow_source": "hand", "mode": "non_prehensile", "flow_switch": record,
                        "hand_flow": hand.record(), "depth_calibration": analysis.calibration.__dict__},
                       flow_image=analysis.flow_image, Ts_world_tcp=grounded.Ts_world_tcp, hand_flow=hand,
                       hand_track=track, analysis=analysis)
            return analysis, grounded
        use = hand if selected == "hand" else None
        contact = contact_points_world(use, obs.T_world_cam, motion_onset(analysis, use)) if use is not None else None
        choice = choose_grasp(obs, target, self.cfg, self.kin, x_ref=x_ref, contact_points=contact,
                              seed=chosen.seed, proposer=self.grasp_proposer)
        choice = self._review_grasp(step, choice, x_ref, contact)
        if use is not None:
            grounded = ground_hand_flow(analysis, use, obs, target, self.cfg, choice.grasp, record,
                                        T_world_park=park, support=support)
        else:
            grounded = ground_object_flow(analysis, obs, target, self.cfg, choice.grasp, T_world_park=park,
                                          support=support, switch_record=record)
        self.log.event("grasp", step, method=choice.method, index=choice.index, T_world_tcp=choice.grasp.T_world_tcp,
                       width_m=choice.grasp.width_m, score=choice.grasp.confidence,
                       filters=choice.selection.counts if choice.selection is not None else None)
        write_grounding(self.log.step_dir(step), analysis, choice, hand, track)
        self.log.write_image(step, "flow.png", analysis.flow_image)
        pts, uv = depth_to_points(obs.depth, obs.intrinsics, stride=3)
        self._emit(
            "grounded", step,
            {"flow_source": grounded.flow_source, "flow_switch": grounded.switch_record,
             "hand_flow": hand.record() if hand is not None else None,
             "depth_calibration": analysis.calibration.__dict__, "object_motion": analysis.flow.record(),
             "grasp_T_world_tcp": grounded.grasp.T_world_tcp},
            flow_image=analysis.flow_image, Ts_world_tcp=grounded.Ts_world_tcp,
            points_world=transform_points(obs.T_world_cam, pts), colors=obs.rgb[uv[:, 1], uv[:, 0]],
            hand_flow=hand, hand_track=track, grasp_choice=choice, analysis=analysis,
        )
        return analysis, grounded

    def _hand_flow(self, live: Rollout, obs: Observation, analysis: RolloutAnalysis, proposal: Proposal,
                   seed: int) -> tuple[HandTrack, HandFlowResult]:
        """Hand estimate of the live rollout (service or simulated estimator), calibrated (dual anchor)."""
        poke = proposal.mode == "non_prehensile"
        if self.hand_backend is not None:
            track = hand_track_from_frames(self.hand_backend.estimate(live.frames, obs.intrinsics), len(live.frames))
        else:
            est = self.hand_estimator.estimate(live, obs.T_world_cam, seed=seed)
            track = HandTrack(joints=np.nan_to_num(est.joints), valid=est.valid)
        hand = calibrate_hand_flow(track, analysis.masks, analysis.depth_metric, obs.intrinsics, self.cfg.hand,
                                   mode="non_prehensile" if poke else "grasp",
                                   contact_finger=proposal.contact_finger if poke else None)
        return track, hand

    def _review_grasp(self, step: int, choice: GraspChoice, x_ref: np.ndarray,
                      contact: np.ndarray | None) -> GraspChoice:
        """Show the candidates (coloured by score, filtered ones marked) and let the operator pick one."""
        self._emit("grasps_proposed", step, None, grasp_choice=choice, contact_points=contact)

        def check(d: Decision) -> None:
            operator_grasp(choice, decisions.picked_grasp_index(d), x_ref)

        d = self._decide(decisions.grasp_request(step, choice, check))
        if d.action == "pick":
            return operator_grasp(choice, decisions.picked_grasp_index(d), x_ref)
        return choice

    def _rescore(self, step: int, obs: Observation, cands: _Candidates, k: int, proposal: Proposal) -> None:
        """Score candidate ``k`` again (tracking and the rubric, or the VLM on the grid) and publish the grid."""
        r = cands.rollouts[k]
        err = None
        try:
            cands.analyses[k] = analyze_rollout(r, obs, self.cfg)
        except NovaPlanError as exc:
            err = str(exc)
        if getattr(self.planner, "name", "offline") != "offline":
            a = cands.analyses[k]
            tile = grid_image([a.flow_image if a is not None else r.frames[0]], [r.frames[-1]], [r.rollout_id])
            new = self.planner.rank(tile, [RankCandidate(0, proposal, r, a, obs, error=err)])[0]
        else:
            new = score_rollout(r, cands.analyses[k], obs, perceive_blocks(obs), error=err)
        old = cands.scores[k]
        cands.scores[k] = dataclasses.replace(new, rollout_id=r.rollout_id)
        self.log.event("rescored", step, rollout_id=r.rollout_id, before=old.__dict__, after=cands.scores[k].__dict__)
        self._publish_candidates(step, obs, cands, proposal, rank=False)

    def _plan_motion(self, step: int, obs: Observation, proposal: Proposal, grounded: GroundedMotion) -> tuple[JointTrajectory, SafetyReport]:
        traj = plan_joint_trajectory(self.kin, grounded.Ts_world_tcp, grounded.gripper, obs.q, self.cfg.motion)
        ignore = [scene_body(proposal.track_object)]
        if proposal.target_object:
            ignore.append(scene_body(proposal.target_object))
        base = self.world.copy_data()
        # The safety layer knows the cell (as a real one has a model of it): the held block
        # is checked at its pose relative to the grasp.
        body = ignore[0]
        carried = None
        if proposal.mode != "non_prehensile" and body in self.world.scene.free_qpos_adr:
            adr = self.world.scene.free_qpos_adr[body]
            T_world_obj = np.eye(4)
            T_world_obj[:3, 3] = base.qpos[adr:adr + 3]
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, base.qpos[adr + 3:adr + 7])
            T_world_obj[:3, :3] = rot.reshape(3, 3)
            carried = CarriedObject(body=body, T_tcp_obj=np.linalg.inv(grounded.grasp.T_world_tcp) @ T_world_obj,
                                    support=ignore[1] if len(ignore) > 1 else None)
        # An articulated object (a drawer) is not carried: its joint guides it and the gripper may touch it.
        report = check_trajectory(self.world.scene, self.kin, traj, self.cfg.motion, ignore_bodies=ignore,
                                  base_data=base, carried=carried)
        sd = self.log.step_dir(step)
        np.savez(sd / "trajectory.npz", times=traj.times, q=traj.q, qd=traj.qd, gripper=traj.gripper,
                 Ts_world_tcp=traj.Ts_world_tcp, waypoints_world_tcp=grounded.Ts_world_tcp)
        write_execution_step(sd / "execution_step", grounded, obs.T_world_cam)
        self._emit("trajectory_planned", step,
                   {"duration_s": traj.duration, "safety": {"ok": report.ok, "violations": list(report.violations)}},
                   traj=traj, safety=report)
        return traj, report

    def _write_selected(self, step: int, rollout: Rollout, analysis: RolloutAnalysis) -> None:
        """NovaPlan's ``step_NNN/selected_rollout/``: the executed rollout's video, end frame and depth."""
        out = self.log.step_dir(step) / "selected_rollout"
        out.mkdir(parents=True, exist_ok=True)
        (out / f"rgb_video_{rollout.fps}fps.mp4").write_bytes(encode_mp4(rollout.frames, fps=rollout.fps))
        self.log.write_image(step, "selected_rollout/end_frame_rgb.png", rollout.frames[-1])
        np.save(out / "end_frame_depth_m.npy", analysis.depth_metric[-1].astype(np.float32))
        self.log.write_json(out / "rollout.json", {
            "rollout_id": rollout.rollout_id, "seed": rollout.seed, "backend": rollout.backend, "fps": rollout.fps,
            "num_frames": int(len(rollout.frames)), "proposal": rollout.proposal.record(),
            "depth_calibration": analysis.calibration.__dict__})

    def _recovery(self, step: int, obs: Observation, failed: tuple[Proposal, StepTarget], attempt: int,
                  regular: Proposal) -> Proposal:
        """After a failed step: the planner picks grasp (a normal step again) or a push toward the target frame."""
        failed_proposal, target = failed
        plan = self.planner.recovery_mode(obs, target, failed_proposal)
        self._emit("recovery_proposed", step, None, plan=plan, annotated=plan.annotated, target=target.frame)
        plan = decisions.edited_recovery(self._decide(decisions.recovery_request(step, attempt, plan, obs)), plan, obs)
        rec_dir = self.log.step_dir(step) / "recovery" / f"attempt_{attempt:03d}"
        rec_dir.mkdir(parents=True, exist_ok=True)
        record = {"attempt": attempt, "mode": plan.mode, "action": plan.action, "summary": plan.discrepancy_summary,
                  "why": plan.why_this_mode, "object": plan.object_name, "contact_px": plan.contact_px,
                  "finger": plan.finger, "prompt_P": plan.video_prompt, "failed_action": failed_proposal.action}
        self.log.write_json(rec_dir / "recovery.json", record)
        self.log.write_image(step, f"recovery/attempt_{attempt:03d}/target.png", target.frame)
        if plan.annotated is not None:
            self.log.write_image(step, f"recovery/attempt_{attempt:03d}/annotated.png", plan.annotated)
        self._emit("recovery_mode", step, record, plan=plan, annotated=plan.annotated)
        self.progress(f"step {step}: recovery attempt {attempt}: {plan.mode} ({plan.why_this_mode})")
        if plan.mode != "non_prehensile":
            return regular
        return Proposal(
            action=plan.action, track_object=failed_proposal.track_object, target_object=failed_proposal.target_object,
            reasoning=f"recovery attempt {attempt}: {plan.discrepancy_summary}", mode="non_prehensile",
            contact_finger=plan.finger, video_prompt=plan.video_prompt, goal_frame=target.frame,
            contact_px=plan.contact_px, first_frame=plan.annotated)

    def _execute(self, step: int, proposal: Proposal, traj: JointTrajectory) -> Any:
        """Run the validated trajectory on the simulated FR3, with any failure injected at this step."""
        pace = self._pacer(step)
        inj = self.injector
        every = VIEWER_TICK_S if self.realtime_factor > 0 else HEADLESS_TICK_S
        if inj is None or inj.at(step) is None:
            return self.controller.execute(traj, stop_event=self.stop_event, on_tick=pace, tick_every_s=every)
        body = scene_body(proposal.track_object)
        support = scene_body(proposal.target_object) if proposal.target_object else None
        inj.begin_step(step, body)

        def tick(t_sim: float) -> None:
            fired = inj.on_tick(self.controller)
            if fired is not None:
                self._emit("injected", step, fired)
            pace(t_sim)

        try:
            result = self.controller.execute(traj, stop_event=self.stop_event, on_tick=tick, tick_every_s=every)
        finally:
            inj.end_step()
        after = inj.after_step(step, body, support)
        if after is not None:
            self._emit("injected", step, after)
        return result

    def _hand_off(self, step: int, grounded: GroundedMotion) -> Observation:
        """Give the validated step to the external robot and wait for its observation."""
        robot = self.robot
        if robot is None:
            raise ConfigError(f"step {step}: no external robot to hand the motion to (robot_factory was None)")
        self.progress(f"step {step}: handed to the external robot ({robot.name}); waiting for its observation")
        ext = robot.execute(step, grounded.relative_ee_transforms, grounded.frame_indices)
        req = getattr(robot, "last_request", None)
        self._emit("handoff", step, {"robot": robot.name,
                                     "request": str(req.request_path) if req is not None else None,
                                     "request_id": req.request_id if req is not None else None,
                                     "image_size": [int(ext.rgb.shape[1]), int(ext.rgb.shape[0])],
                                     "has_depth": bool(np.any(ext.depth > 0))})
        self._external_obs = ext
        return ext

    # -- episode ------------------------------------------------------------------------------
    def run(self, max_steps: int | None = None) -> EpisodeResult:
        """Run the episode to the goal, an abort or an error; ``max_steps`` caps the executed steps."""
        t0 = time.time()
        openings = getattr(self.task, "drawer_openings", None)
        self.world.reset(self.seed, layout=self.task.layout(), drawer_openings=openings() if openings else None)
        reset_watch = getattr(self.task, "reset_watch", None)
        if reset_watch is not None:
            reset_watch()
        self.log.event("episode_started", 0, episode_id=self.episode_id, task=self.task.name, goal=self.task.goal,
                       seed=self.seed, config=self.cfg.to_dict(), robot_source=self.world.scene.info.robot_source)
        steps_done, recoveries, error, success = 0, 0, None, False
        recovered, executed = 0, 0
        budget = self.task.steps_total + self.cfg.planner.max_recovery_attempts
        max_steps = budget if max_steps is None else min(max_steps, budget)
        step = 0
        try:
            last_failed = False
            history: list[Proposal] = []
            constraint = None
            failed: tuple[Proposal, StepTarget] | None = None
            attempts = 0
            while step < max_steps:
                step += 1
                self._check_stop()
                obs = self._external_obs if self._external_obs is not None else self.world.observe()
                self.log.write_image(step, "start.png", obs.rgb)
                write_observation(self.log.step_dir(step), obs)
                self._emit("observation", step, {"time_s": obs.time_s, "q": obs.q}, obs=obs)
                structure = self.planner.structure(obs, tuple(history))
                remaining = max(1, len(structure.pending))
                self.log.event("task_structure", step, mode=structure.mode, horizon=structure.planning_horizon,
                               pending=list(structure.pending), completed=list(structure.completed),
                               reasoning=structure.reasoning)
                pset = self.planner.propose(obs, 1, history=tuple(history), constraint_context=constraint,
                                            remaining_horizon=remaining)
                constraint = pset.constraint
                proposal = pset.proposals[0]
                if last_failed:  # a failed step invalidates the rest of a strategic plan
                    self._plan, self._planned = [], False
                if last_failed and failed is not None and not pset.finished:
                    attempts += 1
                    proposal = self._recovery(step, obs, failed, attempts, proposal)
                elif not pset.finished:
                    proposal = self._review_proposal(step, obs, structure, pset, history, remaining)
                self.log.event("proposal", step, **proposal.record(), planner=getattr(self.planner, "name", "?"),
                               constraint=constraint.to_text(), notes=list(pset.notes))
                if pset.finished:
                    step -= 1
                    break
                if last_failed:
                    recoveries += 1
                self._stage_s = {"generate_s": 0.0, "score_s": 0.0}
                timing: dict[str, float] = {}
                rejected: set[int] = set()
                cands: _Candidates | None = None
                while True:
                    chosen, cands = self._choose(step, obs, proposal, rejected, cands)
                    timing.update(self._stage_s)
                    self.progress(f"step {step}: grounding rollout {chosen.rollout_id}")
                    t = time.time()
                    try:
                        analysis, grounded = self._ground(step, obs, proposal, chosen)
                        timing["regenerate_s"] = self._stage_s.get("regenerate_s", 0.0)
                        timing["ground_s"] = time.time() - t - timing["regenerate_s"]
                        t = time.time()
                        traj, report = self._plan_motion(step, obs, proposal, grounded)
                        timing["plan_s"] = time.time() - t
                    except (TrackingError, GraspError, IKError, CalibrationError, PerceptionError) as exc:
                        self._emit("grounding_failed", step, {"rollout_id": chosen.rollout_id,
                                                              "error": f"{type(exc).__name__}: {exc}"})
                        rejected.add(chosen.seed)
                        continue
                    req = DecisionRequest(
                        kind="approve_motion", step=step,
                        summary=f"step {step}: approve the {traj.duration:.1f} s motion "
                                f"({'safety check passed' if report.ok else 'SAFETY CHECK FAILED'})",
                        default=Decision("execute", note="auto: safety check passed") if report.ok
                        else Decision("reject", note="auto: safety check failed; try another rollout"),
                        payload={"safety": {"ok": report.ok, "violations": list(report.violations)},
                                 "duration_s": traj.duration, "rollout_id": chosen.rollout_id},
                    )
                    if self._decide(req).action == "reject":
                        rejected.add(chosen.seed)
                        continue
                    break
                if not report.ok:  # nothing unvalidated reaches the robot, whoever approved it
                    raise UnsafeTrajectory("; ".join(report.violations))
                self.progress(f"step {step}: executing {traj.duration:.1f} s of motion")
                t = time.time()
                result = self._execute(step, proposal, traj)
                timing["execute_s"] = time.time() - t
                np.savez(self.log.step_dir(step) / "executed.npz", t=result.t_log, q=result.q_log,
                         completed=result.completed, stopped=result.stopped)
                self._emit("executed", step, {"completed": result.completed, "stopped": result.stopped,
                                              "duration_s": result.duration_s,
                                              "final_tcp_error_m": result.final_tcp_error_m})
                self._check_stop()
                t = time.time()
                after = self.world.observe()
                if self.robot is not None:
                    after = self._hand_off(step, grounded)
                self.log.write_image(step, "after.png", after.rgb)
                target = StepTarget(frame=chosen.frames[-1], analysis=analysis)
                verdict: Verdict = self.planner.verify(obs, after, target, proposal)
                self._emit("verification", step, None, start=obs.rgb, current=after.rgb, target=target.frame,
                           success=verdict.success, reason=verdict.reason)
                verdict = decisions.verified(verdict, self._decide(
                    decisions.verification_request(step, verdict, proposal.action)))
                if verdict.success:
                    history.append(proposal)
                    failed, attempts = None, 0
                    if self._planned and self._plan:
                        self._plan.pop(0)
                else:
                    step_proposal = proposal if proposal.mode != "non_prehensile" else failed[0] if failed else proposal
                    failed = (step_proposal, target)
                timing["verify_s"] = time.time() - t
                truth = self.task.steps_succeeded(self.world)
                self._emit("verified", step, {"success": verdict.success, "reason": verdict.reason,
                                              "error_m": verdict.error_m, "ground_truth_steps": truth},
                           success=verdict.success, reason=verdict.reason)
                self.timings.append(StepTiming(**timing))
                self.log.event("timing", step, **timing)
                executed += 1
                if last_failed and verdict.success:
                    recovered += 1
                last_failed = not verdict.success
                steps_done = truth
                self._emit("step_done", step, {"success": verdict.success}, success=verdict.success)
                self.progress(f"step {step}: {'ok' if verdict.success else 'FAILED'} - {verdict.reason}")
            steps_done = self.task.steps_succeeded(self.world)
            success = steps_done >= self.task.steps_total
        except Exception as exc:  # the log survives every failure
            error = f"{type(exc).__name__}: {exc}"
            kind = "aborted" if isinstance(exc, EpisodeAborted) else "error"
            self._emit(kind, step, {"message": error, "error_type": type(exc).__name__,
                                    "traceback": traceback.format_exc()},
                       message=error, error_type=type(exc).__name__)
            steps_done = self.task.steps_succeeded(self.world)
            success = steps_done >= self.task.steps_total  # ground truth: the goal may stand all the same
        wall = time.time() - t0
        res = EpisodeResult(
            episode_id=self.episode_id, success=success, steps_completed=steps_done,
            steps_total=self.task.steps_total, recoveries=recoveries, wall_s=wall, dir=str(self.log.dir),
            recoveries_succeeded=recovered, executed_steps=executed,
            error=error, timings=tuple(self.timings),
        )
        self._emit("episode_done", step, {**res.to_json(), "error": error}, success=success, steps_completed=steps_done)
        self.log.write_json(self.log.dir / "closed_loop_summary.json", {**res.to_json(), "error": error,
                            "task": self.task.name, "goal": self.task.goal, "seed": self.seed,
                            "timings": [t.__dict__ for t in self.timings]})
        self.log.close()
        return res
