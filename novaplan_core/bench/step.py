"""``novaplan bench step``: one greedy block-stacking step, per stage, against its render floor.

Each repeat runs the first step of a ``block_stacking`` episode (seed ``seed``, the same step
every time) headless under the auto-approving supervisor, with ``rollouts`` rollouts per
proposal, and reads the step's stage times from the loop's own record (``StepTiming``, the
``"timings"`` of ``closed_loop_summary.json``). ``total`` is the step's wall time, from its
observation event to its ``step_done`` event, so it holds the stages and what lies between them
(proposing, logging).

The reference, measured in the same run and interleaved with the steps (so both see the same
load), is the render floor: rendering ``rollouts x num_frames`` frames with the world's own
camera renderer (the one the simulated video model draws every rollout frame with) at the
camera's resolution, and nothing else: no scripting, physics, hand, flaws or depth model. A
step can be no faster than the frames its rollouts need; ``total_over_render_floor`` says how far
from that the step is.
"""

from __future__ import annotations

import dataclasses
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import mujoco

from novaplan_core.bench.machine import machine_record
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, NovaPlanError

STAGES = ("generate", "score", "regenerate", "ground", "plan", "execute", "verify")
"""The loop's stages, as named in ``StepTiming`` without the ``_s`` (``regenerate``: re-imagining)."""
TARGET_TOTAL_OVER_RENDER_FLOOR = 3.5
"""Issue 17's target: a step within 3.5x of the time to render its rollouts' frames."""


def render_floor_seconds(world, frames: int) -> float:
    """Seconds to render ``frames`` RGB-D frames of the world's start state with its camera, nothing else."""
    data = mujoco.MjData(world.model)
    with world.lock:
        data.qpos[:] = world.data.qpos
        data.qvel[:] = world.data.qvel
    mujoco.mj_forward(world.model, data)
    t = time.perf_counter()
    for _ in range(frames):
        world.render(data)
    return time.perf_counter() - t


def run_step_benchmark(
    repeats: int = 5, seed: int = 0, *, rollouts: int = 4, cfg: NovaPlanConfig | None = None,
    runs_dir: Path | None = None, progress: Callable[[str], None] | None = None,
) -> dict:
    """Time ``repeats`` first steps of block stacking and as many render floors; the benchmark JSON.

    Args:
        rollouts: L, rollouts per proposal (overrides ``cfg.planner.rollouts_per_proposal``).
        cfg: configuration (default ``NovaPlanConfig()``); a test may shorten the videos with it.
        runs_dir: where the steps' run directories go (default: a temporary directory, removed).

    Returns:
        {"machine", "repeats", "seed", "rollouts", "frames", "image", "median_s": {stage: s, "total": s},
        "render_floor_s", "total_over_render_floor", "stages_sum_s", "per_repeat": [...], "target"}.
    """
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.planning.rollout_pool import join_rollout_workers
    from novaplan_core.sim.tasks import make_task, world_for
    from novaplan_core.supervisor import AutoSupervisor

    if repeats < 1 or rollouts < 1:
        raise ConfigError(f"repeats={repeats} and rollouts={rollouts} must both be >= 1")
    say = progress or (lambda _m: None)
    machine = machine_record()
    base = cfg or NovaPlanConfig()
    cfg = dataclasses.replace(base, planner=dataclasses.replace(base.planner, rollouts_per_proposal=rollouts))
    frames = cfg.planner.num_frames
    tmp = tempfile.TemporaryDirectory(prefix="novaplan_bench_step_") if runs_dir is None else None
    root = Path(tmp.name) if tmp is not None else Path(runs_dir or ".")
    world = None
    per_repeat: list[dict] = []
    try:
        for k in range(repeats):
            task = make_task("block_stacking", seed)
            world = world_for(task, seed, world)
            marks: dict[str, float] = {}

            def mark(ev, marks: dict[str, float] = marks) -> None:
                if ev.step == 1 and ev.kind in ("observation", "step_done") and ev.kind not in marks:
                    marks[ev.kind] = time.perf_counter()

            say(f"step {k + 1}/{repeats}: block_stacking seed {seed}, {rollouts} rollouts x {frames} frames")
            runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=root, seed=seed,
                                   listeners=[mark], progress=lambda m: say(f"  {m}"))
            res = runner.run(max_steps=1)
            if not res.timings or "step_done" not in marks or "observation" not in marks:
                raise NovaPlanError(f"bench step: the step did not complete (error: {res.error}); "
                                    f"its run directory is {res.dir}")
            timing = res.timings[0]
            row = {name: round(getattr(timing, f"{name}_s"), 4) for name in STAGES}
            row["total"] = round(marks["step_done"] - marks["observation"], 4)
            say(f"render floor {k + 1}/{repeats}: {rollouts} x {frames} frames at the camera's resolution")
            world.start_episode(task, seed)
            row["render_floor"] = round(render_floor_seconds(world, rollouts * frames), 4)
            row["step_success"] = res.steps_completed >= 1
            per_repeat.append(row)
            say(f"  total {row['total']:.2f} s, render floor {row['render_floor']:.2f} s")
    finally:
        join_rollout_workers()
        if tmp is not None:
            tmp.cleanup()
    K = world.scene.intrinsics if world is not None else None
    medians = {name: round(statistics.median(r[name] for r in per_repeat), 4) for name in (*STAGES, "total")}
    floor = round(statistics.median(r["render_floor"] for r in per_repeat), 4)
    ratio = round(medians["total"] / floor, 2) if floor > 0 else None
    return {
        "machine": machine,
        "repeats": repeats,
        "seed": seed,
        "task": "block_stacking",
        "rollouts": rollouts,
        "frames": frames,
        "image": [K.width, K.height] if K is not None else None,
        "median_s": medians,
        "stages_sum_s": round(sum(medians[n] for n in STAGES), 4),
        "render_floor_s": floor,
        "total_over_render_floor": ratio,
        "target": {"total_over_render_floor": TARGET_TOTAL_OVER_RENDER_FLOOR},
        "target_met": ratio is not None and ratio <= TARGET_TOTAL_OVER_RENDER_FLOOR,
        "per_repeat": per_repeat,
    }


__all__ = ["STAGES", "TARGET_TOTAL_OVER_RENDER_FLOOR", "render_floor_seconds", "run_step_benchmark"]
