"""``novaplan sim serve``: the embedded simulated world behind the real services' contracts.

One process owns one MuJoCo world and serves, on 127.0.0.1:

* NovaPlan's video service (``--video-port``, default 7000; ``/health`` contract 3),
* its object-flow / depth service (``--flow-port``, 7001),
* its hand-flow service (``--hand-port``, 8080, ``/predict``),
* a GraspGen-compatible ZMQ server (``--graspgen-port``, 5556),
* a simulated FR3 controller on the file handoff (``--handoff-dir``).

A planning process pointed at these (``novaplan run --backends services``) runs whole
episodes through its adapters without importing the simulator.
"""

from __future__ import annotations

import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import uvicorn

from app.sim_serve.ports import ServePorts
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.sim.serve.controller import SimHandoffController
from novaplan_core.sim.serve.graspgen_server import SimGraspGenServer
from novaplan_core.sim.serve.world_services import SimServices
from novaplan_core.sim.tasks import make_task, make_world

HOST = "127.0.0.1"
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0


def check_ports_free(ports: dict[str, int]) -> None:
    """Raise ``ConfigError`` naming the first port something already listens on."""
    for role, port in ports.items():
        if not 0 < port < 65536:
            raise ConfigError(f"--{role}-port={port}: ports are 1..65535")
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((HOST, port))
            except OSError as exc:
                raise ConfigError(f"port {port} on {HOST} ({role}) is in use ({exc.strerror}); stop what holds it "
                                  f"or pass --{role}-port") from None


class _HttpServer:
    """One FastAPI app under uvicorn on a daemon thread."""

    def __init__(self, app: Any, port: int, name: str):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((HOST, port))
        self.port = int(self.sock.getsockname()[1])
        self.server = uvicorn.Server(uvicorn.Config(app, host=HOST, port=self.port, log_level="warning",
                                                    lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True,
                                       name=f"sim-{name}-{self.port}")

    def start(self) -> None:
        self.thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self.server.started and self.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.02)
        if not self.server.started:
            raise ConfigError(f"the server on {HOST}:{self.port} did not start within {START_TIMEOUT_S} s")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=STOP_TIMEOUT_S)
        self.sock.close()


@dataclass
class SimServe:
    """The running services (``start`` / ``stop``); ports 0 pick free ones (tests)."""

    handoff_dir: Path
    task_name: str = "block_stacking"
    seed: int = 0
    ports: ServePorts = field(default_factory=ServePorts)
    cfg: NovaPlanConfig = field(default_factory=NovaPlanConfig)
    progress: Callable[[str], None] = lambda msg: None
    urls: dict[str, str] = field(default_factory=dict)

    def start(self) -> SimServe:
        from app.sim_serve.flow_hand_apps import make_hand_flow_app, make_object_flow_app
        from app.sim_serve.video_app import make_video_app

        wanted = {"video": self.ports.video, "flow": self.ports.flow, "hand": self.ports.hand,
                  "graspgen": self.ports.graspgen}
        check_ports_free({k: v for k, v in wanted.items() if v != 0})
        task = make_task(self.task_name, self.seed)
        world = make_world(task, self.seed)
        self.services = SimServices(world)
        self.controller = SimHandoffController(self.handoff_dir, world, self.task_name, self.seed,
                                               on_world=self.services.use_world, observe=self.services.observe)
        self._http = [_HttpServer(make_video_app(self.services, self.cfg), self.ports.video, "video"),
                      _HttpServer(make_object_flow_app(self.services, self.cfg), self.ports.flow, "flow"),
                      _HttpServer(make_hand_flow_app(self.services), self.ports.hand, "hand")]
        for server in self._http:
            server.start()
        gport = self.ports.graspgen or _free_port()
        self.graspgen = SimGraspGenServer(f"tcp://{HOST}:{gport}", self.cfg.grasp).start()
        self.controller.start()
        video, flow, hand = (s.port for s in self._http)
        self.urls = {"video": f"http://{HOST}:{video}", "flow": f"http://{HOST}:{flow}",
                     "hand": f"http://{HOST}:{hand}/predict", "graspgen": f"tcp://{HOST}:{gport}",
                     "handoff": str(self.controller.root)}
        return self

    def describe(self) -> str:
        u = self.urls
        return "\n".join([
            f"simulated world: {self.task_name}, seed {self.seed} (reset per episode by the planner's reset request)",
            f"  video service        {u['video']}   (NOVAPLAN_VIDEO_SERVER_URL; /health contract 3)",
            f"  object-flow / depth  {u['flow']}   (NOVAPLAN_OBJECT_FLOW_SERVER_URL)",
            f"  hand flow            {u['hand']}   (NOVAPLAN_HAND_FLOW_SERVER_URL)",
            f"  GraspGen (ZMQ)       {u['graspgen']}   (NOVAPLAN_GRASPGEN_ENDPOINT)",
            f"  FR3 controller       file handoff in {u['handoff']}   (--handoff-dir)",
        ])

    def stop(self) -> None:
        self.controller.stop()
        self.graspgen.stop()
        for server in self._http:
            server.stop()
        self.services.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def serve_forever(serve: SimServe, stop: threading.Event) -> int:
    """Start, print what is served, block until ``stop`` is set, shut down cleanly."""
    serve.start()
    print(serve.describe(), file=sys.stderr, flush=True)
    print("ready; Ctrl-C (SIGINT) or SIGTERM stops", file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        serve.stop()
        print("stopped", file=sys.stderr, flush=True)
    return 0
