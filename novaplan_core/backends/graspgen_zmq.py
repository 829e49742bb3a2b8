"""GraspProposer adapter for NVlabs GraspGen's ZMQ inference server.

Wire protocol (read off GraspGen's ``grasp_gen/serving/zmq_server.py``; every field name
lives in ``FIELDS`` so a server variant is one edit away):

* Transport: one ZMQ REQ socket connected to the server's REP socket (default
  ``tcp://127.0.0.1:5556``, or ``$NOVAPLAN_GRASPGEN_ENDPOINT``). Each message is one
  msgpack frame of at most ``max_message_bytes`` (``zmq.MAXMSGSIZE``: a larger reply
  drops the connection instead of filling memory). Numpy arrays travel as msgpack-numpy's
  records (the server calls ``msgpack_numpy.patch()``): a map ``{b"nd": True, b"type":
  "<f4", b"kind": b"", b"shape": [G, 4, 4], b"data": <bytes>}``. This client writes and
  reads those records itself and never calls msgpack-numpy's decoder, which unpickles
  records of kind ``b"O"`` (code from the network). ``unpack`` builds arrays only from
  an allow-listed numeric dtype, a shape of non-negative integers and exactly
  ``prod(shape) * itemsize`` data bytes (``numpy.frombuffer``); anything else is a
  ``BackendPayloadError``.
* ``{"action": "health"}`` -> ``{"status": "ok"}``.
* ``{"action": "metadata"}`` -> ``{"gripper_name", "model_name", "gripper_config", "scale"}``.
* ``{"action": "infer", "point_cloud": (N, 3) float32, "num_grasps", "topk_num_grasps",
  "grasp_threshold", "min_grasps", ...}`` -> ``{"grasps": (G, 4, 4) float32,
  "confidences": (G,) float32, "num_grasps": G, "timing": {...}}``.
* Any failure on the server side -> ``{"error": "<text>"}``.

Frames and conventions (assumptions, each adjustable):

* The cloud is sent in the object's centroid frame (world axes, origin at the centroid).
  GraspGen's sampler subtracts the cloud mean itself and adds it back to the grasp
  translations, so the centring is idempotent for it; it also keeps float32 exact for
  clouds far from the world origin. The client adds the centroid back.
* A GraspGen grasp pose is its gripper *base* frame: +Z approach, +X closing (ACRONYM
  style), origin at the gripper's mounting base. Ours is the TCP between the pads, also
  +Z approach and +X closing, 0.13 m past the flange. So
  ``T_world_tcp = T_world_graspgen @ T_offset`` with ``T_offset`` a translation of
  ``tcp_offset_m`` along +Z (default 0.13 m: the server's gripper base sits at our
  flange) followed by a yaw of ``closing_yaw_rad`` about +Z (default 0: the closing axes
  agree). Set ``tcp_offset_m`` to the served gripper's base-to-pad-centre depth, or 0 if
  its poses are already TCP poses.
* Confidences are the discriminator's scores in [0, 1]; values outside [0, 1] by more
  than ``_CONF_TOL`` are a payload error (they would be logits: another contract).
* The server returns no widths; ``widths_m`` is the cloud's extent along each closing
  axis within the pads' lateral slab (the whole cloud's extent when the slab is empty).
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import zmq

from novaplan_core.errors import (
    BackendError,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
    GraspError,
)
from novaplan_core.grasping.grasp_set import GraspSet
from novaplan_core.grasping.gripper_model import PAD_HALF, TCP_OFFSET_M

ENDPOINT_ENV = "NOVAPLAN_GRASPGEN_ENDPOINT"
DEFAULT_ENDPOINT = "tcp://127.0.0.1:5556"
_CONF_TOL = 1e-3
"""Slack on the [0, 1] confidence range before a reply counts as malformed."""
_ROT_TOL = 1e-2
"""Largest |R^T R - I| entry accepted in a returned rotation (float32 on the wire)."""
_WIDTH_POINTS = 2000
"""At most this many cloud points are used to measure widths."""
_MIN_POINTS = 10
DEFAULT_MAX_MESSAGE_BYTES = 32 * 1024 * 1024
"""Largest reply accepted (``zmq.MAXMSGSIZE``), bytes: 5000 grasps are 0.3 MB, so this is generous."""
ALLOWED_DTYPES = frozenset(np.dtype(t).str for t in (
    "?", "i1", "u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f2", "<f4", "<f8",
    ">i2", ">u2", ">i4", ">u4", ">i8", ">u8", ">f2", ">f4", ">f8"))
"""Array dtypes a reply may carry (numpy's ``dtype.str``): booleans, integers and floats only."""
_DTYPE_RE = re.compile(r"^[<>|=][biuf][1248]$")
_MAX_NDIM = 8


@dataclass(frozen=True)
class GraspGenFields:
    """Every name the wire protocol uses, in one place."""

    action: str = "action"
    health: str = "health"
    metadata: str = "metadata"
    infer: str = "infer"
    status: str = "status"
    status_ok: str = "ok"
    error: str = "error"
    point_cloud: str = "point_cloud"
    num_grasps: str = "num_grasps"
    topk: str = "topk_num_grasps"
    threshold: str = "grasp_threshold"
    min_grasps: str = "min_grasps"
    grasps: str = "grasps"
    confidences: str = "confidences"
    gripper_name: str = "gripper_name"
    model_name: str = "model_name"


FIELDS = GraspGenFields()


@dataclass(frozen=True)
class GraspGenMetadata:
    """What the server says about the model it serves."""

    gripper_name: str
    """E.g. "robotiq_2f_140" or "franka_panda"; "" if the server did not say."""
    model_name: str
    raw: dict
    """The whole metadata reply."""


def _encode(obj: Any) -> Any:
    """msgpack ``default`` hook: a numeric numpy array or scalar as msgpack-numpy's record."""
    if isinstance(obj, np.ndarray | np.generic) and np.dtype(obj.dtype).str in ALLOWED_DTYPES:
        arr = np.asarray(obj)
        if isinstance(obj, np.generic):
            return {b"nd": False, b"type": arr.dtype.str, b"data": arr.tobytes()}
        return {b"nd": True, b"type": arr.dtype.str, b"kind": b"", b"shape": list(arr.shape),
                b"data": np.ascontiguousarray(arr).tobytes()}
    raise TypeError(f"cannot send {type(obj).__name__} (dtype {getattr(obj, 'dtype', None)}) to GraspGen; "
                    f"allowed: numpy arrays of {sorted(ALLOWED_DTYPES)}, and msgpack's own types")


def _dtype_of(record: dict) -> np.dtype:
    descr = record.get(b"type")
    kind = record.get(b"kind", b"")
    if kind not in (b"", "") or not isinstance(descr, str) or not _DTYPE_RE.match(descr):
        raise BackendPayloadError(f"GraspGen array record has type {descr!r} (kind {kind!r}); allowed: "
                                  f"{sorted(ALLOWED_DTYPES)} (object and structured arrays are refused)")
    dtype = np.dtype(descr)
    if dtype.str not in ALLOWED_DTYPES:
        raise BackendPayloadError(f"GraspGen array record has dtype {descr!r}; allowed: {sorted(ALLOWED_DTYPES)}")
    return dtype


def _decode(obj: dict) -> Any:
    """msgpack ``object_hook``: an array record -> a read-only-free copy of its array; other maps as they are."""
    if b"nd" not in obj:
        if b"complex" in obj:
            raise BackendPayloadError("GraspGen reply carries a complex-number record; none is part of the protocol")
        return obj
    data = obj.get(b"data")
    if not isinstance(data, bytes):
        raise BackendPayloadError(f"GraspGen array record data is {type(data).__name__}; expected bytes")
    dtype = _dtype_of(obj)
    if obj[b"nd"] is False:
        if len(data) != dtype.itemsize:
            raise BackendPayloadError(f"GraspGen scalar record of {dtype.str} has {len(data)} bytes; "
                                      f"expected {dtype.itemsize}")
        return np.frombuffer(data, dtype=dtype)[0]
    if obj[b"nd"] is not True:
        raise BackendPayloadError(f"GraspGen array record has nd={obj[b'nd']!r}; expected true or false")
    shape = obj.get(b"shape")
    if (not isinstance(shape, list | tuple) or len(shape) > _MAX_NDIM
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise BackendPayloadError(f"GraspGen array record has shape {shape!r}; expected at most {_MAX_NDIM} "
                                  "non-negative integers")
    count = math.prod(shape)
    if count * dtype.itemsize != len(data):
        raise BackendPayloadError(f"GraspGen array record of shape {tuple(shape)} {dtype.str} needs "
                                  f"{count * dtype.itemsize} bytes; it has {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def pack(message: Any) -> bytes:
    """One msgpack frame, numpy arrays as msgpack-numpy's records (numeric dtypes only)."""
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(frame: bytes) -> Any:
    """Inverse of ``pack``, as data only: no pickle, arrays only from checked records.

    Raises:
        BackendPayloadError: an array record with a refused dtype, a bad shape or the wrong byte count;
            a frame that is not msgpack.
    """
    try:
        return msgpack.unpackb(frame, object_hook=_decode, raw=False)
    except BackendPayloadError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types
        raise BackendPayloadError(f"GraspGen frame of {len(frame)} bytes is not msgpack ({type(exc).__name__}: "
                                  f"{exc})") from exc


def offset_transform(tcp_offset_m: float, closing_yaw_rad: float = 0.0) -> np.ndarray:
    """T_graspgen_tcp (4, 4): our TCP frame expressed in GraspGen's grasp frame.

    Args:
        tcp_offset_m: distance from GraspGen's grasp-frame origin to our TCP along its +Z, metres.
        closing_yaw_rad: rotation about +Z taking GraspGen's closing axis to our +X, radians.
    """
    c, s = np.cos(closing_yaw_rad), np.sin(closing_yaw_rad)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[2, 3] = tcp_offset_m
    return T


def graspgen_to_tcp(Ts_graspgen: np.ndarray, T_offset: np.ndarray) -> np.ndarray:
    """Map (G, 4, 4) GraspGen grasp poses to our (G, 4, 4) T_world_tcp = T_graspgen @ T_offset."""
    return np.asarray(Ts_graspgen, dtype=float) @ T_offset


def _closing_widths(points: np.ndarray, Ts_world_tcp: np.ndarray) -> np.ndarray:
    """(G,) extent of ``points`` (N, 3, world) along each grasp's closing axis near the pads, metres."""
    if len(points) > _WIDTH_POINTS:
        points = points[np.random.default_rng(0).choice(len(points), _WIDTH_POINTS, replace=False)]
    widths = np.zeros(len(Ts_world_tcp))
    chunk = max(1, (1 << 20) // max(len(points), 1))
    for a in range(0, len(Ts_world_tcp), chunk):
        T = Ts_world_tcp[a:a + chunk]
        local = np.einsum("gji,gnj->gni", T[:, :3, :3], points[None] - T[:, None, :3, 3])
        x = local[..., 0]
        slab = (np.abs(local[..., 1]) <= PAD_HALF[1]) & (np.abs(local[..., 2]) <= PAD_HALF[2])
        lo = np.where(slab, x, np.inf).min(axis=1)
        hi = np.where(slab, x, -np.inf).max(axis=1)
        full = x.max(axis=1) - x.min(axis=1)
        widths[a:a + chunk] = np.where(slab.sum(axis=1) >= 2, hi - lo, full)
    return np.maximum(widths, 0.0)


class GraspGenZMQClient:
    """GraspProposer backed by a GraspGen ZMQ server.

    Args:
        endpoint: ZMQ endpoint; None reads ``$NOVAPLAN_GRASPGEN_ENDPOINT``, else ``tcp://127.0.0.1:5556``.
        timeout_s: wait for each reply (and for the connection on send), seconds, > 0.
        retries: extra attempts after a timeout, each on a fresh socket (>= 0).
        deadline_s: total budget of one request with all its attempts, seconds; None:
            ``timeout_s * (1 + retries)``.
        max_message_bytes: largest reply accepted (``zmq.MAXMSGSIZE``), bytes (default
            ``DEFAULT_MAX_MESSAGE_BYTES``).
        tcp_offset_m: GraspGen grasp-frame origin to our TCP along +Z, metres (module docstring).
        closing_yaw_rad: yaw about +Z from GraspGen's closing axis to ours, radians.
        num_grasps: grasps the server samples per inference pass (before its top-k).
        infer_options: extra or overriding ``infer`` request fields, sent as given.
    """

    name = "graspgen"

    def __init__(
        self, endpoint: str | None = None, timeout_s: float = 10.0, retries: int = 1, *,
        tcp_offset_m: float = TCP_OFFSET_M, closing_yaw_rad: float = 0.0, num_grasps: int = 5000,
        infer_options: Mapping[str, Any] | None = None, deadline_s: float | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        if not np.isfinite(timeout_s) or timeout_s <= 0:
            raise ConfigError(f"GraspGen timeout_s={timeout_s}; expected a finite value > 0 s")
        if int(retries) < 0 or int(num_grasps) < 1:
            raise ConfigError(f"GraspGen retries={retries}, num_grasps={num_grasps}; expected >= 0 and >= 1")
        if not np.isfinite(tcp_offset_m) or not np.isfinite(closing_yaw_rad):
            raise ConfigError(f"GraspGen tcp_offset_m={tcp_offset_m}, closing_yaw_rad={closing_yaw_rad}; "
                               "expected finite values")
        if deadline_s is not None and not (np.isfinite(deadline_s) and deadline_s > 0):
            raise ConfigError(f"GraspGen deadline_s={deadline_s}; expected a finite value > 0 s, or None")
        if int(max_message_bytes) < 1024:
            raise ConfigError(f"GraspGen max_message_bytes={max_message_bytes}; expected >= 1024 bytes")
        self.deadline_s = float(deadline_s) if deadline_s is not None else float(timeout_s) * (int(retries) + 1)
        self.max_message_bytes = int(max_message_bytes)
        self.endpoint = endpoint or os.environ.get(ENDPOINT_ENV) or DEFAULT_ENDPOINT
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.num_grasps = int(num_grasps)
        self.T_offset = offset_transform(tcp_offset_m, closing_yaw_rad)
        self.infer_options = dict(infer_options or {})
        # The process's shared context, never a private one: a private context collected by the garbage
        # collector together with its socket blocks forever in term() (the socket's weak reference is
        # cleared first, so the context cannot close it). Each client closes only its own socket.
        self._ctx: zmq.Context = zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._lock = threading.Lock()
        self._healthy = False

    # ------------------------------------------------------------------ transport

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            s = self._ctx.socket(zmq.REQ)
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.IMMEDIATE, 1)  # send waits for a live connection instead of queueing
            s.setsockopt(zmq.SNDTIMEO, int(self.timeout_s * 1000))
            s.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
            try:
                s.connect(self.endpoint)
            except zmq.ZMQError as exc:
                s.close(linger=0)
                raise BackendUnavailable(f"GraspGen endpoint {self.endpoint!r} cannot be connected ({exc}); "
                                         "expected e.g. 'tcp://127.0.0.1:5556'") from exc
            self._sock = s
        return self._sock

    def _drop_socket(self) -> None:
        """Close the socket: a REQ socket whose reply was lost cannot send again."""
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def request(self, message: dict) -> dict:
        """Send one request and return the decoded reply dict.

        Raises:
            BackendUnavailable: no connection to the endpoint within ``timeout_s`` on any attempt.
            BackendTimeout: no reply within ``timeout_s`` on each of the 1 + ``retries`` attempts.
            BackendPayloadError: the reply is not a msgpack dict, or carries a refused array record.
            BackendError: the server answered ``{"error": ...}``.
        """
        action = message.get(FIELDS.action, "?")
        frame = pack(message)
        lost = "no reply"
        raw: bytes | None = None
        with self._lock:
            end = time.monotonic() + self.deadline_s
            for _attempt in range(self.retries + 1):
                wait_ms = int(min(self.timeout_s, end - time.monotonic()) * 1000)
                if wait_ms <= 0:
                    break
                sock = self._socket()
                try:
                    sock.send(frame)
                    if sock.poll(wait_ms, zmq.POLLIN):
                        raw = sock.recv()
                        break
                except zmq.Again:
                    self._drop_socket()
                    lost = "no connection"
                    continue
                except zmq.ZMQError as exc:
                    self._drop_socket()
                    raise BackendUnavailable(f"GraspGen at {self.endpoint}: socket error on {action!r} ({exc})") from exc
                self._drop_socket()
                lost = "no reply"
            if raw is None:
                what = (f"GraspGen at {self.endpoint}: {lost} to {action!r} within {self.timeout_s:g} s per attempt "
                        f"and {self.deadline_s:g} s in all, on up to {self.retries + 1} attempt(s)")
                self._healthy = False  # check health again before the next inference
                if lost == "no connection":
                    raise BackendUnavailable(what + "; is the server running and the endpoint right?")
                raise BackendTimeout(what + f" (a reply over max_message_bytes={self.max_message_bytes} is dropped)")
        try:
            reply = unpack(raw)
        except BackendPayloadError as exc:
            raise BackendPayloadError(f"GraspGen at {self.endpoint}: reply to {action!r}: {exc}") from exc
        if not isinstance(reply, dict):
            raise BackendPayloadError(
                f"GraspGen at {self.endpoint}: reply to {action!r} is a {type(reply).__name__}; expected a dict")
        if FIELDS.error in reply:
            raise BackendError(f"GraspGen at {self.endpoint} failed {action!r}: {reply[FIELDS.error]}")
        return reply

    def close(self) -> None:
        """Close the client's socket (the shared ZMQ context stays for other clients); idempotent."""
        with self._lock:
            self._drop_socket()

    def __enter__(self) -> GraspGenZMQClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ actions

    def health(self) -> bool:
        """Ask the server whether it is up; True when it answers ``{"status": "ok"}``.

        Raises:
            BackendUnavailable: the server answers with another status (or not at all).
            BackendTimeout: no answer in time.
        """
        reply = self.request({FIELDS.action: FIELDS.health})
        status = reply.get(FIELDS.status)
        if status != FIELDS.status_ok:
            raise BackendUnavailable(f"GraspGen at {self.endpoint}: health {FIELDS.status!r} is {status!r}; "
                                     f"expected {FIELDS.status_ok!r}")
        self._healthy = True
        return True

    def metadata(self) -> GraspGenMetadata:
        """The served gripper and model names (plus the raw reply)."""
        reply = self.request({FIELDS.action: FIELDS.metadata})
        return GraspGenMetadata(
            gripper_name=str(reply.get(FIELDS.gripper_name, "")), model_name=str(reply.get(FIELDS.model_name, "")),
            raw=reply,
        )

    def propose(self, object_points: np.ndarray, num_candidates: int) -> GraspSet:
        """Grasp candidates for one object.

        Args:
            object_points: (N, 3) object surface points, world frame, metres; N >= 10 finite
                rows (non-finite rows are dropped).
            num_candidates: most candidates to return (the server's top-k), >= 1.

        Returns:
            ``GraspSet`` in our convention (T_world_tcp, TCP between the pads), sorted by
            confidence, at most ``num_candidates`` long.

        Raises:
            GraspError: ``object_points`` has the wrong shape or too few finite rows.
            BackendTimeout, BackendUnavailable, BackendError: see ``request``.
            BackendPayloadError: missing keys, wrong shapes or non-finite values in the reply.
        """
        pts = np.asarray(object_points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise GraspError(f"object_points has shape {pts.shape}; expected (N, 3)")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) < _MIN_POINTS or int(num_candidates) < 1:
            raise GraspError(f"{len(pts)} finite object points, num_candidates={num_candidates}; "
                             f"expected >= {_MIN_POINTS} and >= 1")
        if not self._healthy:
            self.health()
        centroid = pts.mean(axis=0)
        k = int(num_candidates)
        message = {
            FIELDS.action: FIELDS.infer,
            FIELDS.point_cloud: np.ascontiguousarray(pts - centroid, dtype=np.float32),
            FIELDS.num_grasps: self.num_grasps, FIELDS.topk: k, FIELDS.threshold: -1.0, FIELDS.min_grasps: k,
            **self.infer_options,
        }
        Ts_centroid, conf = self._parse_grasps(self.request(message))
        order = np.argsort(-conf, kind="stable")[:k]
        Ts_centroid, conf = Ts_centroid[order], conf[order]
        Ts_centroid[:, :3, 3] += centroid
        Ts = graspgen_to_tcp(Ts_centroid, self.T_offset)
        return GraspSet(Ts, _closing_widths(pts, Ts), conf)

    def _parse_grasps(self, reply: dict) -> tuple[np.ndarray, np.ndarray]:
        """Validated ((G, 4, 4) grasp poses, (G,) confidences in [0, 1]) from an infer reply."""
        where = f"GraspGen at {self.endpoint}: infer reply"
        for key in (FIELDS.grasps, FIELDS.confidences):
            if key not in reply:
                raise BackendPayloadError(f"{where} lacks {key!r}; has {sorted(map(str, reply))}")
        try:
            Ts = np.array(reply[FIELDS.grasps], dtype=float)
            conf = np.array(reply[FIELDS.confidences], dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise BackendPayloadError(f"{where}: {FIELDS.grasps!r}/{FIELDS.confidences!r} are not numeric "
                                      f"arrays ({exc})") from exc
        if Ts.size == 0 and conf.size == 0:
            return np.zeros((0, 4, 4)), np.zeros(0)
        if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
            raise BackendPayloadError(f"{where}: {FIELDS.grasps!r} has shape {Ts.shape}; expected (G, 4, 4)")
        if conf.shape != (len(Ts),):
            raise BackendPayloadError(f"{where}: {FIELDS.confidences!r} has shape {conf.shape}; "
                                      f"expected ({len(Ts)},), one per grasp")
        if not (np.all(np.isfinite(Ts)) and np.all(np.isfinite(conf))):
            raise BackendPayloadError(f"{where}: {FIELDS.grasps!r} or {FIELDS.confidences!r} has non-finite values")
        if conf.min() < -_CONF_TOL or conf.max() > 1.0 + _CONF_TOL:
            raise BackendPayloadError(f"{where}: {FIELDS.confidences!r} spans [{conf.min():.4g}, {conf.max():.4g}]; "
                                      "expected scores in [0, 1]")
        R = Ts[:, :3, :3]
        err = np.abs(np.einsum("gji,gjk->gik", R, R) - np.eye(3)).max(axis=(1, 2))
        if err.max() > _ROT_TOL or np.linalg.det(R).min() <= 0:
            raise BackendPayloadError(f"{where}: {FIELDS.grasps!r}[{int(err.argmax())}] has no proper rotation "
                                      f"(|R^T R - I| up to {err.max():.3g}); expected rigid transforms")
        U, _, Vt = np.linalg.svd(R)
        Ts[:, :3, :3] = U @ Vt  # re-orthonormalise the float32 rotations
        Ts[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
        return Ts, np.clip(conf, 0.0, 1.0)
