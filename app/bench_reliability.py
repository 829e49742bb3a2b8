"""``novaplan bench reliability``: refused corrupt trajectories, API fuzz, kills, and E-STOP latency.

Four parts, each counted in the run that reports it:

- ``trajectories_refused`` / ``trajectories_corrupted``: random corruptions of valid planned
  trajectories (``novaplan_core.robot.safety_fuzz``: joint jumps with the velocity left as it was,
  non-finite values, time order, acceleration bumps, dips into a perceived block, ...) through
  the safety check that gates execution.
- ``api_requests`` / ``api_5xx``: two passes, summed. Schemathesis over the whole OpenAPI schema,
  valid and malformed, with and without the token (``app.api_fuzz.fuzz_api``, in process); then
  requests generated here from the schema against a live uvicorn server on 127.0.0.1 serving the
  killed episode's run directory (hostile path parameters and artifact paths, NaN and huge
  numbers, broken JSON bodies, the right token, a wrong one and none, foreign Origins). A 5xx or
  a dropped connection counts.
- ``kills`` / ``runs_readable``: a headless episode (``novaplan run``) killed with SIGKILL at
  ``kills`` random moments; after each kill the run directory must open in ``export-rrd`` and in
  Replay (every step), and ``novaplan resume`` continues it; after the last kill a resume finishes
  it (``resumed_to_end``). An episode that ends before a kill comes hands the remaining kills to a
  new one (``ended_before_kill``), so every run counts ``kills`` SIGKILLs.
- ``estop_to_hold_ms``: ``POST /api/estop`` (with the token) while the simulated FR3 executes a
  trajectory paced to wall-clock time, as in the console; the time from sending the request to
  the controller commanding the hold (``SimArmController._brake``), median of ``estop_trials``
  (target <= 50 ms). The bench console behind the API does what ``ConsoleApp.estop`` does to the
  arm (sets the runner's stop event, aborts the session) without the viser UI.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

import novaplan_core  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from novaplan_core.bench.machine import machine_record
from novaplan_core.errors import NovaPlanError

ESTOP_TARGET_MS = 50.0
"""The issue's target for E-STOP -> hold, milliseconds (median)."""
TOKEN = "bench-reliability-token-0123456789"
"""Control token of the bench's API server (>= 16 characters)."""


@dataclass(frozen=True)
class ReliabilityBenchConfig:
    """Sizes of ``run_reliability_benchmark`` (defaults: the issue's benchmark)."""

    trajectories: int = 1000
    """Corrupted trajectories checked."""
    api_requests: int = 2000
    """Generated API requests (at least)."""
    kills: int = 10
    """SIGKILLs of the episode, each at a random moment."""
    kill_task: str = "block_stacking"
    kill_rollouts: int = 2
    """L of the killed episode (fewer rollouts: shorter steps, the same loop)."""
    kill_max_delay_s: float = 60.0
    """A kill comes uniformly within this long after the (resumed) episode wrote its first event, s."""
    kills_after_a_step: tuple[int, ...] = (3, 6)
    """These kills (1-based) wait for the next completed step, then come within ``after_step_delay_s``:
    the others rarely outlast a step, and these make the episode advance between resumes."""
    after_step_delay_s: float = 10.0
    kill_timeout_s: float = 1800.0
    """Longest a resume may take to finish the episode after the last kill, s."""
    estop_trials: int = 10
    seed: int = 0

    @classmethod
    def quick(cls) -> ReliabilityBenchConfig:
        """A reduced run for tests."""
        return cls(trajectories=60, api_requests=200, kills=2, estop_trials=3, kill_max_delay_s=20.0,
                   kills_after_a_step=(2,))

    def __post_init__(self) -> None:
        for name in ("trajectories", "api_requests", "estop_trials"):
            if getattr(self, name) < 1:
                raise NovaPlanError(f"ReliabilityBenchConfig.{name}={getattr(self, name)} must be >= 1")
        if self.kills < 0 or self.kill_rollouts < 1 or not self.kill_max_delay_s > 0:
            raise NovaPlanError(f"ReliabilityBenchConfig: kills={self.kills} (>= 0), kill_rollouts="
                                f"{self.kill_rollouts} (>= 1), kill_max_delay_s={self.kill_max_delay_s} (> 0)")


