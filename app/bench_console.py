"""``novaplan bench console``: the operator console's scene, execution, click and multi-viewer speed.

Four measurements, each beside a reference taken in the same run on this machine:

- ``update_ms``: server-side median of one scene update as the console's UI thread
  pays for it (viser encodes and sends on its event-loop thread; ``viewers10_hz``
  covers that side): the FR3 mirror (``SceneView.sync_robot``, i.e. mjviser's batched link
  meshes) + a 20k-point camera cloud + 500 grasp candidates (one batched gripper
  mesh) + one hand mesh, all inside one ``server.atomic()``. Reference: a bare update
  (one node's position) through the same server.
- ``execution_hz``: scene updates per second while ``SimArmController`` runs a planned
  trajectory on the live world on its own thread, ticking ``UiPump.mark_dirty`` the
  way ``EpisodeRunner`` does (``_pacer``: controller ticks every 0.05 s of simulated
  time, paced to wall-clock time), the pump redrawing with the console's defaults.
  Reference: the same chain unthrottled (ticks as fast as the physics goes, pump
  uncapped), which is what the update path itself sustains. Beside it, the tick rate
  offered and a run ticking every 1/60 s, which separate the controller's tick period
  from the pump's cap.
- ``click_ack_ms``: headless Chromium clicks the real console's "Approve top rollout"
  button (``ConsoleApp`` with a pending ``choose_rollout`` request); the page stamps
  the DOM click event, the server stamps the moment ``OperatorSession.decide``
  returns the decision. Median over the clicks. Reference: the same click on a bare
  viser server with one button whose callback only stamps.
- ``visible_ack_ms``: the same clicks, to the moment the page shows the acknowledgement
  (the approve button turned disabled in the DOM, seen by a ``MutationObserver``; both
  stamps on the page's clock). Median over the clicks (12 by default). Target 500 ms.
- ``viewers10_hz``: 10 websocket viewers (a child process speaking viser's wire
  protocol) connected while the console's pump pushes the full scene update; the
  rate of distinct updates each viewer receives, median over viewers. Reference: the
  same with one viewer.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import mujoco
import numpy as np

import novaplan_core  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from app.bench_console_clicks import _free_port, measure_clicks
from novaplan_core.errors import NovaPlanError

TARGETS = {"update_ms": 5.0, "execution_hz": 30.0, "click_ack_ms": 150.0, "visible_ack_ms": 500.0,
           "viewers10_hz": 20.0}
"""The issue's targets on a 2-core machine (update and click: at most; rates: at least)."""
CONTROLLER_TICK_S = 1.0 / 60.0
"""Tick period of a watched step (``planning.loop.VIEWER_TICK_S``: ``EpisodeRunner`` uses it whenever
``realtime_factor`` > 0, i.e. in the console), simulated seconds."""
CONSOLE_REDRAW_HZ = 40.0
"""``UiPump``'s default redraw cap, which ``ConsoleApp`` uses (at 60 Hz ten viewers of the full scene fall
below 20 updates a second here; at 40 Hz they keep up)."""
VIEWER_CONNECT_TIMEOUT_S = 60.0
"""Longest wait for the viewer process to connect and receive the initial scene, seconds."""


