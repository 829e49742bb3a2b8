"""One batch of candidate rollouts, generated concurrently up to a bound.

``generate_rollouts`` runs ``Imaginer.imagine`` for every seed of a batch on a
``ThreadPoolExecutor`` of at most ``max_workers`` threads and returns the
rollouts in batch order (rollout ``i`` has ``rollout_id=i`` and the ``i``-th
seed, whatever order they finish in). All callbacks run on the calling thread:
workers only post messages to a queue, so listeners and the scorer never see
two calls at once. A batch of one-at-a-time rollouts runs on the calling thread
itself: nothing is gained from a thread hop, and thread-affine imaginers (the
simulator's EGL contexts belong to the thread that made them current) keep
working.

How many run at once: ``PlannerConfig.max_concurrent_rollouts`` if set, else
what the imaginer's optional ``max_workers()`` reports (a video service's worker
count), else ``DEFAULT_MAX_WORKERS``; never more than the batch has rollouts.

Stopping: once ``stop_event`` is set no further rollout starts and the call
raises ``EpisodeAborted``; on the first failed rollout no further rollout starts
and its exception is re-raised with its type. Rollouts already running cannot be
interrupted (a Python thread cannot be killed); they finish in the background,
bounded by their backend's own timeouts, and their results are dropped.
"""

from __future__ import annotations

import inspect
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_futures
from dataclasses import dataclass
from typing import Any, Literal

import mujoco

from novaplan_core.errors import BackendPayloadError, BackendTimeout, ConfigError, EpisodeAborted
from novaplan_core.types import Observation, Proposal, Rollout

log = logging.getLogger(__name__)

RolloutState = Literal["queued", "running", "done", "failed", "cancelled"]
"""queued: waiting for a worker; running: being generated; done: arrived; failed: raised;
cancelled: the batch was stopped or another rollout failed before this one arrived (it
never started, or its result is dropped)."""

TERMINAL_STATES: frozenset[str] = frozenset({"done", "failed", "cancelled"})
"""States a rollout does not leave."""

DEFAULT_MAX_WORKERS = 1
"""Rollouts in flight when neither the config nor the imaginer names a number: one, as a
service that does not report its capacity may run only one job at a time."""

POLL_S = 0.1
"""Longest the calling thread waits for a worker message before re-checking the stop
event and the batch timeout, seconds (bounds the E-STOP reaction time)."""

JOIN_TIMEOUT_S = 10.0
"""How long ``join_rollout_workers`` waits by default for rollouts still running, seconds."""

_outstanding: set[Future] = set()
"""Rollouts submitted to a worker and not finished, over every batch (a stopped or failed batch
returns at once; its running rollouts were told to stop and end by their backend's deadline)."""
_outstanding_lock = threading.Lock()


def _track(future: Future) -> Future:
    with _outstanding_lock:
        _outstanding.add(future)

    def done(f: Future) -> None:
        with _outstanding_lock:
            _outstanding.discard(f)

    future.add_done_callback(done)
    return future


def join_rollout_workers(timeout_s: float = JOIN_TIMEOUT_S) -> int:
    """Wait up to ``timeout_s`` for every rollout still running on a worker thread (call on shutdown).

    Returns:
        How many are still running after the wait (0: every rollout thread is done with its work).
    """
    with _outstanding_lock:
        pending = set(_outstanding)
    if not pending:
        return 0
    _, running = wait_futures(pending, timeout=timeout_s)
    if running:
        log.warning("%d rollout worker(s) still running %.1f s into shutdown", len(running), timeout_s)
    return len(running)


@dataclass(frozen=True)
class RolloutProgress:
    """Where one rollout of a batch is."""

    index: int
    """0-based position in the batch (also the rollout's ``rollout_id``)."""
    total: int
    """Rollouts in the batch."""
    state: RolloutState
    fraction: float
    """Completion in [0, 1]: 0 queued, the backend's own estimate while running, 1 done."""
    elapsed_s: float
    """Seconds since this rollout started running (0 while queued or cancelled)."""
    stage: str = ""
    """The backend's stage name while running (e.g. 'processing'), else ''."""
    error: str | None = None
    """'<ExceptionType>: message' when failed."""