# -- trajectories ----------------------------------------------------------------------------------------


def measure_trajectories(n: int, seed: int) -> dict:
    """``n`` corruptions of valid trajectories through the safety check (``robot.safety_fuzz``)."""
    from novaplan_core.config import MotionConfig, SafetyConfig
    from novaplan_core.robot.kinematics import Fr3Kinematics
    from novaplan_core.robot.safety_fuzz import run_fuzz, synthetic_cases
    from novaplan_core.sim.scene import compile_scene

    model = compile_scene().model
    kin = Fr3Kinematics(model)
    motion, safety = MotionConfig(), SafetyConfig()
    result = run_fuzz(kin, synthetic_cases(model, kin, motion, safety), motion, safety, n=n, seed=seed)
    return result.record()


# -- the API ---------------------------------------------------------------------------------------------


class _Runner:
    """What the API reads of a runner (``episode_id``) and what E-STOP sets (``stop_event``)."""

    def __init__(self, episode_id: str):
        self.episode_id = episode_id
        self.stop_event = threading.Event()


class BenchConsole:
    """A ``ConsoleLike`` without viser: E-STOP does to the arm what ``ConsoleApp.estop`` does."""

    def __init__(self, episode_id: str = "bench"):
        from novaplan_core.supervisor import OperatorSession

        self._session = OperatorSession()
        self._runner: Any = _Runner(episode_id)
        self.event_listeners: list[Callable[[Any], None]] = []
        self.started = 0
        self.estops = 0

    @property
    def session(self) -> Any:
        return self._session

    @property
    def runner(self) -> Any:
        return self._runner

    def set_runner(self, runner: Any) -> None:
        self._runner = runner

    @property
    def episode_running(self) -> bool:
        return False

    @property
    def url(self) -> str:
        return "http://127.0.0.1:0"

    @property
    def status_text(self) -> str:
        return "reliability benchmark"

    def start_episode(self) -> None:
        self.started += 1

    def estop(self) -> None:
        self.estops += 1
        if self._runner is not None:
            self._runner.stop_event.set()
        self._session.abort()

    def rearm(self) -> None:
        """A new session after an E-STOP (the console starts a new episode with a fresh one)."""
        from novaplan_core.supervisor import OperatorSession

        self._session = OperatorSession()


@contextmanager
def api_server(console: BenchConsole, runs_root: Path) -> Iterator[Any]:
    """The real API over ``console`` and ``runs_root``, served by uvicorn on a free 127.0.0.1 port."""
    from app.api import ApiServer, create_api

    server = ApiServer(create_api(console, TOKEN, runs_root), host="127.0.0.1", port=0)
    server.start()
    try:
        yield server
    finally:
        server.stop()


_NASTY_STRINGS = ("", " ", "../../etc/passwd", "..", "%2e%2e%2f", "a" * 300, "\u00e9\u4e2d\U0001f916", "NaN",
                  "-1", "1e309", "null", "<script>", "step_001/../../x.png", "events.jsonl", ".hidden.tmp")
_NASTY_NUMBERS: tuple[Any, ...] = (-1, 0, 1, 2**31, 10**12, -(10**12), 1.5, True, "x", "NaN", "Infinity", "1e999")


def _random_json(rng: random.Random, depth: int = 0) -> Any:
    k = rng.randrange(9 if depth < 3 else 6)
    if k == 0:
        return None
    if k == 1:
        return rng.choice((True, False))
    if k == 2:
        return rng.choice((0, -7, 2**53, 10**30, rng.randint(-1000, 1000)))
    if k == 3:
        return rng.choice((0.5, -1e308, 1e308, rng.uniform(-10, 10)))
    if k in (4, 5):
        return rng.choice(_NASTY_STRINGS + ("approve", "pick", "abort", "execute", "edit", "choose_rollout"))
    if k in (6, 7):
        return [_random_json(rng, depth + 1) for _ in range(rng.randrange(4))]
    keys = ("action", "rollout_id", "data", "note", "kind", "step", "proposals", "index", "mode", "x")
    return {rng.choice(keys): _random_json(rng, depth + 1) for _ in range(rng.randrange(5))}


