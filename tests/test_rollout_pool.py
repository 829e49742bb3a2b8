"""Concurrent rollout batches: the bound, the order, progress, errors, E-STOP; the CLI bar and console line.

Every wait in the fakes is bounded (``WAIT_S``); no assertion is about how long anything took.
"""

from __future__ import annotations

import io
import re
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from fastapi.routing import APIRoute

from app.console.status import ConsoleStatus, RolloutProgressView
from app.progress import ASCII_GLYPHS, RolloutProgressBar
from novaplan_core.backends.novaplan_video import NovaPlanVideoClient
from novaplan_core.backends.protocols import VideoModel
from novaplan_core.config import NovaPlanConfig, PlannerConfig
from novaplan_core.errors import (
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
    EpisodeAborted,
)
from novaplan_core.planning.imagination import ServiceImaginer
from novaplan_core.planning.loop import EpisodeEvent
from novaplan_core.planning.rollout_pool import (
    DEFAULT_MAX_WORKERS,
    RolloutProgress,
    busy_time,
    generate_rollouts,
    resolve_max_workers,
)
from novaplan_core.types import Proposal, Rollout
from tests.fakes.novaplan_services import VideoKnobs, make_video_app, serve

WAIT_S = 10.0
"""Upper bound of every wait inside a fake, seconds (a broken pool fails the test, never hangs it)."""
PROPOSAL = Proposal(action="Pick up the blue block and place it on the red block.", track_object="blue block",
                    target_object="red block")


def _wait(event: threading.Event, what: str) -> None:
    if not event.wait(WAIT_S):
        raise TimeoutError(f"fake imaginer: {what} did not happen within {WAIT_S} s")


class FakeImaginer:
    """Thread-safe imaginer that counts calls in flight and runs ``behaviour(rollout_id)`` inside each."""

    name = "fake"

    def __init__(self, behaviour: Callable[[int], object] | None = None, workers: int | None = None):
        self.behaviour = behaviour
        self.workers = workers
        self.lock = threading.Lock()
        self.in_flight = 0
        self.peak = 0
        self.started: list[int] = []
        self.finished: list[int] = []
        self.threads: set[int] = set()
        self.started_event = {i: threading.Event() for i in range(32)}
        self.finished_event = {i: threading.Event() for i in range(32)}

    def max_workers(self) -> int | None:
        return self.workers

    def imagine(self, obs, state, proposal, seed, *, num_frames, fps, rollout_id, progress=None) -> Rollout:
        with self.lock:
            self.in_flight += 1
            self.peak = max(self.peak, self.in_flight)
            self.started.append(rollout_id)
            self.threads.add(threading.get_ident())
        self.started_event[rollout_id].set()
        try:
            if progress is not None:
                progress("working", 0.5)
            if self.behaviour is not None:
                self.behaviour(rollout_id)
            frames = np.full((2, 4, 4, 3), seed % 256, np.uint8)
            return Rollout(rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames,
                           depth=np.zeros((2, 4, 4), np.float32), fps=fps, backend=self.name)
        finally:
            with self.lock:
                self.in_flight -= 1
                self.finished.append(rollout_id)
            self.finished_event[rollout_id].set()


NO_SCENE: Any = None
"""The fakes never look at the observation or the scene state."""


def _generate(imaginer, n: int, workers: int, **kwargs):
    return generate_rollouts(imaginer, NO_SCENE, NO_SCENE, PROPOSAL, [100 + i for i in range(n)], num_frames=2, fps=16,
                             max_workers=workers, **kwargs)


# -- the bound ---------------------------------------------------------------------------------


@pytest.mark.parametrize("limit", [2, 3])
def test_no_more_and_no_fewer_than_the_limit_are_in_flight(limit: Any) -> None:
    # A barrier of `limit` parties only opens when `limit` calls are inside at once.
    barrier = threading.Barrier(limit, timeout=WAIT_S)
    fake = FakeImaginer(lambda i: barrier.wait())
    batch = _generate(fake, 3 * limit, limit)
    assert fake.peak == limit
    assert batch.workers == limit
    assert sorted(fake.started) == list(range(3 * limit))
    assert threading.get_ident() not in fake.threads


def test_one_at_a_time_runs_on_the_calling_thread() -> None:
    fake = FakeImaginer()
    batch = _generate(fake, 4, 1)
    assert fake.peak == 1 and fake.started == [0, 1, 2, 3]
    assert fake.threads == {threading.get_ident()}
    assert batch.workers == 1


