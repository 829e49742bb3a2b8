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
from pathlib import Path
from typing import Any

import numpy as np

from novaplan_core.atomic import atomic_save_npz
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
from novaplan_core.planning import decisions
from novaplan_core.planning.grounding import GroundedMotion
from novaplan_core.planning.imagination import Imaginer
from novaplan_core.planning.loop_base import (  # noqa: F401  (re-exported: the loop's public records)
    CRITIC_OUTCOMES,
    HEADLESS_TICK_S,
    MAX_REGENERATIONS,
    VIEWER_TICK_S,
    EpisodeEvent,
    EpisodeResult,
    Listener,
    StepTiming,
    critic_outcome,
    scene_body,
)
from novaplan_core.planning.loop_candidates import CandidateStage, _Candidates
from novaplan_core.planning.loop_grounding import GroundingStage
from novaplan_core.planning.planner import OfflinePlanner, Planner, StepTarget
from novaplan_core.planning.postprocess import RecoveryPlan
from novaplan_core.planning.resume import (
    LoopProgress,
    ResumeState,
    capture_physics,
    recorded_observation,
    restore_physics,
    save_state,
    set_aside_interrupted,
    task_scalars,
)
from novaplan_core.planning.roles import Cell, Task
from novaplan_core.planning.strategic import plan_strategic
from novaplan_core.planning.verification import Verdict
from novaplan_core.recording_artifacts import write_observation
from novaplan_core.robot.controller import ExecutionResult
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import JointTrajectory
from novaplan_core.supervisor import Decision, DecisionRequest, Supervisor
from novaplan_core.types import Observation, Proposal


def regrasp_proposal(plan: RecoveryPlan, failed: Proposal, regular: Proposal, attempt: int) -> Proposal:
    """The step a grasp recovery runs: a normal step again, toward the failed step's target.

    ``regular`` is the planner's proposal from the current view. When it is for the failed step's object
    it is run, in the recovery's words if they reword the failed step (set a fallen block down square: the
    turn back is asked for). When the planner moved on to another object (it reads the step as done,
    its perceived stacking being looser than the critic's check), the failed step is done again.
    """
    if regular.track_object != failed.track_object:
        return dataclasses.replace(failed, action=plan.action,
                                   reasoning=f"recovery attempt {attempt}: {plan.discrepancy_summary}")
    if plan.action != failed.action:
        return dataclasses.replace(regular, action=plan.action)
    return regular


