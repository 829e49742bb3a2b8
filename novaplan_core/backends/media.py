"""Payload codecs of the NovaPlan services: JPEG/PNG images, MP4 videos, ``.npy`` arrays, multipart.

Arrays follow the package conventions: images (H, W, 3) uint8 RGB, videos
(T, H, W, 3) uint8 RGB, depth float32 metres. Decoders raise
``BackendPayloadError`` naming ``what`` was being decoded and what was expected;
encoders raise it when handed an array of the wrong shape or dtype.
"""

from __future__ import annotations

import base64
import binascii
import io
from dataclasses import dataclass

import cv2
import imageio.v3 as iio
import numpy as np

from novaplan_core.errors import BackendPayloadError

PNG_DEPTH_MAX_UNITS = 65535
"""Largest value of a uint16 depth PNG."""


def b64encode(data: bytes) -> str:
    """Standard base64 (with padding) as ASCII text."""
    return base64.b64encode(data).decode("ascii")


def b64decode(text: object, *, what: str) -> bytes:
    """Decode standard base64 text.

    Raises:
        BackendPayloadError: ``text`` is not a string of valid base64.
    """
    if not isinstance(text, str):
        raise BackendPayloadError(f"{what}: expected base64 text, got {type(text).__name__}")
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise BackendPayloadError(f"{what}: not valid base64 ({exc})") from exc


def check_rgb_image(image: object, *, what: str) -> np.ndarray:
    """``image`` as a contiguous (H, W, 3) uint8 array, or ``BackendPayloadError``."""
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise BackendPayloadError(f"{what}: expected an (H, W, 3) uint8 RGB image, got {arr.shape} {arr.dtype}")
    return np.ascontiguousarray(arr)


def check_rgb_video(frames: object, *, what: str) -> np.ndarray:
    """``frames`` as a contiguous (T, H, W, 3) uint8 array with T >= 1, or ``BackendPayloadError``."""
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[3] != 3 or arr.dtype != np.uint8 or min(arr.shape[:3]) < 1:
        raise BackendPayloadError(f"{what}: expected (T, H, W, 3) uint8 RGB frames, got {arr.shape} {arr.dtype}")
    return np.ascontiguousarray(arr)