def test_limit_is_capped_by_the_batch_size() -> None:
    fake = FakeImaginer()
    assert _generate(fake, 2, 8).workers == 2


# -- order and seeds -------------------------------------------------------------------------------


def test_order_ids_and_seeds_do_not_depend_on_finishing_order() -> None:
    n = 4

    def last_first(i: int) -> None:  # rollout i finishes only after rollout i + 1 has
        if i + 1 < n:
            _wait(fake.finished_event[i + 1], f"rollout {i + 1} finishing")

    fake = FakeImaginer(last_first)
    arrived: list[int] = []
    batch = _generate(fake, n, n, on_rollout=lambda i, r: arrived.append(i))
    assert arrived == [3, 2, 1, 0]  # really finished in reverse
    assert [r.rollout_id for r in batch.rollouts] == [0, 1, 2, 3]
    assert [r.seed for r in batch.rollouts] == [100, 101, 102, 103]
    sequential = _generate(FakeImaginer(), n, 1)
    for a, b in zip(batch.rollouts, sequential.rollouts, strict=True):
        assert (a.rollout_id, a.seed) == (b.rollout_id, b.seed)
        assert np.array_equal(a.frames, b.frames)


# -- progress ------------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 3])
def test_every_rollout_reports_queued_running_done_on_the_calling_thread(workers: Any) -> None:
    seen: list[tuple[RolloutProgress, int]] = []
    _generate(FakeImaginer(), 5, workers, on_progress=lambda p: seen.append((p, threading.get_ident())))
    assert {tid for _, tid in seen} == {threading.get_ident()}
    by_index: dict[int, list[RolloutProgress]] = {}
    for p, _ in seen:
        assert p.total == 5 and 0.0 <= p.fraction <= 1.0 and p.elapsed_s >= 0.0
        by_index.setdefault(p.index, []).append(p)
    assert sorted(by_index) == [0, 1, 2, 3, 4]
    for events in by_index.values():
        assert events[0].state == "queued"
        assert events[-1].state == "done" and events[-1].fraction == 1.0
        running = [p for p in events if p.state == "running"]
        assert any(p.stage == "working" and p.fraction == 0.5 for p in running)  # the backend's own report
    assert [p.state for p, _ in seen[:5]] == ["queued"] * 5


def test_generation_time_is_the_union_of_the_rollout_spans() -> None:
    assert busy_time([]) == 0.0
    assert busy_time([(0.0, 1.0), (0.5, 2.0), (3.0, 4.0)]) == pytest.approx(3.0)
    assert busy_time([(2.0, 3.0), (0.0, 1.0)]) == pytest.approx(2.0)
    assert busy_time([(0.0, 4.0), (1.0, 2.0)]) == pytest.approx(4.0)


# -- errors ------------------------------------------------------------------------------------------


def test_first_error_propagates_with_its_type_and_nothing_else_starts() -> None:
    release = threading.Event()

    def behaviour(i: int) -> None:
        if i == 0:
            _wait(fake.started_event[1], "rollout 1 starting")
            raise BackendUnavailable("video service at http://x refused the connection")
        _wait(release, "release")

    fake = FakeImaginer(behaviour)
    seen: list[RolloutProgress] = []
    try:
        with pytest.raises(BackendUnavailable, match="refused the connection"):
            _generate(fake, 6, 2, on_progress=seen.append)
        assert sorted(fake.started) == [0, 1]  # 2..5 were cancelled before they started
        assert 1 not in fake.finished  # the pool did not wait for the running one
    finally:
        release.set()
    _wait(fake.finished_event[1], "rollout 1 finishing")
    assert sorted(fake.started) == [0, 1]
    last = {p.index: p for p in seen}
    assert last[0].state == "failed" and last[0].error is not None and last[0].error.startswith("BackendUnavailable")
    assert [last[i].state for i in range(1, 6)] == ["cancelled"] * 5


def test_first_error_one_at_a_time() -> None:
    def behaviour(i: int) -> None:
        if i == 1:
            raise BackendTimeout("job did not finish within max_wait_s=5")

    fake = FakeImaginer(behaviour)
    with pytest.raises(BackendTimeout, match="max_wait_s=5"):
        _generate(fake, 4, 1)
    assert fake.started == [0, 1]


def test_batch_timeout_raises_instead_of_waiting_forever() -> None:
    release = threading.Event()
    fake = FakeImaginer(lambda i: _wait(release, "release"))
    try:
        with pytest.raises(BackendTimeout, match=r"only 0 of 2 rollouts from 'fake' arrived within timeout_s=0.2"):
            _generate(fake, 2, 2, timeout_s=0.2)
    finally:
        release.set()


