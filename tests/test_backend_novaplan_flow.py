"""NovaPlanObjectFlowClient against the fake object-flow service."""

from __future__ import annotations

import base64
import io
import time
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import pytest

from novaplan_core.backends.novaplan_services import FlowResult, NovaPlanObjectFlowClient
from novaplan_core.errors import (
    BackendError,
    BackendJobNotFound,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
)
from novaplan_core.sim.scene import CameraIntrinsics
from tests.fakes.novaplan_flow_hand import FakeFlowState, FlowKnobs, grid_points, make_object_flow_app, rigid_motion
from tests.fakes.novaplan_services import free_closed_port, serve

T, H, W = 6, 48, 64
K = CameraIntrinsics(fx=70.0, fy=90.0, cx=30.5, cy=22.0, width=W, height=H)


@pytest.fixture(scope="module")
def _flow_fake() -> Iterator[tuple[str, FakeFlowState]]:
    app, state = make_object_flow_app()
    with serve(app) as url:
        yield url, state


Configure = Callable[..., tuple[str, FakeFlowState, FlowKnobs]]


@pytest.fixture
def flow_service(_flow_fake: tuple[str, FakeFlowState]) -> Configure:
    """``flow_service(**knobs)`` -> (url, state, knobs) of the module's fake, reset to ``FlowKnobs(**knobs)``."""
    url, state = _flow_fake

    def configure(**knobs: object) -> tuple[str, FakeFlowState, FlowKnobs]:
        settings = FlowKnobs(**knobs)  # type: ignore[arg-type]
        state.reset(settings)
        return url, state, settings
    return configure


# Deadlines generous enough that a loaded machine cannot trip them; the timeout tests set their own.
def client(url: str, **overrides: object) -> NovaPlanObjectFlowClient:
    settings: dict[str, object] = dict(timeout_s=60.0, poll_initial_s=0.05, poll_max_s=0.1, max_wait_s=120.0, retry_backoff_s=0.05)
    settings.update(overrides)
    return NovaPlanObjectFlowClient(base_url=url, **settings)  # type: ignore[arg-type]


def frames() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8)


def prior() -> np.ndarray:
    """(H, W) metres: a slanted plane 0.8-1.6 m with an invalid (NaN) corner."""
    depth = np.linspace(0.8, 1.6, W)[None, :] + np.linspace(0.0, 0.2, H)[:, None]
    depth[:5, :5] = np.nan
    return depth


