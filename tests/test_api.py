"""The HTTP API: auth on every controlling request, malformed bodies, decisions, events, artifacts.

Most tests drive ``create_api`` over ``FakeConsole`` (a real ``OperatorSession``,
no world) in-process; the event stream and the end-to-end round trip run uvicorn
on 127.0.0.1. The slow test starts the real ``ConsoleApp`` with its API and
answers the first rollout choice over HTTP, then checks the core logged it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import socket
import sys
import threading
import time
import types
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    negative_data_rejection,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.core.result import Err
from websockets.sync.client import connect as ws_connect

import novaplan_core  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from app.api import ApiServer, create_api
from app.api_stream import EventHub, json_safe
from app.guard import RequestGuard
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.supervisor import Decision
from tests.fakes.console_fake import FakeConsole, PendingDecision, RunsFixture, choose_request, write_runs
from tests.helpers import STAGE_CEILING_S, UI_CEILING_S

TOKEN = "test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WS_RECV_TIMEOUT_S = 60.0
"""Longest wait for one event-stream message, seconds."""
ROUND_TRIP_DECISION_TIMEOUT_S = STAGE_CEILING_S
"""Real console: imagining and scoring the first candidates on a shared CPU, seconds."""
LOG_TIMEOUT_S = UI_CEILING_S
"""Real console: from the HTTP answer to the decision in events.jsonl, seconds."""

MUTATING: list[tuple[str, dict[str, Any] | None]] = [
    ("/api/episodes", None),
    ("/api/episodes/current/stop", None),
    ("/api/estop", None),
    ("/api/decision", {"action": "approve"}),
]
"""Every state-changing endpoint, with a body it would accept."""


@pytest.fixture
def runs(tmp_path: Path) -> RunsFixture:
    return write_runs(tmp_path / "runs")


@pytest.fixture
def console() -> FakeConsole:
    return FakeConsole()


@pytest.fixture
def client(console: FakeConsole, runs: RunsFixture) -> TestClient:
    return TestClient(create_api(console, TOKEN, runs.root), base_url="http://127.0.0.1")


# -- auth ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path,body", MUTATING, ids=[p for p, _ in MUTATING])
@pytest.mark.parametrize("header,status,detail", [
    (None, 401, "missing Authorization header"),
    ("Basic dXNlcjpwYXNz", 401, "malformed Authorization header"),
    ("Bearer", 401, "malformed Authorization header"),
    ("Bearer   ", 401, "malformed Authorization header"),
    (TOKEN, 401, "malformed Authorization header"),
    ("Bearer wrong-token-0123456789abcdef", 403, "wrong token"),
    (f"Bearer {TOKEN}x", 403, "wrong token"),
    ("Bearer \u00e9t\u00e9", 403, "wrong token"),
], ids=["missing", "basic", "bearer-no-token", "bearer-blank", "no-scheme", "wrong", "longer", "non-ascii"])
def test_every_controlling_endpoint_rejects_bad_auth(client: TestClient, console: FakeConsole, path: str,
                                                      body: dict | None, header: str | None, status: int,
                                                      detail: str) -> None:
    pending = PendingDecision(console.session, choose_request())
    headers = [(b"authorization", header.encode("utf-8"))] if header is not None else []
    r = client.post(path, json=body, headers=headers)
    assert r.status_code == status, r.text
    assert detail in r.json()["detail"]
    if status == 401:
        assert r.headers["www-authenticate"] == "Bearer"
    # Nothing changed: no episode, no E-STOP, the decision still waits.
    assert console.runner is None and console.estops == 0
    assert console.session.pending is pending.request
    console.session.submit(Decision("abort"))
    pending.wait()


def test_token_in_query_or_malformed_body_still_needs_the_header(client: TestClient, console: FakeConsole) -> None:
    assert client.post("/api/estop", params={"token": TOKEN}).status_code == 401
    # Authentication comes before the body is even parsed.
    r = client.post("/api/decision", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 401
    assert console.estops == 0


def test_viewing_needs_no_token(client: TestClient, runs: RunsFixture) -> None:
    for path in ("/api/info", "/api/episodes", f"/api/episodes/{runs.succeeded}",
                 f"/api/episodes/{runs.succeeded}/events", f"/api/episodes/{runs.succeeded}/artifacts",
                 f"/api/episodes/{runs.succeeded}/artifacts/step_001/start.png", "/openapi.json", "/"):
        assert client.get(path).status_code == 200, path
    assert client.get("/api/decision").status_code == 204


def test_weak_tokens_are_refused(console: FakeConsole, tmp_path: Path) -> None:
    for bad in ("", "short", "has spaces in the middle of it", "x" * 15):
        with pytest.raises(ConfigError, match=r"API token must be >= 16"):
            create_api(console, bad, tmp_path)


# -- decisions -----------------------------------------------------------------------------------------


def test_pending_decision_is_shown_with_its_data(client: TestClient, console: FakeConsole) -> None:
    assert client.get("/api/decision").status_code == 204
    pending = PendingDecision(console.session, choose_request(step=2))
    r = client.get("/api/decision")
    assert r.status_code == 200
    view = r.json()
    assert view["kind"] == "choose_rollout" and view["step"] == 2
    assert view["allowed_actions"] == ["approve", "pick", "rescore", "more", "regenerate", "abort"]
    assert view["payload"]["rollout_ids"] == [0, 1, 2, 3]
    assert view["default_action"] == "approve" and view["default_rollout_id"] == 1
    console.session.submit(Decision("abort"))
    pending.wait()
    assert client.get("/api/decision").status_code == 204


@pytest.mark.parametrize("body,field,fragment", [
    ({"action": "fly"}, "action", "'approve'"),
    ({}, "action", "Field required"),
    ({"action": "pick", "rollout_id": "two"}, "rollout_id", "integer"),
    ({"action": "pick", "rollout_id": -1}, "rollout_id", "greater than or equal to 0"),
    ({"action": "approve", "note": "n" * 501}, "note", "at most 500"),
    ({"action": "approve", "extra": 1}, "extra", "Extra inputs"),
    ({"action": "execute"}, "action", "'execute' is not valid for choose_rollout"),
    ({"action": "pick", "rollout_id": 9}, "rollout_id", "rollout_id=9 is not a candidate; candidates: [0, 1, 2, 3]"),
    ({"action": "pick"}, "rollout_id", "rollout_id=None is not a candidate"),
], ids=["bad-action", "no-action", "id-not-int", "id-negative", "note-long", "extra-field", "wrong-kind",
        "not-candidate", "pick-no-id"])
def test_malformed_decisions_are_422_naming_the_field(client: TestClient, console: FakeConsole, body: dict,
                                                      field: str, fragment: str) -> None:
    pending = PendingDecision(console.session, choose_request())
    r = client.post("/api/decision", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    errors = r.json()["detail"]
    assert any(e["loc"][-1] == field and fragment in e["msg"] for e in errors), errors
    assert console.session.pending is pending.request  # still waiting for a valid answer
    console.session.submit(Decision("abort"))
    pending.wait()


def test_non_json_and_non_object_bodies_are_422(client: TestClient, console: FakeConsole) -> None:
    pending = PendingDecision(console.session, choose_request())
    for content in (b"{not json", b"[1, 2]", b'"approve"', b""):
        r = client.post("/api/decision", content=content, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 422, (content, r.text)
    console.session.submit(Decision("abort"))
    pending.wait()


def test_decision_reaches_the_session_and_none_pending_is_409(client: TestClient, console: FakeConsole) -> None:
    assert client.post("/api/decision", json={"action": "approve"}, headers=AUTH).status_code == 409
    pending = PendingDecision(console.session, choose_request())
    r = client.post("/api/decision", json={"action": "pick", "rollout_id": 3, "note": "bluer"}, headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json() == {"kind": "choose_rollout", "step": 1, "action": "pick", "rollout_id": 3, "note": "api: bluer"}
    assert pending.wait() == Decision("pick", 3, note="api: bluer")
    r = client.post("/api/decision", json={"action": "approve"}, headers=AUTH)
    assert r.status_code == 409 and r.json()["detail"] == "no decision is pending"


# -- episodes ------------------------------------------------------------------------------------------


def test_episode_listing_reports_status_from_the_run_directories(client: TestClient, runs: RunsFixture) -> None:
    r = client.get("/api/episodes")
    assert r.status_code == 200
    data = r.json()
    by_id = {e["id"]: e for e in data["episodes"]}
    assert set(by_id) == {runs.succeeded, runs.aborted, runs.incomplete}
    assert [e["started"] for e in data["episodes"]] == sorted((e["started"] for e in data["episodes"]), reverse=True)
    ok, ab, inc = by_id[runs.succeeded], by_id[runs.aborted], by_id[runs.incomplete]
    assert (ok["status"], ok["task"], ok["seed"], ok["success"], ok["steps"], ok["steps_completed"],
            ok["steps_total"], ok["error"]) == ("succeeded", "block_stacking", 3, True, 2, 2, 2, None)
    assert ok["thumbnail"] == f"/api/episodes/{runs.succeeded}/artifacts/step_001/start.png"
    assert (ab["status"], ab["success"], ab["error"]) == ("aborted", False, "EpisodeAborted: E-STOP")
    assert ab["thumbnail"] == f"/api/episodes/{runs.aborted}/artifacts/step_001/grid.png"
    assert (inc["status"], inc["task"], inc["seed"], inc["success"], inc["thumbnail"]) == (
        "incomplete", "pyramid", 5, None, None)
    assert ok["started"].endswith("+00:00")
    assert client.get("/api/episodes", params={"limit": 1}).json()["episodes"] == data["episodes"][:1]
    assert client.get("/api/episodes", params={"limit": 0}).status_code == 422


def test_unknown_and_malformed_episode_ids(client: TestClient) -> None:
    r = client.get("/api/episodes/20990101_000000_nope/events")
    assert r.status_code == 404 and "GET /api/episodes lists them" in r.json()["detail"]
    for bad in ("..", ".hidden", "a..b", "x" * 200, "sp ace"):
        r = client.get(f"/api/episodes/{bad}/artifacts")
        assert r.status_code in (400, 404), (bad, r.status_code)
        if r.status_code == 400:
            assert "is malformed" in r.json()["detail"]


def test_events_as_a_list_from_since(client: TestClient, runs: RunsFixture) -> None:
    all_events = client.get(f"/api/episodes/{runs.succeeded}/events").json()
    assert [e["kind"] for e in all_events] == ["episode_started", "decision_made", "step_done", "step_done"]
    assert client.get(f"/api/episodes/{runs.succeeded}/events", params={"since": 2}).json() == all_events[2:]
    assert client.get(f"/api/episodes/{runs.succeeded}/events", params={"since": 99}).json() == []
    assert client.get(f"/api/episodes/{runs.succeeded}/events", params={"since": -1}).status_code == 422
    torn = client.get(f"/api/episodes/{runs.incomplete}/events").json()  # the torn last line is skipped
    assert [e["kind"] for e in torn] == ["episode_started", "proposal"]


def test_start_stop_and_estop(client: TestClient, console: FakeConsole) -> None:
    assert client.post("/api/episodes/current/stop", headers=AUTH).status_code == 409
    r = client.post("/api/episodes", headers=AUTH)
    assert r.status_code == 201 and r.json()["episode_id"] == "fake_episode_s0"
    r = client.post("/api/episodes", headers=AUTH)
    assert r.status_code == 409 and "fake_episode_s0 is running" in r.json()["detail"]
    assert client.get("/api/info").json()["current_episode"] == "fake_episode_s0"
    pending = PendingDecision(console.session, choose_request())
    assert client.post("/api/episodes/current/stop", headers=AUTH).status_code == 200
    assert pending.wait().action == "abort"  # stopped at the decision point
    assert client.post("/api/estop", headers=AUTH).status_code == 200
    assert console.estops == 1 and not console.episode_running
    r = client.post("/api/episodes", headers=AUTH)  # one episode per console
    assert r.status_code == 409 and "already ran its episode" in r.json()["detail"]


# -- artifacts -----------------------------------------------------------------------------------------


def test_artifacts_are_listed_and_served(client: TestClient, runs: RunsFixture) -> None:
    listing = client.get(f"/api/episodes/{runs.succeeded}/artifacts").json()["artifacts"]
    paths = {a["path"]: a for a in listing}
    assert {"events.jsonl", "closed_loop_summary.json", "step_001/start.png", "step_001/grid.png",
            "step_001/trajectory.npz"} <= set(paths)
    png = paths["step_001/start.png"]
    assert png["media_type"] == "image/png" and png["size"] == len(runs.start_png)
    r = client.get(png["url"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content == runs.start_png
    npz = client.get(paths["step_001/trajectory.npz"]["url"])
    assert npz.status_code == 200 and npz.content[:2] == b"PK"
    summary = client.get(f"/api/episodes/{runs.succeeded}/artifacts/closed_loop_summary.json").json()
    assert summary["success"] is True


def test_artifact_paths_cannot_leave_the_run_directory(client: TestClient, runs: RunsFixture,
                                                       tmp_path: Path) -> None:
    secret = b'{"secret": "outside the run directory"}'
    (runs.root / "secret.json").write_bytes(secret)
    (tmp_path / "outside.png").write_bytes(secret)
    run_dir = runs.root / runs.succeeded
    os.symlink(tmp_path / "outside.png", run_dir / "link.png")
    base = f"/api/episodes/{runs.succeeded}/artifacts"
    attempts = ["../secret.json", "..%2Fsecret.json", "%2e%2e/secret.json", "step_001/../../secret.json",
                "step_001/..%2F..%2Fsecret.json", "%2Fetc%2Fpasswd", "..%5Csecret.json", ".%2Fevents.jsonl",
                "link.png", "step_001/start.png%00.json", "step_001/missing.png", "step_001/sidecar.txt"]
    for attempt in attempts:
        r = client.get(f"{base}/{attempt}")
        assert r.status_code in (400, 404), (attempt, r.status_code, r.text)
        assert r.content != secret, attempt
    r = client.get(f"{base}/link.png")
    assert r.status_code == 400 and "leaves the run directory" in r.json()["detail"]
    assert "link.png" not in {a["path"] for a in client.get(base).json()["artifacts"]}
    r = client.get(f"{base}/step_001/sidecar.txt")
    assert r.status_code == 400 and ".png" in r.json()["detail"]


def test_recording_is_501_until_the_exporter_exists(client: TestClient, runs: RunsFixture,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "app.recording", None)  # makes `from app.recording import ...` fail
    r = client.get(f"/api/episodes/{runs.succeeded}/recording.rrd", headers=AUTH)
    assert r.status_code == 501 and "app.recording could not be imported" in r.json()["detail"]


def test_recording_is_exported_once_per_event_log_version(client: TestClient, runs: RunsFixture,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[Path, Path]] = []

    def export_rrd(run_dir: Path, out_path: Path) -> Path:
        calls.append((Path(run_dir), Path(out_path)))
        Path(out_path).write_bytes(b"RRF2" + Path(run_dir).name.encode())
        return Path(out_path)

    module = types.ModuleType("app.recording")
    module.export_rrd = export_rrd  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "app.recording", module)
    url = f"/api/episodes/{runs.succeeded}/recording.rrd"
    assert client.get(url).status_code == 401 and not calls  # building one needs the token
    first = client.get(url, headers=AUTH)
    assert first.status_code == 200 and first.content == b"RRF2" + runs.succeeded.encode()
    assert client.get(url).content == first.content and len(calls) == 1  # cached, served to viewers too
    assert calls[0][0] == runs.root / runs.succeeded
    events = runs.root / runs.succeeded / "events.jsonl"
    os.utime(events, ns=(time.time_ns() + 10**9, time.time_ns() + 10**9))  # the log grew
    assert client.get(url).status_code == 401 and len(calls) == 1
    assert client.get(url, headers=AUTH).status_code == 200 and len(calls) == 2
    assert not [p for p in (runs.root / runs.succeeded).iterdir() if p.name.startswith(".recording")]


def test_recording_from_the_real_exporter(client: TestClient, runs: RunsFixture) -> None:
    pytest.importorskip("rerun")
    pytest.importorskip("app.recording")
    r = client.get(f"/api/episodes/{runs.succeeded}/recording.rrd", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.content[:4] == b"RRF2"  # rerun's file header
    assert f'filename="{runs.succeeded}.rrd"' in r.headers["content-disposition"]
    assert (runs.root / runs.succeeded / "recording.rrd").read_bytes() == r.content


# -- event stream --------------------------------------------------------------------------------------


def test_json_safe_keeps_small_fields_and_drops_images() -> None:
    @dataclasses.dataclass(frozen=True)
    class Score:
        rollout_id: int
        score: float

    data = {"q": np.arange(9.0), "grid_image": np.zeros((64, 64, 3), np.uint8), "n": np.int64(3),
            "bad": float("nan"), "scores": [Score(1, 0.5)], "flows": [np.zeros((100, 100, 3))],
            "obj": object(), "ok": np.bool_(True)}
    assert json_safe(data) == {"q": list(range(9)), "n": 3, "bad": None, "scores": [{"rollout_id": 1, "score": 0.5}],
                               "ok": True}


def test_event_buffer_drops_the_oldest_on_overflow() -> None:
    async def scenario() -> tuple[list[dict], int]:
        hub = EventHub(maxlen=3)
        sub = hub.subscribe(asyncio.get_running_loop())
        threads = [threading.Thread(target=hub.publish, args=({"i": i},)) for i in range(10)]
        for t in threads:
            t.start()
            t.join()
        await asyncio.wait_for(sub.wait(), timeout=2.0)
        return sub.drain()

    items, dropped = asyncio.run(scenario())
    assert items == [{"i": 7}, {"i": 8}, {"i": 9}] and dropped == 7


@pytest.fixture
def served(console: FakeConsole, runs: RunsFixture):
    server = ApiServer(create_api(console, TOKEN, runs.root), host="127.0.0.1", port=0)
    server.start()
    try:
        yield server
    finally:
        server.stop()


def _recv(ws: Any) -> dict:
    return json.loads(ws.recv(timeout=WS_RECV_TIMEOUT_S))


def test_websocket_streams_events_and_decisions(served: ApiServer, console: FakeConsole) -> None:
    from novaplan_core.planning.loop import EpisodeEvent

    assert served.url.startswith("http://127.0.0.1:")
    with ws_connect(served.url.replace("http://", "ws://") + "/api/events", open_timeout=WS_RECV_TIMEOUT_S) as ws:
        hello = _recv(ws)
        assert hello["type"] == "hello" and hello["pending"] is None and hello["episode_running"] is False
        console.emit(EpisodeEvent("tick", 1))  # not forwarded
        console.emit(EpisodeEvent("rollouts_scored", 1, {"grid_image": np.zeros((240, 320, 3), np.uint8),
                                                         "q": np.arange(7.0), "proposal": {"action": "stack"}}))
        msg = _recv(ws)
        assert msg["type"] == "event" and msg["kind"] == "rollouts_scored" and msg["step"] == 1
        assert msg["data"] == {"q": [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "proposal": {"action": "stack"}}
        pending = PendingDecision(console.session, choose_request(step=1))
        msg = _recv(ws)
        assert msg["type"] == "decision" and msg["pending"]["kind"] == "choose_rollout"
        r = httpx.post(f"{served.url}/api/decision", json={"action": "pick", "rollout_id": 2}, headers=AUTH,
                       timeout=5.0)
        assert r.status_code == 200
        msg = _recv(ws)
        assert msg["type"] == "decision" and msg["pending"] is None
        assert pending.wait() == Decision("pick", 2, note="api")


def test_websocket_clients_are_bounded_and_cleaned_up(console: FakeConsole, runs: RunsFixture) -> None:
    api = create_api(console, TOKEN, runs.root, event_queue_len=4)
    server = ApiServer(api, host="127.0.0.1", port=0)
    server.start()
    try:
        with ws_connect(server.url.replace("http://", "ws://") + "/api/events", open_timeout=5.0) as ws:
            assert _recv(ws)["type"] == "hello"
            deadline = time.monotonic() + 5.0
            while api.state.hub.clients != 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert api.state.hub.clients == 1
        deadline = time.monotonic() + 5.0
        while api.state.hub.clients and time.monotonic() < deadline:
            time.sleep(0.02)
        assert api.state.hub.clients == 0  # the handler noticed the disconnect
    finally:
        server.stop()


def test_api_server_reports_a_busy_port(console: FakeConsole, runs: RunsFixture, served: ApiServer) -> None:
    other = ApiServer(create_api(FakeConsole(), TOKEN, runs.root), host="127.0.0.1", port=served.port,
                      startup_timeout_s=5.0)
    with pytest.raises(ConfigError, match=rf"did not start on 127.0.0.1:{served.port}"):
        other.start()
    other.stop()


# -- property-based fuzz of the OpenAPI schema ---------------------------------------------------------


class _RearmingDecisions:
    """Keeps a choose_rollout request pending on the session so POST /api/decision can succeed."""

    def __init__(self, console: FakeConsole):
        self.console = console
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.console.session.decide(choose_request())
            self._stop.wait(0.01)

    def close(self) -> None:
        self._stop.set()
        self.console.session.abort()
        self._thread.join(timeout=5.0)


FUZZED_OPERATIONS = [
    "GET /api/info", "GET /api/episodes", "POST /api/episodes", "GET /api/episodes/{episode_id}",
    "POST /api/episodes/current/stop", "POST /api/estop", "GET /api/decision", "POST /api/decision",
    "GET /api/episodes/{episode_id}/events", "GET /api/episodes/{episode_id}/artifacts",
    "GET /api/episodes/{episode_id}/artifacts/{path}", "GET /api/episodes/{episode_id}/recording.rrd",
]
MALFORMABLE_OPERATIONS = ["GET /api/episodes", "POST /api/decision", "GET /api/episodes/{episode_id}/events"]
"""Operations with inputs that can break the schema (the others take only free-form strings or nothing)."""
FUZZ_EXAMPLES = 20
"""Generated requests per operation and generation mode."""
FUZZ_CASES = ([(label, GenerationMode.POSITIVE) for label in FUZZED_OPERATIONS]
              + [(label, GenerationMode.NEGATIVE) for label in MALFORMABLE_OPERATIONS])


def _schema(console: FakeConsole, runs: RunsFixture) -> schemathesis.BaseSchema:
    # schemathesis' ASGI client sends Host: testserver
    api = create_api(console, TOKEN, runs.root, guard=RequestGuard(allowed_hosts=("testserver",)))
    return schemathesis.openapi.from_asgi("/openapi.json", api)


def test_every_operation_is_fuzzed(console: FakeConsole, runs: RunsFixture) -> None:
    labels = []
    for result in _schema(console, runs).get_all_operations():
        if isinstance(result, Err):
            pytest.fail(f"the OpenAPI schema has an invalid operation: {result.err()}")
        labels.append(result.ok().label)
    assert sorted(labels) == sorted(FUZZED_OPERATIONS)


@pytest.mark.parametrize("label,mode", FUZZ_CASES, ids=[f"{label}-{mode}" for label, mode in FUZZ_CASES])
def test_openapi_fuzz_never_errors_and_matches_the_schema(label: str, mode: GenerationMode,
                                                          console: FakeConsole, runs: RunsFixture) -> None:
    """Schema-generated requests (valid and malformed), with the token: no 5xx, answers as documented."""
    method, path = label.split(" ", 1)
    operation = _schema(console, runs)[path][method]
    decisions = _RearmingDecisions(console)

    # Random path parameters almost never name a real episode: mix in the fixture's, so the handlers behind
    # the 404 are fuzzed too (their query parameters and artifact paths still generated).
    strategies = [operation.as_strategy(generation_mode=mode)]
    if "{episode_id}" in path:
        strategies += [operation.as_strategy(generation_mode=mode, path_parameters={"episode_id": eid})
                       for eid in (runs.succeeded, runs.incomplete)]
    if "{path}" in path:
        strategies += [operation.as_strategy(generation_mode=mode,
                                             path_parameters={"episode_id": runs.succeeded, "path": name})
                       for name in ("step_001/start.png", "events.jsonl", "closed_loop_summary.json")]

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
              database=None)
    @given(case=st.one_of(strategies))
    def fuzz(case: schemathesis.Case) -> None:
        response = case.call(headers=AUTH if method != "GET" else None)
        if response.status_code == 501 and path.endswith("/recording.rrd"):
            assert "app.recording" in response.json()["detail"]  # documented until the exporter lands
            return
        case.validate_response(response, checks=[not_a_server_error, status_code_conformance,
                                                 content_type_conformance, response_schema_conformance,
                                                 negative_data_rejection])

    try:
        fuzz()
    finally:
        decisions.close()


# -- the real console ----------------------------------------------------------------------------------


def _fast_config() -> NovaPlanConfig:
    cfg = NovaPlanConfig()
    return dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, rollouts_per_proposal=2))


class _Collector:
    """Reads an event-stream WebSocket on a thread until closed (each receive bounded)."""

    def __init__(self, url: str):
        self.messages: list[dict] = []
        self._ws = ws_connect(url, open_timeout=10.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.messages.append(json.loads(self._ws.recv(timeout=0.5)))
            except TimeoutError:
                continue
            except Exception:  # closed by the server
                return

    def close(self) -> None:
        self._stop.set()
        self._ws.close()
        self._thread.join(timeout=5.0)


def _decision_made(events_path: Path) -> list[dict]:
    if not events_path.is_file():
        return []
    lines = events_path.read_text(encoding="utf-8").splitlines()
    return [e for e in (json.loads(line) for line in lines if line.strip()) if e.get("kind") == "decision_made"]


@pytest.mark.slow
def test_real_console_decision_round_trip(tmp_path: Path) -> None:
    """Start the console's episode over HTTP, pick a rollout over HTTP; the core must log that pick."""
    from app.console import ConsoleApp

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        viser_port = int(s.getsockname()[1])
    from novaplan_core.sim.injection import Injection, parse_injections

    app = ConsoleApp(host="127.0.0.1", port=viser_port, task_name="block_stacking", seed=0, cfg=_fast_config(),
                     runs_root=tmp_path / "runs", autostart=False, realtime_factor=0.0, api_port=0,
                     injections=parse_injections(["misplace@2"]))
    collector = None
    try:
        app.start()
        url = app.api_url
        assert url is not None and url.startswith("http://127.0.0.1:")
        collector = _Collector(url.replace("http://", "ws://") + "/api/events")
        with httpx.Client(base_url=url, timeout=30.0) as http:
            assert http.post("/api/episodes").status_code == 401
            r = http.post("/api/episodes", headers={"Authorization": f"Bearer {app.api_token}"})
            assert r.status_code == 201, r.text
            episode_id = r.json()["episode_id"]
            assert app.runner is not None and episode_id == app.runner.episode_id
            # the console's --inject reaches the episode (a recovery demo in the browser)
            assert app.runner.injector is not None and app.runner.injector.at(2) == Injection("misplace", 2)

            def pending(kind: str) -> dict:
                deadline = time.monotonic() + ROUND_TRIP_DECISION_TIMEOUT_S
                while time.monotonic() < deadline:
                    r = http.get("/api/decision")
                    if r.status_code == 200 and r.json()["kind"] == kind:
                        return r.json()
                    if not app.episode_running:
                        pytest.fail(f"the episode ended before {kind} was pending; status: {app.status_text}")
                    time.sleep(0.5)
                pytest.fail(f"no {kind} decision pending after {ROUND_TRIP_DECISION_TIMEOUT_S} s")

            proposal = pending("review_proposal")
            first = proposal["payload"]["proposals"][0]
            edited = "Pick up the blue block and set it down on top of the red block."
            bad = http.post("/api/decision", headers={"Authorization": f"Bearer {app.api_token}"}, json={
                "action": "edit", "data": {"proposals": [{"action": edited, "track_object": "purple block"}]}})
            assert bad.status_code == 422 and "'purple block' is not an object" in bad.text
            r = http.post("/api/decision", headers={"Authorization": f"Bearer {app.api_token}"}, json={
                "action": "edit", "note": "reworded", "data": {"proposals": [{
                    "action": edited, "track_object": first["track_object"],
                    "target_object": first["target_object"]}]}})
            assert r.status_code == 200, r.text
            view = pending("choose_rollout")
            assert view["step"] == 1 and view["payload"]["action"] == edited  # the edit reached the core
            ids = view["payload"]["rollout_ids"]
            assert len(ids) == 2
            pick = next((i for i in ids if i != view["default_rollout_id"]), ids[0])
            r = http.post("/api/decision", json={"action": "pick", "rollout_id": pick, "note": "round trip"},
                          headers={"Authorization": f"Bearer {app.api_token}"})
            assert r.status_code == 200, r.text

            events_path = tmp_path / "runs" / episode_id / "events.jsonl"
            deadline = time.monotonic() + LOG_TIMEOUT_S
            while not _decision_made(events_path) and time.monotonic() < deadline:
                time.sleep(0.2)
            made = _decision_made(events_path)
            assert made, "no decision_made event in events.jsonl"
            while len(_decision_made(events_path)) < 2 and time.monotonic() < deadline:
                time.sleep(0.2)
            made = _decision_made(events_path)
            assert (made[0]["kind_"], made[0]["action"], made[0]["note"]) == ("review_proposal", "edit", "api: reworded")
            assert (made[1]["action"], made[1]["rollout_id"], made[1]["note"]) == ("pick", pick, "api: round trip")

            assert http.post("/api/estop", headers={"Authorization": f"Bearer {app.api_token}"}).status_code == 200
            deadline = time.monotonic() + UI_CEILING_S
            while app.episode_running and time.monotonic() < deadline:
                time.sleep(0.2)
            assert not app.episode_running
            listed = {e["id"]: e for e in http.get("/api/episodes").json()["episodes"]}
            assert listed[episode_id]["status"] in ("aborted", "error"), listed[episode_id]
            assert listed[episode_id]["thumbnail"] is not None

        kinds = [(m["type"], m.get("kind")) for m in collector.messages]
        assert ("event", "observation") in kinds and ("event", "rollouts_scored") in kinds, kinds[:20]
        assert any(m["type"] == "decision" and m["pending"] and m["pending"]["kind"] == "choose_rollout"
                   for m in collector.messages)
    finally:
        if collector is not None:
            collector.close()
        app.stop()


def test_the_browser_gets_a_favicon(client: TestClient) -> None:
    r = client.get("/favicon.ico")
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-icon"
    assert r.content[:4] == b"\x00\x00\x01\x00" and r.content[22:26] == b"\x89PNG"  # an ICO holding a 32x32 PNG
    assert r.content[6] == 32 and r.content[7] == 32