# -- E-STOP --------------------------------------------------------------------------------------------


def test_stop_event_prevents_further_starts() -> None:
    stop, release = threading.Event(), threading.Event()

    def behaviour(i: int) -> None:
        if i == 0:
            _wait(fake.started_event[1], "rollout 1 starting")
            stop.set()
            return
        _wait(release, "release")

    fake = FakeImaginer(behaviour)
    try:
        with pytest.raises(EpisodeAborted, match="E-STOP"):
            _generate(fake, 6, 2, stop_event=stop)
        assert 1 not in fake.finished  # aborted without waiting for the running rollout
    finally:
        release.set()
    _wait(fake.finished_event[1], "rollout 1 finishing")
    assert sorted(fake.started) == [0, 1]


def test_stop_event_one_at_a_time_and_before_the_start() -> None:
    stop = threading.Event()
    fake = FakeImaginer(lambda i: stop.set())
    with pytest.raises(EpisodeAborted, match="E-STOP"):
        _generate(fake, 4, 1, stop_event=stop)
    assert fake.started == [0]
    idle = FakeImaginer()
    with pytest.raises(EpisodeAborted):
        _generate(idle, 4, 2, stop_event=stop)
    assert idle.started == []


# -- the limit: config, imaginer, backend --------------------------------------------------------------


def test_limit_comes_from_config_then_imaginer_then_default() -> None:
    assert resolve_max_workers(2, FakeImaginer(workers=5), 4) == 2
    assert resolve_max_workers(None, FakeImaginer(workers=3), 4) == 3
    assert resolve_max_workers(None, FakeImaginer(workers=None), 4) == DEFAULT_MAX_WORKERS
    assert resolve_max_workers(None, object(), 4) == DEFAULT_MAX_WORKERS
    assert resolve_max_workers(None, FakeImaginer(workers=16), 4) == 4
    with pytest.raises(ConfigError, match=r"max_concurrent_rollouts=0 must be None \(ask the backend\) or an int >= 1"):
        resolve_max_workers(0, FakeImaginer(), 4)
    with pytest.raises(BackendPayloadError, match=r"reports max_workers\(\)=0"):
        resolve_max_workers(None, FakeImaginer(workers=0), 4)
    with pytest.raises(ConfigError, match="max_workers=0 must be an int >= 1"):
        _generate(FakeImaginer(), 2, 0)


@pytest.mark.parametrize("bad", [0, -1, True, 2.0])
def test_config_field_is_validated(bad: Any) -> None:
    with pytest.raises(ConfigError, match="max_concurrent_rollouts="):
        PlannerConfig(max_concurrent_rollouts=bad)
    assert PlannerConfig().max_concurrent_rollouts is None
    assert PlannerConfig(max_concurrent_rollouts=3).max_concurrent_rollouts == 3


def _health_route(app, change: Callable[[dict], dict]) -> None:
    """Put a /health in front of the fake's own that edits its answer."""
    original = next(r for r in app.router.routes if isinstance(r, APIRoute) and r.path == "/health")
    app.router.routes.insert(0, APIRoute("/health", lambda: change(dict(original.endpoint())), methods=["GET"]))


class ZeroDepth:
    """Depth service double: zero relative depth per frame (thread-safe, no state)."""

    def estimate_depth(self, frames, depth_prior_m, intrinsics):
        return np.zeros(frames.shape[:3], np.float32)


def _client(url: str) -> NovaPlanVideoClient:
    return NovaPlanVideoClient(base_url=url, timeout_s=10.0, poll_initial_s=0.05, poll_max_s=0.1, max_wait_s=20.0)


def _imaginer(url: str) -> ServiceImaginer:
    # cast: the frozen client's read-only ``name`` does not match the Protocol's settable one for mypy
    return ServiceImaginer(cast(VideoModel, _client(url)), ZeroDepth())