@dataclass(frozen=True)
class ConsoleBenchConfig:
    """Sizes and durations of ``run_console_benchmark`` (defaults: the issue's benchmark)."""

    cloud_points: int = 20_000
    """Camera points in each scene update."""
    grasps: int = 500
    """Grasp candidates (batched gripper meshes) in each scene update."""
    updates: int = 200
    """Timed scene updates (and bare reference updates)."""
    clicks: int = 12
    """Timed button clicks (after ``warmup_clicks``), per server."""
    warmup_clicks: int = 2
    """Untimed clicks first (the page's first click pays for lazy handlers)."""
    viewers: int = 10
    """Websocket viewers connected for ``viewers10_hz``."""
    viewer_seconds: float = 6.0
    """Updates are pushed to the viewers for this long, seconds."""
    lift_m: float = 0.12
    """Height the executed trajectory lifts the TCP by, metres (then it moves sideways as far)."""
    seed: int = 0
    """Seed of the task layout (block_stacking) and of the synthetic grasp scene."""

    @classmethod
    def quick(cls) -> ConsoleBenchConfig:
        """A reduced run for tests: same scene sizes, fewer repetitions, shorter windows."""
        return cls(updates=20, clicks=3, warmup_clicks=1, viewers=3, viewer_seconds=2.0, lift_m=0.05)

    def __post_init__(self) -> None:
        for name in ("cloud_points", "grasps", "updates", "clicks", "viewers"):
            if getattr(self, name) < 1:
                raise NovaPlanError(f"ConsoleBenchConfig.{name}={getattr(self, name)} must be >= 1")
        if not self.viewer_seconds > 0.5:
            raise NovaPlanError(f"ConsoleBenchConfig.viewer_seconds={self.viewer_seconds} must be > 0.5 s")


def _rate_hz(stamps: list[float]) -> float:
    """Events per second over the span of ``stamps`` (seconds); 0 with fewer than two."""
    if len(stamps) < 2 or stamps[-1] <= stamps[0]:
        return 0.0
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


# -- the scene: what one update sends ----------------------------------------------------------------


def _gripper_mesh(opening_m: float = 0.06) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float32 vertices and (F, 3) uint32 faces of the gripper's box model, gripper frame, metres."""
    import trimesh

    from novaplan_core.grasping.gripper_model import BOX_HALVES, box_centres

    boxes = [trimesh.creation.box(extents=2.0 * half, transform=trimesh.transformations.translation_matrix(c))
             for c, half in zip(box_centres(opening_m)[0], BOX_HALVES)]
    mesh: trimesh.Trimesh = trimesh.util.concatenate(boxes)  # type: ignore[assignment]  # boxes in, one mesh out
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32)