def _body(rng: random.Random) -> tuple[bytes | None, str | None]:
    """(raw body, content type) of one random request body."""
    k = rng.randrange(10)
    if k == 0:
        return None, None
    if k == 1:  # not JSON, or JSON with what strict JSON forbids
        return rng.choice((b"{", b"not json", b'{"action": NaN}', b'{"action": "pick", "rollout_id": Infinity}',
                           b"\xff\xfe", b"[]" * 50)), "application/json"
    if k == 2:
        return b"action=approve", "application/x-www-form-urlencoded"
    if k in (3, 4, 5):  # near a valid decision
        body = {"action": rng.choice(("approve", "pick", "more", "execute", "edit", "abort", "bogus")),
                "rollout_id": rng.choice((None, 0, 1, -1, 10**9, "1")), "note": rng.choice(("", "bench", None)),
                "data": rng.choice(({}, {"proposals": _random_json(rng)}, {"count": rng.choice(_NASTY_NUMBERS)},
                                    _random_json(rng)))}
        return json.dumps(body).encode(), "application/json"
    return json.dumps(_random_json(rng)).encode(), "application/json"


def _operations(schema: dict) -> list[tuple[str, str, list[dict]]]:
    """(method, path template, parameters) of every HTTP operation in an OpenAPI schema."""
    ops = []
    for path, item in schema.get("paths", {}).items():
        for method, op in item.items():
            if method.lower() in ("get", "post", "put", "patch", "delete"):
                ops.append((method.upper(), path, list(op.get("parameters", []))))
    return sorted(ops)


def _fill(template: str, params: list[dict], episodes: list[str], rng: random.Random) -> tuple[str, dict]:
    """A concrete path and query for one operation, with real and hostile values."""
    from urllib.parse import quote

    path, query = template, {}
    for p in params:
        name = p.get("name", "")
        where = p.get("in")
        if where == "path":
            if name == "episode_id":
                value = rng.choice(episodes + list(_NASTY_STRINGS[:8])) if episodes else rng.choice(_NASTY_STRINGS)
            elif name == "path":
                value = rng.choice(("step_001/start.png", "events.jsonl", "closed_loop_summary.json",
                                    "step_001/trajectory.npz", "resume_state.npz") + _NASTY_STRINGS)
            else:
                value = rng.choice(_NASTY_STRINGS)
            safe = "/" if name == "path" else ""
            path = path.replace("{" + name + "}", quote(str(value), safe=safe) or "x")
        elif where == "query" and rng.random() < 0.8:
            query[name] = str(rng.choice(_NASTY_NUMBERS + _NASTY_STRINGS[:6]))
    return path, query


def measure_api(n: int, runs_root: Path, seed: int) -> dict:
    """Schemathesis (about ``n`` requests), then ``n`` requests to the live API; 5xx answers counted."""
    from app.api_fuzz import fuzz_api

    examples = max(1, math.ceil(n / 48))  # 12 operations x 2 token settings x (valid + malformed where any)
    schema_pass = fuzz_api(examples, seed=seed).to_json()
    live = measure_live_api(n, runs_root, seed)
    return {"api_requests": schema_pass["api_requests"] + live["api_requests"],
            "api_5xx": schema_pass["api_5xx"] + live["api_5xx"], "schemathesis": schema_pass, "live": live}