def test_service_imaginer_reports_the_video_servers_worker_count_and_runs_that_many(tmp_path: Path) -> None:
    from novaplan_core.sim.world import SimWorld

    app, state = make_video_app(VideoKnobs(delay_s=0.05))
    _health_route(app, lambda h: {**h, "worker_count": 3})
    obs = SimWorld(0).observe()
    with serve(app) as url:
        imaginer = _imaginer(url)
        assert imaginer.max_workers() == 3
        workers = resolve_max_workers(NovaPlanConfig().planner.max_concurrent_rollouts, imaginer, 4)
        assert workers == 3
        seen: list[RolloutProgress] = []
        batch = generate_rollouts(imaginer, obs, NO_SCENE, PROPOSAL, [7, 8, 9, 10], num_frames=9, fps=16,
                                  max_workers=workers, on_progress=seen.append, timeout_s=60.0)
        submitted = sorted(s["seed"] for s in state.submissions)
    assert batch.workers == 3
    assert submitted == [7, 8, 9, 10]
    assert [(r.rollout_id, r.seed) for r in batch.rollouts] == [(0, 7), (1, 8), (2, 9), (3, 10)]
    assert all(r.frames.shape == (9, 480, 640, 3) for r in batch.rollouts)
    stages = {p.stage for p in seen if p.state == "running"}
    assert {"submitted", "depth"} <= stages  # the backend's stages reached the progress records
    assert {p.index for p in seen if p.state == "done"} == {0, 1, 2, 3}


def test_worker_count_absent_or_malformed() -> None:
    plain, _ = make_video_app()
    absent, _ = make_video_app()
    _health_route(absent, lambda h: {k: v for k, v in h.items() if k != "worker_count"})
    bad, _ = make_video_app()
    _health_route(bad, lambda h: {**h, "worker_count": "3"})
    with serve(plain) as u1, serve(absent) as u2, serve(bad) as u3:
        assert _imaginer(u1).max_workers() == 1  # the fake's own answer
        assert _imaginer(u2).max_workers() is None
        with pytest.raises(BackendPayloadError, match=r"worker_count='3'; expected an int >= 1"):
            _client(u3).worker_count()


# -- the CLI bar and the console line ------------------------------------------------------------------


def _event(step: int, index: int, total: int, state: str, fraction: float = 0.0, elapsed_s: float = 0.0,
           error: str | None = None) -> EpisodeEvent:
    return EpisodeEvent("rollout_progress", step, {"progress": RolloutProgress(index, total, state, fraction,  # type: ignore[arg-type]
                                                                               elapsed_s, error=error)})


def _batch_events(step: int = 1) -> list[EpisodeEvent]:
    return [
        _event(step, 0, 3, "queued"), _event(step, 1, 3, "queued"), _event(step, 2, 3, "queued"),
        _event(step, 0, 3, "running"), _event(step, 0, 3, "running", 0.5, 0.25),
        _event(step, 0, 3, "done", 1.0, 0.5),
        _event(step, 1, 3, "running"), _event(step, 1, 3, "failed", 0.0, 0.2, "BackendError: job failed"),
        _event(step, 2, 3, "cancelled"),
    ]


def test_cli_bar_writes_one_line_per_finished_rollout_when_not_a_tty() -> None:
    out = io.StringIO()
    bar = RolloutProgressBar(out, tty=False, prefix="  ep 1: ")
    for ev in _batch_events():
        bar(ev)
    bar(EpisodeEvent("rollouts_scored", 1, {}))
    assert out.getvalue().splitlines() == [
        "  ep 1: step 1  rollout 1/3 done in 0.5 s  (1/3 finished)",
        "  ep 1: step 1  rollout 2/3 FAILED after 0.2 s: BackendError: job failed  (2/3 finished)",
        "  ep 1: step 1  rollout 3/3 cancelled  (3/3 finished)",
    ]
    stamped = io.StringIO()
    bar = RolloutProgressBar(stamped, tty=False, timestamps=True)
    for ev in _batch_events(step=2):
        bar(ev)
    lines = stamped.getvalue().splitlines()
    assert len(lines) == 3
    assert all(re.fullmatch(r"\[\d\d:\d\d:\d\d\] step 2  rollout \d/3 .*", line) for line in lines)


def test_cli_bar_redraws_in_place_on_a_tty_and_ends_the_line() -> None:
    out = io.StringIO()
    bar = RolloutProgressBar(out, tty=True)
    for ev in _batch_events()[:5]:
        bar(ev)
    assert out.getvalue().rsplit("\r", 1)[1] == "step 1  rollouts [###-----------------] 0/3  ▶··\x1b[K"
    for ev in _batch_events()[5:]:
        bar(ev)
    text = out.getvalue()
    assert text.rsplit("\r", 1)[1] == "step 1  rollouts [#######-------------] 1/3  ✓✗-\x1b[K\n"
    assert "\n" not in text[:-1]  # one line, redrawn, closed once


