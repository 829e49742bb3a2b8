"""The ``novaplan sim serve`` subcommand."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from app.sim_serve.ports import ServePorts


def cmd_sim_serve(args: argparse.Namespace) -> int:
    from app.sim_serve.serve import SimServe, serve_forever
    from novaplan_core.sim.tasks import make_task

    make_task(args.task, args.seed)  # an unknown task is refused (exit 2) before anything binds
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        print(f"{signal.Signals(signum).name}: stopping the simulated services", file=sys.stderr, flush=True)
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        serve = SimServe(handoff_dir=Path(args.handoff_dir), task_name=args.task, seed=args.seed,
                         ports=ServePorts(video=args.video_port, flow=args.flow_port, hand=args.hand_port,
                                          graspgen=args.graspgen_port))
        return serve_forever(serve, stop)
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def add_sim_parser(sub: argparse._SubParsersAction) -> None:
    """``novaplan sim serve ...``."""
    sim = sub.add_parser("sim", help="the embedded simulated world as services (the real contracts)")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    serve = sim_sub.add_parser(
        "serve", help="serve the simulated world on 127.0.0.1 as NovaPlan's video, object-flow and hand-flow "
                      "services, a GraspGen ZMQ server and an FR3 controller on the file handoff",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ports = ServePorts()
    serve.add_argument("--task", default="block_stacking", help="the scene laid out until a planner's reset request")
    serve.add_argument("--seed", type=int, default=0, help="its layout seed")
    serve.add_argument("--video-port", type=int, default=ports.video, help="NovaPlan video service port")
    serve.add_argument("--flow-port", type=int, default=ports.flow, help="object-flow / depth service port")
    serve.add_argument("--hand-port", type=int, default=ports.hand, help="hand-flow service port (/predict)")
    serve.add_argument("--graspgen-port", type=int, default=ports.graspgen, help="GraspGen ZMQ port")
    serve.add_argument("--handoff-dir", default="handoff", help="the file-handoff directory the FR3 controller watches")
    serve.set_defaults(func=cmd_sim_serve)
