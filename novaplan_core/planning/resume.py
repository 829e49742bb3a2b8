"""What an interrupted episode needs to continue: saved after every completed step, read by ``novaplan resume``.

At the end of every completed step (and once right after the world's reset, as step 0) the loop
writes ``<run>/resume_state.npz`` atomically: one ``meta`` JSON record and the arrays beside it.

    meta                 format, package version, episode id, task, seed, the loop's carried state
                         (step index, history of done proposals, ordering constraints, the failed
                         step's proposal, recovery attempts, the strategic plan left, counters,
                         per-step timings) and the task's scalar bookkeeping (e.g. water_plant's
                         ``poured``)
    physics_state        MuJoCo's full integration state (``mj_getState``, ``mjSTATE_INTEGRATION``:
                         time, qpos, qvel, act, warm start, ctrl, mocap ...)
    physics_qpos/qvel/act/ctrl   the same, readable without MuJoCo's layout
    <owner>_<k>_goal_frame / _first_frame   (H, W, 3) uint8 images of recovery proposals

Rollout seeds are a function of (episode seed, step, candidate) (``loop_candidates``), so the
resumed step imagines what the interrupted one would have. Not kept: the failed step's
``StepTarget.analysis`` (the offline critic's measurements of the rollout it executed); a step
resumed after a failed one is planned afresh from the camera, counted as a recovery.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

import novaplan_core
from novaplan_core.atomic import TornArtifact, atomic_save_npz, load_npz, load_rgb
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import NovaPlanError
from novaplan_core.planning.loop_base import StepTiming
from novaplan_core.planning.postprocess import ConstraintContext, Ordering
from novaplan_core.recording_artifacts import OBSERVATION_FILE, read_observation
from novaplan_core.types import Observation, Proposal

RESUME_FORMAT = 1
"""Layout version of ``resume_state.npz``; a different one cannot be resumed."""
STATE_FILE = "resume_state.npz"
SUMMARY_FILE = "closed_loop_summary.json"
PHYSICS_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
"""What of ``MjData`` is saved: everything ``mj_step`` integrates from."""
INTERRUPTED_DIR = "interrupted"
"""Where a resume moves the step directories of the step that was interrupted (kept as evidence)."""


class ResumeError(NovaPlanError):
    """An episode cannot be resumed; the message says why in one line."""


@dataclass(frozen=True)
class LoopProgress:
    """The closed loop's carried state at the end of a completed step."""

    step: int = 0
    """Last completed step (0: none yet, right after the reset)."""
    history: tuple[Proposal, ...] = ()
    """Proposals of the steps verified done, in order (the planner's history)."""
    constraint: ConstraintContext | None = None
    """Ordering constraints carried to the next proposal."""
    failed: Proposal | None = None
    """The last step failed its check: the proposal it ran (its recovery target is not kept)."""
    failed_frame: np.ndarray | None = field(default=None, repr=False, compare=False)
    """(H, W, 3) uint8 planned last frame of the failed step, or None."""
    attempts: int = 0
    """Recovery attempts made for the failed step."""
    last_failed: bool = False
    plan: tuple[Proposal, ...] = ()
    """Strategic mode: the searched plan's actions not yet executed."""
    planned: bool = False
    granted: int = 0
    """Recovery attempts the operator granted beyond the bound."""
    recoveries: int = 0
    recovered: int = 0
    executed: int = 0
    steps_done: int = 0
    """Steps of the task done on the simulator's ground truth."""
    timings: tuple[StepTiming, ...] = ()


@dataclass(frozen=True)
class ResumeState:
    """Everything ``novaplan resume`` restores, as read from a run directory."""

    episode_id: str
    task: str
    seed: int
    progress: LoopProgress
    task_state: dict[str, bool | int | float]
    """Scalar attributes of the task object (ground-truth bookkeeping its ``watch`` keeps)."""
    physics: dict[str, np.ndarray]
    """``state`` (mjSTATE_INTEGRATION vector) and ``qpos``, ``qvel``, ``act``, ``ctrl``, ``time``."""
    model_sizes: tuple[int, int, int, int]
    """(nq, nv, na, nu) of the model the state belongs to."""
    version: str = novaplan_core.__version__
    format: int = RESUME_FORMAT


# -- values <-> records -------------------------------------------------------------------------------


def _proposal_record(p: Proposal, key: str, arrays: dict[str, np.ndarray]) -> dict:
    rec = p.record()
    for name in ("goal_frame", "first_frame"):
        img = getattr(p, name)
        if img is not None:
            arrays[f"{key}_{name}"] = np.asarray(img, np.uint8)
    return rec


