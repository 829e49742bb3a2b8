"""Where ``novaplan bench tasks`` runs its episodes: here, one after another, or as Ray tasks.

``local`` (the default) is the suite runner's own loop in ``bench.tasks``. ``ray`` runs every
episode as one Ray task (one CPU each) on a local Ray instance started with ``num_cpus=workers``,
no dashboard, its servers bound to 127.0.0.1 (``loopback_only``), or on an existing cluster when
an address is given; the ``ray`` extra (``pip install 'novaplan-console[ray]'``) provides it.

A worker runs its episode into a temporary directory and returns plain data only: the episode's
``EpisodeResult.to_json()`` and its run directory as ``{relative path: bytes}``, so a worker on
another machine needs no shared disk. The driver checks that payload (types, and file names that
stay inside the run directory) and writes the files under ``runs_dir/bench_tasks/<episode_id>/``
as they arrive, so at most one episode's files are held at a time.

Per-seed determinism: an episode's outcome depends on its task and seed only (a worker builds a
fresh world for each), never on which worker ran it or in which order episodes finish; results
are returned in the suite's order. The scheduling (at most ``workers`` in flight, a failed
attempt retried once, then reported as lost) is ``schedule``, which knows nothing of Ray: it
drives any ``EpisodePool``, so the retry path is tested with a fake pool.

A failed attempt is a worker that raised or died (Ray's own task retries are switched off so
that every retry is this module's and is reported); an episode that ran and failed its task is
a result, not a failure.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import time
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import IO, Any, Protocol

from novaplan_core.atomic import atomic_write_bytes
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError, NovaPlanError

ENGINES = ("local", "ray")
"""``--engine`` choices: local (this process, sequential) or ray (Ray tasks)."""

RETRIES = 1
"""Further attempts a failed worker's episode gets before it is reported lost."""

RAY_OBJECT_STORE_BYTES = 256 * 1024**2
"""Object store of the local Ray instance, bytes: an episode's run directory is a few MB."""

WORKER_THREADS = 1
"""Threads of the software renderer (Mesa llvmpipe) and of OpenCV in a Ray worker: a worker holds
one CPU (``num_cpus=1``), and by default both would spread over every core, so N workers would
oversubscribe N cores. Ray pins OpenMP to the task's CPUs itself."""

RAY_MISSING = ("--engine ray needs Ray, which is not installed: pip install 'novaplan-console[ray]' "
               "(or pip install --require-hashes --no-deps -r requirements/ray.txt)")
"""The one line a missing Ray gives."""

WAIT_POLL_S = 1.0
"""Longest single wait for a finished Ray task, seconds (bounds how long Ctrl-C goes unheard)."""

_EPISODE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,200}$")


class EngineError(NovaPlanError):
    """The ray engine could not start, or a worker's payload is malformed."""


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode of the suite: ``task`` at ``seed``, trial ``trial`` (0-based) of that task."""

    task: str
    seed: int
    trial: int


@dataclass(frozen=True)
class EpisodeOutcome:
    """What became of one ``EpisodeSpec``: its result (None when every attempt failed) and its failed attempts."""

    spec: EpisodeSpec
    result: dict | None
    """The episode's ``EpisodeResult.to_json()``, ``dir`` pointing at the gathered run directory."""
    attempts: int
    """Attempts made, 1 or 1 + RETRIES."""
    errors: tuple[str, ...] = field(default=())
    """One line per failed attempt (the worker's exception type and message)."""


class EpisodePool(Protocol):
    """Runs episodes somewhere; ``schedule`` drives it."""

    def submit(self, spec: EpisodeSpec) -> Hashable:
        """Start ``spec``; returns a ticket naming this attempt."""
        ...

    def wait_any(self, tickets: Sequence[Hashable]) -> tuple[Hashable, dict | BaseException]:
        """Block until one of ``tickets`` is done; its ticket and its payload, or the exception it failed with."""
        ...