def encode_jpeg(image: np.ndarray, *, quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes at ``quality`` (the video service expects q95)."""
    rgb = check_rgb_image(image, what="JPEG input")
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise BackendPayloadError(f"JPEG encoding of a {rgb.shape} image failed")
    return buf.tobytes()


def encode_png_rgb(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes."""
    rgb = check_rgb_image(image, what="PNG input")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise BackendPayloadError(f"PNG encoding of a {rgb.shape} image failed")
    return buf.tobytes()


def decode_image_rgb(data: bytes, *, what: str) -> np.ndarray:
    """PNG/JPEG bytes -> (H, W, 3) uint8 RGB (grey is replicated, alpha dropped)."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise BackendPayloadError(f"{what}: {len(data)} bytes are not a decodable PNG/JPEG image")
    return np.ascontiguousarray(bgr[..., ::-1])


def encode_depth_png_mm(depth_m: np.ndarray, *, depth_factor: float = 0.001) -> bytes:
    """(H, W) float metres -> single-channel uint16 PNG in units of ``depth_factor`` metres.

    Non-finite and negative depths become 0 (invalid); depths beyond the uint16
    range are clipped to 65535 units (65.535 m at the default millimetre unit).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.ndim != 2 or min(depth.shape) < 1:
        raise BackendPayloadError(f"depth prior: expected (H, W) metres, got shape {depth.shape}")
    units = np.where(np.isfinite(depth) & (depth > 0.0), depth / depth_factor, 0.0)
    ok, buf = cv2.imencode(".png", np.clip(np.rint(units), 0, PNG_DEPTH_MAX_UNITS).astype(np.uint16))
    if not ok:
        raise BackendPayloadError(f"PNG encoding of a {depth.shape} depth prior failed")
    return buf.tobytes()


def decode_depth_png(data: bytes, *, what: str, depth_factor: float = 0.001) -> np.ndarray:
    """Single-channel integer PNG -> (H, W) float32 metres (value x ``depth_factor``)."""
    raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if raw is None or raw.ndim != 2:
        shape = None if raw is None else raw.shape
        raise BackendPayloadError(f"{what}: expected a single-channel integer PNG, got {shape}")
    return (raw.astype(np.float64) * depth_factor).astype(np.float32)


def encode_mp4(frames: np.ndarray, *, fps: int) -> bytes:
    """(T, H, W, 3) uint8 RGB -> H.264 MP4 bytes at ``fps``, size kept exactly.

    Even sizes use yuv420p (what every decoder reads); odd sizes, which 4:2:0
    cannot hold, use yuv444p rather than being resized.
    """
    video = check_rgb_video(frames, what="MP4 input")
    even = video.shape[1] % 2 == 0 and video.shape[2] % 2 == 0
    try:
        return iio.imwrite(
            "<bytes>", video, extension=".mp4", plugin="FFMPEG", fps=int(fps), codec="libx264",
            quality=8, macro_block_size=1, pixelformat="yuv420p" if even else "yuv444p",
        )
    except Exception as exc:  # imageio/ffmpeg raise assorted types (OSError, RuntimeError, ...)
        raise BackendPayloadError(f"MP4 encoding of frames {video.shape} failed: {exc}") from exc


def decode_mp4(data: bytes, *, what: str) -> np.ndarray:
    """MP4 bytes -> (T, H, W, 3) uint8 RGB frames (imageio's ffmpeg plugin).

    Raises:
        BackendPayloadError: the bytes are not a decodable video with at least one RGB frame.
    """
    if not data:
        raise BackendPayloadError(f"{what}: empty body, expected MP4 bytes")
    try:
        frames = iio.imread(data, extension=".mp4", plugin="FFMPEG")
    except Exception as exc:  # imageio/ffmpeg raise assorted types (OSError, RuntimeError, ...)
        raise BackendPayloadError(f"{what}: {len(data)} bytes are not a decodable MP4 ({exc})") from exc
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[3] != 3 or frames.shape[0] < 1 or frames.dtype != np.uint8:
        raise BackendPayloadError(f"{what}: decoded to {frames.shape} {frames.dtype}, expected (T, H, W, 3) uint8")
    return np.ascontiguousarray(frames)


def npy_bytes(array: np.ndarray) -> bytes:
    """``numpy.save`` bytes of ``array`` (no pickles)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


def load_npy(data: bytes, *, what: str) -> np.ndarray:
    """``numpy.save`` bytes -> array (pickled object arrays are refused).

    Raises:
        BackendPayloadError: the bytes are not a ``.npy`` file of a plain numeric array.
    """
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise BackendPayloadError(f"{what}: {len(data)} bytes are not a .npy array ({exc})") from exc
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "biuf":
        raise BackendPayloadError(f"{what}: .npy holds {type(array).__name__}, expected a numeric array")
    return array


@dataclass(frozen=True)
class MultipartPart:
    """One body part of a ``multipart/mixed`` answer.

    Attributes:
        headers: header names lower-cased -> values (stripped).
        content: the part's bytes, without the CRLF that precedes the next delimiter.
    """

    headers: dict[str, str]
    content: bytes


def content_type_param(content_type: str, name: str) -> str | None:
    """Parameter ``name`` of a Content-Type header value (quotes removed), or None."""
    for piece in content_type.split(";")[1:]:
        key, sep, value = piece.partition("=")
        if sep and key.strip().lower() == name.lower():
            return value.strip().strip('"')
    return None


def parse_multipart_mixed(body: bytes, content_type: str, *, what: str) -> list[MultipartPart]:
    """Split a ``multipart/mixed`` body (RFC 2046) into its parts.

    Args:
        body: the whole response body.
        content_type: its Content-Type value, carrying ``boundary=...``.
        what: the answer being parsed, for error messages.

    Returns:
        The parts in body order (at least one).

    Raises:
        BackendPayloadError: no boundary, no part, a part without a header block,
            or no closing ``--<boundary>--`` (a truncated body).
    """
    boundary = content_type_param(content_type, "boundary")
    if not boundary:
        raise BackendPayloadError(f"{what}: Content-Type {content_type!r} has no boundary parameter")
    delimiter = b"--" + boundary.encode("latin-1")
    start = body.find(delimiter)
    if start < 0:
        raise BackendPayloadError(f"{what}: boundary {boundary!r} does not occur in the {len(body)}-byte body")
    parts: list[MultipartPart] = []
    pos = start + len(delimiter)
    for _ in range(len(body) // len(delimiter) + 1):
        if body[pos:pos + 2] == b"--":
            if not parts:
                raise BackendPayloadError(f"{what}: multipart body closes before its first part")
            return parts
        line_end = body.find(b"\r\n", pos)
        header_end = body.find(b"\r\n\r\n", pos)
        if line_end < 0 or header_end < 0:
            raise BackendPayloadError(f"{what}: part {len(parts)} has no header block (truncated body?)")
        next_delim = body.find(b"\r\n" + delimiter, header_end + 4)
        if next_delim < 0:
            raise BackendPayloadError(f"{what}: part {len(parts)} has no closing --{boundary} delimiter (truncated?)")
        headers: dict[str, str] = {}
        for line in body[line_end + 2:header_end].decode("latin-1").split("\r\n"):
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        parts.append(MultipartPart(headers=headers, content=body[header_end + 4:next_delim]))
        pos = next_delim + 2 + len(delimiter)
    raise BackendPayloadError(f"{what}: multipart body does not end with --{boundary}--")
