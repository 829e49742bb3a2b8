"""``novaplan run --backends services``: whole episodes with every role behind its real adapter.

The composition root for a planning process that imports no simulator: the cell is the file
handoff (``backends.handoff_cell.HandoffCell``), rollouts come from NovaPlan's video
service with depth from its object-flow service, hands from its hand-flow service, grasps
from GraspGen's ZMQ server, and each checked trajectory goes to the controller through the
handoff. Against ``novaplan sim serve`` the controller is the simulated FR3, whose evaluator
reports ground truth into the summary; against a real cell nothing changes but the far side.

Role defaults of this mode: ``--video novaplan --depth novaplan --hand novaplan --grasp graspgen
--robot handoff --handoff-dir handoff``; a per-role flag other than ``sim`` (and the adapters'
environment variables) overrides one role.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from pathlib import Path
from typing import Any

from novaplan_core.config import NovaPlanConfig

SERVICE_DEFAULTS = {"video": "novaplan", "depth": "novaplan", "hand": "novaplan", "grasp": "graspgen"}
"""What each role uses with ``--backends services`` unless its own flag names another real backend."""
DEFAULT_HANDOFF_DIR = "handoff"


def services_roles(args: argparse.Namespace) -> dict[str, str]:
    """The backend of each role in services mode (``sim`` is never one of them)."""
    roles = {}
    for role, default in SERVICE_DEFAULTS.items():
        chosen = getattr(args, role, None)
        roles[role] = chosen if chosen not in (None, "sim") else default
    return roles


def sim_modules_loaded() -> list[str]:
    """The simulator's modules this process has imported (a services run must have none)."""
    return sorted(m for m in sys.modules if m == "novaplan_core.sim" or m.startswith("novaplan_core.sim."))


def run_services(args: argparse.Namespace, cfg: NovaPlanConfig, progress: Any, stop: threading.Event,
                 on_runner: Any = None) -> dict:
    """Run ``args.episodes`` episodes through the services; the run summary (printed by the caller).

    Args:
        progress: ``progress(msg)`` for stderr lines.
        stop: set to stop after the current episode (the signal handler sets it).
        on_runner: called with each ``EpisodeRunner`` before it runs (to wire the stop signal).
    """
    from app.progress import RolloutProgressBar
    from app.services_console import ServicesEpisode
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.supervisor import AutoSupervisor

    services = ServicesEpisode.from_args(args)  # the console's factory: one set of checks and role defaults
    roles, cell, handoff_dir = dict(services.roles), services.cell, services.handoff_dir
    episodes = []
    task = None
    for k in range(args.episodes):
        if stop.is_set():
            break
        seed = args.seed + k
        task = services.task(seed, goal=args.goal)
        progress(f"episode {k + 1}/{args.episodes}: {task.name}, seed {seed} (services: {roles}, "
                 f"handoff {handoff_dir})")

        def step_progress(msg: str, k: int = k) -> None:
            progress(f"  ep {k + 1}: {msg}")

        bar = RolloutProgressBar(sys.stderr, prefix=f"  ep {k + 1}: ", timestamps=True)
        runner = EpisodeRunner(
            cell, task, AutoSupervisor(), cfg, runs_root=Path(args.runs_dir), seed=seed, progress=step_progress,
            listeners=[bar], **services.runner_roles(task, cfg),
        )
        if on_runner is not None:
            on_runner(runner)
        res = runner.run()
        evaluation = services.evaluation()
        note = f" ({res.error})" if res.error else ""
        progress(f"episode {k + 1}: {'success' if res.success else 'failure'}, "
                 f"{res.steps_completed}/{res.steps_total} steps, {res.wall_s:.1f} s{note}")
        episodes.append({**res.to_json(), "error": res.error, "evaluation": evaluation,
                         "stage_s": _stage_seconds(Path(res.dir))})
    rate = sum(e["success"] for e in episodes) / max(1, len(episodes))
    return {"task": args.task, "goal": task.goal if task is not None else None, "seed": args.seed,
            "backends": "services", "roles": {**roles, "robot": "handoff", "vlm": args.vlm},
            "episodes": episodes, "success_rate": rate, "errors": sum(e["error"] is not None for e in episodes),
            "planning_process_sim_modules": sim_modules_loaded()}


def _stage_seconds(run_dir: Path) -> dict[str, float]:
    """Per-stage wall time summed over the episode's steps, from its summary (``closed_loop_summary.json``)."""
    try:
        summary = json.loads((run_dir / "closed_loop_summary.json").read_text())
    except (OSError, ValueError):
        return {}
    totals: dict[str, float] = {}
    for step in summary.get("timings", []) or []:
        for key, value in step.items():
            if key.endswith("_s") and isinstance(value, int | float):
                totals[key] = round(totals.get(key, 0.0) + float(value), 2)
    return totals