def measure_live_api(n: int, runs_root: Path, seed: int) -> dict:
    """``n`` (at least) generated requests to every operation of the live API; 5xx answers counted."""
    import httpx

    logging.getLogger("httpx").setLevel(logging.WARNING)  # one INFO line per request otherwise
    rng = random.Random(seed)
    console = BenchConsole()
    episodes = sorted(p.name for p in Path(runs_root).iterdir() if (p / "events.jsonl").is_file()) \
        if Path(runs_root).is_dir() else []
    with api_server(console, Path(runs_root)) as server, httpx.Client(base_url=server.url, timeout=60.0) as client:
        ops = _operations(client.get("/openapi.json").json())
        if not ops:
            raise NovaPlanError(f"{server.url}/openapi.json lists no operations")
        sent, fives = 0, 0
        by_status: dict[int, int] = {}
        samples: list[str] = []
        auths: tuple[dict[str, str], ...] = ({"Authorization": f"Bearer {TOKEN}"}, {"Authorization": "Bearer wrong-token-wrong-token"},
                 {"Authorization": "Basic Zm9vOmJhcg=="}, {})
        per_op = max(1, math.ceil(n / len(ops)))
        for method, template, params in ops:
            for _ in range(per_op):
                path, query = _fill(template, params, episodes, rng)
                headers = dict(rng.choice(auths))
                if rng.random() < 0.1:
                    headers["Origin"] = rng.choice(("http://evil.example", "null", server.url))
                body, ctype = _body(rng) if method != "GET" else (None, None)
                if ctype:
                    headers["Content-Type"] = ctype
                try:
                    r = client.request(method, path, params=query, content=body, headers=headers)
                    status = r.status_code
                except httpx.HTTPError as exc:  # a dropped connection counts as a server error
                    status, r = 599, None
                    samples.append(f"{method} {path}: {type(exc).__name__}: {exc}"[:300])
                sent += 1
                by_status[status] = by_status.get(status, 0) + 1
                if status >= 500:
                    fives += 1
                    if r is not None and len(samples) < 10:
                        samples.append(f"{method} {path} {query} -> {status}: {r.text[:200]}")
                if console.estops:  # an E-STOP latches the session: re-arm so decisions stay reachable
                    console.rearm()
                    console.estops = 0
    return {"api_requests": sent, "api_5xx": fives, "operations": len(ops),
            "by_status": {str(k): v for k, v in sorted(by_status.items())}, "server_errors": samples}


# -- kills ----------------------------------------------------------------------------------------------


def _novaplan(*args: str) -> list[str]:
    return [sys.executable, "-m", "app.cli", *args]


def run_readable(run_dir: Path, scratch: Path) -> tuple[bool, str]:
    """(True, "") when ``run_dir`` opens in ``export-rrd`` and in Replay (every step), else (False, why)."""
    from app.console.replay import RunReplay
    from app.recording import export_rrd

    try:
        summary = export_rrd(run_dir, scratch / f"{run_dir.name}.rrd")
        replay = RunReplay(run_dir)
        for k in replay.steps:
            replay.step(k)
        replay.summary_lines()
    except Exception as exc:  # noqa: BLE001 - anything raised here is a reader failing on a killed run
        return False, f"{type(exc).__name__}: {exc}"
    return True, "; ".join(summary.get("torn", []))


def _wait_for_growth(path: Path, size0: int, proc: subprocess.Popen, timeout_s: float) -> bool:
    """Wait until ``path`` grows past ``size0`` bytes (the process writes events) or the process exits."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file() and path.stat().st_size > size0:
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def _wait_for_step(run_dir: Path, last: int | None, proc: subprocess.Popen, timeout_s: float) -> None:
    """Wait until the episode saves a step after ``last`` (or the process exits)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        step = _last_step(run_dir)
        if step is not None and (last is None or step > last):
            return
        time.sleep(0.2)


