"""OpenAIVideosClient against the in-process fake Videos API (real MP4s of a moving square)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from novaplan_core.backends.openai_videos import OpenAIVideosClient, decode_mp4
from novaplan_core.backends.protocols import VideoModel, VideoRequest
from novaplan_core.errors import (
    BackendError,
    BackendJobNotFound,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
)
from tests.fakes.openai_fake import FAIL_MESSAGE, SQUARE_PX, closed_port_url

W, H, T, FPS = 160, 128, 33, 16


def _request(**kw) -> VideoRequest:
    frame = np.zeros((H, W, 3), np.uint8)
    frame[:, :, 1] = np.linspace(0, 120, W, dtype=np.uint8)[None, :]  # a green ramp, no red
    base = {"first_frame": frame, "prompt": "a hand pushes the red square to the right", "num_videos": 1, "seed": 5,
            "num_frames": T, "fps": FPS, "width": W, "height": H}
    return VideoRequest(**{**base, **kw})


@pytest.fixture()
def fake(openai_fake_server):
    openai_fake_server.reset()
    return openai_fake_server


def _client(fake, **kw) -> OpenAIVideosClient:
    kw = {"base_url": fake.url, "model": "fake-wan", "api_key": "test", "poll_interval_s": 0.02,
          "max_wait_s": 10.0, **kw}
    return OpenAIVideosClient(**kw)


def _square_x(frames: np.ndarray) -> np.ndarray:
    """(T,) column of the red square's centre per frame."""
    red = (frames[..., 0] > 180) & (frames[..., 1] < 90) & (frames[..., 2] < 90)
    return np.array([np.nonzero(m)[1].mean() for m in red])


@pytest.mark.parametrize("transport", [True, False], ids=["openai-client", "httpx"])
def test_round_trip(fake, transport):
    client = _client(fake, use_openai_client=transport)
    assert isinstance(client, VideoModel) and client.transport == ("openai" if transport else "httpx")
    seen: list[tuple[str, float]] = []
    req = _request(num_videos=2, negative_prompt="blurry")
    videos = client.generate(req, lambda stage, frac: seen.append((stage, frac)))
    assert [v.seed for v in videos] == [5, 6] and all(v.backend == "openai" and v.fps == FPS for v in videos)
    for v in videos:
        assert v.frames.dtype == np.uint8 and v.frames.shape[1:] == (H, W, 3)
        assert abs(v.frames.shape[0] - T) <= 1
        x = _square_x(v.frames)
        assert np.all(np.diff(x) > 0) and x[-1] - x[0] > 0.8 * (W - SQUARE_PX)  # it moves right, all the way
        assert abs(int(v.frames[0, 5, 100, 1]) - int(req.first_frame[5, 100, 1])) < 12  # over the reference
    assert len(fake.video_requests) == 2
    for sent, seed in zip(fake.video_requests, (5, 6)):
        assert sent["model"] == "fake-wan" and sent["prompt"] == req.prompt and sent["size"] == f"{W}x{H}"
        assert (sent["num_frames"], sent["fps"], sent["seed"], sent["seconds"]) == (str(T), str(FPS), str(seed), "3")
        assert sent["negative_prompt"] == "blurry" and np.array_equal(sent["_image"], req.first_frame)
    assert seen[-1] == ("videos ready", 1.0) and all(0.0 <= f <= 1.0 for _, f in seen)


def test_first_frame_resized_and_extensions_off(fake):
    big = np.zeros((2 * H, 2 * W, 3), np.uint8)
    _client(fake, send_extensions=False).generate(_request(first_frame=big))
    (sent,) = fake.video_requests
    assert sent["_image"].shape == (H, W, 3) and "num_frames" not in sent and "seed" not in sent


def test_sync_reply(fake):
    fake.video_mode = "sync"
    (video,) = _client(fake).generate(_request())
    assert video.frames.shape == (T, H, W, 3) and video.seed == 5


