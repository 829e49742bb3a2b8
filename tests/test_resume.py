"""Resume state: the physics continues exactly, the carried loop state round-trips, and the refusals say why."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from novaplan_core.episode import EpisodeLog
from novaplan_core.planning.loop_base import StepTiming
from novaplan_core.planning.postprocess import ConstraintContext, Ordering
from novaplan_core.planning.resume import (
    STATE_FILE,
    LoopProgress,
    ResumeError,
    ResumeState,
    capture_physics,
    check_resumable,
    load_state,
    restore_physics,
    save_state,
    set_aside_interrupted,
)
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal


def _state(world: SimWorld, episode_id: str, progress: LoopProgress) -> ResumeState:
    physics, sizes = capture_physics(world.model, world.data)
    return ResumeState(episode_id=episode_id, task="block_stacking", seed=0, progress=progress,
                       task_state={"poured": True, "max_tilt_over_pot_deg": 12.5}, physics=physics,
                       model_sizes=(sizes[0], sizes[1], sizes[2], sizes[3]))


def _push(world: SimWorld, steps: int) -> np.ndarray:
    """Step the physics with a fixed torque on the arm; the qpos after."""
    adr = np.asarray(world.scene.arm_actuators)
    for _ in range(steps):
        world.data.ctrl[adr] = 3.0
        mujoco.mj_step(world.model, world.data)
    return world.data.qpos.copy()


def test_restored_physics_continues_exactly_as_the_original(tmp_path):
    world = SimWorld(0)
    _push(world, 150)  # the arm and the blocks in motion, contacts active
    log = EpisodeLog(tmp_path, "ep")
    save_state(log.dir, _state(world, "ep", LoopProgress(step=1)))
    qvel_then = world.data.qvel.copy()
    expected = _push(world, 300)

    other = SimWorld(3)  # another layout: everything must come from the saved state
    state = load_state(log.dir)
    restore_physics(other.model, other.data, state)
    assert np.array_equal(other.data.qvel, qvel_then)
    assert np.array_equal(_push(other, 300), expected)  # bit for bit: the resumed world is the same world


def test_the_carried_loop_state_round_trips(tmp_path):
    world = SimWorld(0)
    frame = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    done = Proposal("put the blue block on the red block", "blue block", "1 of 3", target_object="red block")
    push = Proposal("push the green block left", "green block", mode="non_prehensile", contact_finger="index",
                    video_prompt="CONTACT FINGER: index", goal_frame=frame, contact_px=(12.5, 30.0),
                    first_frame=frame[::-1].copy())
    progress = LoopProgress(
        step=2, history=(done,), constraint=ConstraintContext((Ordering("red block", "blue block", "under"),), "n"),
        failed=push, failed_frame=frame, attempts=1, last_failed=True, plan=(push, done), planned=True, granted=1,
        recoveries=1, recovered=0, executed=2, steps_done=1, timings=(StepTiming(generate_s=1.5, execute_s=2.0),))
    log = EpisodeLog(tmp_path, "ep")
    save_state(log.dir, _state(world, "ep", progress))
    back = load_state(log.dir)
    p = back.progress
    assert (back.episode_id, back.task, back.seed) == ("ep", "block_stacking", 0)
    assert back.task_state == {"poured": True, "max_tilt_over_pot_deg": 12.5}
    assert p.history == (done,) and p.plan == (push, done) and p.failed == push
    assert np.array_equal(p.plan[0].goal_frame, frame) and np.array_equal(p.failed.first_frame, frame[::-1])
    assert np.array_equal(p.failed_frame, frame)
    assert p.constraint == progress.constraint
    assert (p.step, p.attempts, p.last_failed, p.planned, p.granted, p.recoveries, p.executed, p.steps_done) == \
        (2, 1, True, True, 1, 1, 2, 1)
    assert p.timings == progress.timings


def test_resume_refuses_and_says_why(tmp_path):
    world = SimWorld(0)
    with pytest.raises(ResumeError, match="not a run directory"):
        check_resumable(tmp_path)
    log = EpisodeLog(tmp_path, "ep")
    with pytest.raises(ResumeError, match="no completed step state"):
        check_resumable(log.dir)
    save_state(log.dir, _state(world, "ep", LoopProgress(step=1)))
    assert check_resumable(log.dir).progress.step == 1
    # another version's layout
    from novaplan_core.atomic import atomic_save_npz, load_npz

    arrays = load_npz(log.dir / STATE_FILE)
    meta = json.loads(str(arrays["meta"]))
    atomic_save_npz(log.dir / STATE_FILE, **{**arrays, "meta": np.array(json.dumps({**meta, "format": 99}))})
    with pytest.raises(ResumeError, match="resume format 99"):
        check_resumable(log.dir)
    # a torn state
    data = (log.dir / STATE_FILE).read_bytes()
    (log.dir / STATE_FILE).write_bytes(data[: len(data) // 2])
    with pytest.raises(ResumeError, match="torn"):
        check_resumable(log.dir)
    # the state of another episode
    save_state(log.dir, _state(world, "other", LoopProgress(step=1)))
    with pytest.raises(ResumeError, match="belongs to episode 'other'"):
        check_resumable(log.dir)
    # a finished episode
    log.write_json(log.dir / "closed_loop_summary.json", {"success": True})
    with pytest.raises(ResumeError, match="is complete"):
        check_resumable(log.dir)
    # another scene
    small = ResumeState(episode_id="ep", task="x", seed=0, progress=LoopProgress(), task_state={},
                        physics={"state": np.zeros(3)}, model_sizes=(1, 1, 0, 0))
    with pytest.raises(ResumeError, match="scene differs"):
        restore_physics(world.model, world.data, small)


def test_the_interrupted_steps_are_set_aside(tmp_path):
    log = EpisodeLog(tmp_path, "ep")
    for k in (1, 2, 3):
        log.write_json(log.step_dir(k) / "x.json", {"k": k})
    assert set_aside_interrupted(log.dir, 1) == ["interrupted/step_002.1", "interrupted/step_003.1"]
    log.step_dir(2)
    assert set_aside_interrupted(log.dir, 1) == ["interrupted/step_002.2"]
    assert sorted(p.name for p in log.dir.glob("step_*")) == ["step_001"]


def test_the_cli_says_why_it_cannot_resume_in_one_line(tmp_path):
    log = EpisodeLog(tmp_path, "20260101_000000_block_stacking_s0_abcdef")
    log.close()
    out = subprocess.run([sys.executable, "-m", "app.cli", "resume", str(log.dir)], capture_output=True, text=True,
                         cwd=Path(__file__).parents[1], timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot resume" in lines[0] and "no completed step state" in lines[0], out.stderr