def kill_and_resume(runs_root: Path, cfg: ReliabilityBenchConfig,
                    progress: Callable[[str], None] | None = None) -> dict:
    """``cfg.kills`` SIGKILLs of headless episodes at random moments, each checked and resumed.

    The kills go to one episode (``novaplan run``, then ``novaplan resume`` after each kill). An
    episode that ends before its next kill comes (a fast machine finishes it within the random
    delay) is not a kill: it is logged under ``ended_before_kill`` and the remaining kills go to a
    new episode (the next seed), so ``kills`` always reaches ``cfg.kills``. Every episode killed and
    not finished is resumed to its end afterwards.
    """
    say = progress or (lambda _m: None)
    rng = random.Random(cfg.seed)
    runs_root = Path(runs_root).resolve()  # the episode runs from the repository root: never relative to our cwd
    runs_root.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="novaplan_kill_rrd_"))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    run_dirs: list[Path] = []
    run_dir: Path | None = None
    cmd: list[str] = []
    kills: list[dict] = []
    ended: list[dict] = []
    readable = 0
    max_attempts = 3 * cfg.kills + 3  # an episode per attempt at worst: a bound, never an endless loop
    attempts = 0
    while len(kills) < cfg.kills:
        attempts += 1
        if attempts > max_attempts:
            raise NovaPlanError(f"only {len(kills)} of {cfg.kills} kills in {max_attempts} attempts: every "
                                f"episode ended within its random delay (kill_max_delay_s={cfg.kill_max_delay_s})")
        k = len(kills)
        if run_dir is None:  # a new episode
            seed = cfg.seed + len(run_dirs)
            before = {p.name for p in runs_root.iterdir()}
            cmd = _novaplan("run", "--task", cfg.kill_task, "--seed", str(seed), "--runs-dir", str(runs_root),
                            "--rollouts", str(cfg.kill_rollouts), "--json")
        log_path = run_dir / "events.jsonl" if run_dir is not None else runs_root / "(not yet)"
        size0 = log_path.stat().st_size if log_path.is_file() else 0
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                cwd=Path(__file__).parents[1])
        try:
            if run_dir is None:  # the episode's first run: wait for its directory
                deadline = time.monotonic() + 300.0
                while run_dir is None and time.monotonic() < deadline and proc.poll() is None:
                    new = [p for p in runs_root.iterdir() if p.name not in before and p.is_dir()]
                    run_dir = new[0] if new else None
                    time.sleep(0.05)
                if run_dir is None:
                    raise NovaPlanError(f"`{' '.join(cmd)}` made no run directory under {runs_root}")
                run_dirs.append(run_dir)
                log_path = run_dir / "events.jsonl"
            if not _wait_for_growth(log_path, size0, proc, 300.0):
                raise NovaPlanError(f"kill {k + 1}: the episode wrote no event (exit {proc.poll()})")
            deadline = time.monotonic() + 60.0  # the first run saves its reset state right after its first event
            while not (run_dir / "resume_state.npz").is_file() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            if k + 1 in cfg.kills_after_a_step:
                _wait_for_step(run_dir, _last_step(run_dir), proc, cfg.kill_timeout_s)
                delay = rng.uniform(0.0, cfg.after_step_delay_s)
            else:
                delay = rng.uniform(0.0, cfg.kill_max_delay_s)
            t_kill = time.monotonic() + delay
            while time.monotonic() < t_kill and proc.poll() is None:
                time.sleep(0.02)
            finished = proc.poll() is not None
            if not finished:
                os.kill(proc.pid, signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30.0)
        ok, note = run_readable(run_dir, scratch)
        state = _last_step(run_dir)
        record = {"after_s": round(delay, 2), "readable": ok, "note": note, "last_completed_step": state,
                  "run": run_dir.name}
        if finished:  # the episode ended within the delay: no kill happened; the next kill goes to a new one
            ended.append({**record, "exit": proc.returncode})
            say(f"{run_dir.name} ended before kill {k + 1} came ({delay:.1f} s); the next kill goes to a new episode")
            run_dir = None
            continue
        readable += ok
        kills.append({"kill": k + 1, **record})
        say(f"kill {k + 1}/{cfg.kills} after {delay:.1f} s: {'readable' if ok else 'NOT readable: ' + note}; "
            f"last completed step {state}")
        cmd = _novaplan("resume", str(run_dir), "--json")
    episodes = [_resume_to_end(d, cfg, env, scratch, say) for d in run_dirs]
    return {"kills": len(kills), "runs_readable": readable,
            "resumed_to_end": bool(episodes) and all(e["resumed_to_end"] for e in episodes),
            "final_readable": bool(episodes) and all(e["final_readable"] for e in episodes),
            "episodes": episodes, "run_dirs": [str(d) for d in run_dirs],
            "kill_log": kills, "ended_before_kill": ended}


