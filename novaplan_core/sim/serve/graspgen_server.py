"""A GraspGen-compatible ZMQ server whose model is the core's antipodal grasp sampler.

GraspGen serves a diffusion grasp generator over ZMQ (REP socket, msgpack frames with
numpy arrays as msgpack-numpy records): ``health``, ``metadata`` and ``infer`` actions.
This server speaks the same protocol, decoding requests as data only (the client
module's ``unpack``: numeric array records, no pickle) and answering GraspGen's
convention: poses in the request cloud's frame with the origin at the gripper base,
``tcp_offset_m`` behind the pad centre along the approach (+Z).
"""

from __future__ import annotations

import threading

import numpy as np
import zmq

from novaplan_core.backends.graspgen_zmq import DEFAULT_MAX_MESSAGE_BYTES, FIELDS, offset_transform, pack, unpack
from novaplan_core.config import GraspConfig
from novaplan_core.errors import NovaPlanError
from novaplan_core.grasping.gripper_model import TCP_OFFSET_M
from novaplan_core.grasping.proposer import AntipodalGraspProposer

POLL_MS = 100
"""How often the serving loop looks at its stop flag, milliseconds."""
MAX_GRASPS = 20000
"""Most grasps one ``infer`` may ask for."""


class SimGraspGenServer:
    """GraspGen's ZMQ protocol on ``endpoint``, answered by ``AntipodalGraspProposer``.

    Args:
        endpoint: where to bind, e.g. ``tcp://127.0.0.1:5556``.
        cfg: grasp configuration (gripper stroke, candidate count default).
        tcp_offset_m: base-to-pad-centre depth of the reported gripper, metres.
        seed: seeds the sampler (each request advances it).
    """

    def __init__(self, endpoint: str, cfg: GraspConfig | None = None, *, tcp_offset_m: float = TCP_OFFSET_M,
                 seed: int = 0):
        self.cfg = cfg or GraspConfig()
        self.proposer = AntipodalGraspProposer.from_config(self.cfg)
        self.T_tcp_base = np.linalg.inv(offset_transform(tcp_offset_m))
        self._rng = np.random.default_rng(seed)
        self._ctx: zmq.Context = zmq.Context.instance()  # shared: a private context collected with its socket hangs in term()
        self._sock = self._ctx.socket(zmq.REP)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.MAXMSGSIZE, DEFAULT_MAX_MESSAGE_BYTES)
        self._sock.bind(endpoint)
        self.endpoint = endpoint
        self.requests = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-graspgen", daemon=True)

    def start(self) -> SimGraspGenServer:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout_s)
        self._sock.close(linger=0)

    def _serve(self) -> None:
        while not self._stop.is_set():
            if not self._sock.poll(POLL_MS, zmq.POLLIN):
                continue
            frame = self._sock.recv()
            self.requests += 1
            self._sock.send(self.reply(frame))

    def reply(self, frame: bytes) -> bytes:
        """The reply frame to one request frame (errors as ``{"error": ...}``, as GraspGen answers)."""
        try:
            request = unpack(frame)
        except NovaPlanError as exc:
            return pack({FIELDS.error: f"undecodable request: {exc}"})
        if not isinstance(request, dict):
            return pack({FIELDS.error: f"a request is a map with {FIELDS.action!r}; got {type(request).__name__}"})
        action = request.get(FIELDS.action)
        if action == FIELDS.health:
            return pack({FIELDS.status: FIELDS.status_ok})
        if action == FIELDS.metadata:
            return pack({FIELDS.gripper_name: "simulated_parallel_jaw_85mm", FIELDS.model_name: "antipodal-sampler",
                         "backend": "simulated"})
        if action != FIELDS.infer:
            return pack({FIELDS.error: f"Unknown action: {action!r}; actions: health, metadata, infer"})
        cloud = np.asarray(request.get(FIELDS.point_cloud), dtype=float)
        if cloud.ndim != 2 or cloud.shape[1] != 3 or not np.all(np.isfinite(cloud)):
            return pack({FIELDS.error: f"point_cloud must be finite (N, 3); got shape {cloud.shape}"})
        topk = request.get(FIELDS.topk, -1)
        count = request.get(FIELDS.num_grasps, self.cfg.num_candidates)
        if not isinstance(count, int) or not 1 <= count <= MAX_GRASPS:
            return pack({FIELDS.error: f"num_grasps={count!r}; allowed 1..{MAX_GRASPS}"})
        try:
            grasps = self.proposer.propose(cloud, num_candidates=count, rng=self._rng)
        except NovaPlanError as exc:
            return pack({FIELDS.error: f"no grasps: {exc}"})
        order = np.argsort(-grasps.confidence, kind="stable")
        if isinstance(topk, int) and topk > 0:
            order = order[:topk]
        Ts = (grasps.Ts_world_tcp[order] @ self.T_tcp_base).astype(np.float32)
        conf = grasps.confidence[order].astype(np.float32)
        return pack({FIELDS.grasps: Ts, FIELDS.confidences: conf, FIELDS.num_grasps: len(Ts)})
