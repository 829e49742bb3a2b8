"""Codecs and HTTP helpers shared by the NovaPlan adapters (no server needed)."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from novaplan_core.backends import media
from novaplan_core.backends._http import PollPolicy, RetryPolicy, poll_job, server_detail
from novaplan_core.errors import BackendError, BackendPayloadError, BackendTimeout, ConfigError

BOUNDARY = "----VideoBoundaryabc123"


def multipart(contents: list[bytes], *, close: bool = True) -> bytes:
    body = b""
    for i, content in enumerate(contents):
        body += (f"--{BOUNDARY}\r\nContent-Type: video/mp4\r\nContent-Disposition: inline; filename=video_{i + 1}.mp4"
                 f"\r\nX-Video-Index: {i}\r\n\r\n").encode() + content + b"\r\n"
    return body + (f"--{BOUNDARY}--\r\n".encode() if close else b"")


def test_multipart_parts_keep_binary_content_and_headers() -> None:
    blobs = [b"\x00\r\n\r\nbinary--" + bytes(range(256)), b"second\r\n", b""]
    parts = media.parse_multipart_mixed(multipart(blobs), f'multipart/mixed; boundary="{BOUNDARY}"', what="test")
    assert [p.content for p in parts] == blobs
    assert parts[1].headers == {"content-type": "video/mp4", "content-disposition": "inline; filename=video_2.mp4",
                                "x-video-index": "1"}


@pytest.mark.parametrize("body, ctype, match", [
    (multipart([b"abc"], close=False)[:-2], f"multipart/mixed; boundary={BOUNDARY}", "no closing"),
    (multipart([b"abc"]), "multipart/mixed", "no boundary"),
    (b"nothing here", f"multipart/mixed; boundary={BOUNDARY}", "does not occur"),
    (f"--{BOUNDARY}--\r\n".encode(), f"multipart/mixed; boundary={BOUNDARY}", "before its first part"),
])
def test_broken_multipart_is_a_payload_error(body: bytes, ctype: str, match: str) -> None:
    with pytest.raises(BackendPayloadError, match=match):
        media.parse_multipart_mixed(body, ctype, what="GET /result/x/binary")


def test_mp4_round_trip_keeps_size_including_odd_sizes() -> None:
    frames = np.zeros((9, 31, 45, 3), np.uint8)
    frames[:, 10:20, 10:20] = (200, 40, 40)
    decoded = media.decode_mp4(media.encode_mp4(frames, fps=16), what="test")
    assert decoded.shape == frames.shape
    assert np.abs(decoded.astype(int) - frames).mean() < 4.0
    with pytest.raises(BackendPayloadError, match="not a decodable MP4"):
        media.decode_mp4(b"\x00" * 100, what="test")


def test_images_depth_png_and_npy() -> None:
    rgb = np.zeros((6, 7, 3), np.uint8)
    rgb[..., 0] = 255
    np.testing.assert_array_equal(media.decode_image_rgb(media.encode_png_rgb(rgb), what="t"), rgb)
    assert media.encode_jpeg(rgb)[:2] == b"\xff\xd8"
    with pytest.raises(BackendPayloadError, match="not a decodable PNG"):
        media.decode_image_rgb(b"garbage", what="t")
    depth = np.array([[0.6001, np.nan], [-1.0, 70.0]])
    back = media.decode_depth_png(media.encode_depth_png_mm(depth), what="t")
    np.testing.assert_allclose(back, [[0.600, 0.0], [0.0, 65.535]], atol=1e-6)
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(media.load_npy(media.npy_bytes(arr), what="t"), arr)
    with pytest.raises(BackendPayloadError, match="not a .npy array"):
        media.load_npy(b"nope", what="t")
    with pytest.raises(BackendPayloadError, match="not valid base64"):
        media.b64decode("***", what="t")


def test_poll_job_stops_on_unknown_status_failure_and_budget() -> None:
    fast = PollPolicy(initial_s=0.01, max_s=0.02, max_wait_s=0.3)
    with pytest.raises(BackendPayloadError, match="status 'weird'"):
        poll_job(lambda _: {"status": "weird"}, service="s", job="j", running=("queued",), policy=fast)
    with pytest.raises(BackendError, match="failed on the server: boom"):
        poll_job(lambda _: {"status": "failed", "error": "boom"}, service="s", job="j", running=("queued",), policy=fast)
    calls: list[float] = []
    with pytest.raises(BackendTimeout, match="still 'queued'"):
        def stuck(delay: float) -> dict:
            calls.append(delay)
            return {"status": "queued"}

        poll_job(stuck, service="s", job="j", running=("queued",), policy=fast)
    assert 5 < len(calls) <= fast.max_polls
    statuses = iter(["queued", "processing", "completed"])
    seen: list[str] = []
    record = poll_job(lambda _: {"status": next(statuses)}, service="s", job="j", running=("queued", "processing"),
                      policy=fast, progress=lambda stage, _: seen.append(stage))
    assert record == {"status": "completed"} and seen == ["queued", "processing", "completed"]


def test_policies_reject_bad_settings() -> None:
    with pytest.raises(ConfigError):
        RetryPolicy(retries=-1)
    with pytest.raises(ConfigError):
        PollPolicy(initial_s=1.0, max_s=0.5)
    with pytest.raises(ConfigError):
        PollPolicy(max_wait_s=float("inf"))


def test_server_detail_prefers_json_detail() -> None:
    assert server_detail(httpx.Response(400, json={"detail": "bad shape"})) == "bad shape"
    assert server_detail(httpx.Response(422, json={"detail": [{"loc": ["body", "x"]}]})) == '[{"loc": ["body", "x"]}]'
    assert server_detail(httpx.Response(500, text="Error: " + "x" * 500)).endswith("...")