def test_depth_round_trip_is_the_affine_of_the_prior_within_a_millimetre(flow_service: Configure) -> None:
    url, state, knobs = flow_service()
    depth = client(url).estimate_depth(frames(), prior(), K)
    assert depth.shape == (T, H, W) and depth.dtype == np.float32
    want = knobs.depth_scale * prior() + knobs.depth_offset_m
    valid = np.isfinite(want)
    assert np.abs(depth[:, valid] - want[valid]).max() < 1e-3
    np.testing.assert_allclose(depth[:, ~valid], knobs.depth_offset_m, atol=1e-6)  # invalid prior sent as 0
    body = state.requests[0]
    assert body["task"] == "depth_estimation" and body["depth_factor"] == 0.001
    assert body["intrinsics"] == [70.0, 90.0, 30.5, 22.0]
    png = cv2.imdecode(np.frombuffer(base64.b64decode(body["depth_prior_base64"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (H, W) and png[0, 0] == 0
    assert png[-1, -1] == round(1000 * prior()[-1, -1])


def test_flow_round_trip_returns_the_rigid_motion_in_camera_frame(flow_service: Configure) -> None:
    depth = np.repeat((1.0 + 0.3 * np.linspace(0, 1, W)[None, :] * np.ones((H, 1)))[None], T, axis=0)
    url, state, knobs = flow_service()
    result = client(url).extract_flow(frames(), depth, K, "red mug")
    assert isinstance(result, FlowResult) and result.job_id
    N = knobs.grid**2
    assert result.coords_3d.shape == (T, N, 3) and result.visibilities.shape == (T, N)
    expected0 = grid_points(depth[0], [70.0, 90.0, 30.5, 22.0], knobs.grid)  # back-projection with [fx, fy, cx, cy]
    np.testing.assert_allclose(result.coords_3d[0], expected0, atol=1e-5)
    for t in range(T):
        np.testing.assert_allclose(result.coords_3d[t], rigid_motion(t, expected0, knobs), atol=1e-5)
    assert not result.visible[1, 0] and result.visible[0, 0] and result.visible[1, 1:].all()
    assert result.object_flow_evaluation["valid"] is True
    assert result.object_flow_evaluation["max_rotation_deg"] == knobs.rot_step_deg
    body = state.requests[0]
    assert body["mask_prompt"] == "red mug" and body["intrinsics"] == [70.0, 90.0, 30.5, 22.0]
    assert body["depth_npy_base64"] and body["depth_source_job_id"] is None and body["depth_video_mp4_base64"] is None
    sent = np.load(io.BytesIO(base64.b64decode(body["depth_npy_base64"])))
    assert sent.shape == (T, H, W) and sent.dtype == np.float32


def test_service_without_health_endpoint_is_fine_and_transient_503_is_retried(flow_service: Configure) -> None:
    url, state, _ = flow_service(unavailable_first=2)
    depth = client(url, retries=2).estimate_depth(frames(), prior(), K)
    assert depth.shape == (T, H, W) and state.counter["requests"] >= 4


def test_persistent_503_is_a_backend_error(flow_service: Configure) -> None:
    url, _, _ = flow_service(unavailable_first=10**6)
    with pytest.raises(BackendError, match="HTTP 503") as info:
        client(url, retries=1).estimate_depth(frames(), prior(), K)
    assert type(info.value) is BackendError


def test_unknown_job_is_job_not_found(flow_service: Configure) -> None:
    url, _, _ = flow_service(forget_jobs=True)
    with pytest.raises(BackendJobNotFound, match="Job not found"):
        client(url).estimate_depth(frames(), prior(), K)


def test_failed_job_quotes_the_server_error(flow_service: Configure) -> None:
    url, _, _ = flow_service(fail_with="MoGe2 checkpoint missing")
    with pytest.raises(BackendError, match="failed on the server: MoGe2 checkpoint missing"):
        client(url).extract_flow(frames(), np.ones((T, H, W)), K, "mug")


def test_stuck_job_times_out(flow_service: Configure) -> None:
    url, _, _ = flow_service(never_complete=True)
    start = time.monotonic()
    with pytest.raises(BackendTimeout, match="still 'queued'"):
        client(url, max_wait_s=0.8).estimate_depth(frames(), prior(), K)
    # It gave up because the wait ran out (never before), not because anything else failed; the job never ends,
    # so without the deadline the call would never return.
    assert time.monotonic() - start >= 0.8


@pytest.mark.parametrize("where, match", [("depths", "not a .npy array"), ("status", "is not JSON")])
def test_malformed_answers_are_payload_errors(flow_service: Configure, where: str, match: str) -> None:
    url, _, _ = flow_service(malformed=where)
    with pytest.raises(BackendPayloadError, match=match):
        client(url).estimate_depth(frames(), prior(), K)


def test_malformed_coords_are_payload_errors(flow_service: Configure) -> None:
    url, _, _ = flow_service(malformed="coords_3d")
    with pytest.raises(BackendPayloadError, match="coords_3d"):
        client(url).extract_flow(frames(), np.ones((T, H, W)), K, "mug")


def test_unreachable_server_is_unavailable() -> None:
    with pytest.raises(BackendUnavailable, match="jobs/depth_estimation"):
        client(f"http://127.0.0.1:{free_closed_port()}").estimate_depth(frames(), prior(), K)


def test_inputs_are_checked_before_sending() -> None:
    c = NovaPlanObjectFlowClient(base_url="http://127.0.0.1:1")
    with pytest.raises(BackendPayloadError, match="depth_prior_m"):
        c.estimate_depth(frames(), np.ones((H + 1, W)), K)
    with pytest.raises(BackendPayloadError, match="depth_m"):
        c.extract_flow(frames(), np.ones((T - 1, H, W)), K, "mug")
    with pytest.raises(BackendPayloadError, match="mask_prompt"):
        c.extract_flow(frames(), np.ones((T, H, W)), K, "  ")


def test_base_url_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOVAPLAN_OBJECT_FLOW_SERVER_URL", raising=False)
    assert NovaPlanObjectFlowClient().base_url == "http://127.0.0.1:7001"
    monkeypatch.setenv("NOVAPLAN_OBJECT_FLOW_SERVER_URL", "http://flow-box:7001")
    assert NovaPlanObjectFlowClient().base_url == "http://flow-box:7001"
