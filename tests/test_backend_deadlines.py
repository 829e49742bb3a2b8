"""Hostile backends: GraspGen replies that would run code, HTTP servers that trickle, hang or send garbage.

Every probe runs on 127.0.0.1 against the fakes in ``tests/fakes`` and checks a typed error
plus a count (bytes the server got to send, requests it saw, files that appeared), never a
duration.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import msgpack
import msgpack_numpy
import numpy as np
import pytest
import zmq

from novaplan_core.backends._http import call_deadline, deadline_client
from novaplan_core.backends.graspgen_zmq import GraspGenZMQClient, pack, unpack
from novaplan_core.backends.novaplan_services import NovaPlanHandFlowClient, NovaPlanVideoClient
from novaplan_core.backends.openai_vlm import OpenAICompatibleVLM
from novaplan_core.backends.schemas import schema_for
from novaplan_core.errors import BackendPayloadError, BackendTimeout
from novaplan_core.sim.scene import CameraIntrinsics
from tests.fakes.hostile_http import HostileServer

# -- GraspGen: data in, never code -------------------------------------------------------------------


class _Touch:
    """Unpickling this opens (creates) ``path``: the side effect a code-running reply would have."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self) -> tuple:
        return (open, (self.path, "w"))


def _object_record(path: Path) -> dict:
    """msgpack-numpy's record of an object array, whose data is a pickle (what ``decode`` unpickles)."""
    return {b"nd": True, b"type": "|O", b"kind": b"O", b"shape": [1], b"data": pickle.dumps(_Touch(path))}


class _OneReplyServer:
    """A ZMQ REP socket on 127.0.0.1 that answers every request with ``frame``."""

    def __init__(self, frame: bytes):
        self.frame = frame
        self.ctx: zmq.Context = zmq.Context.instance()  # shared: a private context collected with its socket hangs in term()
        self.sock = self.ctx.socket(zmq.REP)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.endpoint = f"tcp://127.0.0.1:{self.sock.bind_to_random_port('tcp://127.0.0.1')}"

    def serve(self, n: int = 1) -> None:
        for _ in range(n):
            if not self.sock.poll(5000, zmq.POLLIN):
                return
            self.sock.recv()
            self.sock.send(self.frame)

    def close(self) -> None:
        self.sock.close(linger=0)


def _reply_to(frame: bytes, **client_kw: object) -> Exception:
    """The exception a client raises on its first request when the server answers ``frame``."""
    import threading

    server = _OneReplyServer(frame)
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with GraspGenZMQClient(server.endpoint, timeout_s=2.0, retries=0, **client_kw) as client:  # type: ignore[arg-type]
            with pytest.raises(Exception) as err:
                client.health()
        return err.value
    finally:
        thread.join(timeout=5.0)
        server.close()


def test_the_pickle_probe_is_live_under_msgpack_numpy(tmp_path: Path) -> None:
    """Control: msgpack-numpy's own decoder runs the payload (so the next test probes a real hole)."""
    marker = tmp_path / "ran_under_msgpack_numpy"
    frame = msgpack.packb({"status": "ok", "grasps": _object_record(marker)}, use_bin_type=True)
    msgpack.unpackb(frame, object_hook=msgpack_numpy.decode, raw=False)
    assert marker.exists()