def _resume_to_end(run_dir: Path, cfg: ReliabilityBenchConfig, env: dict, scratch: Path,
                   say: Callable[[str], None]) -> dict:
    """Resume a killed episode until it ends; its summary and whether the finished run still reads."""
    final: dict[str, Any] = {}
    if not (run_dir / "closed_loop_summary.json").is_file():
        say(f"resuming {run_dir.name} to the end")
        out = subprocess.run(_novaplan("resume", str(run_dir), "--json"), capture_output=True, text=True,
                             env=env, timeout=cfg.kill_timeout_s, cwd=Path(__file__).parents[1])
        lines = out.stdout.strip().splitlines()
        final = {"exit": out.returncode, "stderr_tail": out.stderr.strip().splitlines()[-3:],
                 "result": json.loads(lines[-1]) if lines and lines[-1].startswith("{") else None}
    summary = _summary(run_dir)
    ok, note = run_readable(run_dir, scratch)
    return {"run_dir": str(run_dir), "resumed_to_end": summary is not None, "final_readable": ok,
            "final_note": note, "episode": summary, "final_resume": final}


def _last_step(run_dir: Path) -> int | None:
    from novaplan_core.planning.resume import ResumeError, load_state

    try:
        return load_state(run_dir).progress.step
    except ResumeError:
        return None


def _summary(run_dir: Path) -> dict | None:
    p = run_dir / "closed_loop_summary.json"
    if not p.is_file():
        return None
    s = json.loads(p.read_text())
    return {k: s.get(k) for k in ("success", "steps_completed", "steps_total", "error")}


# -- E-STOP -> hold ------------------------------------------------------------------------------------


def measure_estop(trials: int, seed: int, progress: Callable[[str], None] | None = None) -> dict:
    """E-STOP through the API during a paced motion -> the controller's hold command, milliseconds."""
    import httpx

    from novaplan_core.config import NovaPlanConfig
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.robot.trajectory import GRIPPER_MAX, plan_joint_trajectory
    from novaplan_core.sim.tasks import make_task, world_for
    from novaplan_core.supervisor import AutoSupervisor
    from novaplan_core.types import Proposal

    say = progress or (lambda _m: None)
    logging.getLogger("httpx").setLevel(logging.WARNING)
    rng = random.Random(seed)
    task = make_task("block_stacking", seed)
    world = world_for(task, seed, None)
    cfg = NovaPlanConfig()
    root = Path(tempfile.mkdtemp(prefix="novaplan_estop_"))
    runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=root, seed=seed, realtime_factor=1.0)
    console = BenchConsole(runner.episode_id)
    console.set_runner(runner)
    controller: Any = runner.controller  # SimArmController: its hold command is stamped below
    held: list[float] = []
    brake = controller._brake

    def stamped_brake(*a: Any, **kw: Any) -> None:  # the moment the arm is commanded to hold its pose
        held.append(time.perf_counter())
        brake(*a, **kw)

    controller._brake = stamped_brake
    proposal = Proposal(action="bench: lift and move sideways", track_object="red block")
    latencies: list[float] = []
    moved: list[float] = []
    with api_server(console, root) as server, httpx.Client(base_url=server.url, timeout=10.0) as client:
        for i in range(trials):
            openings = getattr(task, "drawer_openings", None)
            world.reset(seed, layout=task.layout(), drawer_openings=openings() if openings else None)
            runner.stop_event.clear()
            console.rearm()
            with world.lock:
                q0 = world.data.qpos[np.asarray(world.scene.arm_qpos_adr)].copy()
            T0 = runner.kin.fk(q0)
            T1, T2 = T0.copy(), T0.copy()
            T1[2, 3] += 0.12
            T2[2, 3] += 0.12
            T2[1, 3] += 0.15
            traj = plan_joint_trajectory(runner.kin, np.stack([T0, T1, T2]), np.full(3, GRIPPER_MAX), q0, cfg.motion)
            box: dict[str, Any] = {}

            def motion(box: dict[str, Any] = box, traj: Any = traj) -> None:
                box["r"] = runner._execute(1, proposal, traj)

            thread = threading.Thread(target=motion, name="bench-estop-motion", daemon=True)
            held.clear()
            thread.start()
            time.sleep(rng.uniform(0.3, 0.6 * traj.duration))  # well inside the executing motion
            t0 = time.perf_counter()
            r = client.post("/api/estop", headers={"Authorization": f"Bearer {TOKEN}"})
            thread.join(timeout=30.0)
            if r.status_code != 200 or thread.is_alive() or not held:
                raise NovaPlanError(f"E-STOP trial {i + 1}: status {r.status_code}, motion still running: "
                                    f"{thread.is_alive()}, hold commanded: {bool(held)}")
            result = box["r"]
            if not result.stopped:
                raise NovaPlanError(f"E-STOP trial {i + 1}: the motion ran to its end ({result.duration_s:.2f} s)")
            latencies.append(1e3 * (held[0] - t0))
            with world.lock:
                qd = world.data.qvel[np.asarray(world.scene.arm_dof_adr)].copy()
            moved.append(float(np.abs(qd).max()))
            say(f"E-STOP {i + 1}/{trials}: hold after {latencies[-1]:.1f} ms")
    runner.log.close()
    med = statistics.median(latencies)
    return {"estop_to_hold_ms": round(med, 2), "estop_max_ms": round(max(latencies), 2),
            "estop_trials_ms": [round(x, 2) for x in latencies], "estop_target_ms": ESTOP_TARGET_MS,
            "estop_target_met": med <= ESTOP_TARGET_MS,
            "arm_speed_after_brake_rad_s": round(max(moved), 4)}