def one_line(exc: BaseException) -> str:
    """``Type: first line of the message`` (Ray's task errors carry the remote traceback below)."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:300]


def schedule(specs: Sequence[EpisodeSpec], pool: EpisodePool, *, max_in_flight: int,
             on_done: Callable[[EpisodeSpec, dict], dict], on_update: Callable[[EpisodeOutcome | None], None]
             | None = None, retries: int = RETRIES) -> list[EpisodeOutcome]:
    """Run every spec on ``pool``, at most ``max_in_flight`` at once, retrying a failed attempt ``retries`` times.

    Args:
        on_done: ``on_done(spec, payload) -> result``: gathers a successful attempt's payload (writes its
            files) and returns its result dict; an exception it raises counts as that attempt's failure.
        on_update: called with each settled outcome (and with None for a failed attempt that is retried).

    Returns:
        One outcome per spec, in the order of ``specs`` (not of completion).
    """
    if isinstance(max_in_flight, bool) or not isinstance(max_in_flight, int) or max_in_flight < 1:
        raise ConfigError(f"max_in_flight={max_in_flight!r} must be an int >= 1")
    if retries < 0:
        raise ConfigError(f"retries={retries!r} must be >= 0")
    queue = list(range(len(specs)))
    queue.reverse()  # pop() from the end: the suite's order
    in_flight: dict[Hashable, int] = {}
    attempts = [0] * len(specs)
    errors: list[list[str]] = [[] for _ in specs]
    outcomes: list[EpisodeOutcome | None] = [None] * len(specs)
    while queue or in_flight:
        while queue and len(in_flight) < max_in_flight:
            i = queue.pop()
            attempts[i] += 1
            in_flight[pool.submit(specs[i])] = i
        ticket, payload = pool.wait_any(list(in_flight))
        i = in_flight.pop(ticket)
        result = None
        if not isinstance(payload, BaseException):
            try:
                result = on_done(specs[i], payload)
            except Exception as exc:  # a malformed payload counts as a failed attempt
                payload = exc
        if isinstance(payload, BaseException):
            errors[i].append(one_line(payload))
            if attempts[i] <= retries:
                queue.append(i)  # next to start
                if on_update is not None:
                    on_update(None)
                continue
        outcomes[i] = EpisodeOutcome(specs[i], result, attempts[i], tuple(errors[i]))
        if on_update is not None:
            on_update(outcomes[i])
    return [o for o in outcomes if o is not None]


def pin_worker_threads(threads: int = WORKER_THREADS) -> None:
    """Keep this worker's renderer and OpenCV to ``threads`` threads (before its first GL context)."""
    import cv2

    os.environ["LP_NUM_THREADS"] = str(threads)  # llvmpipe reads it when the driver loads
    cv2.setNumThreads(threads)


def run_episode_payload(task_name: str, seed: int, cfg: NovaPlanConfig) -> dict:
    """Run one episode in a temporary directory; its result and run directory as plain data.

    Returns:
        ``{"episode_id": str, "result": EpisodeResult.to_json() and ``cpu_s`` (the worker process's CPU
        time over the episode, all threads, seconds), "files": {posix relative path: bytes}}``.
    """
    pin_worker_threads()
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import make_task, make_world
    from novaplan_core.supervisor import AutoSupervisor

    task = make_task(task_name, seed)
    world = make_world(task, seed)
    with tempfile.TemporaryDirectory(prefix="novaplan_episode_") as tmp:
        runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=Path(tmp), seed=seed)
        cpu0 = time.process_time()
        res = runner.run()
        cpu_s = time.process_time() - cpu0
        runner.log.close()
        run_dir = runner.log.dir
        files = {p.relative_to(run_dir).as_posix(): p.read_bytes()
                 for p in sorted(run_dir.rglob("*")) if p.is_file()}
    return {"episode_id": runner.episode_id, "result": {**res.to_json(), "cpu_s": round(cpu_s, 2)}, "files": files}


