"""The ``novaplan`` command line: headless runs, the operator console, benchmarks.

Progress goes to stderr; with ``--json`` the last stdout line is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import novaplan_core  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from app.guard import MAX_WS_CLIENTS
from app.resume import add_parser as add_resume_parser
from app.resume import write_run_options
from app.sim_serve.cli import add_sim_parser
from novaplan_core.backends.registry import (
    REAL_MODELS_HELP,
    ROLE_CHOICES,
    help_text,
    make_grasp_proposer,
    make_hand_estimator,
    make_imaginer,
    make_planner,
    make_robot_factory,
    make_segmenter,
)
from novaplan_core.config import MODEL_DTYPES, LearnedModelsConfig, NovaPlanConfig, PlannerConfig
from novaplan_core.errors import NovaPlanError

EXIT_EPISODE_ERROR = 3
"""Exit status of ``novaplan run`` when an episode ended in an error (2 is a usage or setup error)."""


def _progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def _on_stop_signals(first: Callable[[], None]) -> Iterator[None]:
    """SIGTERM is handled like SIGINT: the first one calls ``first`` (a clean stop), a second raises
    ``KeyboardInterrupt``. Previous handlers come back on exit; off the main thread this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    seen: list[int] = []

    def handler(signum: int, _frame: object) -> None:
        if seen:
            raise KeyboardInterrupt
        seen.append(signum)
        _progress(f"{signal.Signals(signum).name}: stopping (send it again to quit at once)")
        first()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _raise_interrupt() -> None:
    raise KeyboardInterrupt


def _config(args: argparse.Namespace) -> NovaPlanConfig:
    cfg = NovaPlanConfig()
    planner = dataclasses.replace(
        cfg.planner,
        **{k: v for k, v in {"rollouts_per_proposal": args.rollouts}.items() if v is not None},
    )
    return dataclasses.replace(cfg, planner=planner)


def _models_config(args: argparse.Namespace) -> LearnedModelsConfig:
    """Device, dtype and CPU threads of the in-process models (``--model-*``; defaults for a resumed run without them)."""
    return LearnedModelsConfig(device=getattr(args, "model_device", None) or "auto",
                               dtype=getattr(args, "model_dtype", None) or "auto",
                               torch_threads=getattr(args, "model_threads", None))


def _depth_choice(args: argparse.Namespace) -> str:
    return args.depth or ("sim" if args.video == "sim" else "novaplan")


def _hand_choice(args: argparse.Namespace) -> str:
    hand = args.hand or ("sim" if args.video == "sim" else "novaplan")
    if hand == "sim" and args.video != "sim":
        raise NovaPlanError(f"--hand sim reads the simulated video's hand; with --video {args.video} use --hand novaplan")
    return hand


def _backends(args: argparse.Namespace, cfg: NovaPlanConfig, world: object) -> dict:
    """EpisodeRunner keyword arguments for the roles chosen on the command line."""
    from novaplan_core.sim.injection import parse_injections
    from novaplan_core.sim.scene import camera_pose

    return {
        "grasp_proposer": make_grasp_proposer(args.grasp, cfg.grasp) if args.grasp != "sim" else None,
        "imaginer": make_imaginer(args.video, _depth_choice(args), world, depth_weights=getattr(args, "depth_weights", None),
                                  models=_models_config(args)),
        "segmenter": make_segmenter(getattr(args, "segmenter", None) or "palette",
                                    getattr(args, "segmenter_weights", None), _models_config(args)),
        "hand_estimator": make_hand_estimator(_hand_choice(args)),
        "robot_factory": make_robot_factory(args.robot, args.handoff_dir, args.handoff_wait, camera_pose()),
        "injections": parse_injections(args.inject),
    }


def _task_for(args: argparse.Namespace, task: Any) -> Any:
    """``task``, or with ``--goal`` its scene with the operator's goal (judged by the goal's own steps)."""
    if getattr(args, "goal", None) is None:
        return task
    from novaplan_core.sim.tasks.goal_task import GoalTask

    return GoalTask(task, args.goal)