class BenchScene:
    """The console's ``SceneView`` plus the grasp and hand overlays, updated as one scene update.

    Args:
        server: The viser server.
        world: The live world (its arm is moved between updates).
        cfg: Sizes of the cloud and the grasp batch.
    """

    def __init__(self, server, world, cfg: ConsoleBenchConfig):
        import viser.transforms as vtf

        from app.console.scene_view import SceneView, depth_to_world_points
        from novaplan_core.config import NovaPlanConfig
        from novaplan_core.grasping.proposer import AntipodalGraspProposer
        from novaplan_core.grasping.synthetic import benchmark_inputs
        from novaplan_core.sim.hand import capsule_mesh, hand_joints_local

        self.server, self.world = server, world
        self.view = SceneView(server, world)
        obs = world.observe()
        self.view.show_observation(obs)  # the console's per-observation path (frustum, thumbnail)
        pts, cols = depth_to_world_points(obs, max_points=obs.depth.size)
        pick = np.linspace(0, len(pts) - 1, cfg.cloud_points).astype(np.int64)
        rng = np.random.default_rng(cfg.seed)
        # A few jittered copies, so each update ships a fresh cloud without timing the jitter.
        self._clouds = [(pts[pick] + rng.normal(0, 0.001, (len(pick), 3))).astype(np.float32) for _ in range(4)]
        self._colors = cols[pick]
        obj_pts, _, _ = benchmark_inputs(cfg.seed)
        gcfg = NovaPlanConfig().grasp
        grasps = AntipodalGraspProposer.from_config(gcfg).propose(obj_pts, num_candidates=gcfg.num_candidates)
        if len(grasps) == 0:
            raise NovaPlanError("the antipodal proposer returned no grasps on the benchmark scene")
        Ts = grasps.Ts_world_tcp[np.arange(cfg.grasps) % len(grasps)]
        self._grasp_wxyzs = vtf.SO3.from_matrix(Ts[:, :3, :3]).wxyz.astype(np.float32)
        self._grasp_positions = Ts[:, :3, 3].astype(np.float32)
        g_verts, g_faces = _gripper_mesh()
        self.grasps = server.scene.add_batched_meshes_simple(
            "/grasps/candidates", g_verts, g_faces, self._grasp_wxyzs, self._grasp_positions,
            batched_colors=(60, 200, 90), opacity=0.5, cast_shadow=False, receive_shadow=False)
        meshes = [capsule_mesh(hand_joints_local(g)) for g in np.linspace(0.0, 1.0, 8)]
        if len({len(v) for v, _ in meshes}) != 1:
            raise NovaPlanError("the capsule hand mesh changed topology with the grip; cannot animate its vertices")
        self._hand_verts = [np.asarray(v, np.float32) for v, _ in meshes]
        self.hand = server.scene.add_mesh_simple(
            "/hand/mesh", self._hand_verts[0], np.asarray(meshes[0][1], np.uint32), color=(222, 168, 138),
            position=(0.45, 0.15, 0.25), cast_shadow=False)
        self.cloud = server.scene.add_point_cloud(
            "/camera/cloud_bench", self._clouds[0], self._colors, point_size=0.007, point_shape="square")
        self.marker = server.scene.add_frame("/bench/marker", show_axes=False)
        self._arm_adr = np.asarray(world.scene.arm_qpos_adr)
        self._q_home = world.data.qpos[self._arm_adr].copy()
        self.counter = 0
        self.hand_vertices = len(self._hand_verts[0])

    def home(self) -> None:
        """Put the arm back at its start pose, at rest (before a trajectory is planned from it)."""
        w = self.world
        with w.lock:
            w.data.qpos[self._arm_adr] = self._q_home
            w.data.qvel[:] = 0.0
            mujoco.mj_forward(w.model, w.data)

    def move_arm(self, k: int) -> None:
        """Put the arm at the k-th pose of a small joint-space wave (kinematics only, under the world lock)."""
        w = self.world
        with w.lock:
            w.data.qpos[self._arm_adr] = self._q_home + 0.15 * np.sin(0.2 * k + np.arange(7))
            mujoco.mj_kinematics(w.model, w.data)

    def update(self, parts: dict[str, list[float]] | None = None) -> None:
        """One full scene update: robot, cloud, grasps, hand, and the marker viewers count by.

        Args:
            parts: If given, each part's wall time (seconds) is appended under its name.
        """
        k = self.counter = self.counter + 1
        clock = time.perf_counter
        with self.server.atomic():
            t0 = clock()
            self.view.sync_robot()
            t1 = clock()
            self.cloud.points = self._clouds[k % len(self._clouds)]
            self.cloud.colors = self._colors
            t2 = clock()
            shift = np.float32(0.002 * math.sin(0.3 * k))
            self.grasps.batched_positions = self._grasp_positions + shift
            self.grasps.batched_wxyzs = self._grasp_wxyzs
            t3 = clock()
            self.hand.vertices = self._hand_verts[k % len(self._hand_verts)]
            t4 = clock()
            self.marker.position = (float(k), 0.0, 0.0)
        if parts is not None:
            for name, dt in (("robot", t1 - t0), ("cloud", t2 - t1), ("grasps", t3 - t2), ("hand", t4 - t3)):
                parts.setdefault(name, []).append(dt)

    def bare_update(self) -> None:
        """The reference: one node's position through the same server, also atomic."""
        self.counter += 1
        with self.server.atomic():
            self.marker.position = (float(self.counter), 0.0, 0.0)