def gather_run_dir(payload: Any, runs_root: Path) -> dict:
    """Check a worker's payload and write its files under ``runs_root/<episode_id>/``; its result, ``dir`` set there.

    Raises:
        EngineError: the payload is not ``run_episode_payload``'s shape, or a file name leaves the directory.
    """
    if not isinstance(payload, dict) or set(payload) != {"episode_id", "result", "files"}:
        keys = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
        raise EngineError(f"worker payload {keys!r}: expected the keys ['episode_id', 'files', 'result']")
    episode_id, result, files = payload["episode_id"], payload["result"], payload["files"]
    if not isinstance(episode_id, str) or not _EPISODE_ID.match(episode_id):
        raise EngineError(f"worker payload episode_id={episode_id!r}: expected one path component [A-Za-z0-9_.-]")
    if not isinstance(result, dict) or not isinstance(files, dict):
        raise EngineError(f"worker payload result is {type(result).__name__}, files {type(files).__name__}: "
                          "expected dict and dict")
    run_dir = Path(runs_root) / episode_id
    checked: list[tuple[Path, bytes]] = []
    for name, data in files.items():
        rel = PurePosixPath(name) if isinstance(name, str) else None
        if rel is None or rel.is_absolute() or not rel.parts or any(p in ("", ".", "..") for p in rel.parts) \
                or "\\" in name or not isinstance(data, bytes):
            raise EngineError(f"worker file {name!r} ({type(data).__name__}): expected a relative path inside "
                              "the run directory, no '..', and bytes")
        checked.append((run_dir.joinpath(*rel.parts), data))
    if run_dir.exists():
        raise EngineError(f"{run_dir} exists already: a worker returned an episode id twice")
    for path, data in checked:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data)
    run_dir.mkdir(parents=True, exist_ok=True)  # an episode with no files still has its directory
    return {**result, "dir": str(run_dir)}