def test_object_array_reply_is_refused_without_running_it(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    frame = msgpack.packb({"status": "ok", "grasps": _object_record(marker)}, use_bin_type=True)
    err = _reply_to(frame)
    assert isinstance(err, BackendPayloadError)
    assert "'|O'" in str(err) and "object" in str(err)
    assert not marker.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("record", "why"), [
    ({b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [2, 4], b"data": b"\0" * 31}, "needs 32 bytes"),
    ({b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [-1], b"data": b"\0" * 4}, "non-negative"),
    ({b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [1.5], b"data": b"\0" * 4}, "non-negative"),
    ({b"nd": True, b"type": [["a", "<f4"]], b"kind": b"V", b"shape": [1], b"data": b"\0" * 4}, "structured"),
    ({b"nd": True, b"type": "<U4", b"kind": b"", b"shape": [1], b"data": b"\0" * 16}, "'<U4'"),
    ({b"nd": True, b"type": "<M8[s]", b"kind": b"", b"shape": [1], b"data": b"\0" * 8}, "allowed"),
    ({b"nd": False, b"type": "<f8", b"data": b"\0" * 4}, "expected 8"),
    ({b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [1], b"data": "text"}, "expected bytes"),
    ({b"complex": True, b"data": "1+2j"}, "complex"),
])
def test_malformed_array_records_are_payload_errors(record: dict, why: str) -> None:
    frame = msgpack.packb({"grasps": record}, use_bin_type=True)
    with pytest.raises(BackendPayloadError, match=None) as err:
        unpack(frame)
    assert why in str(err.value)


def test_wire_format_matches_msgpack_numpy_both_ways() -> None:
    """What GraspGen's server (msgpack_numpy.patch) sends we read, and what we send it reads."""
    rng = np.random.default_rng(3)
    Ts = rng.normal(size=(7, 4, 4)).astype(np.float32)
    conf = rng.uniform(size=7).astype(np.float32)
    theirs = msgpack.packb({"grasps": Ts, "confidences": conf, "n": np.int64(7)}, default=msgpack_numpy.encode,
                           use_bin_type=True)
    ours = unpack(theirs)
    assert ours["grasps"].dtype == np.float32 and ours["grasps"].shape == (7, 4, 4)
    np.testing.assert_array_equal(ours["grasps"], Ts)
    np.testing.assert_array_equal(ours["confidences"], conf)
    assert ours["n"] == 7
    cloud = rng.normal(size=(100, 3)).astype(np.float32)
    back = msgpack.unpackb(pack({"point_cloud": cloud, "k": np.float64(0.5)}), object_hook=msgpack_numpy.decode,
                           raw=False)
    np.testing.assert_array_equal(back["point_cloud"], cloud)
    assert back["k"] == 0.5


def test_object_arrays_are_never_sent() -> None:
    with pytest.raises(TypeError, match="cannot send ndarray"):
        pack({"point_cloud": np.array([object()], dtype=object)})


