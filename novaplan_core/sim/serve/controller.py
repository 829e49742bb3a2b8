"""A simulated FR3 controller on NovaPlan's file handoff: it owns the MuJoCo world of a services episode.

The planning process writes one request per validated step (contract section 4); this
controller answers it the way a robot's side does: it executes the motion on the
simulated FR3 (joint impedance control in MuJoCo), renders the camera and writes the
bundle (``rgb.png``, ``depth.npy``, ``config.json``) and, last and atomically, ``READY``.

Beyond the contract's files (each an addition a real controller may ignore):

* The request names the safety-checked joint trajectory (``joint_trajectory``: an
  ``.npz`` with ``times``, ``q``, ``qd``, ``gripper``; ``joint_trajectory_sha256``). The
  controller executes exactly those samples, after checking the digest, so no motion
  runs that the planner's safety check did not see. The planner also puts a copy of the
  request into the inbox (``<root>/step_NNN/observation_request.json``), where the
  controller finds it.
* An episode starts with ``<root>/episode/reset_request.json``
  (``{"request_id", "task", "seed"}``): the controller lays the task's scene out for that
  seed and answers with the contract's initial sample (``episode/step_001/start.png``,
  ``start_depth.npy``, ``config.json``) and ``episode/READY``. A real robot's operator
  sets the scene up by hand instead.
* ``config.json`` carries ``T_world_camera`` (the camera's pose in the robot base frame,
  as an extrinsic calibration gives it), ``joint_positions`` and ``gripper_opening``.
* After every executed step the simulator's evaluator writes
  ``episode/evaluation.json``: the task's ground-truth predicates (steps satisfied,
  success). It reports; nothing in the planning process decides from it.
"""

from __future__ import annotations

import hashlib
import io
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from novaplan_core.atomic import atomic_write_bytes
from novaplan_core.backends.file_handoff import EPISODE_DIR, EVALUATION_FILE, REQUEST_COPY, RESET_REQUEST
from novaplan_core.errors import ConfigError, NovaPlanError
from novaplan_core.robot.controller import SimArmController
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import JointTrajectory
from novaplan_core.sim.tasks import make_task, world_for
from novaplan_core.sim.world import SimWorld