def measure_update(scene: BenchScene, cfg: ConsoleBenchConfig) -> dict:
    """Median full scene update and bare update (no viewer connected), milliseconds."""
    for k in range(5):  # warm caches and viser's first-send paths
        scene.move_arm(k)
        scene.update()
    totals: list[float] = []
    bare: list[float] = []
    parts: dict[str, list[float]] = {}
    for k in range(cfg.updates):
        scene.move_arm(k)
        t = time.perf_counter()
        scene.update(parts)
        totals.append(time.perf_counter() - t)
        t = time.perf_counter()
        scene.bare_update()
        bare.append(time.perf_counter() - t)
    ms = 1e3 * statistics.median(totals)
    ref = 1e3 * statistics.median(bare)
    return {
        "update_ms": round(ms, 3),
        "update_p90_ms": round(1e3 * float(np.percentile(totals, 90)), 3),
        "update_parts_ms": {k: round(1e3 * statistics.median(v), 3) for k, v in parts.items()},
        "reference_bare_update_ms": round(ref, 4),
        "update_over_bare": round(ms / ref, 1) if ref > 0 else None,
        "updates": cfg.updates,
    }


# -- execution: a planned trajectory through the console's tick -> pump -> redraw chain ---------------


def _trajectory(world, lift_m: float):
    """A planned trajectory from the current arm pose: lift the TCP, then move it sideways."""
    from novaplan_core.config import NovaPlanConfig
    from novaplan_core.robot.kinematics import Fr3Kinematics
    from novaplan_core.robot.trajectory import GRIPPER_MAX, plan_joint_trajectory

    kin = Fr3Kinematics(world.model)
    with world.lock:
        q0 = world.data.qpos[np.asarray(world.scene.arm_qpos_adr)].copy()
    T0 = kin.fk(q0)
    T1, T2 = T0.copy(), T0.copy()
    T1[2, 3] += lift_m
    T2[2, 3] += lift_m
    T2[1, 3] += lift_m
    Ts = np.stack([T0, T1, T2])
    return kin, plan_joint_trajectory(kin, Ts, np.full(3, GRIPPER_MAX), q0, NovaPlanConfig().motion)


def _run_execution(world, redraw: Callable[[], None], *, realtime_factor: float, max_redraw_hz: float,
                   lift_m: float, tick_every_s: float = CONTROLLER_TICK_S) -> dict:
    """Execute one trajectory on its own thread; the pump redraws on ticks. Returns rates and counts."""
    from app.console.pump import UiPump
    from novaplan_core.robot.controller import SimArmController

    kin, traj = _trajectory(world, lift_m)
    controller = SimArmController(world.scene, world.data, kin)
    redraws: list[float] = []
    ticks: list[float] = []
    running = threading.Event()

    def counted_redraw() -> None:
        redraw()
        if running.is_set():
            redraws.append(time.perf_counter())

    pump = UiPump(lambda _item: None, counted_redraw, max_redraw_hz=max_redraw_hz)
    stop = threading.Event()
    t_wall0, t_sim0 = time.monotonic(), None

    def tick(t_sim: float) -> None:  # EpisodeRunner._pacer: tell the viewer, keep sim time near wall time
        nonlocal t_sim0
        if t_sim0 is None:
            t_sim0 = t_sim
        ticks.append(time.perf_counter())
        pump.mark_dirty()
        if realtime_factor > 0:
            ahead = (t_sim - t_sim0) / realtime_factor - (time.monotonic() - t_wall0)
            if ahead > 0:
                stop.wait(ahead)

    result: dict = {}

    def episode() -> None:
        result["exec"] = controller.execute(traj, stop_event=stop, on_tick=tick, tick_every_s=tick_every_s)

    pump.start()
    try:
        running.set()
        t_wall0 = time.monotonic()
        thread = threading.Thread(target=episode, name="bench-episode", daemon=True)
        t_start = time.perf_counter()
        thread.start()
        thread.join(timeout=max(60.0, 10.0 * traj.duration / max(realtime_factor, 0.1)))
        if thread.is_alive():
            stop.set()
            thread.join(timeout=5.0)
            raise NovaPlanError("the benchmark trajectory did not finish in time")
        wall = time.perf_counter() - t_start
        running.clear()
    finally:
        pump.stop()
    ex = result["exec"]
    return {"hz": round(_rate_hz(redraws), 2), "redraws": len(redraws), "tick_hz": round(_rate_hz(ticks), 2),
            "ticks": len(ticks), "wall_s": round(wall, 3), "sim_s": round(ex.duration_s, 3),
            "completed": bool(ex.completed)}