def test_cli_bar_falls_back_to_ascii() -> None:
    raw = io.BytesIO()
    stream = io.TextIOWrapper(raw, encoding="ascii")
    bar = RolloutProgressBar(stream, tty=True)
    for ev in _batch_events():
        bar(ev)
    stream.flush()
    last = raw.getvalue().decode("ascii").rsplit("\r", 1)[1]
    assert last.split()[-1].startswith(ASCII_GLYPHS["done"] + ASCII_GLYPHS["failed"] + ASCII_GLYPHS["cancelled"])


class _Bar:
    def __init__(self, value: float, visible: bool):
        self.value, self.visible = value, visible


class _Gui:
    def __init__(self) -> None:
        self.bars: list[_Bar] = []

    def add_progress_bar(self, value: float, *, visible: bool = True, animated: bool = False, order=None) -> _Bar:
        self.bars.append(_Bar(value, visible))
        return self.bars[-1]


def test_console_status_shows_the_batch_and_hides_it_after() -> None:
    status = ConsoleStatus()
    gui = _Gui()
    view = RolloutProgressView(gui, status)
    events = _batch_events()
    for ev in events[:6]:
        status.on_event(ev)
    view.refresh()
    batch = status.rollout_progress
    assert batch is not None and (batch.done, batch.total, batch.glyphs) == (1, 3, "✓··")
    assert batch.fraction == pytest.approx(1 / 3)
    assert "Rollouts 1/3 ✓··" in status.text
    assert gui.bars[0].visible and gui.bars[0].value == pytest.approx(33.3)
    status.on_event(events[6])
    assert "Rollouts 1/3 ✓▶·" in status.text
    status.on_event(EpisodeEvent("rollouts_scored", 1, {}))
    view.refresh()
    assert status.rollout_progress is None and "Rollouts 1/3" not in status.text
    assert not gui.bars[0].visible


# -- in the loop ---------------------------------------------------------------------------------------


class StillImaginer(FakeImaginer):
    """Rollouts that show the observation unchanged (nothing moves), generated two at a time."""

    def imagine(self, obs, state, proposal, seed, *, num_frames, fps, rollout_id, progress=None) -> Rollout:
        super().imagine(obs, state, proposal, seed, num_frames=num_frames, fps=fps, rollout_id=rollout_id,
                        progress=progress)
        frames = np.repeat(obs.rgb[None], num_frames, axis=0)
        depth = np.repeat(obs.depth[None], num_frames, axis=0).astype(np.float32)
        return Rollout(rollout_id=rollout_id, proposal=proposal, seed=seed, frames=frames, depth=depth, fps=fps,
                       backend=self.name)


class AbortAtFirstDecision:
    def __init__(self) -> None:
        self.seen: list[Any] = []

    def decide(self, request):
        from novaplan_core.supervisor import Decision

        if request.kind == "review_proposal":
            return request.default
        self.seen.append(request)
        return Decision("abort", note="test")


def test_loop_generates_concurrently_and_reports_progress_per_rollout(tmp_path: Path) -> None:
    import dataclasses

    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import make_task
    from novaplan_core.sim.world import SimWorld

    barrier = threading.Barrier(2, timeout=WAIT_S)
    fake = StillImaginer(lambda i: barrier.wait(), workers=1)  # the config's 2 beats the imaginer's 1
    base = NovaPlanConfig()
    cfg = dataclasses.replace(base, planner=dataclasses.replace(base.planner, rollouts_per_proposal=4,
                                                                max_concurrent_rollouts=2, num_frames=9))
    events: list[EpisodeEvent] = []
    sup = AbortAtFirstDecision()
    runner = EpisodeRunner(SimWorld(0), make_task("block_stacking", 0), sup, cfg, runs_root=tmp_path, seed=0,
                           imaginer=fake, listeners=[events.append])
    res = runner.run(max_steps=1)
    assert res.error is not None and "aborted" in res.error
    assert fake.peak == 2
    assert sup.seen[0].kind == "choose_rollout"
    assert sup.seen[0].payload["rollout_ids"] == [0, 1, 2, 3]
    assert [s["rollout_id"] for s in sup.seen[0].payload["scores"]] == [0, 1, 2, 3]
    progress = [e.data["progress"] for e in events if e.kind == "rollout_progress"]
    last = {p.index: p.state for p in progress}
    assert last == {0: "done", 1: "done", 2: "done", 3: "done"}
    assert sorted(e.data["index"] for e in events if e.kind == "rollout_generated") == [0, 1, 2, 3]
    assert runner._stage_s["generate_s"] > 0.0 and runner._stage_s["score_s"] > 0.0
