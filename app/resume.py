"""``novaplan resume RUN_DIR``: continue a headless episode that was interrupted (killed, power cut).

``novaplan run`` keeps its command-line choices in ``<run>/run_options.json``; the loop keeps its
carried state and the simulated world's physics after every completed step
(``novaplan_core.planning.resume``). Resuming rebuilds the task, the world and the backends
from those options, restores the state and runs on from the next step, appending to the same
``events.jsonl``. When it cannot (the episode is complete, it has no saved state, the state was
written by an incompatible version, or the run drove an external robot) it says why in one line
and exits 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from novaplan_core.atomic import TornArtifact, atomic_write_json, load_json
from novaplan_core.planning.resume import ResumeError, check_resumable

RUN_OPTIONS_FILE = "run_options.json"
RUN_OPTIONS = ("task", "seed", "rollouts", "grasp", "video", "depth", "vlm", "hand", "robot", "inject",
               "handoff_dir", "handoff_wait")
"""The ``novaplan run`` arguments an episode is rebuilt from (``--episodes``, ``--json`` are not)."""
OPTIONAL_RUN_OPTIONS = ("goal", "segmenter", "segmenter_weights", "depth_weights", "model_device", "model_dtype",
                        "model_threads")
"""Arguments recorded when ``novaplan run`` has them (None when absent: the run's defaults)."""
EXIT_EPISODE_ERROR = 3
"""Exit status when the resumed episode ended in an error (as ``novaplan run``)."""


def write_run_options(run_dir: Path, args: argparse.Namespace, seed: int) -> Path:
    """Keep the choices an episode of ``novaplan run`` was made with (its own ``seed``) in its run directory."""
    opts: dict[str, Any] = {k: getattr(args, k, None) for k in RUN_OPTIONS + OPTIONAL_RUN_OPTIONS}
    opts["seed"] = int(seed)
    return atomic_write_json(Path(run_dir) / RUN_OPTIONS_FILE, opts)


def read_run_options(run_dir: Path) -> argparse.Namespace:
    """The ``novaplan run`` options of a run directory, as an argparse namespace.

    Raises:
        ResumeError: the file is missing or torn, or the run drove an external robot.
    """
    path = Path(run_dir) / RUN_OPTIONS_FILE
    if not path.is_file():
        raise ResumeError(f"{run_dir} has no {RUN_OPTIONS_FILE}: only episodes of `novaplan run` can be resumed")
    try:
        opts = load_json(path)
    except TornArtifact as exc:
        raise ResumeError(str(exc)) from exc
    missing = [k for k in RUN_OPTIONS if k not in opts]
    if missing:
        raise ResumeError(f"{path} lacks {missing}; written by another version?")
    if opts["robot"] != "sim":
        raise ResumeError(f"the run drove an external robot (--robot {opts['robot']}); its state cannot be "
                          "restored from the run directory, only the simulated FR3's can")
    return argparse.Namespace(**{**{k: None for k in OPTIONAL_RUN_OPTIONS}, **opts})


def cmd_resume(args: argparse.Namespace) -> int:
    """Resume ``args.run_dir``; prints the same JSON line as ``novaplan run`` with ``--json``."""
    from app.cli import _backends, _config, _progress
    from app.progress import RolloutProgressBar
    from novaplan_core.backends.registry import make_planner
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import make_task, world_for
    from novaplan_core.supervisor import AutoSupervisor

    run = Path(args.run_dir)
    try:
        state = check_resumable(run)
        opts = read_run_options(run)
    except ResumeError as exc:
        raise ResumeError(f"cannot resume {run}: {exc}") from exc
    cfg = _config(opts)
    task = make_task(opts.task, opts.seed)
    if opts.goal is not None:  # the operator's own goal on the task's scene, as `novaplan run --goal`
        from app.cli import _task_for

        task = _task_for(opts, task)
    if task.name != state.task:
        raise ResumeError(f"cannot resume {run}: its state is of task {state.task!r}, its options of {task.name!r}")
    world = world_for(task, opts.seed, None)
    _progress(f"resuming {run.name} after step {state.progress.step}: {task.name}, seed {opts.seed}")

    def progress(msg: str) -> None:
        _progress(f"  {msg}")

    bar = RolloutProgressBar(sys.stderr, prefix="  ", timestamps=True)
    runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=run.resolve().parent, seed=opts.seed,
                           progress=progress, listeners=[bar], planner=make_planner(opts.vlm, task.goal, cfg),
                           resume=state, **_backends(opts, cfg, world))
    res = runner.run()
    note = f" ({res.error})" if res.error else ""
    _progress(f"{'success' if res.success else 'failure'}, {res.steps_completed}/{res.steps_total} steps, "
              f"{res.wall_s:.1f} s{note}")
    episode = {**res.to_json(), "error": res.error, "resumed_after_step": state.progress.step}
    summary = {"task": opts.task, "seed": opts.seed, "episodes": [episode], "success_rate": float(res.success),
               "errors": int(res.error is not None)}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{res.episode_id}: {'success' if res.success else 'failure'} {res.steps_completed}/"
              f"{res.steps_total} (resumed after step {state.progress.step}) -> {res.dir}{note}")
    return EXIT_EPISODE_ERROR if res.error else 0


def add_parser(sub: Any) -> None:
    """The ``resume`` subcommand on the ``novaplan`` parser's subparsers."""
    p = sub.add_parser("resume", help="continue an interrupted headless episode from its last completed step")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the episode's run directory (runs/<episode_id>)")
    p.add_argument("--json", action="store_true", help="print one JSON summary as the last stdout line")
    p.set_defaults(func=cmd_resume)