@dataclass(frozen=True)
class RolloutBatch:
    """What a batch produced."""

    rollouts: tuple[Rollout, ...]
    """In batch order: ``rollouts[i].rollout_id == i``."""
    workers: int
    """Rollouts that were allowed in flight at once."""
    generate_s: float
    """Wall time during which at least one rollout was being generated, seconds (the batch's
    wall time when they overlap, the sum of their times when they ran one after another)."""


ProgressListener = Callable[[RolloutProgress], None]
RolloutListener = Callable[[int, Rollout], None]


def _positive_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 1


def resolve_max_workers(configured: int | None, imaginer: Any, total: int) -> int:
    """How many rollouts of a ``total``-rollout batch may be in flight at once.

    Args:
        configured: ``PlannerConfig.max_concurrent_rollouts`` (None: ask the imaginer).
        imaginer: any imaginer; its optional ``max_workers() -> int | None`` is used when
            ``configured`` is None (None from it means "no opinion").
        total: rollouts in the batch (>= 1).

    Raises:
        ConfigError: ``configured`` or ``total`` is not an int >= 1.
        BackendPayloadError: the imaginer reports something other than None or an int >= 1.
    """
    if not _positive_int(total):
        raise ConfigError(f"a rollout batch needs total >= 1 rollouts; got total={total!r}")
    if configured is not None and not _positive_int(configured):
        raise ConfigError(f"max_concurrent_rollouts={configured!r} must be None (ask the backend) or an int >= 1")
    limit = configured
    if limit is None:
        ask = getattr(imaginer, "max_workers", None)
        reported = ask() if callable(ask) else None
        if reported is not None and not _positive_int(reported):
            raise BackendPayloadError(
                f"imaginer {getattr(imaginer, 'name', imaginer)!r} reports max_workers()={reported!r}; "
                "expected None or an int >= 1"
            )
        limit = reported or DEFAULT_MAX_WORKERS
    return min(limit, total)


def busy_time(spans: Sequence[tuple[float, float]]) -> float:
    """Length of the union of ``(start, end)`` intervals (seconds in, seconds out)."""
    total, reach = 0.0, float("-inf")
    for start, end in sorted(spans):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


def _accepts_progress(imaginer: Any) -> bool:
    """True if ``imaginer.imagine`` takes a ``progress`` keyword (older imaginers do not)."""
    try:
        params = inspect.signature(imaginer.imagine).parameters
    except (TypeError, ValueError):
        return False
    return "progress" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


class _Batch:
    """The state of one ``generate_rollouts`` call, shared by its workers and the calling thread."""

    def __init__(self, imaginer: Any, obs: Observation, state: mujoco.MjData, proposal: Proposal,
                 seeds: Sequence[int], num_frames: int, fps: int, stop_event: threading.Event | None):
        self.imaginer = imaginer
        self.obs, self.state, self.proposal = obs, state, proposal
        self.seeds = [int(s) for s in seeds]
        self.num_frames, self.fps = num_frames, fps
        self.stop_event = stop_event
        self.halt = threading.Event()
        """Set on the first failure (by the failing worker itself, before it takes more work)."""
        self.pass_progress = _accepts_progress(imaginer)
        self._clock = threading.Lock()
        self.spans: list[tuple[float, float]] = []
        """(start, end) perf_counter seconds of every rollout generated."""

    @property
    def total(self) -> int:
        return len(self.seeds)

    def stopped(self) -> bool:
        return self.stop_event is not None and self.stop_event.is_set()

    def run(self, i: int, post: Callable[[tuple], None]) -> None:
        """Generate rollout ``i`` and ``post`` what happens (on a worker or the calling thread)."""
        if self.halt.is_set() or self.stopped():
            post(("cancelled", i))
            return
        t0 = time.perf_counter()
        post(("progress", i, "", 0.0, 0.0))

        def report(stage: str, fraction: float) -> None:
            f = min(1.0, max(0.0, float(fraction)))
            post(("progress", i, str(stage), f, time.perf_counter() - t0))

        kwargs: dict[str, Any] = {"num_frames": self.num_frames, "fps": self.fps, "rollout_id": i}
        if self.pass_progress:
            kwargs["progress"] = report
        try:
            rollout = self.imaginer.imagine(self.obs, self.state, self.proposal, self.seeds[i], **kwargs)
        except BaseException as exc:  # re-raised with its type on the calling thread
            self.halt.set()
            post(("failed", i, exc, time.perf_counter() - t0))
            return
        t1 = time.perf_counter()
        with self._clock:
            self.spans.append((t0, t1))
        post(("done", i, rollout, t1 - t0))