def test_reply_over_the_size_cap_is_dropped(tmp_path: Path) -> None:
    """zmq.MAXMSGSIZE: a 2 MB reply to a client capped at 1 MB never reaches the decoder."""
    big = np.zeros(2 * 1024 * 1024 // 4, np.float32)
    err = _reply_to(pack({"status": "ok", "pad": big}), max_message_bytes=1024 * 1024)
    assert isinstance(err, BackendTimeout)
    assert "max_message_bytes=1048576" in str(err)


def test_reply_under_the_size_cap_passes() -> None:
    import threading

    server = _OneReplyServer(pack({"status": "ok", "pad": np.zeros(1000, np.float32)}))
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    try:
        with GraspGenZMQClient(server.endpoint, timeout_s=2.0, retries=0, max_message_bytes=1024 * 1024) as c:
            assert c.health() is True
    finally:
        thread.join(timeout=5.0)
        server.close()


# -- HTTP: one deadline per call ---------------------------------------------------------------------

K = CameraIntrinsics(fx=60.0, fy=61.0, cx=27.5, cy=19.5, width=8, height=6)
FRAMES = np.zeros((2, 6, 8, 3), np.uint8)


@pytest.mark.parametrize("mode", ["trickle_body", "trickle_headers"])
def test_a_trickling_server_is_cut_at_the_deadline(mode: str) -> None:
    """1 byte every 0.1 s would take 100+ s to finish; the 0.6 s deadline stops it after a few bytes."""
    with HostileServer(mode, interval_s=0.1) as server:
        client = NovaPlanHandFlowClient(url=server.url, timeout_s=0.6, retries=2)
        with pytest.raises(BackendTimeout, match="one deadline"):
            client.estimate(FRAMES, K)
        sent = server.trickled
    assert server.requests == 1  # a timed-out read is not retried past the deadline
    assert 1 <= sent <= 20, sent  # ~6 bytes fit in 0.6 s; without the deadline it would be 1000+


def test_a_hung_server_gets_one_deadline_not_one_per_retry() -> None:
    with HostileServer("hang") as server:
        client = NovaPlanHandFlowClient(url=server.url, timeout_s=0.5, retries=2)
        with pytest.raises(BackendTimeout):
            client.estimate(FRAMES, K)
    assert server.requests == 1


def test_deadline_client_without_a_deadline_is_plain_httpx() -> None:
    with HostileServer("json", json_body={"ok": 1}) as server, deadline_client() as http:
        assert http.get(server.url + "/x").json() == {"ok": 1}
        with call_deadline(5.0):
            assert http.get(server.url + "/y").json() == {"ok": 1}


def test_garbage_200_from_the_hand_service_is_a_payload_error() -> None:
    with HostileServer("garbage") as server:
        with pytest.raises(BackendPayloadError, match="not JSON"):
            NovaPlanHandFlowClient(url=server.url, timeout_s=5.0, retries=0).estimate(FRAMES, K)


def test_garbage_200_from_the_video_service_is_a_payload_error() -> None:
    with HostileServer("garbage") as server:
        with pytest.raises(BackendPayloadError, match="not JSON"):
            NovaPlanVideoClient(base_url=server.url, timeout_s=5.0, retries=0).check_health()


def _vlm(url: str, **kw: object) -> OpenAICompatibleVLM:
    return OpenAICompatibleVLM(base_url=url + "/v1", model="m", api_key="k", **kw)  # type: ignore[arg-type]


def test_garbage_200_from_the_vlm_is_a_payload_error() -> None:
    """It was a raw JSONDecodeError (UnicodeDecodeError for a non-UTF-8 body) out of the openai client."""
    with HostileServer("garbage") as server:
        with pytest.raises(BackendPayloadError, match="not a JSON chat completion"):
            _vlm(server.url, timeout_s=5, max_retries=2).complete_json("x", [], schema_for("state_verification"))
    assert server.requests == 1  # a malformed 200 is not retried


def test_trickling_vlm_is_cut_at_one_deadline_over_its_retries() -> None:
    with HostileServer("trickle_body", interval_s=0.1) as server:
        with pytest.raises(BackendTimeout, match="within 0.6 s"):
            _vlm(server.url, timeout_s=0.6, max_retries=2).complete_json("x", [], schema_for("state_verification"))
        sent = server.trickled
    assert server.requests == 1 and 1 <= sent <= 20, (server.requests, sent)


def test_hung_vlm_is_not_retried_past_the_deadline() -> None:
    with HostileServer("hang") as server:
        with pytest.raises(BackendTimeout):
            _vlm(server.url, timeout_s=0.5, max_retries=2).complete_json("x", [], schema_for("state_verification"))
    assert server.requests == 1  # before: 3 attempts of the full timeout each


# -- novaplan run: a failed episode is an error ------------------------------------------------------


@pytest.mark.slow
def test_run_exits_nonzero_with_an_error_per_failed_episode(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import EXIT_EPISODE_ERROR, main

    with HostileServer("garbage") as server:
        monkeypatch.setenv("NOVAPLAN_VLM_BASE_URL", server.url + "/v1")
        monkeypatch.setenv("NOVAPLAN_VLM_MODEL", "m")
        code = main(["run", "--vlm", "openai", "--runs-dir", str(tmp_path), "--episodes", "2", "--json"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == EXIT_EPISODE_ERROR
    assert summary["errors"] == 2 and len(summary["episodes"]) == 2
    for episode in summary["episodes"]:
        assert episode["success"] is False
        assert episode["error"].startswith("BackendPayloadError"), episode["error"]
