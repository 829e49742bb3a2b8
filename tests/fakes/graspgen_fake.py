"""An in-process stand-in for GraspGen's ZMQ server, speaking the same msgpack protocol.

It binds 127.0.0.1 on a random port. The socket is a ROUTER rather than GraspGen's REP:
the two are the same on the wire to a REQ client, but a ROUTER may leave a request
unanswered (the ``"slow"`` knob) and still serve the next one, which a REP socket cannot.

Grasps are generated for a box-like cloud the way GraspGen would report a top-down grasp:
poses in the cloud's own frame, approach (+Z) along world -z, closing (+X) across the
footprint's narrower side, and the pose origin at the gripper *base*, ``gripper_depth_m``
above the TCP (the pad centre), which sits ``grasp_depth_m`` below the top face.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zmq

from novaplan_core.backends.graspgen_zmq import FIELDS, pack, unpack

MODES = ("ok", "slow", "malformed", "wrong_shapes", "nonfinite", "garbage", "error", "bad_conf")


def top_down_grasps(points: np.ndarray, count: int, *, gripper_depth_m: float, grasp_depth_m: float = 0.02,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(count, 4, 4) GraspGen-style base poses and (count,) confidences for a box cloud (N, 3)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, half = (lo + hi) / 2.0, (hi - lo) / 2.0
    yaw0 = 0.0 if half[0] <= half[1] else np.pi / 2.0
    Ts = np.tile(np.eye(4), (count, 1, 1))
    jitter = rng.uniform(-0.25, 0.25, size=(count, 2)) * half[:2]
    yaw = yaw0 + rng.uniform(-0.1, 0.1, size=count) + np.pi * rng.integers(0, 2, size=count)
    x = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(count)], axis=1)
    z = np.tile([0.0, 0.0, -1.0], (count, 1))
    Ts[:, :3, 0], Ts[:, :3, 1], Ts[:, :3, 2] = x, np.cross(z, x), z
    tcp = np.c_[centre[:2] + jitter, np.full(count, hi[2] - min(grasp_depth_m, half[2]))]
    Ts[:, :3, 3] = tcp - gripper_depth_m * z  # the base sits behind the TCP along the approach
    off = np.linalg.norm(jitter / np.maximum(half[:2], 1e-6), axis=1) / np.sqrt(2 * 0.25**2)
    conf = 1.0 - 0.5 * np.clip(off, 0.0, 1.0)
    return Ts.astype(np.float32), conf.astype(np.float32)


class FakeGraspGenServer:
    """GraspGen ZMQ server on a background thread.

    Args:
        mode: one of ``MODES``, applied to the actions in ``affects``; switchable at run time.
            "slow" never answers; "malformed" drops "confidences"; "wrong_shapes" sends (G, 3, 4)
            grasps; "nonfinite" puts a NaN in; "garbage" sends bytes that are not msgpack;
            "error" answers ``{"error": ...}``; "bad_conf" sends confidences of 5.
        gripper_depth_m: distance from the reported pose origin to the pad centre along +Z, metres.
        gripper_name: reported by "metadata".
        lifetime_s: the thread stops on its own after this long.
    """

    def __init__(self, mode: str = "ok", *, gripper_depth_m: float = 0.13, gripper_name: str = "fake_parallel_jaw",
                 affects: tuple[str, ...] = ("infer",), lifetime_s: float = 30.0, seed: int = 0) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r}; expected one of {MODES}")
        self.mode = mode
        self.affects = affects
        self.gripper_depth_m = gripper_depth_m
        self.gripper_name = gripper_name
        self.lifetime_s = lifetime_s
        self.requests: list[dict] = []
        """Every decoded request, in arrival order."""
        self._rng = np.random.default_rng(seed)
        self._ctx: zmq.Context = zmq.Context.instance()  # shared: a private context collected with its socket hangs in term()
        self._sock = self._ctx.socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        self.port = self._sock.bind_to_random_port("tcp://127.0.0.1")
        self.endpoint = f"tcp://127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="fake-graspgen", daemon=True)

    def start(self) -> FakeGraspGenServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close(linger=0)  # idempotent; the thread closes it too when it ran

    def __enter__(self) -> FakeGraspGenServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _serve(self) -> None:
        deadline = time.monotonic() + self.lifetime_s
        try:
            while not self._stop.is_set() and time.monotonic() < deadline:
                if not self._sock.poll(20, zmq.POLLIN):
                    continue
                *envelope, frame = self._sock.recv_multipart()
                reply = self._reply(frame)
                if reply is not None:
                    self._sock.send_multipart([*envelope, reply])
        finally:
            self._sock.close(linger=0)

    def _reply(self, frame: bytes) -> bytes | None:
        try:
            request = unpack(frame)
        except Exception as exc:  # noqa: BLE001 - a fake server answers every bad frame
            return pack({FIELDS.error: f"undecodable request: {exc}"})
        self.requests.append(request)
        action = request.get(FIELDS.action)
        mode = self.mode if action in self.affects else "ok"
        if mode == "slow":
            return None
        if mode == "garbage":
            return b"\xc1 this is not msgpack"
        if mode == "error":
            return pack({FIELDS.error: f"fake failure on {action}"})
        if action == FIELDS.health:
            return pack({FIELDS.status: FIELDS.status_ok})
        if action == FIELDS.metadata:
            return pack({FIELDS.gripper_name: self.gripper_name, FIELDS.model_name: "fake-diffusion-discriminator",
                         "gripper_config": "fake.yml", "scale": 1.0})
        if action != FIELDS.infer:
            return pack({FIELDS.error: f"Unknown action: {action}"})
        cloud = np.asarray(request.get(FIELDS.point_cloud), dtype=np.float32)
        if cloud.ndim != 2 or cloud.shape[1] != 3:
            return pack({FIELDS.error: f"point_cloud must be (N, 3), got {cloud.shape}"})
        topk = int(request.get(FIELDS.topk, -1))
        Ts, conf = top_down_grasps(cloud, topk if topk > 0 else 100, gripper_depth_m=self.gripper_depth_m,
                                   rng=self._rng)
        reply = {FIELDS.grasps: Ts, FIELDS.confidences: conf, FIELDS.num_grasps: len(Ts), "timing": {"infer_ms": 1.0}}
        if mode == "malformed":
            del reply[FIELDS.confidences]
        elif mode == "wrong_shapes":
            reply[FIELDS.grasps] = Ts[:, :3, :]
        elif mode == "nonfinite":
            Ts[0, 0, 3] = np.nan
        elif mode == "bad_conf":
            reply[FIELDS.confidences] = np.full_like(conf, 5.0)
        return pack(reply)