class _Collector:
    """Turns worker messages into progress records, results and the first error (calling thread only)."""

    def __init__(self, batch: _Batch, on_progress: ProgressListener | None, on_rollout: RolloutListener | None):
        self.batch = batch
        self.on_progress = on_progress or (lambda p: None)
        self.on_rollout = on_rollout or (lambda i, r: None)
        self.results: list[Rollout | None] = [None] * batch.total
        self.states: list[RolloutState] = ["queued"] * batch.total
        self.remaining = batch.total

    def announce(self) -> None:
        for i in range(self.batch.total):
            self.on_progress(RolloutProgress(i, self.batch.total, "queued", 0.0, 0.0))

    def handle(self, msg: tuple) -> None:
        kind, i = msg[0], msg[1]
        n = self.batch.total
        if kind == "progress":
            _, _, stage, fraction, elapsed = msg
            self.states[i] = "running"
            self.on_progress(RolloutProgress(i, n, "running", fraction, elapsed, stage))
        elif kind == "done":
            rollout, elapsed = msg[2], msg[3]
            self.results[i], self.states[i] = rollout, "done"
            self.remaining -= 1
            self.on_progress(RolloutProgress(i, n, "done", 1.0, elapsed))
            self.on_rollout(i, rollout)
        elif kind == "cancelled":
            self.states[i] = "cancelled"
            self.remaining -= 1
            self.on_progress(RolloutProgress(i, n, "cancelled", 0.0, 0.0))
        elif kind == "failed":
            exc, elapsed = msg[2], msg[3]
            self.states[i] = "failed"
            self.remaining -= 1
            self.on_progress(RolloutProgress(i, n, "failed", 0.0, elapsed, error=f"{type(exc).__name__}: {exc}"))
            raise exc

    def cancel_rest(self) -> None:
        """Report every rollout not yet finished as cancelled (the batch ends early; results are dropped)."""
        for i, state in enumerate(self.states):
            if state in ("queued", "running"):
                self.states[i] = "cancelled"
                self.on_progress(RolloutProgress(i, self.batch.total, "cancelled", 0.0, 0.0))


def _stop_error(collector: _Collector) -> EpisodeAborted:
    finished = collector.states.count("done")
    return EpisodeAborted(f"E-STOP (during rollout generation, {finished} of {collector.batch.total} rollouts done)")