class ProgressBar:
    """Episodes done of the total on ``stream`` (stderr): redrawn in place on a terminal, one line per update else."""

    WIDTH = 30

    def __init__(self, total: int, stream: IO[str] | None = None):
        self.total = total
        self.done = 0
        self.retried = 0
        self.lost = 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()

    def update(self, outcome: EpisodeOutcome | None) -> None:
        if outcome is None:
            self.retried += 1
            note = "a worker failed: retrying its episode"
        else:
            self.done += 1
            spec = outcome.spec
            if outcome.result is None:
                self.lost += 1
                note = f"{spec.task} seed {spec.seed}: lost ({outcome.errors[-1]})"
            else:
                r = outcome.result
                note = (f"{spec.task} seed {spec.seed}: {'success' if r.get('success') else 'failure'} "
                        f"{r.get('steps_completed')}/{r.get('steps_total')} steps")
        filled = round(self.WIDTH * self.done / max(1, self.total))
        elapsed = time.monotonic() - self.t0
        line = (f"[{'#' * filled}{'.' * (self.WIDTH - filled)}] {self.done}/{self.total} episodes, "
                f"{self.retried} retried, {self.lost} lost, {elapsed:.0f} s; {note}")
        if self.tty:
            self.stream.write("\r\x1b[K" + line + ("\n" if self.done == self.total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def import_ray() -> Any:
    """The ray module; EngineError with the one-line install hint when the extra is missing."""
    try:
        import ray
    except ImportError as exc:
        raise EngineError(RAY_MISSING) from exc
    return ray


class RayPool:
    """An ``EpisodePool`` of Ray tasks, one CPU each, Ray's own retries off (``schedule`` retries)."""

    def __init__(self, ray: Any, cfg: NovaPlanConfig):
        self.ray = ray
        self.cfg_ref = ray.put(cfg)
        self.remote = ray.remote(run_episode_payload).options(num_cpus=1, max_retries=0,
                                                               retry_exceptions=False)

    def submit(self, spec: EpisodeSpec) -> Hashable:
        return self.remote.remote(spec.task, spec.seed, self.cfg_ref)

    def wait_any(self, tickets: Sequence[Hashable]) -> tuple[Hashable, dict | BaseException]:
        ready: list = []
        while not ready:  # short waits: Ctrl-C reaches Python between them
            ready, _ = self.ray.wait(list(tickets), num_returns=1, timeout=WAIT_POLL_S)
        ref = ready[0]
        try:
            return ref, self.ray.get(ref)
        except Exception as exc:  # RayTaskError (the episode raised), WorkerCrashedError, node lost, ...
            return ref, exc


RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch for its multi-node addressing (read when ray is imported; on by default on Linux)."""


@contextmanager
def loopback_only() -> Iterator[None]:
    """A local Ray instance whose servers bind 127.0.0.1 only, while the block runs.

    With multi-node addressing on, Ray replaces a ``_node_ip_address`` of 127.0.0.1 by the machine's
    routable address and its GCS, raylet and workers listen there; off, they listen on loopback.
    The switch is an environment variable read at import (so the processes Ray starts see it too)
    and a module constant, set both ways here and restored after.
    """
    before = os.environ.get(RAY_CLUSTER_ENV)
    os.environ[RAY_CLUSTER_ENV] = "0"
    constants = sys.modules.get("ray._private.ray_constants")  # ray imported before: its copy of the switch
    old = getattr(constants, "ENABLE_RAY_CLUSTER", None)
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False  # type: ignore[attr-defined]
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(RAY_CLUSTER_ENV, None)
        else:
            os.environ[RAY_CLUSTER_ENV] = before
        if constants is not None:
            constants.ENABLE_RAY_CLUSTER = old  # type: ignore[attr-defined]


def start_ray(workers: int | None, address: str | None) -> tuple[Any, int]:
    """``ray.init`` a local instance of ``workers`` CPUs on 127.0.0.1, or connect to ``address``; (ray, workers).

    Call a local instance inside ``loopback_only()``.
    """
    ray = import_ray()
    if address:
        ray.init(address=address, log_to_driver=False)
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            ray.shutdown()
            raise EngineError(f"the Ray cluster at {address!r} reports {cpus} CPUs: episodes need one each")
        return ray, workers or cpus
    n = workers or 1
    ray.init(num_cpus=n, include_dashboard=False, object_store_memory=RAY_OBJECT_STORE_BYTES,
             _node_ip_address="127.0.0.1", log_to_driver=False, configure_logging=False)
    return ray, n


def run_on_ray(specs: Sequence[EpisodeSpec], cfg: NovaPlanConfig, runs_root: Path, *, workers: int | None = None,
               address: str | None = None, stream: IO[str] | None = None) -> tuple[list[EpisodeOutcome], dict]:
    """Run ``specs`` as Ray tasks, gathering each run directory under ``runs_root``; outcomes and the engine's JSON.

    The JSON: ``{"name": "ray", "workers", "address", "retried": [...], "lost": [...]}``, one entry
    ``{"task", "seed", "errors"}`` per episode that needed its retry / failed every attempt.
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"--workers={workers!r} must be an int >= 1")
    with nullcontext() if address else loopback_only():
        ray, n = start_ray(workers, address)
        try:
            bar = ProgressBar(len(specs), stream)
            outcomes = schedule(specs, RayPool(ray, cfg), max_in_flight=n,
                                on_done=lambda spec, payload: gather_run_dir(payload, runs_root),
                                on_update=bar.update)
        finally:
            ray.shutdown()
    return outcomes, engine_json("ray", n, address, outcomes)


def engine_json(name: str, workers: int, address: str | None, outcomes: Sequence[EpisodeOutcome]) -> dict:
    """The benchmark JSON's ``engine`` entry: which engine, how many workers, the episodes retried and lost."""
    def entry(o: EpisodeOutcome) -> dict:
        return {"task": o.spec.task, "seed": o.spec.seed, "errors": list(o.errors)}

    return {"name": name, "workers": workers, "address": address,
            "retried": [entry(o) for o in outcomes if o.errors and o.result is not None],
            "lost": [entry(o) for o in outcomes if o.result is None]}
