"""What every stage of the episode loop shares: its records, and the plumbing to listeners and the supervisor.

``EpisodeRunner`` (``planning.loop``) is assembled from this base and the stage mixins
(``loop_candidates``: imagine, score, choose; ``loop_grounding``: ground, grasp, plan the motion).
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from novaplan_core.config import NovaPlanConfig
from novaplan_core.episode import EpisodeLog
from novaplan_core.errors import (
    EpisodeAborted,
)
from novaplan_core.perception.props import receptacle_kind
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.planning.imagination import Imaginer
from novaplan_core.planning.planner import Planner
from novaplan_core.planning.roles import Cell, Evaluator, RolloutHandEstimator, Task
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.supervisor import Decision, DecisionRequest, Supervisor

Listener = Callable[["EpisodeEvent"], None]
VIEWER_TICK_S = 1.0 / 60.0
"""Simulated time between listener ticks while a paced (watched) step executes, s: a viewer redraws at
up to 60 Hz."""
HEADLESS_TICK_S = 0.05
"""The same when nobody watches (``realtime_factor`` 0): enough for the task's watch hook (>= 10 Hz)."""
PAUSE_POLL_S = 0.05
"""How often a paused motion checks for resume or E-STOP, seconds."""
MAX_REGENERATIONS = 6
"""Fresh candidate batches per step before the episode gives up."""


def scene_body(name: str) -> str:
    """The simulated cell's body for an object name: "red block" -> block_red, "blue cup" -> cup_blue.

    The safety layer's model of the cell uses it (the decision path never reads poses from it).
    """
    words = name.lower().replace("_", " ").replace("-", " ").split()
    kind = receptacle_kind(name) or next((k for w, k in _BODY_KINDS if w in words), "block")
    return f"{'cup' if kind == 'container' else kind}_{colour_of(name)}"


_BODY_KINDS = (("drawer", "drawer"), ("can", "can"), ("board", "fmb_base"), ("u", "u"), ("bar", "bar"),
               ("arch", "arch"))
"""Name word -> body kind of the simulated cell (``sim.props`` names bodies ``<kind>_<colour>``)."""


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
    critic: dict[str, int] | None = None
    """The critic's verdicts against the cell's ground truth, counted per executed step (``CRITIC_OUTCOMES``
    keys); None without an evaluator. A resumed episode counts the steps after the resume."""

    def to_json(self) -> dict:
        out = {
            "episode_id": self.episode_id, "success": self.success, "steps_completed": self.steps_completed,
            "steps_total": self.steps_total, "recoveries": self.recoveries,
            "recoveries_succeeded": self.recoveries_succeeded, "executed_steps": self.executed_steps,
            "wall_s": round(self.wall_s, 2), "dir": self.dir,
        }
        if self.critic is not None:
            out["critic"] = dict(self.critic)
        return out


CRITIC_OUTCOMES = ("true_pos", "false_pos", "false_neg", "true_neg")
"""How a step's verdict compares with the ground truth: said done and done, said done but not, said failed but
done, said failed and not done."""


def critic_outcome(said_done: bool, steps_held: int, steps_believed: int) -> str:
    """One of ``CRITIC_OUTCOMES`` for a step's verdict (bookkeeping from an evaluator: never a decision).

    Args:
        said_done: the verdict the loop acted on.
        steps_held: the task's steps that hold in the true state after the step.
        steps_believed: the steps the loop counts as done after the verdict (this one included when said done).
    """
    if said_done:
        return "true_pos" if steps_held >= steps_believed else "false_pos"
    return "false_neg" if steps_held > steps_believed else "true_neg"



class LoopBase:
    """State and plumbing of a running episode (set up by ``EpisodeRunner.__init__``)."""

    world: Cell
    task: Task
    supervisor: Supervisor
    cfg: NovaPlanConfig
    seed: int
    listeners: list[Listener]
    progress: Callable[[str], None]
    stop_event: threading.Event
    realtime_factor: float
    kin: Fr3Kinematics
    imaginer: Imaginer
    hand_estimator: RolloutHandEstimator
    evaluator: Evaluator | None
    hand_backend: Any
    segmenter: Any
    """Masks of the tracked object in rollouts (``Segmenter``); None: the palette."""
    grasp_proposer: Any
    planner: Planner
    log: EpisodeLog
    paused: threading.Event
    """Set: the executing motion holds at its next tick (the arm keeps its pose) until cleared."""
    _stage_s: dict[str, float]
    _planned: bool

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
                       rollout_id=decision.rollout_id, note=decision.note, data=dict(decision.data))
        if decision.action == "abort":
            raise EpisodeAborted(f"step {request.step}: aborted at {request.kind} ({decision.note or 'no note'})")
        return decision

    def _pacer(self, step: int) -> Callable[[float], None]:
        """Tick callback: tell listeners the world moved, and keep sim time near wall time if asked."""
        t_wall0, t_sim0 = time.monotonic(), None

        evaluator = self.evaluator

        def tick(t_sim: float) -> None:
            nonlocal t_sim0, t_wall0
            if t_sim0 is None:
                t_sim0 = t_sim
            if evaluator is not None:  # ground-truth bookkeeping of the task's success check (never a decision)
                evaluator.watch()
            self._emit("tick", step)
            if self.paused.is_set():  # hold here: the controller steps no physics until resumed or stopped
                t_held = time.monotonic()
                self._emit("paused", step, {"sim_time_s": t_sim})
                while self.paused.is_set() and not self.stop_event.is_set():
                    self.stop_event.wait(PAUSE_POLL_S)
                t_wall0 += time.monotonic() - t_held  # the pause does not count as time to catch up
                self._emit("resumed", step, {"held_s": time.monotonic() - t_held})
            if self.realtime_factor > 0:
                ahead = (t_sim - t_sim0) / self.realtime_factor - (time.monotonic() - t_wall0)
                if ahead > 0:
                    self.stop_event.wait(ahead)
        return tick

    def _check_stop(self) -> None:
        if self.stop_event.is_set():
            raise EpisodeAborted("E-STOP")