def test_failed_job(fake):
    fake.video_mode = "fail"
    with pytest.raises(BackendError, match=f"failed \\[generation_failed\\]: {FAIL_MESSAGE}") as err:
        _client(fake).generate(_request())
    assert type(err.value) is BackendError and "video_fake_" in str(err.value) and fake.url in str(err.value)


def test_partial_results_when_allowed(fake):
    client = _client(fake, allow_partial=True)
    fake.video_mode = "ok"
    fake.polls_to_complete = 1
    assert len(client.generate(_request())) == 1
    fake.video_mode = "fail"
    with pytest.raises(BackendError, match=FAIL_MESSAGE):  # none succeeded: still an error
        client.generate(_request(num_videos=2))


def test_stuck_job_times_out(fake):
    fake.video_mode = "stuck"
    t0 = time.monotonic()
    with pytest.raises(BackendTimeout, match=r"1 of 1 video jobs not finished.*max_wait_s=0.4.*in_progress"):
        _client(fake, max_wait_s=0.4).generate(_request())
    assert 0.4 <= time.monotonic() - t0 < 30.0  # the job never ends: only max_wait_s stops it


def test_unknown_and_lost_jobs(fake):
    client = _client(fake)
    with pytest.raises(BackendJobNotFound, match="videos/video_nope"):
        client.status("video_nope")
    fake.video_mode = "lost"
    with pytest.raises(BackendJobNotFound, match="HTTP 404"):
        client.generate(_request())
    httpx_client = _client(fake, use_openai_client=False)
    with pytest.raises(BackendJobNotFound):
        httpx_client.status("video_nope")


@pytest.mark.parametrize("transport", [True, False], ids=["openai-client", "httpx"])
def test_unknown_model(fake, transport):
    with pytest.raises(BackendError, match="HTTP 404.*model 'no-such-wan'") as err:
        _client(fake, model="no-such-wan", use_openai_client=transport).generate(_request())
    assert type(err.value) is BackendError


def test_unreachable_and_config(monkeypatch):
    with pytest.raises(BackendUnavailable, match="unreachable"):
        OpenAIVideosClient(base_url=closed_port_url(), max_retries=0).generate(_request())
    monkeypatch.delenv("NOVAPLAN_VIDEOS_BASE_URL", raising=False)
    with pytest.raises(ConfigError, match="NOVAPLAN_VIDEOS_BASE_URL"):
        OpenAIVideosClient()
    monkeypatch.setenv("NOVAPLAN_VIDEOS_BASE_URL", "http://127.0.0.1:9/v1/")
    monkeypatch.setenv("NOVAPLAN_VIDEOS_MODEL", "Wan-AI/Wan2.2-I2V-A14B-Diffusers")
    cfg = OpenAIVideosClient().config
    assert cfg.base_url == "http://127.0.0.1:9/v1" and cfg.model == "Wan-AI/Wan2.2-I2V-A14B-Diffusers"
    with pytest.raises(ConfigError, match="max_wait_s"):
        OpenAIVideosClient(max_wait_s=0)


def test_request_checks(fake):
    client = _client(fake)
    with pytest.raises(ConfigError, match="last-frame"):
        client.generate(_request(last_frame=np.zeros((H, W, 3), np.uint8)))
    with pytest.raises(ConfigError, match="num_frames"):
        client.generate(_request(num_frames=0))
    with pytest.raises(ConfigError, match=r"\(H, W, 3\) uint8"):
        client.generate(_request(first_frame=np.zeros((H, W), np.uint8)))
    assert fake.video_requests == []
    fake.polls_to_complete = 1
    assert len(_client(fake, ignore_last_frame=True).generate(_request(last_frame=np.zeros((H, W, 3), np.uint8)))) == 1


def test_undecodable_content():
    with pytest.raises(BackendPayloadError, match="not a decodable MP4"):
        decode_mp4(b"<html>oops</html>")