# -- the benchmark -------------------------------------------------------------------------------------


def run_reliability_benchmark(cfg: ReliabilityBenchConfig | None = None, *, runs_dir: Path | None = None,
                              progress: Callable[[str], None] | None = None) -> dict:
    """Run the four parts; returns the JSON-ready result."""
    cfg = cfg or ReliabilityBenchConfig()
    say = progress or (lambda _m: None)
    runs = Path(runs_dir) if runs_dir is not None else Path(tempfile.mkdtemp(prefix="novaplan_reliability_"))
    runs.mkdir(parents=True, exist_ok=True)
    machine = machine_record()
    t0 = time.perf_counter()
    say(f"trajectories: {cfg.trajectories} corruptions through the safety check")
    traj = measure_trajectories(cfg.trajectories, cfg.seed)
    say(f"kills: {cfg.kill_task} episodes killed {cfg.kills} times, checked and resumed after each")
    kills = kill_and_resume(runs / "killed", cfg, progress=say) if cfg.kills > 0 else {
        "kills": 0, "runs_readable": 0, "resumed_to_end": None}
    say(f"API: {cfg.api_requests} generated requests against the live API (runs of this benchmark)")
    api = measure_api(cfg.api_requests, runs / "killed", cfg.seed)
    say(f"E-STOP: {cfg.estop_trials} presses through the API during a paced motion")
    estop = measure_estop(cfg.estop_trials, cfg.seed, progress=say)
    return {
        "machine": machine,
        "trajectories_refused": traj["trajectories_refused"], "trajectories_corrupted": traj["trajectories_corrupted"],
        "api_requests": api["api_requests"], "api_5xx": api["api_5xx"],
        "kills": kills["kills"], "runs_readable": kills["runs_readable"], "resumed_to_end": kills["resumed_to_end"],
        "estop_to_hold_ms": estop["estop_to_hold_ms"],
        "targets_met": {"trajectories": traj["trajectories_refused"] == traj["trajectories_corrupted"],
                        "api": api["api_5xx"] == 0,
                        "kills": kills["kills"] == cfg.kills and kills["runs_readable"] == kills["kills"]
                        and bool(kills["resumed_to_end"]),
                        "estop": estop["estop_target_met"]},
        "wall_s": round(time.perf_counter() - t0, 1),
        "config": asdict(cfg),
        "details": {"trajectories": traj, "api": api, "kills": kills, "estop": estop},
    }
