"""The API as a hostile but fair client sees it: foreign Host/Origin, bad decisions, big bodies, symlinked runs,
concurrent recording exports and too many event-stream clients. Every answer is a 4xx naming the problem."""

from __future__ import annotations

import math
import threading
import types
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.api import create_api
from app.api_runs import RecordingCache
from app.guard import RequestGuard
from novaplan_core.planning.decisions import proposal_request
from novaplan_core.planning.loop_base import scene_body
from novaplan_core.types import Proposal
from tests.fakes.console_fake import FakeConsole, PendingDecision, RunsFixture, write_runs

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WS_URL = "ws://127.0.0.1:8081/api/events"
OBJECTS = {"red_block", "blue_block"}


@pytest.fixture
def runs(tmp_path: Path) -> RunsFixture:
    return write_runs(tmp_path / "runs")


@pytest.fixture
def console() -> FakeConsole:
    return FakeConsole()


def _client(console: FakeConsole, runs: RunsFixture, **kw: object) -> TestClient:
    guard = RequestGuard("127.0.0.1", ports=(8080, 8081))
    return TestClient(create_api(console, TOKEN, runs.root, guard=guard, **kw),  # type: ignore[arg-type]
                      base_url="http://127.0.0.1:8081")


@pytest.fixture
def client(console: FakeConsole, runs: RunsFixture) -> TestClient:
    return _client(console, runs)


# -- Host and Origin ---------------------------------------------------------------------------------


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8081", "127.0.0.1.nip.io:8081", "[::2]:8081", "::"])
def test_foreign_host_is_refused_on_every_route(client: TestClient, runs: RunsFixture, host: str) -> None:
    for method, path in [("GET", "/api/info"), ("GET", "/"), ("GET", f"/api/episodes/{runs.succeeded}"),
                         ("POST", "/api/estop")]:
        r = client.request(method, path, headers={"Host": host, **AUTH})
        assert r.status_code == 421, (path, r.text)
        assert "DNS rebinding" in r.json()["detail"] and "--allowed-host" in r.json()["detail"]


@pytest.mark.parametrize("host", ["127.0.0.1:8081", "localhost:8081", "[::1]:8081", "127.0.0.1"])
def test_loopback_hosts_pass(client: TestClient, host: str) -> None:
    assert client.get("/api/info", headers={"Host": host}).status_code == 200


@pytest.mark.parametrize("origin", ["http://evil.example", "http://127.0.0.1:9999", "null", "file://",
                                    "http://localhost.evil.example:8080", "ftp://127.0.0.1:8080"])
def test_foreign_origin_is_refused_even_with_the_token(client: TestClient, console: FakeConsole, origin: str) -> None:
    r = client.post("/api/estop", headers={"Origin": origin, **AUTH})
    assert r.status_code == 403 and "--allowed-origin" in r.json()["detail"]
    assert console.estops == 0
    assert client.get("/api/info", headers={"Origin": origin}).status_code == 403


@pytest.mark.parametrize("origin", ["http://127.0.0.1:8080", "http://localhost:8081", "http://[::1]:8080"])
def test_the_consoles_own_origins_pass(client: TestClient, console: FakeConsole, origin: str) -> None:
    assert client.post("/api/estop", headers={"Origin": origin, **AUTH}).status_code == 200
    assert console.estops == 1


def test_allowed_origin_flag_adds_one(console: FakeConsole, runs: RunsFixture) -> None:
    guard = RequestGuard("127.0.0.1", allowed_origins=("http://192.168.1.20:8080",), ports=(8080,))
    c = TestClient(create_api(console, TOKEN, runs.root, guard=guard), base_url="http://127.0.0.1:8081")
    assert c.get("/api/info", headers={"Origin": "http://192.168.1.20:8080"}).status_code == 200
    assert c.get("/api/info", headers={"Origin": "http://192.168.1.20:8081"}).status_code == 403