def _proposal(rec: dict, key: str, arrays: dict[str, np.ndarray]) -> Proposal:
    px = rec.get("contact_px")
    return Proposal(
        action=str(rec["action"]), track_object=str(rec["track_object"]), reasoning=str(rec.get("reasoning") or ""),
        target_object=rec.get("target_object"), mode=str(rec.get("mode") or "grasp"),
        contact_finger=rec.get("contact_finger"), video_prompt=rec.get("video_prompt"),
        goal_frame=arrays.get(f"{key}_goal_frame"), contact_px=(float(px[0]), float(px[1])) if px else None,
        first_frame=arrays.get(f"{key}_first_frame"),
    )


def _constraint_record(c: ConstraintContext | None) -> dict | None:
    if c is None:
        return None
    return {"orderings": [[o.first, o.then, o.reason] for o in c.orderings], "notes": c.notes}


def _constraint(rec: dict | None) -> ConstraintContext | None:
    if rec is None:
        return None
    return ConstraintContext(tuple(Ordering(str(a), str(b), str(r)) for a, b, r in rec["orderings"]), str(rec["notes"]))


def task_scalars(task: object) -> dict[str, bool | int | float]:
    """The task object's bool/int/float attributes (its ground-truth bookkeeping)."""
    return {k: v for k, v in vars(task).items() if type(v) in (bool, int, float)}