EVALUATION = EVALUATION_FILE
REQUEST_NAME = REQUEST_COPY
POLL_S = 0.1
"""How often the controller looks for new requests, seconds."""


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_joint_trajectory(path: Path, sha256: str | None) -> JointTrajectory:
    """The trajectory file a request names, as data (no pickle), its digest checked.

    Raises:
        ConfigError: missing file, wrong digest, or arrays that do not form a trajectory.
    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"joint trajectory {path} cannot be read: {exc}") from exc
    digest = hashlib.sha256(raw).hexdigest()
    if sha256 is not None and digest != sha256:
        raise ConfigError(f"joint trajectory {path} has sha256 {digest}; the request says {sha256}")
    with np.load(io.BytesIO(raw), allow_pickle=False) as z:
        missing = [k for k in ("times", "q", "qd", "gripper", "Ts_world_tcp") if k not in z]
        if missing:
            raise ConfigError(f"joint trajectory {path} lacks {missing}")
        return JointTrajectory(times=z["times"], q=z["q"], qd=z["qd"], gripper=z["gripper"],
                               Ts_world_tcp=z["Ts_world_tcp"])


@dataclass
class _Episode:
    request_id: str
    task: Any
    world: SimWorld
    arm: SimArmController


class SimHandoffController:
    """Serves file-handoff requests under ``root`` on the simulated FR3.

    Args:
        root: the handoff directory (``--handoff-dir`` of the planning process).
        world: the world to move before any reset arrives (``sim serve`` builds it from
            ``--task``/``--seed``); replaced by each reset.
        task_name, seed: what that first world is.
        on_world: called with each new world (the video model imagines from it).
        observe: renders the current world (``sim serve`` passes its render thread's, so one
            thread owns the GL context); default ``world.observe`` on the calling thread.
    """

    def __init__(self, root: str | Path, world: SimWorld, task_name: str, seed: int,
                 on_world: Any = None, observe: Any = None) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.on_world = on_world
        self.observe = observe
        self.lock = threading.Lock()
        task = make_task(task_name, seed)
        self.episode = _Episode("", task, world, self._arm(world))
        self.served: set[str] = set()
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-fr3-handoff", daemon=True)

    @staticmethod
    def _arm(world: SimWorld) -> SimArmController:
        return SimArmController(world.scene, world.data, Fr3Kinematics(world.model))

    def start(self) -> SimHandoffController:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout_s)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll_once()
            except NovaPlanError as exc:  # a bad request is reported and the next one served
                self.errors.append(str(exc))
            self._stop.wait(POLL_S)

    def poll_once(self) -> int:
        """Answer every pending request once; returns how many were answered."""
        answered = 0
        reset = _json(self.root / EPISODE_DIR / RESET_REQUEST)
        if isinstance(reset, dict) and isinstance(reset.get("request_id"), str) and reset["request_id"] not in self.served:
            self.served.add(reset["request_id"])
            self._reset(reset)
            answered += 1
        for req_path in sorted(self.root.glob(f"step_*/{REQUEST_NAME}")):
            req = _json(req_path)
            if not isinstance(req, dict) or not isinstance(req.get("request_id"), str):
                continue
            if req["request_id"] in self.served or req.get("status") != "awaiting_external_execution":
                continue
            self.served.add(req["request_id"])
            self._step(req_path.parent, req)
            answered += 1
        return answered

    # -- one episode -------------------------------------------------------------------------
    def _reset(self, reset: dict) -> None:
        name, seed = reset.get("task"), reset.get("seed")
        if not isinstance(name, str) or isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"reset request {reset!r}: needs a task name and an integer seed")
        task = make_task(name, seed)
        with self.lock:
            world = world_for(task, seed, self.episode.world)
            openings = getattr(task, "drawer_openings", None)
            world.reset(seed, layout=task.layout(), drawer_openings=openings() if openings else None)
            reset_watch = getattr(task, "reset_watch", None)
            if reset_watch is not None:
                reset_watch()
            self.episode = _Episode(reset["request_id"], task, world, self._arm(world))
        if self.on_world is not None:
            self.on_world(world)
        out = self.root / EPISODE_DIR
        self._write_bundle(out / "step_001", "start.png", "start_depth.npy")
        self._evaluate(step=0)
        atomic_write_bytes(out / "READY", json.dumps({"request_id": reset["request_id"]}).encode())

    def _step(self, inbox: Path, req: dict) -> None:
        ep = self.episode
        path = req.get("joint_trajectory")
        if isinstance(path, str):
            traj = load_joint_trajectory(Path(path), req.get("joint_trajectory_sha256"))
            watch = getattr(ep.task, "watch", None)

            def tick(_t: float) -> None:
                if callable(watch):
                    watch(ep.world)

            ep.arm.execute(traj, on_tick=tick, tick_every_s=0.05)
        self._write_bundle(inbox, "rgb.png", "depth.npy")
        self._evaluate(step=int(req.get("step", 0)))
        atomic_write_bytes(inbox / "READY", json.dumps({"request_id": req["request_id"]}).encode())

    def _write_bundle(self, out: Path, rgb_name: str, depth_name: str) -> None:
        obs = self.observe() if self.observe is not None else self.episode.world.observe()
        ok, png = cv2.imencode(".png", cv2.cvtColor(obs.rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ConfigError("the simulated camera's frame could not be encoded as PNG")
        atomic_write_bytes(out / rgb_name, png.tobytes())
        buf = io.BytesIO()
        np.save(buf, obs.depth.astype(np.float32), allow_pickle=False)
        atomic_write_bytes(out / depth_name, buf.getvalue())
        K = obs.intrinsics
        config = {"intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}, "depth_scale": 1.0,
                  "joint_positions": [float(v) for v in obs.q], "gripper_opening": float(obs.gripper),
                  "T_world_camera": np.asarray(obs.T_world_cam, dtype=float).tolist(),
                  "time_s": float(obs.time_s), "source": "simulated FR3 (novaplan sim serve)"}
        atomic_write_bytes(out / "config.json", json.dumps(config).encode())

    def _evaluate(self, step: int) -> None:
        ep = self.episode
        done = int(ep.task.steps_succeeded(ep.world))
        record = {"request_id": ep.request_id, "task": ep.task.name, "seed": ep.task.seed, "after_step": step,
                  "steps_total": int(ep.task.steps_total), "steps_succeeded": done,
                  "success": done >= int(ep.task.steps_total), "judged_at": time.time(),
                  "judge": "simulator ground truth (evaluation only)"}
        atomic_write_bytes(self.root / EPISODE_DIR / EVALUATION, json.dumps(record).encode())