def measure_execution(scene: BenchScene, cfg: ConsoleBenchConfig) -> dict:
    """``execution_hz`` as the console runs; the same chain unthrottled as the reference.

    A third run ("fast_tick") ticks every 1/60 s of simulated time with the pump as the
    console configures it, to separate the controller's tick period from the pump's cap.
    """
    scene.home()
    console = _run_execution(scene.world, scene.view.sync_robot, realtime_factor=1.0,
                             max_redraw_hz=CONSOLE_REDRAW_HZ, lift_m=cfg.lift_m)
    unthrottled = _run_execution(scene.world, scene.view.sync_robot, realtime_factor=0.0, max_redraw_hz=1000.0,
                                 lift_m=-cfg.lift_m)
    fast_tick = _run_execution(scene.world, scene.view.sync_robot, realtime_factor=1.0,
                               max_redraw_hz=CONSOLE_REDRAW_HZ, lift_m=cfg.lift_m, tick_every_s=1.0 / 60.0)
    return {
        "execution_hz": console["hz"],
        "execution": console,
        "reference_unthrottled_hz": unthrottled["hz"],
        "execution_unthrottled": unthrottled,
        "execution_fast_tick": fast_tick,
    }


# -- viewers: websocket clients in a child process ---------------------------------------------------


@dataclass
class _ViewerLog:
    """What one websocket viewer received while recording."""

    counters: list[float] = field(default_factory=list)
    """Marker value (the update's counter) of every marker update received."""
    times: list[float] = field(default_factory=list)
    """``time.perf_counter()`` at each receipt, seconds."""
    latency_s: list[float] = field(default_factory=list)
    """Receipt minus the server's send stamp (same monotonic clock on one machine), seconds."""
    bytes: int = 0
    """Websocket payload bytes received."""

    def summary(self) -> dict:
        """Distinct updates, their rate (Hz, first receipt of each), megabytes and median latency (ms)."""
        first: dict[float, float] = {}
        for c, t in zip(self.counters, self.times):
            first.setdefault(c, t)
        distinct = sorted(first)
        return {"updates": len(distinct), "hz": _rate_hz([first[c] for c in distinct]), "mbytes": self.bytes / 1e6,
                "latency_ms": 1e3 * statistics.median(self.latency_s) if self.latency_s else None}


async def _viewer_clients(url: str, version: str, n: int, seconds: float) -> list[dict]:
    """Connect ``n`` viser websocket clients, say READY, then record marker updates for ``seconds``."""
    import msgspec
    import websockets
    import zstandard
    from websockets.typing import Subprotocol

    decoder = zstandard.ZstdDecompressor()
    stats = [_ViewerLog() for _ in range(n)]
    recording = asyncio.Event()

    def markers(frame: bytes) -> tuple[list[float], float]:
        raw = int.from_bytes(frame[0:8], "little")
        size = int.from_bytes(frame[8:16], "little")
        inner = msgspec.msgpack.decode(decoder.decompress(frame[16:16 + size], max_output_size=raw))
        found = [m["position"][0] for m in inner.get("messages", ())
                 if isinstance(m, dict) and m.get("type") == "SetPositionMessage" and m.get("name") == "/bench/marker"]
        return found, float(inner.get("timestampSec", 0.0))

    async def client(i: int, ws) -> None:
        async for frame in ws:
            if not recording.is_set() or isinstance(frame, str):
                continue
            now = time.perf_counter()
            found, sent = markers(frame)
            s = stats[i]
            s.bytes += len(frame)
            for c in found:
                s.counters.append(c)
                s.times.append(now)
                s.latency_s.append(now - sent)

    async with contextlib.AsyncExitStack() as stack:
        conns = [await stack.enter_async_context(
            websockets.connect(url, subprotocols=[Subprotocol(f"viser-v{version}")], max_size=None,
                               open_timeout=30))
            for _ in range(n)]
        tasks = [asyncio.create_task(client(i, ws)) for i, ws in enumerate(conns)]
        await asyncio.sleep(2.0)  # let the initial scene (robot meshes) drain to every client
        print("READY", flush=True)
        recording.set()
        await asyncio.sleep(seconds)
        recording.clear()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return [s.summary() for s in stats]