def capture_physics(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[dict[str, np.ndarray], tuple[int, ...]]:
    """(arrays, (nq, nv, na, nu)) of the live state (the caller holds the world's lock)."""
    state = np.empty(mujoco.mj_stateSize(model, PHYSICS_SPEC))
    mujoco.mj_getState(model, data, state, PHYSICS_SPEC)
    arrays = {"state": state, "qpos": data.qpos.copy(), "qvel": data.qvel.copy(), "act": data.act.copy(),
              "ctrl": data.ctrl.copy(), "time": np.array(float(data.time))}
    return arrays, (int(model.nq), int(model.nv), int(model.na), int(model.nu))


def restore_physics(model: mujoco.MjModel, data: mujoco.MjData, state: ResumeState) -> None:
    """Put the saved state into ``data`` (the caller holds the world's lock).

    Raises:
        ResumeError: the model's sizes differ from those the state was saved with.
    """
    sizes = (int(model.nq), int(model.nv), int(model.na), int(model.nu))
    if sizes != state.model_sizes:
        raise ResumeError(f"the scene differs from the one the run was made in: (nq, nv, na, nu) {sizes} now, "
                          f"{state.model_sizes} saved")
    vec = np.asarray(state.physics["state"], np.float64)
    if vec.shape != (mujoco.mj_stateSize(model, PHYSICS_SPEC),):
        raise ResumeError(f"saved physics state has {vec.shape} values; this MuJoCo expects "
                          f"{mujoco.mj_stateSize(model, PHYSICS_SPEC)}")
    mujoco.mj_setState(model, data, vec, PHYSICS_SPEC)
    mujoco.mj_forward(model, data)


def save_state(run_dir: Path, state: ResumeState) -> Path:
    """Write ``run_dir/resume_state.npz`` atomically; returns its path."""
    p = state.progress
    arrays: dict[str, np.ndarray] = {f"physics_{k}": np.asarray(v) for k, v in state.physics.items()}
    if p.failed_frame is not None:
        arrays["failed_frame"] = np.asarray(p.failed_frame, np.uint8)
    progress = {
        "step": p.step, "history": [_proposal_record(h, f"history_{i}", arrays) for i, h in enumerate(p.history)],
        "constraint": _constraint_record(p.constraint),
        "failed": _proposal_record(p.failed, "failed", arrays) if p.failed is not None else None,
        "attempts": p.attempts, "last_failed": p.last_failed,
        "plan": [_proposal_record(a, f"plan_{i}", arrays) for i, a in enumerate(p.plan)],
        "planned": p.planned, "granted": p.granted, "recoveries": p.recoveries, "recovered": p.recovered,
        "executed": p.executed, "steps_done": p.steps_done, "timings": [t.__dict__ for t in p.timings],
    }
    meta = {"format": state.format, "version": state.version, "episode_id": state.episode_id, "task": state.task,
            "seed": state.seed, "progress": progress, "task_state": state.task_state,
            "model_sizes": list(state.model_sizes)}
    arrays["meta"] = np.array(json.dumps(meta))
    return atomic_save_npz(Path(run_dir) / STATE_FILE, **arrays)


def load_state(run_dir: Path) -> ResumeState:
    """The run's last saved state.

    Raises:
        ResumeError: the run has no state (it predates resuming or was killed before its first reset
            was saved), the state is torn, or it was written by an incompatible version.
    """
    path = Path(run_dir) / STATE_FILE
    if not path.is_file():
        raise ResumeError(f"{run_dir} has no completed step state ({STATE_FILE}); it was made before episodes "
                          "could be resumed, or killed before its first reset was saved")
    try:
        arrays = load_npz(path)
    except TornArtifact as exc:
        raise ResumeError(str(exc)) from exc
    if "meta" not in arrays:
        raise ResumeError(f"{path} has no meta record; keys: {sorted(arrays)}")
    meta = json.loads(str(arrays["meta"]))
    if meta.get("format") != RESUME_FORMAT:
        raise ResumeError(f"{path} has resume format {meta.get('format')!r} (novaplan {meta.get('version')}); "
                          f"this novaplan {novaplan_core.__version__} reads format {RESUME_FORMAT}")
    pr = meta["progress"]
    failed = _proposal(pr["failed"], "failed", arrays) if pr.get("failed") else None
    progress = LoopProgress(
        step=int(pr["step"]), history=tuple(_proposal(h, f"history_{i}", arrays) for i, h in enumerate(pr["history"])),
        constraint=_constraint(pr.get("constraint")), failed=failed, failed_frame=arrays.get("failed_frame"),
        attempts=int(pr["attempts"]), last_failed=bool(pr["last_failed"]),
        plan=tuple(_proposal(a, f"plan_{i}", arrays) for i, a in enumerate(pr["plan"])),
        planned=bool(pr["planned"]), granted=int(pr["granted"]), recoveries=int(pr["recoveries"]),
        recovered=int(pr["recovered"]), executed=int(pr["executed"]), steps_done=int(pr["steps_done"]),
        timings=tuple(StepTiming(**t) for t in pr["timings"]),
    )
    physics = {k[len("physics_"):]: v for k, v in arrays.items() if k.startswith("physics_")}
    if "state" not in physics:
        raise ResumeError(f"{path} has no physics state; keys: {sorted(arrays)}")
    sizes = tuple(int(x) for x in meta["model_sizes"])
    return ResumeState(
        episode_id=str(meta["episode_id"]), task=str(meta["task"]), seed=int(meta["seed"]), progress=progress,
        task_state=dict(meta.get("task_state") or {}), physics=physics,
        model_sizes=(sizes[0], sizes[1], sizes[2], sizes[3]), version=str(meta.get("version")),
        format=int(meta["format"]),
    )


def check_resumable(run_dir: Path) -> ResumeState:
    """The state to resume ``run_dir`` from, after checking the episode did not end.

    Raises:
        ResumeError: not a run directory, the episode ended (its summary is written), or ``load_state``'s reasons.
    """
    run = Path(run_dir)
    if not (run / "events.jsonl").is_file():
        raise ResumeError(f"{run} is not a run directory: it has no events.jsonl")
    if (run / SUMMARY_FILE).is_file():
        try:
            summary: Any = json.loads((run / SUMMARY_FILE).read_text(encoding="utf-8"))
        except ValueError:
            summary = {}
        outcome = ("success" if summary.get("success") else "failure") if isinstance(summary, dict) else "?"
        error = summary.get("error") if isinstance(summary, dict) else None
        raise ResumeError(f"{run.name} is complete ({outcome}{f', {error}' if error else ''}; "
                          f"{SUMMARY_FILE} is written); nothing to resume")
    state = load_state(run)
    if state.episode_id != run.name:
        raise ResumeError(f"{run}/{STATE_FILE} belongs to episode {state.episode_id!r}, not {run.name!r}")
    return state


def recorded_observation(step_dir: Path) -> Observation | None:
    """A step's start observation rebuilt from ``start.png`` and ``observation.npz``; None if either is
    missing or torn."""
    sd = Path(step_dir)
    if not (sd / "start.png").is_file() or not (sd / OBSERVATION_FILE).is_file():
        return None
    try:
        rgb, rec = load_rgb(sd / "start.png"), read_observation(sd)
    except TornArtifact:
        return None
    if rec is None or rgb.shape[:2] != rec.depth.shape:
        return None
    K = rec.K
    intr = CameraIntrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                            width=rec.width, height=rec.height)
    return Observation(rgb=rgb, depth=rec.depth, intrinsics=intr, T_world_cam=rec.T_world_cam, q=rec.q,
                       gripper=rec.gripper, time_s=rec.time_s)


def set_aside_interrupted(run_dir: Path, last_completed: int) -> list[str]:
    """Move the step directories after ``last_completed`` to ``interrupted/`` (the resumed run redoes them).

    Returns:
        The moved directories' new paths, relative to ``run_dir``.
    """
    run = Path(run_dir)
    moved = []
    for d in sorted(run.glob("step_[0-9][0-9][0-9]")):
        if d.is_dir() and d.name[5:].isdigit() and int(d.name[5:]) > last_completed:
            k = 1
            while (dest := run / INTERRUPTED_DIR / f"{d.name}.{k}").exists():
                k += 1
            dest.parent.mkdir(exist_ok=True)
            d.rename(dest)
            moved.append(str(dest.relative_to(run)))
    return moved


__all__ = ["RESUME_FORMAT", "STATE_FILE", "LoopProgress", "ResumeError", "ResumeState", "capture_physics",
           "check_resumable", "load_state", "recorded_observation", "restore_physics", "save_state", "set_aside_interrupted",
           "task_scalars"]