class EpisodeRunner(CandidateStage, GroundingStage):
    """Runs one episode of a task in a cell (the simulated world, or one mirrored on a real FR3) under a supervisor."""

    def __init__(
        self, world: Cell, task: Task, supervisor: Supervisor, cfg: NovaPlanConfig, *,
        runs_root: Path, seed: int, listeners: Sequence[Listener] = (),
        progress: Callable[[str], None] | None = None, realtime_factor: float = 0.0,
        grasp_proposer: Any = None, imaginer: Imaginer | None = None, segmenter: Any = None,
        hand_estimator: Any = None, robot_factory: Callable[[Path], Any] | None = None,
        injections: Sequence[object] = (), planner: Planner | None = None,
        resume: ResumeState | None = None,
    ):
        """Args:
            realtime_factor: 0 runs the physics as fast as it goes (headless); 1 paces execution
                to wall-clock time so an operator can watch and stop it (the console).
            grasp_proposer: grasp backend (see ``backends.registry``); default the built-in sampler.
            segmenter: masks the tracked object in every rollout (a ``Segmenter``: SAM3, see
                ``backends.registry.make_segmenter``); None: the palette (HSV colour masks).
            imaginer: where rollouts come from (see ``planning.imagination``); default the
                cell's (``Cell.default_imaginer``: the simulated video model).
            hand_estimator: a ``HandEstimator`` backend (NovaPlan's hand-flow service) for hand
                flow; None uses the simulated estimator on simulated videos.
            robot_factory: ``factory(run_dir) -> robot`` for an external robot (the file handoff):
                each validated step is mirrored on the simulated FR3 and handed to that robot,
                whose returned RGB-D observation is what the loop perceives next. None: the
                simulated FR3 alone.
            planner: proposes, ranks, verifies and picks recoveries (``planning.planner``): the
                VLM planner, or by default the offline one (perception and the goal text).
            injections: failures for the cell to inject (``sim.injection.Injection``), for
                recovery demos; the critic has to notice them from the camera.
            resume: continue the interrupted episode this state was saved by (``planning.resume``), in
                its run directory ``runs_root/<episode_id>``, appending to its event log.
        """
        self.world = world
        self.task = task
        self.supervisor = supervisor
        self.cfg = cfg
        self.seed = seed
        self.listeners = list(listeners)
        self.progress = progress or (lambda msg: None)
        self.stop_event = threading.Event()
        self.paused = threading.Event()
        self.realtime_factor = realtime_factor
        self.kin = Fr3Kinematics(world.model)
        roles = world.roles(task, self.kin, injections=tuple(injections), seed=seed)
        self.controller = roles.controller
        self.imaginer: Imaginer = imaginer or world.default_imaginer()
        self.hand_estimator = roles.hand_estimator
        self.evaluator = roles.evaluator
        self.grasp_proposer = grasp_proposer
        self.hand_backend = hand_estimator
        self.segmenter = segmenter
        self.planner: Planner = planner or OfflinePlanner(task.goal, cfg.planner)
        self._resume = resume
        self.episode_id = resume.episode_id if resume is not None else new_episode_id(task.name, seed)
        self.log = EpisodeLog(Path(runs_root), self.episode_id, reopen=resume is not None)
        self.robot = robot_factory(self.log.dir) if robot_factory is not None else None
        self._external_obs: Observation | None = None
        self.injector = roles.injector
        self.timings: list[StepTiming] = []
        self._plan: list[Proposal] = []
        """Strategic mode: the best plan's actions not yet executed (the first is the current step's)."""
        self._planned = False
        """The current step executes an action of a strategic plan (8 fresh rollouts, not L)."""
        self._granted = 0
        """Recovery attempts the operator granted beyond ``max_recovery_attempts`` (each extends the step budget)."""
        self._stage_s: dict[str, float] = {"generate_s": 0.0, "score_s": 0.0}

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
            on_rollout=lambda n: self._emit("search_progress", step, None, done=n, total=total),
            segmenter=self.segmenter)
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

    def _recovery(self, step: int, obs: Observation, failed: tuple[Proposal, StepTarget], attempt: int,
                  regular: Proposal) -> Proposal:
        """After a failed step: the planner picks grasp (a normal step again) or a push toward the target frame."""
        failed_proposal, target = failed
        plan = self.planner.recovery_mode(obs, target, failed_proposal)
        self._emit("recovery_proposed", step, None, plan=plan, annotated=plan.annotated, target=target.frame)
        limit = self.cfg.planner.max_recovery_attempts
        answer = self._decide(decisions.recovery_request(step, attempt, plan, obs, limit))
        if attempt > limit:  # the operator granted one more attempt beyond the bound
            self._granted += 1
        plan = decisions.edited_recovery(answer, plan, obs)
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
            return regrasp_proposal(plan, failed_proposal, regular, attempt)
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

    def _handed_over_result(self, traj: JointTrajectory, after: Observation) -> ExecutionResult:
        """What the external controller's observation says of the handed-over motion: where the arm ended
        against where the checked trajectory ends (the controller reports joint angles, not a log)."""
        q_end = np.asarray(after.q, dtype=float)
        tcp_err = float(np.linalg.norm(self.kin.fk(q_end)[:3, 3] - self.kin.fk(traj.q[-1])[:3, 3]))
        return ExecutionResult(completed=True, stopped=False, duration_s=float(traj.duration),
                               max_tracking_error_rad=float(np.abs(q_end - traj.q[-1]).max()),
                               final_tcp_error_m=tcp_err, q_log=q_end[None, :], t_log=np.array([traj.duration]))

    def _hand_off(self, step: int, grounded: GroundedMotion, traj: JointTrajectory) -> Observation:
        """Give the validated step (its transforms and checked joint trajectory) to the external robot and
        wait for its observation."""
        robot = self.robot
        if robot is None:
            raise ConfigError(f"step {step}: no external robot to hand the motion to (robot_factory was None)")
        self.progress(f"step {step}: handed to the external robot ({robot.name}); waiting for its observation")
        ext = robot.execute(step, grounded.relative_ee_transforms, grounded.frame_indices, trajectory=traj)
        req = getattr(robot, "last_request", None)
        self._emit("handoff", step, {"robot": robot.name,
                                     "request": str(req.request_path) if req is not None else None,
                                     "request_id": req.request_id if req is not None else None,
                                     "image_size": [int(ext.rgb.shape[1]), int(ext.rgb.shape[0])],
                                     "has_depth": bool(np.any(ext.depth > 0))})
        self._external_obs = ext
        return ext

    def _save_progress(self, progress: LoopProgress) -> None:
        """Keep what ``novaplan resume`` needs to continue after this step (``planning.resume``)."""
        with self.world.lock:
            physics, sizes = capture_physics(self.world.model, self.world.data)
        state = ResumeState(episode_id=self.episode_id, task=self.task.name, seed=self.seed, progress=progress,
                            task_state=task_scalars(self.task), physics=physics,
                            model_sizes=(sizes[0], sizes[1], sizes[2], sizes[3]))
        try:
            save_state(self.log.dir, state)
        except OSError as exc:  # a full disk must not stop the robot; the run just cannot be resumed from here
            self._emit("resume_state_failed", progress.step, {"error": f"{type(exc).__name__}: {exc}"})

    def _restore(self, state: ResumeState) -> LoopProgress:
        """Put the world, the task's bookkeeping and the planner back where ``state`` was saved."""
        with self.world.lock:
            restore_physics(self.world.model, self.world.data, state)
        for k, v in state.task_state.items():
            if k in vars(self.task) and type(getattr(self.task, k)) is type(v):
                setattr(self.task, k, v)
        carried = state.progress
        moved = set_aside_interrupted(self.log.dir, carried.step)
        warmed = self._warm_planner(carried.step)
        self.log.event("episode_resumed", carried.step, episode_id=self.episode_id, from_step=carried.step + 1,
                       history=[p.record() for p in carried.history], last_failed=carried.last_failed,
                       set_aside=moved, planner_views=warmed, sim_time_s=float(self.world.data.time),
                       note="the failed step is planned afresh" if carried.last_failed else "")
        self.progress(f"resumed after step {carried.step} (set aside: {moved or 'nothing'})")
        return carried

    def _warm_planner(self, last_step: int) -> int:
        """Show the offline planner the recorded start views of the done steps (its receptacle and socket maps
        remember views in which a block did not hide them); returns how many views it saw."""
        if not isinstance(self.planner, OfflinePlanner):  # a VLM planner carries nothing between calls
            return 0
        seen = 0
        for k in range(1, last_step + 1):
            obs = recorded_observation(self.log.dir / f"step_{k:03d}")
            if obs is None:
                continue
            try:
                self.planner.structure(obs, ())
                seen += 1
            except NovaPlanError as exc:
                self.log.event("planner_warmup_skipped", k, error=f"{type(exc).__name__}: {exc}")
        return seen

    def _steps_held(self, verified: int) -> int:
        """The task's steps that hold, from the cell's evaluator (ground truth, reported, never decided on);
        without one, ``verified``: the steps verification passed."""
        return self.evaluator.steps_succeeded() if self.evaluator is not None else verified

    def run(self, max_steps: int | None = None) -> EpisodeResult:
        """Run the episode to the goal, an abort or an error; ``max_steps`` caps the executed steps."""
        t0 = time.time()
        self.world.start_episode(self.task, self.seed)
        if self.evaluator is not None:
            self.evaluator.reset()
        if self._resume is None:
            self.log.event("episode_started", 0, episode_id=self.episode_id, task=self.task.name,
                           goal=self.task.goal, seed=self.seed, config=self.cfg.to_dict(),
                           robot_source=self.world.scene.info.robot_source)
            carried = LoopProgress()
        else:
            carried = self._restore(self._resume)
        steps_done, recoveries, error, success = carried.steps_done, carried.recoveries, None, False
        recovered, executed = carried.recovered, carried.executed
        critic = dict.fromkeys(CRITIC_OUTCOMES, 0)  # the critic against ground truth (reported, never decided on)
        self.timings = list(carried.timings)
        self._plan, self._planned = list(carried.plan), carried.planned
        # each step may fail and be recovered max_recovery_attempts times; one more attempt after that
        # pauses for the operator (``_recovery``), who may grant it
        budget = self.task.steps_total * (1 + self.cfg.planner.max_recovery_attempts) + 1
        max_steps = budget if max_steps is None else min(max_steps, budget)
        self._granted = carried.granted
        step = carried.step
        try:
            last_failed = carried.last_failed
            history: list[Proposal] = list(carried.history)
            constraint = carried.constraint
            # a resumed failed step is planned afresh (its target's analysis is not kept; ``planning.resume``)
            failed: tuple[Proposal, StepTarget] | None = None
            attempts = carried.attempts
            if self._resume is None:
                self._save_progress(carried)
            while step < max_steps + self._granted:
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
                self.log.event("proposal", step, **proposal.record(), planner=self.planner.name,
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
                handed: Observation | None = None
                if self.robot is not None and not self.world.mirrors_external_robot:
                    handed = self._hand_off(step, grounded, traj)  # the external controller runs the checked samples
                    result = self._handed_over_result(traj, handed)
                else:
                    result = self._execute(step, proposal, traj)
                timing["execute_s"] = time.time() - t
                atomic_save_npz(self.log.step_dir(step) / "executed.npz", t=result.t_log, q=result.q_log,
                         completed=result.completed, stopped=result.stopped)
                self._emit("executed", step, {"completed": result.completed, "stopped": result.stopped,
                                              "duration_s": result.duration_s,
                                              "final_tcp_error_m": result.final_tcp_error_m})
                self._check_stop()
                t = time.time()
                if handed is not None:
                    after = handed
                else:
                    after = self.world.observe()
                    if self.robot is not None:
                        after = self._hand_off(step, grounded, traj)
                self.log.write_image(step, "after.png", after.rgb)
                target = StepTarget(frame=chosen.frames[-1], analysis=analysis)
                verdict: Verdict = self.planner.verify(obs, after, target, proposal)
                # ``after`` (the post-motion observation) lets a viewer refresh its 3D cloud.
                self._emit("verification", step, None, start=obs.rgb, current=after.rgb, target=target.frame,
                           success=verdict.success, reason=verdict.reason, after=after)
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
                truth = self._steps_held(len(history))
                judged = critic_outcome(verdict.success, truth, len(history)) if self.evaluator is not None else None
                if judged is not None:
                    critic[judged] += 1
                self._emit("verified", step, {"success": verdict.success, "reason": verdict.reason,
                                              "error_m": verdict.error_m, "ground_truth_steps": truth,
                                              "critic_vs_truth": judged},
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
                self._save_progress(LoopProgress(
                    step=step, history=tuple(history), constraint=constraint,
                    failed=failed[0] if failed is not None else None,
                    failed_frame=failed[1].frame if failed is not None else None, attempts=attempts,
                    last_failed=last_failed, plan=tuple(self._plan), planned=self._planned, granted=self._granted,
                    recoveries=recoveries, recovered=recovered, executed=executed, steps_done=steps_done,
                    timings=tuple(self.timings)))
            steps_done = self._steps_held(steps_done)
            success = steps_done >= self.task.steps_total
        except Exception as exc:  # the log survives every failure
            error = f"{type(exc).__name__}: {exc}"
            kind = "aborted" if isinstance(exc, EpisodeAborted) else "error"
            self._emit(kind, step, {"message": error, "error_type": type(exc).__name__,
                                    "traceback": traceback.format_exc()},
                       message=error, error_type=type(exc).__name__)
            steps_done = self._steps_held(steps_done)
            success = steps_done >= self.task.steps_total  # ground truth: the goal may stand all the same
        wall = time.time() - t0
        res = EpisodeResult(
            episode_id=self.episode_id, success=success, steps_completed=steps_done,
            steps_total=self.task.steps_total, recoveries=recoveries, wall_s=wall, dir=str(self.log.dir),
            recoveries_succeeded=recovered, executed_steps=executed,
            error=error, timings=tuple(self.timings), critic=critic if self.evaluator is not None else None,
        )
        self._emit("episode_done", step, {**res.to_json(), "error": error}, success=success, steps_completed=steps_done)
        self.log.write_json(self.log.dir / "closed_loop_summary.json", {**res.to_json(), "error": error,
                            "task": self.task.name, "goal": self.task.goal, "seed": self.seed,
                            "timings": [t.__dict__ for t in self.timings]})
        self.log.close()
        return res