def cmd_run(args: argparse.Namespace) -> int:
    if args.backends == "services":
        return _run_services(args)
    from app.progress import RolloutProgressBar
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import make_task, world_for
    from novaplan_core.sim.world import SimWorld
    from novaplan_core.supervisor import AutoSupervisor

    cfg = _config(args)
    if args.episodes < 1:
        raise NovaPlanError(f"--episodes={args.episodes} must be >= 1")
    from novaplan_core.sim.injection import parse_injections

    parse_injections(args.inject)  # a bad --inject is refused before any world loads
    world: SimWorld | None = None
    episodes = []
    interrupted = threading.Event()
    for k in range(args.episodes):
        if interrupted.is_set():
            break
        seed = args.seed + k
        task = _task_for(args, make_task(args.task, seed))
        world = world_for(task, seed, world)
        if args.goal is not None and args.vlm == "offline":
            from novaplan_core.sim.tasks.goal_task import check_goal_in_scene

            check_goal_in_scene(task, world, seed)  # GoalError (exit 2) before anything moves
        _progress(f"episode {k + 1}/{args.episodes}: {task.name}, seed {seed}")
        def progress(msg: str, k: int = k) -> None:
            _progress(f"  ep {k + 1}: {msg}")

        bar = RolloutProgressBar(sys.stderr, prefix=f"  ep {k + 1}: ", timestamps=True)
        runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=Path(args.runs_dir), seed=seed,
                               progress=progress, listeners=[bar], planner=make_planner(args.vlm, task.goal, cfg),
                               **_backends(args, cfg, world))
        write_run_options(runner.log.dir, args, seed)  # what `novaplan resume` rebuilds the episode from
        def stop(runner: EpisodeRunner = runner) -> None:
            interrupted.set()
            runner.stop_event.set()

        with _on_stop_signals(stop):
            res = runner.run()  # a stop signal aborts it cleanly: its log and summary are written
        note = f" ({res.error})" if res.error else ""
        _progress(f"episode {k + 1}: {'success' if res.success else 'failure'}, "
                  f"{res.steps_completed}/{res.steps_total} steps, {res.wall_s:.1f} s{note}")
        episodes.append({**res.to_json(), "error": res.error})
    from novaplan_core.planning.rollout_pool import join_rollout_workers

    join_rollout_workers()  # no rollout thread outlives the run unseen
    rate = sum(e["success"] for e in episodes) / len(episodes)
    errors = sum(e["error"] is not None for e in episodes)
    summary = {"task": args.task, "goal": task.goal, "seed": args.seed, "episodes": episodes, "success_rate": rate, "errors": errors}
    if args.json:
        print(json.dumps(summary))
    else:
        for e in episodes:
            note = f" (error: {e['error']})" if e["error"] else ""
            print(f"{e['episode_id']}: {'success' if e['success'] else 'failure'} "
                  f"{e['steps_completed']}/{e['steps_total']} in {e['wall_s']} s -> {e['dir']}{note}")
        print(f"success rate {rate:.2f}")
    # An episode that ended in an error (a backend failure, an abort, a refused trajectory) is a fault of
    # the run, not a task outcome: the exit status says so (a plain task failure still exits 0).
    return EXIT_EPISODE_ERROR if errors else 0


def _run_services(args: argparse.Namespace) -> int:
    """``novaplan run --backends services``: the roles through their adapters, no simulator in this process."""
    from app.services_run import run_services

    if args.episodes < 1:
        raise NovaPlanError(f"--episodes={args.episodes} must be >= 1")
    interrupted = threading.Event()
    runners: list[Any] = []

    def stop() -> None:
        interrupted.set()
        for runner in runners:
            runner.stop_event.set()

    with _on_stop_signals(stop):
        summary = run_services(args, _config(args), _progress, interrupted, on_runner=runners.append)
    if args.json:
        print(json.dumps(summary))
    else:
        for e in summary["episodes"]:
            note = f" (error: {e['error']})" if e["error"] else ""
            print(f"{e['episode_id']}: {'success' if e['success'] else 'failure'} "
                  f"{e['steps_completed']}/{e['steps_total']} in {e['wall_s']} s -> {e['dir']}{note}")
        print(f"success rate {summary['success_rate']:.2f}")
    return EXIT_EPISODE_ERROR if summary["errors"] else 0


def _console_common(args: argparse.Namespace) -> dict[str, Any]:
    """``ConsoleApp`` keyword arguments both console paths share: the API, its token and the guards."""
    return {"api_port": args.api_port if args.api_port >= 0 else None, "api_token": args.token,
            "allowed_origins": tuple(args.allowed_origin), "allowed_hosts": tuple(args.allowed_host),
            "max_clients": args.max_clients}