def _push_while_viewing(scene: BenchScene, port: int, viewers: int, seconds: float) -> dict:
    """Start the viewer process, push updates with the console's pump while it records, collect its report."""
    import viser

    from app.console.pump import UiPump

    cmd = [sys.executable, "-m", "app.bench_console", "viewers", "--url", f"ws://127.0.0.1:{port}",
           "--version", viser.__version__, "--viewers", str(viewers), "--seconds", str(seconds)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
    pushes: list[float] = []

    def redraw() -> None:
        scene.move_arm(scene.counter)
        scene.update()
        pushes.append(time.perf_counter())

    pump = UiPump(lambda _item: None, redraw, max_redraw_hz=CONSOLE_REDRAW_HZ)
    try:
        ready = _read_line(proc, VIEWER_CONNECT_TIMEOUT_S)
        if ready != "READY":
            raise NovaPlanError(f"viewer process did not connect: {ready!r}; stderr: {_stderr_tail(proc)}")
        pump.start()
        stop = time.monotonic() + seconds + 1.0
        while time.monotonic() < stop and proc.poll() is None:
            pump.mark_dirty()  # ticks faster than the pump redraws, as during execution
            time.sleep(0.005)
        out, err = proc.communicate(timeout=30.0)
    finally:
        pump.stop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10.0)
    if proc.returncode != 0:
        raise NovaPlanError(f"viewer process failed ({proc.returncode}): {err[-2000:]}")
    per = json.loads(out.strip().splitlines()[-1])
    rates = [c["hz"] for c in per]
    lat = [c["latency_ms"] for c in per if c["latency_ms"] is not None]
    return {"hz": round(statistics.median(rates), 2), "min_hz": round(min(rates), 2),
            "pushed_hz": round(_rate_hz(pushes), 2), "viewers": viewers,
            "received_updates": [c["updates"] for c in per],
            "mbytes_per_viewer": round(statistics.median(c["mbytes"] for c in per), 1),
            "latency_ms": round(statistics.median(lat), 1) if lat else None}


def _read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The child's next stdout line, or '' after ``timeout_s`` seconds or at its exit."""
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(proc.stdout.readline() if proc.stdout else ""), daemon=True)
    reader.start()
    reader.join(timeout=timeout_s)
    return box[0].strip() if box else ""


