"""``novaplan bench goals --file FILE``: goal texts in the operator's words, run on seeded suite scenes.

The file holds one goal a line, optionally prefixed by the suite task whose scene it runs on
(``color_sorting: put the blue block into the red container``; default ``block_stacking``); blank
lines and lines starting with ``#`` are skipped. Each goal runs ``trials`` episodes (seeds ``seed``,
``seed + 1``, ...) under the auto-approving supervisor with the offline planner, and is judged on
ground truth by its own steps (``sim.tasks.goal_task.GoalTask``). A goal the grammar refuses, or one
naming an object the camera does not see, counts as failed with the refusal as its error.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from novaplan_core.bench.machine import machine_record
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, GoalError

DEFAULT_SCENE = "block_stacking"
"""The suite task whose scene a goal line without a prefix runs on."""
_PREFIX = re.compile(r"^\s*([a-z_]+)\s*:\s*(.+)$")


@dataclass(frozen=True)
class GoalLine:
    """One goal of a goal file."""

    scene: str
    """Suite task name whose scene (layout, props) the goal runs on."""
    goal: str
    line: int
    """1-based line number in the file."""


def read_goal_file(path: Path, known_scenes: set[str]) -> list[GoalLine]:
    """The goals of ``path`` in file order.

    Raises:
        ConfigError: the file is missing or empty, or a prefix names no suite task.
    """
    if not path.is_file():
        raise ConfigError(f"goal file {str(path)!r} does not exist")
    out: list[GoalLine] = []
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        m = _PREFIX.match(text)
        scene, goal = (m.group(1), m.group(2).strip()) if m is not None else (DEFAULT_SCENE, text)
        if scene not in known_scenes:
            raise ConfigError(f"{path}:{n}: unknown scene {scene!r}; known: {sorted(known_scenes)}")
        out.append(GoalLine(scene, goal, n))
    if not out:
        raise ConfigError(f"goal file {str(path)!r} holds no goal")
    return out


def run_goals_benchmark(path: Path, trials: int, seed: int, *, runs_dir: Path = Path("runs"),
                        cfg: NovaPlanConfig | None = None, limit: int | None = None,
                        progress: Callable[[str], None] | None = None) -> dict:
    """Run every goal of ``path`` (the first ``limit`` when given) ``trials`` times; the benchmark JSON."""
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import TASKS, make_task, world_for
    from novaplan_core.sim.tasks.goal_task import GoalTask, check_goal_in_scene
    from novaplan_core.supervisor import AutoSupervisor

    if trials < 1:
        raise ConfigError(f"--trials={trials} must be >= 1")
    machine = machine_record()
    lines = read_goal_file(path, set(TASKS))[:limit]
    cfg = cfg or NovaPlanConfig()
    say = progress or (lambda msg: None)
    entries: list[dict[str, Any]] = []
    rates: list[float] = []
    for g in lines:
        results: list[dict[str, Any]] = []
        error = None
        world = None
        for k in range(trials):
            s = seed + k
            task = GoalTask(make_task(g.scene, s), g.goal)
            world = world_for(task, s, world)
            say(f"goal {g.line} ({g.scene}, seed {s}): {g.goal}")
            try:
                check_goal_in_scene(task, world, s)
            except GoalError as exc:
                error = str(exc)
                results.append({"success": False, "steps_completed": 0, "steps_total": task.steps_total,
                                "error": error})
                say(f"  refused: {error}")
                continue

            def step_progress(msg: str, line: int = g.line) -> None:
                say(f"  goal {line}: {msg}")

            runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=runs_dir / "bench_goals", seed=s,
                                   progress=step_progress)
            res = runner.run()
            results.append({"success": res.success, "steps_completed": res.steps_completed,
                            "steps_total": res.steps_total, "error": res.error, "dir": res.dir})
            say(f"  goal {g.line}: {'success' if res.success else 'failure'}, {res.steps_completed}/"
                f"{res.steps_total} steps" + (f" ({res.error})" if res.error else ""))
        rate = sum(1.0 for r in results if r["success"]) / len(results)
        rates.append(rate)
        entries.append({"line": g.line, "scene": g.scene, "goal": g.goal, "success_rate": rate,
                        "steps": [f"{r['steps_completed']}/{r['steps_total']}" for r in results],
                        "refused": error})
    overall = sum(rates) / len(rates)
    return {"machine": machine, "file": str(path), "seed": seed, "trials": trials, "goals": entries, "success_rate": overall}


__all__ = ["DEFAULT_SCENE", "GoalLine", "read_goal_file", "run_goals_benchmark"]