def _console_services(args: argparse.Namespace) -> Any:
    """``novaplan console --backends services``: the handoff cell and the adapters (``app.services_console``)."""
    from app.services_console import ServicesEpisode

    if args.rerun is not None:
        raise NovaPlanError(f"--rerun {args.rerun}: the live rerun stream mirrors the simulated world's bodies; with "
                            "--backends services record the run and use `novaplan export-rrd RUN_DIR OUT.rrd`")
    return ServicesEpisode.from_args(args)


def cmd_console(args: argparse.Namespace) -> int:
    from app.console import ConsoleApp

    cfg = _config(args)
    segmenter = make_segmenter(args.segmenter, args.segmenter_weights, _models_config(args))
    if args.backends == "services":
        app = ConsoleApp(host=args.host, port=args.port, task_name=args.task, seed=args.seed, cfg=cfg,
                         runs_root=Path(args.runs_dir), segmenter=segmenter, **_console_common(args),
                         goal=args.goal, services=_console_services(args))
    else:
        from novaplan_core.sim.injection import parse_injections

        proposer = make_grasp_proposer(args.grasp, cfg.grasp) if args.grasp != "sim" else None
        for role in ("video", "robot", "vlm"):
            if getattr(args, role) not in ("sim", "offline"):
                raise NovaPlanError(f"--{role} {getattr(args, role)}: the console's default is the simulated world; "
                                    "for real backends give --backends services")
        app = ConsoleApp(host=args.host, port=args.port, task_name=args.task, seed=args.seed, cfg=cfg,
                         runs_root=Path(args.runs_dir), grasp_proposer=proposer, segmenter=segmenter,
                         **_console_common(args), injections=parse_injections(args.inject), goal=args.goal)
    stream = None
    signals = contextlib.ExitStack()
    try:
        signals.enter_context(_on_stop_signals(_raise_interrupt))  # SIGTERM as SIGINT: both reach app.stop()
        if args.rerun is not None:
            from app.console_rerun import ConsoleRerunStream

            stream = ConsoleRerunStream(app, args.rerun)
        app.start()
        _progress(f"NovaPlan console on {app.url} (Ctrl-C to quit); control token: {app.api_token} "
                  "(paste it under Control > Take control to decide; other browsers only watch)")
        if stream is not None:
            _progress(f"streaming the episode to rerun: {args.rerun}")
        if app.api_url is not None:
            _progress(f"HTTP API and episode browser on {app.api_url} (docs: {app.api_url}/docs); "
                      f"control token: {app.api_token}")
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        _progress("stopping")
    finally:
        app.stop()
        if stream is not None:
            stream.close()
        signals.close()
    return 0


def _bench_compare(args: argparse.Namespace) -> int:
    """``novaplan bench compare OLD NEW``: exit 1 when a timing got more than --threshold slower."""
    from novaplan_core.bench.compare import load_bench_json, report

    if len(args.files) != 2:
        raise NovaPlanError(f"bench compare needs two files, OLD.json NEW.json; got {len(args.files)}: {args.files}")
    old, new = (load_bench_json(Path(f)) for f in args.files)
    lines, warnings, flagged = report(old, new, args.threshold, names=(args.files[0], args.files[1]))
    for w in warnings:
        print(f"novaplan: warning: {w}", file=sys.stderr)
    print("\n".join(lines))
    return 1 if flagged else 0