def test_event_stream_refuses_a_foreign_origin_and_host(client: TestClient) -> None:
    for headers in ({"Origin": "http://evil.example"}, {"Host": "evil.example:8081"}):
        with pytest.raises(WebSocketDisconnect) as err, client.websocket_connect(WS_URL, headers=headers):
            pass
        assert err.value.code == 1008
    with client.websocket_connect(WS_URL, headers={"Origin": "http://127.0.0.1:8080"}) as ws:
        assert ws.receive_json()["type"] == "hello"


# -- bad decisions -----------------------------------------------------------------------------------


def _proposal_pending(console: FakeConsole) -> PendingDecision:
    request = proposal_request(1, [Proposal(action="stack red on blue", track_object="red block",
                                            target_object="blue block", reasoning="")],
                               "greedy", sorted(OBJECTS), lambda name: scene_body(name) in OBJECTS)
    return PendingDecision(console.session, request)


@pytest.mark.parametrize("name", ["mauve block", "../../etc/passwd", "", "x" * 300, "red block; rm -rf /"])
def test_unknown_object_names_are_422_naming_the_field(client: TestClient, console: FakeConsole, name: str) -> None:
    pending = _proposal_pending(console)
    body = {"action": "edit", "data": {"proposals": [{"action": "pick it", "track_object": name}]}}
    r = client.post("/api/decision", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "data"]
    assert repr(name)[:40].rstrip("'") in error["msg"], error["msg"]  # the bad value, quoted
    assert console.session.pending is not None  # still waiting for a valid answer
    console.session.abort()
    pending.wait()


@pytest.mark.parametrize("raw", ['{"action": "edit", "data": {"count": NaN}}',
                                 '{"action": "edit", "data": {"proposals": [{"x": [1, Infinity]}]}}',
                                 '{"action": "edit", "data": {"a": -Infinity}}'])