def _stderr_tail(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        proc.kill()
    try:
        _, err = proc.communicate(timeout=10.0)
    except subprocess.TimeoutExpired:
        return "(no stderr)"
    return (err or "")[-2000:]


def measure_viewers(scene: BenchScene, port: int, cfg: ConsoleBenchConfig) -> dict:
    """Rate each of ``cfg.viewers`` clients receives, and the one-viewer reference."""
    one = _push_while_viewing(scene, port, 1, cfg.viewer_seconds)
    many = _push_while_viewing(scene, port, cfg.viewers, cfg.viewer_seconds)
    return {"viewers10_hz": many["hz"], "viewers": many, "reference_one_viewer_hz": one["hz"], "one_viewer": one}


# -- click -> acknowledgement in headless Chromium ----------------------------------------------------

# -- the benchmark -------------------------------------------------------------------------------------


@contextlib.contextmanager
def _bench_server() -> Iterator:
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        yield server
    finally:
        server.stop()


def run_console_benchmark(cfg: ConsoleBenchConfig | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """Run the four console measurements with their references; returns the JSON-ready result."""
    from novaplan_core.sim.tasks import make_task, make_world

    cfg = cfg or ConsoleBenchConfig()
    say = progress or (lambda _m: None)
    from novaplan_core.bench.machine import machine_record

    machine = machine_record()
    out: dict = {"config": asdict(cfg)}
    with _bench_server() as server:
        world = make_world(make_task("block_stacking", cfg.seed), cfg.seed)
        say(f"building the scene: FR3 mirror, {cfg.cloud_points} cloud points, {cfg.grasps} grasps, one hand")
        scene = BenchScene(server, world, cfg)
        out["scene"] = {"cloud_points": int(len(scene.cloud.points)), "grasps": int(len(scene.grasps.batched_positions)),
                        "hand_vertices": scene.hand_vertices, "robot_mesh_groups": len(scene.view.mujoco._mesh_groups)}
        say(f"scene update: {cfg.updates} full updates and {cfg.updates} bare ones")
        out["update"] = measure_update(scene, cfg)
        say(f"viewers: 1, then {cfg.viewers} websocket clients for {cfg.viewer_seconds} s each")
        out["viewers"] = measure_viewers(scene, server.get_port(), cfg)
        say("execution: a planned trajectory at real time through tick -> pump -> redraw, then unthrottled")
        out["execution"] = measure_execution(scene, cfg)
    say(f"click -> acknowledgement: {cfg.clicks} clicks in headless Chromium on the console, then a bare button")
    out["click"] = measure_clicks(cfg)
    result = {
        "machine": machine,
        "update_ms": out["update"]["update_ms"],
        "execution_hz": out["execution"]["execution_hz"],
        "click_ack_ms": out["click"]["click_ack_ms"],
        "visible_ack_ms": out["click"]["visible_ack_ms"],
        "viewers10_hz": out["viewers"]["viewers10_hz"],
        "reference": {
            "bare_update_ms": out["update"]["reference_bare_update_ms"],
            "execution_unthrottled_hz": out["execution"]["reference_unthrottled_hz"],
            "bare_button_click_ms": out["click"]["reference_bare_button_ms"],
            "one_viewer_hz": out["viewers"]["reference_one_viewer_hz"],
        },
    }
    result["ratios"] = {
        "update_over_bare": out["update"]["update_over_bare"],
        "execution_over_unthrottled": round(result["execution_hz"] / result["reference"]["execution_unthrottled_hz"], 3)
        if result["reference"]["execution_unthrottled_hz"] > 0 else None,
        "click_over_bare": out["click"]["click_over_bare"],
        "viewers_over_one_viewer": round(result["viewers10_hz"] / result["reference"]["one_viewer_hz"], 3)
        if result["reference"]["one_viewer_hz"] > 0 else None,
    }
    result["targets"] = TARGETS
    result["targets_met"] = {
        "update_ms": result["update_ms"] <= TARGETS["update_ms"],
        "execution_hz": result["execution_hz"] >= TARGETS["execution_hz"],
        "click_ack_ms": result["click_ack_ms"] <= TARGETS["click_ack_ms"],
        "visible_ack_ms": result["visible_ack_ms"] <= TARGETS["visible_ack_ms"],
        "viewers10_hz": result["viewers10_hz"] >= TARGETS["viewers10_hz"],
    }
    result["details"] = out
    return result


def _viewers_main(argv: list[str]) -> int:
    """Child-process entry: ``python -m app.bench_console viewers --url ... --viewers N --seconds S``."""
    p = argparse.ArgumentParser(prog="app.bench_console viewers")
    p.add_argument("--url", required=True)
    p.add_argument("--version", required=True, help="viser version the server speaks")
    p.add_argument("--viewers", type=int, required=True)
    p.add_argument("--seconds", type=float, required=True)
    args = p.parse_args(argv)
    stats = asyncio.run(asyncio.wait_for(_viewer_clients(args.url, args.version, args.viewers, args.seconds),
                                         timeout=VIEWER_CONNECT_TIMEOUT_S + args.seconds + 30.0))
    print(json.dumps(stats), flush=True)
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] != ["viewers"]:
        sys.exit("usage: python -m app.bench_console viewers --url WS_URL --version V --viewers N --seconds S")
    sys.exit(_viewers_main(sys.argv[2:]))