def _bench_tables(args: argparse.Namespace) -> int:
    """``novaplan bench tables [--check]``: the README's marked timing sections from docs/bench/*.json."""
    from novaplan_core.bench.tables import rewrite_readme

    readme, bench_dir = Path(args.readme), Path(args.bench_dir)
    changed = rewrite_readme(readme, bench_dir, check=args.check)
    if args.check:
        print(f"{readme}: sections differing from {bench_dir}: {', '.join(changed)}" if changed
              else f"{readme}: every marked section matches {bench_dir}")
        return 1 if changed else 0
    print(f"{readme}: rewrote {', '.join(changed)}" if changed else f"{readme}: already up to date")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.suite == "compare":
        return _bench_compare(args)
    if args.suite == "tables":
        return _bench_tables(args)
    if args.files:
        raise NovaPlanError(f"bench {args.suite} takes no file arguments (got {args.files}); only compare does")
    if args.suite == "core" and (args.sweep or args.sweep_quick):
        from novaplan_core.bench.sweep import run_sweep_benchmark

        if args.sweep_quick:  # one pass per point: a few minutes on 2 cores
            repeats = 1
        elif args.repeats < 5:
            raise NovaPlanError(f"--repeats={args.repeats}: medians need at least 5 repetitions (or --sweep-quick)")
        else:
            repeats = args.repeats
        figure = Path(args.figure) if args.figure else Path(args.runs_dir) / "bench_core_sweep.png"
        result = run_sweep_benchmark(repeats=repeats, seed=args.seed, figure=figure, progress=_progress)
    elif args.suite == "core":
        from novaplan_core.bench.core import run_core_benchmark

        if args.repeats < 5:
            raise NovaPlanError(f"--repeats={args.repeats}: medians need at least 5 repetitions")
        result = run_core_benchmark(repeats=args.repeats, seed=args.seed, progress=_progress)
    elif args.suite == "step":
        from novaplan_core.bench.step import run_step_benchmark

        if args.repeats < 1:
            raise NovaPlanError(f"--repeats={args.repeats} must be >= 1 (medians want >= 5, the default)")
        result = run_step_benchmark(repeats=args.repeats, seed=args.seed, rollouts=args.rollouts or 4,
                                    progress=_progress)
    elif args.suite == "tasks":
        from novaplan_core.bench.tasks import run_tasks_benchmark

        tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
        result = run_tasks_benchmark(args.trials, args.seed, tasks=tasks, runs_dir=Path(args.runs_dir),
                                     figure=Path(args.figure) if args.figure else None, progress=_progress,
                                     engine=args.engine, workers=args.workers, address=args.address)
    elif args.suite == "goals":
        from novaplan_core.bench.goals import run_goals_benchmark

        if args.file is None:
            raise NovaPlanError("bench goals needs --file FILE (one goal a line, optionally 'task_name: goal')")
        result = run_goals_benchmark(Path(args.file), args.trials, args.seed, runs_dir=Path(args.runs_dir),
                                     limit=args.limit, progress=_progress)
    elif args.suite == "world":
        from novaplan_core.bench.world import run_world_benchmark

        if args.repeats < 5 or args.groups < 1:
            raise NovaPlanError(f"--repeats={args.repeats} (>= 5) and --groups={args.groups} (>= 1) are required")
        result = run_world_benchmark(repeats=args.repeats, groups=args.groups, seed=args.seed, progress=_progress,
                                     flaws=args.flaws)
    elif args.suite == "console":
        from app.bench_console import ConsoleBenchConfig, run_console_benchmark

        result = run_console_benchmark(ConsoleBenchConfig(seed=args.seed), progress=_progress)
    elif args.suite == "reliability":
        from app.bench_reliability import ReliabilityBenchConfig, run_reliability_benchmark

        rel = ReliabilityBenchConfig(seed=args.seed, kills=args.kills)
        result = run_reliability_benchmark(rel, runs_dir=Path(args.runs_dir) / "bench_reliability", progress=_progress)
    elif args.suite == "models":
        from novaplan_core.bench.models import run_models_benchmark

        result = run_models_benchmark(repeats=args.repeats, seed=args.seed, models=_models_config(args),
                                      sam3_weights=args.segmenter_weights, depth_weights=args.depth_weights,
                                      progress=_progress)
    else:  # argparse restricts the choices
        raise NovaPlanError(f"unknown benchmark suite {args.suite!r}")
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def cmd_export_rrd(args: argparse.Namespace) -> int:
    from app.recording import RecordingError, export_rrd

    try:
        summary = export_rrd(Path(args.run_dir), Path(args.out), progress=_progress)
    except ImportError as exc:  # the optional rerun extra is not installed
        raise RecordingError(str(exc)) from exc
    if args.json:
        print(json.dumps(summary))
    else:
        note = f"; missing {', '.join(summary['missing'])}" if summary["missing"] else ""
        print(f"{summary['out']}: {summary['steps']} steps, {len(summary['entities'])} entities, "
              f"{summary['bytes'] / 1e6:.1f} MB{note}")
    return 0


