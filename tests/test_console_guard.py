"""The console's own servers against foreign pages and greedy clients: viser's WebSocket and pages behind the
Host/Origin guard and a client cap, the Replay folder refusing runs outside --runs-dir, the bounded UI queue,
rollout threads joined on shutdown and SIGTERM handled like SIGINT."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import viser
import websockets.exceptions
from websockets.sync.client import ClientConnection, connect

from app.console.pump import UiPump
from app.console.replay import ReplayPanel, list_runs
from app.console.ws_guard import ClientCounter, guarded_viser_server
from app.guard import RequestGuard

SUBPROTOCOL = f"viser-v{viser.__version__}"


@pytest.fixture
def served() -> Iterator[tuple[viser.ViserServer, ClientCounter, RequestGuard]]:
    guard = RequestGuard("127.0.0.1")
    server, counter = guarded_viser_server(guard, max_clients=2, host="127.0.0.1", port=0, verbose=False)
    try:
        yield server, counter, guard
    finally:
        server.stop()


def _ws(port: int, origin: str | None) -> ClientConnection:
    return connect(f"ws://127.0.0.1:{port}", origin=origin, subprotocols=[SUBPROTOCOL],  # type: ignore[arg-type, list-item]
                   open_timeout=10.0)


@pytest.mark.parametrize("origin", ["http://evil.example", "http://127.0.0.1:1", "null"])
def test_a_foreign_page_cannot_open_viser_s_websocket(served: Any, origin: str) -> None:
    server, counter, _ = served
    with pytest.raises(websockets.exceptions.InvalidStatus) as err:
        _ws(server.get_port(), origin)
    assert err.value.response.status_code == 403
    assert b"--allowed-origin" in err.value.response.body
    assert counter.live == 0


def test_the_console_s_own_page_and_scripts_connect(served: Any) -> None:
    server, counter, guard = served
    port = server.get_port()
    assert port in guard.ports
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", None):
        with _ws(port, origin) as ws:
            assert ws.subprotocol == SUBPROTOCOL
            ws.recv(timeout=10.0)  # viser's first messages: the connection is live


def test_foreign_host_gets_421_on_viser_s_pages(served: Any) -> None:
    server, _, _ = served
    url = f"http://127.0.0.1:{server.get_port()}/"
    with httpx.Client(timeout=10.0) as http:
        assert http.get(url).status_code == 200
        r = http.get(url, headers={"Host": "rebound.evil.example"})
    assert r.status_code == 421 and "DNS rebinding" in r.text


def test_viser_clients_are_capped(served: Any) -> None:
    server, counter, _ = served
    port = server.get_port()
    origin = f"http://127.0.0.1:{port}"
    with _ws(port, origin) as a, _ws(port, origin) as b:
        a.recv(timeout=10.0)
        b.recv(timeout=10.0)
        with pytest.raises(websockets.exceptions.InvalidStatus) as err:
            _ws(port, origin)
        assert err.value.response.status_code == 503 and counter.refused == 1
    deadline = time.monotonic() + 10.0
    while counter.live and time.monotonic() < deadline:  # the server notices the closes
        time.sleep(0.02)
    with _ws(port, origin) as again:
        again.recv(timeout=10.0)


# -- Replay ------------------------------------------------------------------------------------------


def _run(root: Path, name: str) -> Path:
    d = root / name
    d.mkdir(parents=True)
    (d / "events.jsonl").write_text('{"kind": "episode_started", "step": 0}\n')
    return d


def test_replay_opens_only_runs_listed_under_runs_dir(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    _run(runs, "20260101_000000_a")
    elsewhere = _run(tmp_path / "elsewhere" / "runs", "secret")
    (runs / "linked").symlink_to(elsewhere, target_is_directory=True)
    assert [p.name for p in list_runs(runs)] == ["20260101_000000_a"]  # the link out is not listed

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        panel = ReplayPanel(server, runs, None)  # type: ignore[arg-type]  # no run is loaded: no robot needed
        assert panel.run.options == ("20260101_000000_a",)
        for value in ("../elsewhere/runs/secret", str(elsewhere), "linked", "/etc"):
            panel.run.value = value  # type: ignore[misc]  # what any connected browser can send
            panel._open_selected()
            assert panel.replay is None
            assert "Not a run under --runs-dir" in panel.summary.content
        with pytest.raises(Exception, match="not a run directory under the runs root"):
            panel.load(elsewhere)
        with pytest.raises(Exception, match="not a run directory under the runs root"):
            panel.load(runs / "linked")
    finally:
        server.stop()


# -- resources ---------------------------------------------------------------------------------------


def test_ui_queue_is_bounded_and_drops_the_oldest_droppable(tmp_path: Path) -> None:
    handled: list[Any] = []
    pump = UiPump(handled.append, lambda: None, max_items=5)  # not started: nothing drains it
    pump.post(("request", "R1"))
    for i in range(20):
        pump.post(("event", i))
    assert pump.pending == 5 and pump.dropped == 16
    pump.start()
    deadline = time.monotonic() + 10.0
    while pump.pending and time.monotonic() < deadline:
        time.sleep(0.01)
    pump.stop()
    assert handled == [("request", "R1"), ("event", 16), ("event", 17), ("event", 18), ("event", 19)]


def test_rollout_workers_are_joined_on_shutdown() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from novaplan_core.planning import rollout_pool

    release = threading.Event()
    executor = ThreadPoolExecutor(max_workers=1)
    future = rollout_pool._track(executor.submit(release.wait, 10.0))
    executor.shutdown(wait=False)
    assert rollout_pool.join_rollout_workers(timeout_s=0.05) == 1  # still running: reported, not forgotten
    release.set()
    assert rollout_pool.join_rollout_workers(timeout_s=10.0) == 0
    assert future.done()


def test_sigterm_is_handled_like_sigint() -> None:
    from app.cli import _on_stop_signals

    stops: list[int] = []
    before = signal.getsignal(signal.SIGTERM)
    with _on_stop_signals(lambda: stops.append(1)):
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        while not stops and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stops == [1]  # the first signal stops cleanly
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5.0)
    assert signal.getsignal(signal.SIGTERM) is before


# -- E-STOP over viser's WebSocket -------------------------------------------------------------------

_CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 1.0], "fov": 1.0,
           "near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640, "look_at": [0.0, 0.0, 0.0],
           "up_direction": [0.0, 0.0, 1.0]}
"""What a viser page sends first; the server counts a client connected from then on."""


def _press(ws: Any, uuid: str) -> None:
    """Speak viser's wire protocol as its page does: the camera, then a click on the button ``uuid``."""
    import msgspec

    ws.send(msgspec.msgpack.encode(_CAMERA))
    ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": True}}))


def test_estop_stays_open_to_a_same_origin_viewer_and_closed_to_a_foreign_page(served: Any) -> None:
    from app.console.decision_panel import DecisionPanel

    server, _, _ = served
    pressed = threading.Event()
    panel = DecisionPanel(server, on_decision=lambda _d: None, on_estop=pressed.set,
                          on_auto_approve=lambda _v: None, on_start=lambda: None, gate=lambda _e: False)
    uuid = panel.estop._impl.uuid  # the button's id on the wire (a viewer's page reads it from the GUI messages)
    port = server.get_port()
    with pytest.raises(websockets.exceptions.InvalidStatus):
        _ws(port, "http://evil.example")  # a foreign page never gets a socket to press it with
    assert not pressed.is_set()
    with _ws(port, f"http://127.0.0.1:{port}") as viewer:  # no token, decisions gated off: still a viewer
        _press(viewer, uuid)
        assert pressed.wait(10.0)
