"""GraspGenZMQClient against the in-process fake GraspGen server."""

from __future__ import annotations

import time

import numpy as np
import pytest

from novaplan_core.backends.graspgen_zmq import (
    DEFAULT_ENDPOINT,
    ENDPOINT_ENV,
    GraspGenZMQClient,
    graspgen_to_tcp,
    offset_transform,
)
from novaplan_core.backends.protocols import GraspProposer
from novaplan_core.errors import BackendError, BackendPayloadError, BackendTimeout, BackendUnavailable
from novaplan_core.grasping.grasp_set import GraspSet
from tests.fakes.graspgen_fake import FakeGraspGenServer

BOX_CENTRE = np.array([0.55, -0.10, 0.025])
BOX_HALF = np.array([0.025, 0.04, 0.025])


def box_cloud(n: int = 1500, seed: int = 1) -> np.ndarray:
    """(n, 3) points on the surface of an axis-aligned box resting on the table, world frame."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1.0, 1.0, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
    return BOX_CENTRE + p * BOX_HALF


@pytest.fixture()
def server():
    with FakeGraspGenServer() as s:
        yield s


def test_round_trip_maps_to_our_convention(server):
    with GraspGenZMQClient(server.endpoint, timeout_s=2.0) as client:
        assert isinstance(client, GraspProposer) and client.name == "graspgen"
        grasps = client.propose(box_cloud(), num_candidates=32)
    assert isinstance(grasps, GraspSet) and len(grasps) == 32
    assert [r["action"] for r in server.requests] == ["health", "infer"]
    sent = server.requests[1]["point_cloud"]
    assert sent.dtype == np.float32 and sent.shape == (1500, 3)
    assert np.allclose(sent.mean(axis=0), 0.0, atol=1e-5)  # centroid frame
    assert server.requests[1]["topk_num_grasps"] == 32 and server.requests[1]["num_grasps"] == 5000
    # approach (+Z) points down at the box; TCP inside the box's footprint, below the top face
    assert np.all(grasps.approach_axes @ np.array([0.0, 0.0, -1.0]) > 0.99)
    rel = grasps.positions - BOX_CENTRE
    assert np.all(np.abs(rel[:, :2]) <= BOX_HALF[:2])
    assert np.all(np.abs(rel[:, 2]) <= BOX_HALF[2])
    # closing across the narrow (x) side; measured width about the box's x size
    assert np.all(np.abs(grasps.closing_axes[:, 0]) > 0.98)
    assert np.allclose(grasps.widths_m, 2 * BOX_HALF[0], atol=0.006)
    assert np.all(np.diff(grasps.confidence) <= 0) and grasps.confidence.max() <= 1.0
    R = grasps.Ts_world_tcp[:, :3, :3]
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_offset_maps_a_known_pose():
    # GraspGen base 0.30 m above the table, approaching straight down, closing along world y
    T_gg = np.eye(4)
    T_gg[:3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T_gg[:3, 3] = (0.5, 0.1, 0.30)
    T = graspgen_to_tcp(T_gg[None], offset_transform(0.13))[0]
    assert np.allclose(T[:3, 3], (0.5, 0.1, 0.17))  # 0.13 m further along the approach (down)
    assert np.allclose(T[:3, :3], T_gg[:3, :3])
    T_yaw = graspgen_to_tcp(T_gg[None], offset_transform(0.10, np.pi / 2))[0]
    assert np.allclose(T_yaw[:3, 3], (0.5, 0.1, 0.20))
    assert np.allclose(T_yaw[:3, 0], T_gg[:3, 1]) and np.allclose(T_yaw[:3, 2], T_gg[:3, 2])


def test_offset_must_match_the_served_gripper():
    cloud = box_cloud()
    with FakeGraspGenServer(gripper_depth_m=0.10) as s:
        with GraspGenZMQClient(s.endpoint, timeout_s=2.0, tcp_offset_m=0.10) as client:
            ok = client.propose(cloud, 8)
        with GraspGenZMQClient(s.endpoint, timeout_s=2.0, tcp_offset_m=0.0) as client:
            base = client.propose(cloud, 8)
    assert np.all(np.abs(ok.positions[:, 2] - BOX_CENTRE[2]) <= BOX_HALF[2])
    assert np.allclose(base.positions[:, 2] - ok.positions[:, 2], 0.10)  # the un-mapped base is above


def test_health_and_metadata(server):
    with GraspGenZMQClient(server.endpoint, timeout_s=2.0) as client:
        assert client.health() is True
        meta = client.metadata()
    assert meta.gripper_name == "fake_parallel_jaw" and meta.model_name.startswith("fake")
    assert meta.raw["scale"] == 1.0


def test_endpoint_from_environment(monkeypatch):
    monkeypatch.setenv(ENDPOINT_ENV, "tcp://127.0.0.1:5999")
    with GraspGenZMQClient() as client:
        assert client.endpoint == "tcp://127.0.0.1:5999"
    monkeypatch.delenv(ENDPOINT_ENV)
    with GraspGenZMQClient() as client:
        assert client.endpoint == DEFAULT_ENDPOINT


def test_timeout_then_socket_recovers(server):
    server.mode = "slow"
    with GraspGenZMQClient(server.endpoint, timeout_s=0.3, retries=1) as client:
        t0 = time.monotonic()
        with pytest.raises(BackendTimeout, match=server.endpoint.replace(".", r"\.")):
            client.propose(box_cloud(), 4)
        elapsed = time.monotonic() - t0
        assert 0.55 <= elapsed < 60.0  # two attempts of timeout_s each (the server never answers: no end without them)
        assert [r["action"] for r in server.requests] == ["health", "infer", "infer"]  # one retry
        server.mode = "ok"
        t0 = time.monotonic()
        assert len(client.propose(box_cloud(), 4)) == 4  # fresh socket, not stuck in REQ's send state


def test_no_server_is_unavailable():
    with FakeGraspGenServer() as s:
        endpoint = s.endpoint  # a port that was free a moment ago; nothing listens now
    with GraspGenZMQClient(endpoint, timeout_s=0.2, retries=0) as client:
        with pytest.raises(BackendUnavailable, match="no connection"):
            client.health()


@pytest.mark.parametrize(
    ("mode", "match"),
    [("malformed", "lacks 'confidences'"), ("wrong_shapes", r"shape \(4, 3, 4\)"), ("nonfinite", "non-finite"),
     ("garbage", "not msgpack"), ("bad_conf", r"expected scores in \[0, 1\]")],
)
def test_malformed_replies(server, mode, match):
    server.mode = mode
    with GraspGenZMQClient(server.endpoint, timeout_s=2.0) as client:
        with pytest.raises(BackendPayloadError, match=match):
            client.propose(box_cloud(), 4)


def test_server_error_is_a_backend_error(server):
    server.mode = "error"
    with GraspGenZMQClient(server.endpoint, timeout_s=2.0) as client:
        with pytest.raises(BackendError, match="fake failure on infer"):
            client.propose(box_cloud(), 4)