def _add_model_flags(sp: argparse.ArgumentParser) -> None:
    """The in-process models' options (the models extra): weights directories, device, dtype, CPU threads."""
    sp.add_argument("--segmenter-weights", default=None, metavar="DIR",
                    help="SAM3 checkpoint directory (facebook/sam3, read locally, never downloaded; default "
                         "$NOVAPLAN_SAM3_WEIGHTS)")
    sp.add_argument("--depth-weights", default=None, metavar="DIR",
                    help="metric depth checkpoint directory (Depth-Anything-V2-Metric-Indoor-*-hf; default "
                         "$NOVAPLAN_DEPTH_WEIGHTS)")
    sp.add_argument("--model-device", default="auto", metavar="DEVICE",
                    help="device of the in-process models: auto (CUDA when present, else CPU), cpu, cuda, cuda:N")
    sp.add_argument("--model-dtype", choices=MODEL_DTYPES, default="auto",
                    help="dtype of the in-process models (auto: float32 on CPU, bfloat16 or float16 on CUDA)")
    sp.add_argument("--model-threads", type=int, default=None, metavar="N",
                    help="CPU threads torch may use (default: torch's own, one per core)")


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Epilogs as written, and every option's default in its help unless the help already names it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not action.option_strings or action.nargs == 0 or action.default is argparse.SUPPRESS:
            return text  # positionals, flags, --help
        unset = action.default in (None, [])
        value = action.default
        shown = "none" if unset else str(int(value) if isinstance(value, float) and value.is_integer() else value)
        # Already said: "default X" / "default: X", or a None default the help explains in words.
        said = re.search(r"default:? " + re.escape(shown), text) or (unset and "default" in text.lower())
        return text if said else f"{text} (default: {shown})"