def generate_rollouts(
    imaginer: Any,
    obs: Observation,
    state: mujoco.MjData,
    proposal: Proposal,
    seeds: Sequence[int],
    *,
    num_frames: int,
    fps: int,
    max_workers: int,
    stop_event: threading.Event | None = None,
    on_progress: ProgressListener | None = None,
    on_rollout: RolloutListener | None = None,
    timeout_s: float | None = None,
) -> RolloutBatch:
    """Imagine one rollout per seed, at most ``max_workers`` at once, and return them in seed order.

    Args:
        imaginer: an ``Imaginer``; called from several threads when ``max_workers`` > 1, so it
            must be thread-safe then. ``state`` is shared read-only between the calls.
        obs, state, proposal: what every rollout of the batch is imagined from.
        seeds: one seed per rollout; rollout ``i`` gets ``seeds[i]`` and ``rollout_id=i``.
        num_frames, fps: of every rollout.
        max_workers: rollouts in flight at once (see ``resolve_max_workers``); 1 runs them one
            after another on the calling thread.
        stop_event: once set, no further rollout starts and ``EpisodeAborted`` is raised.
        on_progress: called with a ``RolloutProgress`` on every state change or backend
            progress report: first ``queued`` for every rollout, then per rollout ``running``
            (0 or more times) and one terminal state.
        on_rollout: called with ``(i, rollout)`` as each rollout arrives (in finishing order),
            e.g. to score it while the others are still being generated.
        timeout_s: bound on the whole batch, seconds; None relies on the imaginer's own bounds
            (every backend bounds its waits). With ``max_workers`` 1 it is checked between
            rollouts only.

    Returns:
        The batch: rollouts in seed order, the worker bound used, the generation wall time.

    Raises:
        ConfigError: no seeds, or ``max_workers`` / ``timeout_s`` out of range.
        EpisodeAborted: ``stop_event`` was set before every rollout had arrived.
        BackendTimeout: ``timeout_s`` passed before every rollout had arrived.
        Exception: the first error a rollout raised, with its own type (e.g. ``BackendUnavailable``).
    """
    if len(seeds) == 0:
        raise ConfigError("a rollout batch needs at least one seed; got none")
    if not _positive_int(max_workers):
        raise ConfigError(f"max_workers={max_workers!r} must be an int >= 1")
    if timeout_s is not None and not timeout_s > 0:
        raise ConfigError(f"timeout_s={timeout_s!r} must be None or > 0 seconds")
    workers = min(max_workers, len(seeds))
    batch = _Batch(imaginer, obs, state, proposal, seeds, num_frames, fps, stop_event)
    collector = _Collector(batch, on_progress, on_rollout)
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    collector.announce()
    try:
        if workers == 1:
            _run_inline(batch, collector, deadline, timeout_s)
        else:
            _run_pooled(batch, collector, workers, deadline, timeout_s)
    except BaseException:
        batch.halt.set()
        collector.cancel_rest()
        raise
    rollouts = tuple(r for r in collector.results if r is not None)
    return RolloutBatch(rollouts=rollouts, workers=workers, generate_s=busy_time(batch.spans))


def _timeout_error(collector: _Collector, timeout_s: float | None) -> BackendTimeout:
    name = getattr(collector.batch.imaginer, "name", "?")
    return BackendTimeout(f"only {collector.states.count('done')} of {collector.batch.total} rollouts from "
                          f"{name!r} arrived within timeout_s={timeout_s} s")


def _run_inline(batch: _Batch, collector: _Collector, deadline: float | None, timeout_s: float | None) -> None:
    for i in range(batch.total):
        if batch.stopped():
            raise _stop_error(collector)
        if deadline is not None and time.monotonic() > deadline:
            raise _timeout_error(collector, timeout_s)
        batch.run(i, collector.handle)
    if batch.stopped() and collector.remaining:
        raise _stop_error(collector)


def _run_pooled(batch: _Batch, collector: _Collector, workers: int, deadline: float | None,
                timeout_s: float | None) -> None:
    messages: queue.SimpleQueue[tuple] = queue.SimpleQueue()
    executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="rollout")
    futures: list[Future] = []
    try:
        futures = [_track(executor.submit(batch.run, i, messages.put)) for i in range(batch.total)]
        while collector.remaining:
            if batch.stopped():
                raise _stop_error(collector)
            wait_s = POLL_S
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise _timeout_error(collector, timeout_s)
                wait_s = min(wait_s, left)
            try:
                msg = messages.get(timeout=wait_s)
            except queue.Empty:
                continue
            collector.handle(msg)
    finally:
        batch.halt.set()
        for f in futures:
            f.cancel()
        # Returns at once (the first error propagates without waiting); what still runs is tracked and
        # joined by ``join_rollout_workers`` when the console or the run shuts down.
        executor.shutdown(wait=False, cancel_futures=True)
