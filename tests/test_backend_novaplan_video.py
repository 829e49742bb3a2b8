"""NovaPlanVideoClient against the fake video service: round trips and every typed error path."""

from __future__ import annotations

import base64
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from novaplan_core.backends.novaplan_services import NovaPlanVideoClient
from novaplan_core.backends.protocols import GeneratedVideo, VideoModel, VideoRequest
from novaplan_core.errors import (
    BackendContractError,
    BackendError,
    BackendJobNotFound,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
)
from tests.fakes.novaplan_services import (
    SQUARE_COLOURS,
    FakeVideoState,
    VideoKnobs,
    flow_colour,
    free_closed_port,
    make_video_app,
    serve,
    square_centre,
)

W, H, T = 128, 96, 41


@pytest.fixture(scope="module")
def _video_fake() -> Iterator[tuple[str, FakeVideoState]]:
    app, state = make_video_app()
    with serve(app) as url:
        yield url, state


Configure = Callable[..., tuple[str, FakeVideoState]]


@pytest.fixture
def video_service(_video_fake: tuple[str, FakeVideoState]) -> Configure:
    """``video_service(**knobs)`` -> (url, state) of the module's fake, reset to ``VideoKnobs(**knobs)``."""
    url, state = _video_fake

    def configure(**knobs: object) -> tuple[str, FakeVideoState]:
        state.reset(VideoKnobs(**knobs))  # type: ignore[arg-type]
        return url, state
    return configure


# Deadlines generous enough that a loaded machine cannot trip them; the timeout tests set their own.
def client(url: str, **overrides: object) -> NovaPlanVideoClient:
    settings: dict[str, object] = dict(timeout_s=60.0, poll_initial_s=0.05, poll_max_s=0.1, max_wait_s=120.0, retry_backoff_s=0.05)
    settings.update(overrides)
    return NovaPlanVideoClient(base_url=url, **settings)  # type: ignore[arg-type]


def video_request(**overrides: object) -> VideoRequest:
    first = np.full((120, 160, 3), 90, np.uint8)
    settings: dict[str, object] = dict(first_frame=first, prompt="push the cup", width=W, height=H, num_frames=T, seed=7)
    settings.update(overrides)
    return VideoRequest(**settings)  # type: ignore[arg-type]