def test_nan_and_infinity_in_data_are_422(client: TestClient, console: FakeConsole, raw: str) -> None:
    pending = _proposal_pending(console)
    r = client.post("/api/decision", content=raw, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    (error,) = r.json()["detail"]
    assert error["loc"] == ["body", "data"] and "not a finite number" in error["msg"]
    console.session.abort()
    pending.wait()


def test_a_body_over_the_limit_is_413_before_parsing(console: FakeConsole, runs: RunsFixture) -> None:
    c = _client(console, runs, max_body_bytes=1024)
    pending = _proposal_pending(console)
    big = '{"action": "approve", "note": "' + "x" * 2000 + '"}'
    r = c.post("/api/decision", content=big, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 413 and "1024 bytes" in r.json()["detail"]

    def chunks():  # no Content-Length: the cap counts what arrives
        for _ in range(4):
            yield b"x" * 400

    r = c.post("/api/decision", content=chunks(), headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 413
    assert console.session.pending is not None
    assert c.post("/api/decision", json={"action": "approve"}, headers=AUTH).status_code == 200
    pending.wait()


def test_a_body_needs_no_token_to_be_refused_but_no_token_never_reaches_a_route(client: TestClient,
                                                                                 console: FakeConsole) -> None:
    r = client.post("/api/estop", content=b"x" * (2 * 1024 * 1024))
    assert r.status_code == 413 and console.estops == 0


# -- run directories and recordings ------------------------------------------------------------------


def test_a_run_directory_linking_out_of_runs_dir_is_refused(client: TestClient, runs: RunsFixture,
                                                           tmp_path: Path) -> None:
    outside = tmp_path / "elsewhere" / "run"
    outside.mkdir(parents=True)
    (outside / "events.jsonl").write_text('{"kind": "episode_started", "t": 1.0}\n')
    (outside / "secret.json").write_text("{}")
    (runs.root / "linked_run").symlink_to(outside, target_is_directory=True)
    for path in ["/api/episodes/linked_run", "/api/episodes/linked_run/events",
                 "/api/episodes/linked_run/artifacts", "/api/episodes/linked_run/artifacts/secret.json"]:
        r = client.get(path)
        assert r.status_code == 404 and "leaves the runs directory" in r.json()["detail"], (path, r.text)
    r = client.get("/api/episodes/linked_run/recording.rrd", headers=AUTH)
    assert r.status_code == 404
    assert "linked_run" not in [e["id"] for e in client.get("/api/episodes").json()["episodes"]]
    assert sorted(p.name for p in outside.iterdir()) == ["events.jsonl", "secret.json"]  # nothing written there


def test_an_events_file_linking_out_is_refused(client: TestClient, runs: RunsFixture, tmp_path: Path) -> None:
    outside = tmp_path / "secret_events.jsonl"
    outside.write_text('{"kind": "episode_started"}\n')
    run = runs.root / "20260101_000000_x"
    run.mkdir()
    (run / "events.jsonl").symlink_to(outside)
    assert client.get(f"/api/episodes/{run.name}/events").status_code == 404


def test_concurrent_recording_requests_build_once(runs: RunsFixture) -> None:
    started, release = threading.Event(), threading.Event()
    calls: list[Path] = []

    def export(run_dir: Path) -> Path:
        calls.append(run_dir)
        started.set()
        release.wait(10.0)
        out = run_dir / "recording.rrd"
        out.write_bytes(b"RRF2")
        return out

    cache = RecordingCache(export)
    run_dir = runs.root / runs.succeeded
    results: list[Path] = []
    threads = [threading.Thread(target=lambda: results.append(cache.build(run_dir))) for _ in range(3)]
    for t in threads:
        t.start()
    assert started.wait(10.0)
    release.set()
    for t in threads:
        t.join(10.0)
    assert len(calls) == 1 and cache.builds == 1 and len(results) == 3
    assert {p.read_bytes() for p in results} == {b"RRF2"}


def test_recording_needs_the_token_until_built(client: TestClient, runs: RunsFixture,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    module = types.ModuleType("app.recording")

    def export_rrd(run_dir: Path, out: Path) -> Path:
        Path(out).write_bytes(b"RRF2")
        return Path(out)

    module.export_rrd = export_rrd  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "app.recording", module)
    url = f"/api/episodes/{runs.succeeded}/recording.rrd"
    r = client.get(url)
    assert r.status_code == 401 and "token holder" in r.json()["detail"]
    assert not (runs.root / runs.succeeded / "recording.rrd").exists()  # a viewer wrote nothing
    assert client.get(url, headers={"Authorization": "Bearer wrong-token-0123456789"}).status_code == 403
    assert client.get(url, headers=AUTH).status_code == 200
    assert client.get(url).content == b"RRF2"


# -- resources ---------------------------------------------------------------------------------------


def test_event_stream_clients_are_capped(console: FakeConsole, runs: RunsFixture) -> None:
    c = _client(console, runs, max_ws_clients=2)
    with c.websocket_connect(WS_URL) as a, c.websocket_connect(WS_URL) as b:
        assert a.receive_json()["type"] == "hello" and b.receive_json()["type"] == "hello"
        with pytest.raises(WebSocketDisconnect) as err, c.websocket_connect(WS_URL):
            pass
        assert err.value.code == 1013
    with c.websocket_connect(WS_URL) as again:  # the slots are free again
        assert again.receive_json()["type"] == "hello"


def test_non_finite_payloads_never_reach_json(client: TestClient, console: FakeConsole) -> None:
    """A pending decision whose payload holds NaN is still served as strict JSON."""
    from novaplan_core.supervisor import Decision, DecisionRequest

    request = DecisionRequest(kind="approve_motion", step=1, summary="s", default=Decision("execute"),
                              payload={"safety": {"max_speed": math.nan, "margin": math.inf}})
    pending = PendingDecision(console.session, request)
    r = client.get("/api/decision")
    assert r.status_code == 200 and r.json()["payload"]["safety"] == {"max_speed": None, "margin": None}
    console.session.abort()
    pending.wait()
