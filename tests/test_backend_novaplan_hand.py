"""NovaPlanHandFlowClient against the fake hand-flow service (including its BGR check)."""

from __future__ import annotations

import base64
import io
from collections.abc import Callable, Iterator

import httpx
import numpy as np
import pytest

from novaplan_core.backends.novaplan_hand import parse_mesh_record
from novaplan_core.backends.novaplan_services import NovaPlanHandFlowClient
from novaplan_core.backends.protocols import HandEstimator
from novaplan_core.errors import (
    BackendContractError,
    BackendError,
    BackendPayloadError,
    BackendUnavailable,
    ConfigError,
)
from novaplan_core.sim.scene import CameraIntrinsics
from tests.fakes.novaplan_flow_hand import MARKER_PX, FakeHandState, HandKnobs, make_hand_app, synthetic_joints
from tests.fakes.novaplan_services import free_closed_port, serve

T, H, W = 5, 40, 56
K = CameraIntrinsics(fx=60.0, fy=61.0, cx=27.5, cy=19.5, width=W, height=H)


@pytest.fixture(scope="module")
def _hand_fake() -> Iterator[tuple[str, FakeHandState]]:
    app, state = make_hand_app()
    with serve(app) as url:
        yield url, state


Configure = Callable[..., tuple[str, FakeHandState]]


@pytest.fixture
def hand_service(_hand_fake: tuple[str, FakeHandState]) -> Configure:
    """``hand_service(**knobs)`` -> (url, state) of the module's fake, reset to ``HandKnobs(**knobs)``."""
    url, state = _hand_fake

    def configure(**knobs: object) -> tuple[str, FakeHandState]:
        state.reset(HandKnobs(**knobs))  # type: ignore[arg-type]
        return url, state
    return configure


def client(url: str, **overrides: object) -> NovaPlanHandFlowClient:
    settings: dict[str, object] = dict(timeout_s=60.0, retry_backoff_s=0.05)  # generous: a loaded machine cannot trip it
    settings.update(overrides)
    return NovaPlanHandFlowClient(url=url + "/predict", **settings)  # type: ignore[arg-type]


def frames_with_red_marker() -> np.ndarray:
    """(T, H, W, 3) uint8 RGB, grey, with a pure red (255, 0, 0) patch in the top-left corner."""
    frames = np.full((T, H, W, 3), 100, np.uint8)
    frames[:, :MARKER_PX, :MARKER_PX] = (255, 0, 0)
    return frames


def test_round_trip_sends_bgr_and_parses_every_hand(hand_service: Configure) -> None:
    url, state = hand_service()
    c = client(url)
    assert isinstance(c, HandEstimator)
    hands = c.estimate(frames_with_red_marker(), K)
    assert state.marker_means == [[0.0, 0.0, 255.0]]  # the server saw B, G, R
    assert state.requests[0]["camera_intrinsics"] == [60.0, 61.0, 27.5, 19.5]
    assert [h.frame_idx for h in hands] == list(range(T))
    for h in hands:
        assert h.is_right
        np.testing.assert_allclose(h.joints, synthetic_joints(h.frame_idx), atol=1e-12)
        assert h.vertices is not None and h.vertices.shape == (42, 3)
        assert h.faces is not None and h.faces.shape == (20, 3) and h.faces.dtype == np.int64
    assert hands[3].joints[0, 0] - hands[0].joints[0, 0] == pytest.approx(0.03)


def test_the_fake_rejects_rgb_frames(hand_service: Configure) -> None:
    """The BGR check lives in the fake: a raw RGB upload with the marker is refused with 400."""
    buf = io.BytesIO()
    np.save(buf, frames_with_red_marker())
    url, _ = hand_service()
    response = httpx.post(url + "/predict", json={"rgb_videob64": base64.b64encode(buf.getvalue()).decode()},
                          timeout=5.0)
    assert response.status_code == 400 and "frames look RGB" in response.json()["detail"]
    blue = frames_with_red_marker()
    blue[:, :MARKER_PX, :MARKER_PX] = (0, 0, 255)  # RGB blue -> sent as BGR red-in-channel-0
    with pytest.raises(BackendPayloadError, match="HTTP 400: red marker patch"):
        client(url).estimate(blue, K)