def build_parser() -> argparse.ArgumentParser:
    from novaplan_core.tasks import DECLARATIONS  # the core's task names: the parser loads no simulator

    p = argparse.ArgumentParser(
        prog="novaplan", epilog=REAL_MODELS_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="NovaPlan operator console and core: closed-loop video-language planning, "
                    "grounded on a simulated Franka FR3 (offline, CPU only).",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--task", default="block_stacking", metavar="TASK",
                        help="task of the simulated suite, one of: " + ", ".join(sorted(DECLARATIONS))
                             + " (default: block_stacking)")
        sp.add_argument("--seed", type=int, default=0, help="seed of the first episode; layouts and rollouts follow it")
        sp.add_argument("--goal", default=None, metavar="TEXT",
                        help="the goal in your own words, on --task's scene (default: the task's own goal); the "
                             "offline planner reads it by its grammar (novaplan_core/planning/goal_grammar.py) and "
                             "refuses, exit 2, words it cannot use or objects the camera does not see; with "
                             "--vlm openai the text goes to the VLM as is")
        sp.add_argument("--runs-dir", default="runs", help="where episode run directories are written (default: runs)")
        sp.add_argument("--rollouts", type=int, default=None,
                        help=f"L, rollouts per proposal (default {PlannerConfig.rollouts_per_proposal})")
        sp.add_argument("--grasp", choices=sorted(ROLE_CHOICES["grasp"]), default="sim",
                        help="grasp proposer: " + help_text("grasp"))
        sp.add_argument("--video", choices=sorted(ROLE_CHOICES["video"]), default="sim",
                        help="video model: " + help_text("video"))
        sp.add_argument("--depth", choices=sorted(ROLE_CHOICES["depth"]), default=None,
                        help="depth of generated videos: " + help_text("depth")
                             + " (default: sim with --video sim, else novaplan)")
        sp.add_argument("--vlm", choices=sorted(ROLE_CHOICES["vlm"]), default="offline",
                        help="planner (proposals, rollout ranking, verification, recovery): " + help_text("vlm"))
        sp.add_argument("--hand", choices=sorted(ROLE_CHOICES["hand"]), default=None,
                        help="hand estimator for hand flow: " + help_text("hand")
                             + " (default: sim with --video sim, else novaplan)")
        sp.add_argument("--robot", choices=sorted(ROLE_CHOICES["robot"]), default="sim",
                        help="robot that executes: " + help_text("robot"))
        sp.add_argument("--segmenter", choices=sorted(ROLE_CHOICES["segmenter"]), default="palette",
                        help="masks of the tracked object in each rollout: " + help_text("segmenter"))
        _add_model_flags(sp)
        sp.add_argument("--inject", action="append", default=[], metavar="KIND@STEP",
                        help="inject a failure into the simulated world for a recovery demo: slip@STEP (the "
                             "carried object slides out of the gripper), misplace@STEP (knocked off its place "
                             "after release), jam@STEP (left tilted on the rim of its support); repeatable")
        sp.add_argument("--handoff-dir", default=None,
                        help="--robot handoff: observation inbox root (NovaPlan's --observation_dir; "
                             "default <run>/external_observations)")
        sp.add_argument("--backends", choices=("sim", "services"), default="sim",
                        help="sim: every role in-process on the embedded simulated world (default); services: "
                             "every role through its real adapter (video, depth and hand services, GraspGen, the "
                             "file handoff to a controller; start them with `novaplan sim serve`), the planning "
                             "process importing no simulator; a per-role flag other than sim overrides one role")
        sp.add_argument("--handoff-wait", type=float, default=600.0,
                        help="--robot handoff: seconds to wait for the robot's READY per step (default 600)")

    run = sub.add_parser("run", help="run autonomous episodes headless (auto-approving supervisor)",
                         epilog=REAL_MODELS_HELP, formatter_class=_HelpFormatter)
    common(run)
    run.add_argument("--episodes", type=int, default=1, help="number of episodes (seeds seed, seed+1, ...)")
    run.add_argument("--json", action="store_true", help="print one JSON summary as the last stdout line")
    run.set_defaults(func=cmd_run)

    con = sub.add_parser("console", help="start the viser operator console on the simulated world, or with "
                                         "--backends services on a cell behind the file handoff",
                         formatter_class=_HelpFormatter,
                         description="The viser operator console over one episode; the operator approves every step.\n\n"
                                     "--backends services: the episode runs on the cell behind the file handoff with\n"
                                     "every role through its adapter (the role defaults and per-role flags of\n"
                                     "`novaplan run --backends services`; start the far side with `novaplan sim serve`).\n"
                                     "The 3D view draws the robot from the controller's observed joints and the objects\n"
                                     "as the camera's cloud; --inject and --rerun need the simulated world and are refused.")
    common(con)
    con.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    con.add_argument("--port", type=int, default=8080, help="HTTP port of the console (default 8080)")
    con.add_argument("--api-port", type=int, default=8081,
                     help="port of the HTTP API and episode browser on --host (default 8081; 0: any free port; "
                          "-1: no API)")
    con.add_argument("--token", default=None,
                     help="bearer token for controlling API requests (>= 16 characters; default: generated and "
                          "printed once)")
    con.add_argument("--allowed-origin", action="append", default=[], metavar="ORIGIN",
                     help="also accept pages from ORIGIN (scheme://host[:port]) on the console's WebSockets and "
                          "API; by default only the console's own origins are (repeatable)")
    con.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                     help="also answer requests whose Host is NAME (e.g. the machine's LAN name); by default "
                          "only --host and the loopback names are, against DNS rebinding (repeatable)")
    con.add_argument("--max-clients", type=int, default=MAX_WS_CLIENTS,
                     help=f"most concurrent WebSocket clients per server (default {MAX_WS_CLIENTS})")
    con.add_argument("--rerun", default=None, metavar="SINK",
                     help="also stream the episode live to rerun: 'spawn' (start a viewer), a viewer URL "
                          "(rerun+http://127.0.0.1:9876/proxy) or a path ending in .rrd (needs the [rerun] extra)")
    con.set_defaults(func=cmd_console)
    bench = sub.add_parser("bench", help="benchmarks: medians and ratios against references measured in the same run")
    bench.add_argument("suite", choices=["core", "world", "tasks", "goals", "console", "reliability", "models",
                                         "step", "compare", "tables"],
                       help="core: the grounding stages on one rendered rollout (--sweep: against frames, "
                            "resolution and rollouts per step, with a PNG); step: one greedy block-stacking step "
                            "per stage against its render floor; compare OLD.json NEW.json: every timing in both, "
                            "exit 1 when one is more than --threshold slower; tables: the README's timing tables "
                            "from docs/bench/*.json (--check: exit 1 when they differ); world: simulated video "
                            "generation speed and the scorer's precision at 1; tasks: the simulated task "
                            "suite run autonomously (success per task and per step, recoveries, time per step) "
                            "with a PNG of per-step success; goals: the goal texts of --file run on seeded suite "
                            "scenes, success per goal judged by the goal's own steps; console: the operator "
                            "console's scene update, "
                            "update rate during execution, click-to-acknowledgement in headless Chromium and "
                            "update rate with 10 viewers; reliability: corrupt trajectories refused, API "
                            "fuzz 5xx, SIGKILLs of an episode then export-rrd / Replay / resume, E-STOP -> hold; models: per-frame "
                            "latency of the in-process models (SAM3 image and video, metric depth) on tiny random "
                            "checkpoints, and on --segmenter-weights / --depth-weights when given")
    bench.add_argument("files", nargs="*", metavar="FILE", help="compare: OLD.json NEW.json")
    bench.add_argument("--threshold", type=float, default=0.2,
                       help="compare: flag timings more than this fraction slower (default 0.2: 20 %%)")
    bench.add_argument("--sweep", action="store_true",
                       help="core: time grounding against frames (41, 81, 121), resolution (320x240, 640x480, "
                            "1280x720) and rollouts per step (4, 8, 16), one at a time; PNG at --figure")
    bench.add_argument("--sweep-quick", action="store_true", help="core: --sweep with one pass per point")
    bench.add_argument("--rollouts", type=int, default=None, help="step: rollouts per proposal (default 4)")
    bench.add_argument("--check", action="store_true", help="tables: only report sections that differ (exit 1)")
    bench.add_argument("--readme", default="README.md", help="tables: the README to rewrite (default README.md)")
    bench.add_argument("--bench-dir", default="docs/bench", help="tables: where the benchmark JSONs are")

    bench.add_argument("--kills", type=int, default=10,
                       help="reliability: SIGKILLs of the episode at random moments (default 10)")
    bench.add_argument("--repeats", type=int, default=5, help="repetitions per measurement (>= 5; default 5)")
    _add_model_flags(bench)
    bench.add_argument("--seed", type=int, default=0, help="seed of the scene and the rollout")
    bench.add_argument("--groups", type=int, default=100, help="world: groups of 8 rollouts for precision@1 (default 100)")
    bench.add_argument("--flaws", choices=["default", "hard"], default="default",
                       help="world: the simulated video model's failure-mode mix: the gross modes (default) or the "
                            "subtle ones the scorer must also catch (hard)")
    bench.add_argument("--trials", type=int, default=3, help="tasks: episodes per task (default 3)")
    bench.add_argument("--tasks", default=None, help="tasks: comma-separated subset of the suite (default: all)")
    bench.add_argument("--file", default=None,
                       help="goals: a goal file, one goal a line, optionally prefixed 'task_name: ' for its scene "
                            "(default scene block_stacking); '#' lines are comments")
    bench.add_argument("--limit", type=int, default=None, help="goals: run only the file's first N goals")
    bench.add_argument("--runs-dir", default="runs", help="tasks: where episodes and the figure go (default: runs)")
    bench.add_argument("--figure", default=None,
                       help="tasks: PNG path of the per-step success figure (default: in --runs-dir)")
    bench.add_argument("--engine", choices=["local", "ray"], default="local",
                       help="tasks: run the episodes here one after another (local, default) or as Ray tasks "
                            "(ray: a local Ray instance, or the cluster at --address; needs the [ray] extra), "
                            "the same results per seed either way")
    bench.add_argument("--workers", type=int, default=None,
                       help="tasks, --engine ray: episodes run at once (the local instance's CPUs; default 1, "
                            "or the cluster's CPU count with --address)")
    bench.add_argument("--address", default=None, metavar="ADDR",
                       help="tasks, --engine ray: an existing Ray cluster (e.g. ray://head:10001 or auto) instead "
                            "of a local instance; its nodes need this package installed")
    bench.add_argument("--json", action="store_true", help="print one JSON object as the last stdout line")
    bench.set_defaults(func=cmd_bench)
    rrd = sub.add_parser("export-rrd", help="write a run directory's episode to a rerun recording (.rrd)")
    rrd.add_argument("run_dir", metavar="RUN_DIR", help="the episode's run directory (runs/<episode_id>)")
    rrd.add_argument("out", metavar="OUT.rrd", help="the recording to write (open it with `rerun OUT.rrd`)")
    rrd.add_argument("--json", action="store_true", help="print the export summary as one JSON line")
    rrd.set_defaults(func=cmd_export_rrd)
    add_resume_parser(sub)
    add_sim_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    if not args.verbose:  # one line per HTTP request drowns the progress lines; -v shows them
        logging.getLogger("httpx").setLevel(logging.WARNING)
    try:
        return args.func(args)
    except NovaPlanError as exc:
        print(f"novaplan: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