def colour_centroid(frame: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    """(x, y) centroid of the pixels within 60 of ``colour`` (each channel)."""
    mask = np.all(np.abs(frame.astype(int) - np.array(colour)) < 60, axis=2)
    assert mask.sum() > 20, "square not found"
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def check_square_track(video: GeneratedVideo, k: int) -> None:
    """The square of sub-job k moves as the fake rendered it (centroid within 1.5 px on every 8th frame)."""
    for t in range(0, T, 8):
        got = colour_centroid(video.frames[t], SQUARE_COLOURS[k - 1])
        want = np.array(square_centre(t, T, W, H)) - 0.5  # pixel centres of the filled block
        assert np.linalg.norm(got - want) < 1.5, (t, got, want)


def test_single_video_round_trip_decodes_frames_and_flow(video_service: Configure) -> None:
    stages: list[tuple[str, float]] = []
    url, state = video_service()
    c = client(url)
    assert isinstance(c, VideoModel) and c.name == "novaplan"
    videos = c.generate(video_request(), progress=lambda s, f: stages.append((s, f)))
    assert len(videos) == 1
    v = videos[0]
    assert v.frames.shape == (T, H, W, 3) and v.frames.dtype == np.uint8
    assert v.seed == 7 and v.backend == "novaplan" and v.fps == 16
    check_square_track(v, k=1)
    assert abs(colour_centroid(v.frames[-1], SQUARE_COLOURS[0])[0] - colour_centroid(v.frames[0], SQUARE_COLOURS[0])[0]) > 50
    assert v.flow_image is not None and v.flow_image.shape == (H, W, 3)
    np.testing.assert_array_equal(v.flow_image[0, 0], flow_colour(1))
    body = state.submissions[0]
    assert body["mode"] == "full" and body["prompt"] == "push the cup" and body["seed"] == 7
    assert (body["width"], body["height"], body["frames"], body["fps"], body["num_videos"]) == (W, H, T, 16, 1)
    assert base64.b64decode(body["first_frame_base64"])[:2] == b"\xff\xd8"  # JPEG
    assert body["last_frame_base64"] is None
    names = [s for s, _ in stages]
    assert names[0] == "health" and names[-1] == "done"
    assert {"submitted", "queued", "processing", "completed", "downloading"} <= set(names)
    fractions = [f for _, f in stages]
    assert fractions == sorted(fractions) and 0.0 <= fractions[0] and fractions[-1] == 1.0


def test_multi_video_multipart_pairs_each_video_with_its_flow(video_service: Configure) -> None:
    url, state = video_service()
    last = np.zeros((120, 160, 3), np.uint8)
    videos = client(url).generate(video_request(num_videos=3, last_frame=last))
    assert base64.b64decode(state.submissions[0]["last_frame_base64"])[:2] == b"\xff\xd8"
    assert state.submissions[0]["num_videos"] == 3
    assert [v.seed for v in videos] == [7, 8, 9]
    for k, v in enumerate(videos, start=1):
        check_square_track(v, k)
        assert v.flow_image is not None
        np.testing.assert_array_equal(v.flow_image[0, 0], flow_colour(k))


def test_videos_without_inline_flow_are_dropped(video_service: Configure) -> None:
    url, _ = video_service(no_flow_for=frozenset({2}))
    videos = client(url).generate(video_request(num_videos=3))
    assert [v.seed for v in videos] == [7, 9]
    check_square_track(videos[1], k=3)
    np.testing.assert_array_equal(videos[1].flow_image[0, 0], flow_colour(3))  # type: ignore[index]


@pytest.mark.parametrize("num_videos", [1, 2])
def test_no_inline_flow_at_all_is_an_error(video_service: Configure, num_videos: int) -> None:
    url, _ = video_service(no_flow_for=frozenset({1, 2}))
    with pytest.raises(BackendError, match="no inline flow image"):
        client(url).generate(video_request(num_videos=num_videos))


@pytest.mark.parametrize("knobs, match", [
    ({"contract_version": 2}, "contract_version=2"),
    ({"wan_full_inline_flow": False}, "wan_full_inline_flow=False"),
])
def test_stale_server_fails_the_contract_check_before_submitting(video_service: Configure, knobs: dict, match: str) -> None:
    url, state = video_service(**knobs)
    with pytest.raises(BackendContractError, match=match):
        client(url).generate(video_request())
    assert state.submissions == []


def test_unreachable_server_is_unavailable_quickly() -> None:
    url = f"http://127.0.0.1:{free_closed_port()}"
    start = time.monotonic()
    with pytest.raises(BackendUnavailable, match=r"cannot reach .*/health after 3 attempt"):
        client(url).generate(video_request())
    assert time.monotonic() - start < 30.0  # refused at once: not the 60 s call deadline


def test_transient_503_is_retried_then_succeeds(video_service: Configure) -> None:
    url, state = video_service(unavailable_first=2)
    videos = client(url, retries=2).generate(video_request())
    assert len(videos) == 1 and state.counter["requests"] > 2


def test_persistent_503_is_a_backend_error_naming_the_status(video_service: Configure) -> None:
    url, state = video_service(unavailable_first=10**6)
    start = time.monotonic()
    with pytest.raises(BackendError, match="HTTP 503: service warming up") as info:
        client(url, retries=2).generate(video_request())
    assert type(info.value) is BackendError
    assert state.counter["requests"] == 3 and time.monotonic() - start < 30.0  # no wait for the 60 s deadline


@pytest.mark.parametrize("where, match", [
    ("health", "is not JSON"), ("submit", "job_id=None"), ("status", "is not JSON"), ("binary", "not a decodable MP4"),
])
def test_malformed_answers_are_payload_errors(video_service: Configure, where: str, match: str) -> None:
    url, _ = video_service(malformed=where)
    with pytest.raises(BackendPayloadError, match=match):
        client(url).generate(video_request())


def test_server_losing_the_job_is_job_not_found(video_service: Configure) -> None:
    url, _ = video_service(forget_jobs=True)
    with pytest.raises(BackendJobNotFound, match="not_found"):
        client(url).generate(video_request())


def test_failed_job_quotes_the_server_error(video_service: Configure) -> None:
    url, _ = video_service(fail_with="ComfyUI worker crashed: CUDA OOM")
    with pytest.raises(BackendError, match="failed on the server: ComfyUI worker crashed"):
        client(url).generate(video_request())


def test_stuck_job_times_out_within_max_wait(video_service: Configure) -> None:
    url, _ = video_service(never_complete=True)
    start = time.monotonic()
    with pytest.raises(BackendTimeout, match="still 'processing'"):
        client(url, max_wait_s=1.0).generate(video_request())
    assert 1.0 <= time.monotonic() - start < 30.0  # the job never ends: only max_wait_s stops it


def test_bad_request_and_bad_settings_are_typed() -> None:
    c = NovaPlanVideoClient(base_url="http://127.0.0.1:1")
    with pytest.raises(BackendPayloadError, match="first_frame"):
        c.generate(video_request(first_frame=np.zeros((8, 8), np.uint8)))
    with pytest.raises(BackendPayloadError, match="num_videos"):
        c.generate(video_request(num_videos=0))
    with pytest.raises(ConfigError, match="poll_initial_s"):
        NovaPlanVideoClient(poll_initial_s=0.0)
    with pytest.raises(ConfigError, match="timeout_s"):
        NovaPlanVideoClient(timeout_s=-1.0)


def test_base_url_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOVAPLAN_VIDEO_SERVER_URL", raising=False)
    assert NovaPlanVideoClient().base_url == "http://127.0.0.1:7000"
    monkeypatch.setenv("NOVAPLAN_VIDEO_SERVER_URL", "http://gpu-box:7000/")
    assert NovaPlanVideoClient().base_url == "http://gpu-box:7000"