def test_stride_keeps_frame_indices_into_the_submitted_video(hand_service: Configure) -> None:
    url, state = hand_service()
    hands = client(url, stride=2).estimate(frames_with_red_marker(), K)
    assert [h.frame_idx for h in hands] == [0, 2, 4] and state.requests[0]["stride"] == 2


@pytest.mark.parametrize("status, detail, error", [
    (400, "camera_intrinsics has a bad shape", BackendPayloadError),
    (422, "max_frames must be -1 or > 0", BackendPayloadError),
    (409, "body_detector 'regnety' differs from the loaded 'vitdet'", BackendContractError),
    (500, "HaMeR prediction failed: CUDA out of memory", BackendError),
])
def test_server_errors_are_typed_and_quote_the_detail(hand_service: Configure, status: int, detail: str, error: type) -> None:
    url, _ = hand_service(error_status=status, error_detail=detail)
    with pytest.raises(error, match=f"HTTP {status}: {detail}") as info:
        client(url, retries=1).estimate(frames_with_red_marker(), K)
    if status == 500:
        assert type(info.value) is BackendError


def test_detector_mismatch_is_a_contract_error(hand_service: Configure) -> None:
    url, _ = hand_service()
    with pytest.raises(BackendContractError, match="409.*regnety"):
        client(url, body_detector="regnety").estimate(frames_with_red_marker(), K)


def test_transient_503_is_retried(hand_service: Configure) -> None:
    url, state = hand_service(unavailable_first=2)
    hands = client(url, retries=2).estimate(frames_with_red_marker(), K)
    assert len(hands) == T and state.counter["requests"] == 3


def test_unreachable_server_is_unavailable() -> None:
    with pytest.raises(BackendUnavailable, match="/predict"):
        client(f"http://127.0.0.1:{free_closed_port()}").estimate(frames_with_red_marker(), K)


def test_malformed_mesh_records_are_payload_errors() -> None:
    good = {"frame_idx": 1, "is_right": False, "vertices": [[0, 0, 1]] * 3, "faces": [[0, 1, 2]],
            "semantic_xyz": {"keypoints_3d": np.zeros((21, 3)).tolist()}}
    hand = parse_mesh_record(good, 0, num_frames=3, where="test")
    assert hand.frame_idx == 1 and not hand.is_right and hand.joints.shape == (21, 3)
    bad: list[tuple[dict, str]] = [({"semantic_xyz": {"keypoints_3d": [[0, 0, 0]] * 20}}, r"keypoints_3d has shape \(20, 3\)"),
           ({"frame_idx": 3}, r"frame_idx=3, expected an int in \[0, 3\)"),
           ({"faces": [[0, 1, 5]]}, "indices into 3 vertices"),
           ({"is_right": "yes"}, "is_right='yes'"),
           ({"vertices": [[np.nan, 0, 0]] * 3}, "non-finite")]
    for change, match in bad:
        with pytest.raises(BackendPayloadError, match=match):
            parse_mesh_record({**good, **change}, 4, num_frames=3, where="test")


def test_url_and_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOVAPLAN_HAND_FLOW_SERVER_URL", raising=False)
    assert NovaPlanHandFlowClient().url == "http://127.0.0.1:8080/predict"
    monkeypatch.setenv("NOVAPLAN_HAND_FLOW_SERVER_URL", "http://hand-box:8080/predict")
    assert NovaPlanHandFlowClient().url == "http://hand-box:8080/predict"
    assert NovaPlanHandFlowClient(url="http://hand-box:9000/").url == "http://hand-box:9000/predict"
    with pytest.raises(ConfigError, match="body_detector"):
        NovaPlanHandFlowClient(body_detector="yolo")
    with pytest.raises(BackendPayloadError, match="uint8 RGB"):
        NovaPlanHandFlowClient().estimate(np.zeros((2, 4, 4, 3), np.float32), K)
