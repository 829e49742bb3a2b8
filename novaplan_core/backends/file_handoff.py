"""Robot adapter for NovaPlan's file handoff to an external robot controller (contract §4, §5).

One ``execute`` call is one round of the filesystem protocol:

1. Write ``<run>/step_NNN/execution_step/relative_ee_transforms.npy`` (float64 (T, 4, 4),
   entry 0 identity, camera-frame left deltas in metres, §5) and, when given,
   ``relative_ee_frame_indices.npy`` (int64 (T,)); both atomically (temp + rename).
2. Write ``<run>/step_NNN/observation_request.json`` (``REQUEST_KEYS``, a fresh uuid4-hex
   ``request_id``) unless a pending one with the same id, transform path and sha256 is
   there: that one is kept, so a call after a timeout resumes the same request.
3. Poll ``<root>/step_NNN/READY`` every ``poll_s`` for up to ``wait_s``; a READY that is
   missing, unparsable or names another ``request_id`` is ignored.
4. Read the bundle: ``rgb.png`` (required), ``depth.npy`` (float metres, channel 0 if 3-D)
   or else ``depth.png`` x ``depth_scale``, and ``config.json`` (else ``intrinsics.json``).
5. Rewrite the request with status ``observation_consumed`` and ``consumed_at``.

Assumptions beyond the contract (each local to one helper):

* ``root`` defaults to ``<run>/external_observations``; the observation id is
  ``step_NNN`` from the caller's 1-based step (recovery ids are not produced here).
* ``required`` lists ``rgb.png`` and ``READY``; ``optional`` lists the depth and config files.
* A bundle without depth yields an all-zero depth (0 = invalid, as ``Observation`` defines).
  Intrinsics missing from the bundle fall back to the constructor's ``intrinsics``; with
  neither, the bundle is rejected. Width and height are the RGB image's.
* Non-finite or negative depth becomes 0. Config ``gripper_opening`` (metres) is taken as
  ``Observation.gripper`` unchanged; ``joint_positions`` must have 7 entries (radians).
  ``time_s`` is the RGB file's modification time (Unix seconds).
"""

from __future__ import annotations

import hashlib
import io
import json
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from novaplan_core.atomic import atomic_write_bytes, atomic_write_json
from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import BackendPayloadError, BackendTimeout, ConfigError
from novaplan_core.types import Observation

STATUS_AWAITING = "awaiting_external_execution"
STATUS_CONSUMED = "observation_consumed"
REQUEST_KEYS = (
    "status", "step", "observation_id", "request_id", "relative_ee_transforms", "relative_ee_transforms_sha256",
    "write_bundle_to", "required", "optional", "depth_requirement", "atomicity", "requested_at",
)
"""Keys of a pending request file, in the order written (``consumed_at`` is added on consumption)."""
REQUIRED_FILES = ("rgb.png", "READY")
OPTIONAL_FILES = ("depth.npy", "depth.png", "config.json", "intrinsics.json")
DEPTH_REQUIREMENT = (
    "depth.npy: float metres, HxW (channel 0 is used if HxWxC), preferred; else depth.png: single-channel "
    "integer units times depth_scale (config.json, metres per unit, default 0.001). Same HxW as rgb.png. "
    "Needed (with intrinsics in config.json) to ground another step; rgb.png alone suffices for terminal "
    "verification."
)
ATOMICITY = (
    "Write every bundle file first. Write READY last and atomically (a temp file in the same directory, "
    'then rename it to READY), containing {"request_id": "<request_id of this request>"}.'
)
REQUEST_COPY = "observation_request.json"
"""The request's copy in the inbox (``<root>/step_NNN/``), where a controller watching the handoff directory looks."""
EPISODE_DIR = "episode"
"""``<root>/episode/``: the reset request, the initial sample and a simulator's evaluation."""
RESET_REQUEST = "reset_request.json"
EVALUATION_FILE = "evaluation.json"
DEFAULT_DEPTH_SCALE = 0.001
_IDENTITY_TOL = 1e-6


@dataclass(frozen=True)
class BundleNames:
    """File names of one observation bundle."""

    rgb: str
    depth_npy: str
    depth_png: str
    configs: tuple[str, ...]
    """Config files; the first that exists is read."""


BUNDLE = BundleNames("rgb.png", "depth.npy", "depth.png", ("config.json", "intrinsics.json"))
INITIAL_SAMPLE = BundleNames("start.png", "start_depth.npy", "start_depth.png", ("config.json",))


@dataclass(frozen=True)
class HandoffRequest:
    """One pending (or consumed) observation request."""

    step: int
    observation_id: str
    """``step_NNN``."""
    request_id: str
    """uuid4 hex, which READY must repeat."""
    request_path: Path
    inbox_dir: Path
    """Absolute directory the robot side writes the bundle to."""
    transforms_path: Path
    transforms_sha256: str
    reused: bool
    """A matching pending request was found and kept."""


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _write_npy_once(path: Path, array: np.ndarray) -> str:
    """Write ``array`` as .npy unless the file already holds the same bytes; the bytes' sha256 hex."""
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    if not (path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == digest):
        atomic_write_bytes(path, data)
    return digest


def _write_trajectory_once(path: Path, trajectory: Any) -> str:
    """Write a ``JointTrajectory`` as ``.npz`` (times, q, qd, gripper, Ts_world_tcp) unless the file already
    holds the same bytes; the bytes' sha256 hex."""
    buf = io.BytesIO()
    np.savez(buf, times=np.asarray(trajectory.times, dtype=np.float64), q=np.asarray(trajectory.q, dtype=np.float64),
             qd=np.asarray(trajectory.qd, dtype=np.float64), gripper=np.asarray(trajectory.gripper, dtype=np.float64),
             Ts_world_tcp=np.asarray(trajectory.Ts_world_tcp, dtype=np.float64))
    data = buf.getvalue()
    digest = hashlib.sha256(data).hexdigest()
    if not (path.is_file() and hashlib.sha256(path.read_bytes()).hexdigest() == digest):
        atomic_write_bytes(path, data)
    return digest


def _read_json(path: Path) -> Any:
    """Parsed JSON of ``path``, or None if it is missing or unparsable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _float(value: Any) -> float:
    """float(value), NaN for anything that is not a real number."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def _number(section: dict, keys: tuple[str, ...], source: str) -> float:
    """The finite number under the first of ``keys`` present in ``section``."""
    for k in (k for k in keys if k in section):
        if not np.isfinite(v := _float(section[k])):
            raise BackendPayloadError(f"{source}: {k!r} is {section[k]!r}; expected a finite number")
        return v
    raise BackendPayloadError(f"{source}: none of {list(keys)} present; has {sorted(section)}")


def parse_intrinsics(config: dict, width: int, height: int, source: str) -> CameraIntrinsics | None:
    """Intrinsics from ``intrinsics`` | ``depth_intrinsics`` | ``camera_intrinsics_and_extrinsics.depth_intrinsics``.

    Args:
        config: the parsed config.json.
        width, height: the RGB image size, pixels (the intrinsics' own, if given, must agree).
        source: file name for error messages.

    Returns:
        ``CameraIntrinsics`` (fx, fy, cx|ppx, cy|ppy in pixels), or None when no section exists.
    """
    nested = config.get("camera_intrinsics_and_extrinsics")
    candidates = [("intrinsics", config.get("intrinsics")), ("depth_intrinsics", config.get("depth_intrinsics")),
                  ("camera_intrinsics_and_extrinsics.depth_intrinsics",
                   nested.get("depth_intrinsics") if isinstance(nested, dict) else None)]
    for key, section in candidates:
        if section is None:
            continue
        where = f"{source} [{key}]"
        if not isinstance(section, dict):
            raise BackendPayloadError(f"{where} is a {type(section).__name__}; expected an object with fx, fy, cx, cy")
        fx, fy = _number(section, ("fx",), where), _number(section, ("fy",), where)
        cx, cy = _number(section, ("cx", "ppx"), where), _number(section, ("cy", "ppy"), where)
        if fx <= 0 or fy <= 0:
            raise BackendPayloadError(f"{where}: fx={fx}, fy={fy}; expected focal lengths > 0 pixels")
        for k, expected in (("width", width), ("height", height)):
            if k in section and _number(section, (k,), where) != expected:
                raise BackendPayloadError(f"{where}: {k}={section[k]} but the RGB image has {expected} pixels")
        return CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height)
    return None


def parse_depth_scale(config: dict, source: str) -> float:
    """``depth_scale`` (top level, else under ``camera_intrinsics_and_extrinsics``), metres per unit."""
    nested = config.get("camera_intrinsics_and_extrinsics")
    raw = config.get("depth_scale", nested.get("depth_scale") if isinstance(nested, dict) else None)
    if raw is None:
        return DEFAULT_DEPTH_SCALE
    if not np.isfinite(scale := _float(raw)) or scale <= 0:
        raise BackendPayloadError(f"{source}: depth_scale is {raw!r}; expected a finite number > 0 (metres per unit)")
    return scale


def _read_depth(directory: Path, names: BundleNames, scale: float, shape: tuple[int, int]) -> np.ndarray:
    npy, png = directory / names.depth_npy, directory / names.depth_png
    if npy.is_file():
        try:
            raw = np.load(npy, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise BackendPayloadError(f"{npy}: unreadable ({exc}); expected an HxW float .npy in metres") from exc
        source, units = npy, 1.0
    elif png.is_file():
        raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise BackendPayloadError(f"{png}: not a readable PNG; expected single-channel integer depth")
        source, units = png, scale
    else:
        return np.zeros(shape, dtype=np.float32)
    if raw.ndim == 3:
        raw = raw[..., 0]
    if raw.shape != shape or raw.dtype.kind not in "fiub":
        raise BackendPayloadError(f"{source}: depth has shape {raw.shape}, dtype {raw.dtype}; expected numeric "
                                  f"{shape} (the RGB image's HxW)")
    depth = raw.astype(np.float64) * units
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth.astype(np.float32)


def parse_camera_pose(config: dict, source: str) -> np.ndarray | None:
    """``T_world_camera`` (4, 4) from a bundle's config (the camera's extrinsic calibration), or None.

    Raises:
        BackendPayloadError: present but not a finite rigid transform.
    """
    raw = config.get("T_world_camera")
    if raw is None:
        return None
    try:
        T = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise BackendPayloadError(f"{source}: T_world_camera is {raw!r}; expected a 4x4 list of numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise BackendPayloadError(f"{source}: T_world_camera has shape {T.shape}; expected a finite 4x4")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(R) - 1.0) > 1e-4 or np.abs(T[3] - [0, 0, 0, 1]).max() > 0:
        raise BackendPayloadError(f"{source}: T_world_camera is not a rigid transform (rotation not orthonormal "
                                  "with det 1, or last row not [0, 0, 0, 1])")
    return T


def read_bundle(directory: Path, names: BundleNames = BUNDLE, *, T_world_cam: np.ndarray | None = None,
                intrinsics: CameraIntrinsics | None = None) -> Observation:
    """Read one observation bundle into an ``Observation``.

    Args:
        directory: the bundle's directory.
        names: which file names to read (``BUNDLE`` or ``INITIAL_SAMPLE``).
        T_world_cam: (4, 4) camera-to-world pose for the observation; None is identity.
        intrinsics: used when the config has none (must match the RGB size).

    Raises:
        BackendPayloadError: no (readable) RGB, mismatched shapes, bad config values.
    """
    rgb_path = directory / names.rgb
    if not rgb_path.is_file():
        raise BackendPayloadError(f"{rgb_path} is missing; the bundle must contain {names.rgb} (H x W x 3 RGB)")
    bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise BackendPayloadError(f"{rgb_path}: not a readable image; expected an H x W x 3 uint8 PNG")
    rgb = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    h, w = rgb.shape[:2]
    config_path = next((directory / n for n in names.configs if (directory / n).is_file()), None)
    config: dict = {}
    if config_path is not None:
        config = _read_json(config_path)
        if not isinstance(config, dict):
            raise BackendPayloadError(f"{config_path}: not a JSON object; expected intrinsics and depth_scale")
    source = str(config_path or directory / names.configs[0])
    K = parse_intrinsics(config, w, h, source) or intrinsics
    if K is None:
        raise BackendPayloadError(f"{source}: no intrinsics (intrinsics | depth_intrinsics | camera_intrinsics_"
                                  "and_extrinsics.depth_intrinsics with fx, fy, cx|ppx, cy|ppy) and no fallback")
    if (K.width, K.height) != (w, h):
        raise BackendPayloadError(f"fallback intrinsics are {K.width}x{K.height} but {rgb_path} is {w}x{h}")
    depth = _read_depth(directory, names, parse_depth_scale(config, source), (h, w))
    raw_q = config.get("joint_positions", [0.0] * 7)
    q = np.array([_float(v) for v in raw_q] if isinstance(raw_q, list) else [np.nan])
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise BackendPayloadError(f"{source}: joint_positions is {raw_q!r}; expected a list of 7 finite radians")
    gripper = _number(config, ("gripper_opening",), source) if "gripper_opening" in config else 0.0
    if gripper < 0:
        raise BackendPayloadError(f"{source}: gripper_opening is {gripper}; expected finite metres >= 0")
    T = parse_camera_pose(config, source)
    if T is None:
        T = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, dtype=float)
    return Observation(rgb=rgb, depth=depth, intrinsics=K, T_world_cam=T, q=q, gripper=gripper,
                       time_s=rgb_path.stat().st_mtime)


def read_initial_observation(sample_root: str | Path, *, T_world_cam: np.ndarray | None = None,
                             intrinsics: CameraIntrinsics | None = None) -> Observation:
    """The initial sample ``<sample_root>/step_001/{start.png, start_depth.npy|png, config.json}``."""
    return read_bundle(Path(sample_root) / "step_001", INITIAL_SAMPLE, T_world_cam=T_world_cam, intrinsics=intrinsics)


class FileHandoffRobot:
    """Robot backend that hands each step's motion to an external controller through files.

    Args:
        root_dir: observation inbox root (``--observation_dir``); None is ``<run_dir>/external_observations``.
        run_dir: the run directory holding ``step_NNN/``.
        wait_s: how long ``execute`` waits for READY, seconds (0: check once).
        poll_s: READY polling period, seconds.
        T_world_cam: (4, 4) pose given to every returned observation; None is identity.
        intrinsics: fallback when a bundle's config carries none.
    """

    name = "file_handoff"

    def __init__(self, root_dir: str | Path | None, run_dir: str | Path, wait_s: float, poll_s: float = 0.25, *,
                 T_world_cam: np.ndarray | None = None, intrinsics: CameraIntrinsics | None = None) -> None:
        if not (np.isfinite(wait_s) and wait_s >= 0 and np.isfinite(poll_s) and poll_s > 0):
            raise ConfigError(f"file handoff wait_s={wait_s}, poll_s={poll_s}; expected >= 0 and > 0 s")
        T = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ConfigError(f"file handoff T_world_cam has shape {T.shape}; expected a finite (4, 4)")
        self.run_dir = Path(run_dir).resolve()
        self.root_dir = (Path(root_dir) if root_dir is not None else self.run_dir / "external_observations").resolve()
        self.wait_s, self.poll_s = float(wait_s), float(poll_s)
        self.T_world_cam = T
        self.intrinsics = intrinsics
        self.last_request: HandoffRequest | None = None
        self.episode_request_id: str | None = None

    def execute(self, step: int, relative_ee_transforms: np.ndarray, frame_indices: np.ndarray | None,
                trajectory: Any = None) -> Observation:
        """Hand one step's motion over and wait for the robot's observation.

        Args:
            step: 1-based step number (``step_NNN``).
            relative_ee_transforms: (T, 4, 4) camera-frame deltas, metres, entry 0 identity (§5).
            frame_indices: (T,) source video frame of each entry, or None.
            trajectory: the safety-checked ``JointTrajectory`` of the step, or None: written to
                ``execution_step/joint_trajectory.npz`` and named in the request (``joint_trajectory``,
                ``joint_trajectory_sha256``), so a controller can execute exactly what was checked.

        Raises:
            ConfigError: transforms or frame indices not as documented.
            BackendPayloadError: a bundle that breaks the contract.
            BackendTimeout: no matching READY within ``wait_s``; the request stays pending.
        """
        request = self.prepare(step, relative_ee_transforms, frame_indices, trajectory)
        return self.wait_for_observation(request)

    def prepare(self, step: int, relative_ee_transforms: np.ndarray, frame_indices: np.ndarray | None,
                trajectory: Any = None) -> HandoffRequest:
        """Write the transforms and the request (or find the matching pending one)."""
        if int(step) != step or step < 0:
            raise ConfigError(f"file handoff step={step}; expected a non-negative integer")
        rel = np.asarray(relative_ee_transforms, dtype=np.float64)
        if rel.ndim != 3 or rel.shape[1:] != (4, 4) or len(rel) == 0 or not np.all(np.isfinite(rel)):
            raise ConfigError(f"step {step}: relative_ee_transforms has shape {rel.shape}; expected finite "
                                      "(T, 4, 4), T >= 1")
        if np.abs(rel[0] - np.eye(4)).max() > _IDENTITY_TOL:
            raise ConfigError(f"step {step}: relative_ee_transforms[0] is not identity (contract §5)")
        obs_id = f"step_{int(step):03d}"
        exec_dir = self.run_dir / obs_id / "execution_step"
        tf_path = exec_dir / "relative_ee_transforms.npy"
        digest = _write_npy_once(tf_path, rel)
        if frame_indices is not None:
            idx = np.asarray(frame_indices).reshape(-1)
            if idx.shape != (len(rel),) or idx.dtype.kind not in "iu":
                raise ConfigError(f"step {step}: frame_indices has shape {idx.shape}, dtype {idx.dtype}; "
                                          f"expected ({len(rel)},) integers")
            _write_npy_once(exec_dir / "relative_ee_frame_indices.npy", idx.astype(np.int64))
        traj_path, traj_digest = None, None
        if trajectory is not None:
            traj_path = exec_dir / "joint_trajectory.npz"
            traj_digest = _write_trajectory_once(traj_path, trajectory)
        req_path = self.run_dir / obs_id / "observation_request.json"
        inbox = self.root_dir / obs_id
        inbox.mkdir(parents=True, exist_ok=True)
        old = _read_json(req_path)
        if (isinstance(old, dict) and old.get("status") == STATUS_AWAITING and old.get("observation_id") == obs_id
                and old.get("relative_ee_transforms") == str(tf_path)
                and old.get("relative_ee_transforms_sha256") == digest
                and old.get("joint_trajectory_sha256") == traj_digest
                and isinstance(old.get("request_id"), str) and old["request_id"]):
            request_id, reused = old["request_id"], True
        else:
            request_id, reused = uuid.uuid4().hex, False
            record = {
                "status": STATUS_AWAITING, "step": int(step), "observation_id": obs_id, "request_id": request_id,
                "relative_ee_transforms": str(tf_path), "relative_ee_transforms_sha256": digest,
                "write_bundle_to": str(inbox), "required": list(REQUIRED_FILES), "optional": list(OPTIONAL_FILES),
                "depth_requirement": DEPTH_REQUIREMENT, "atomicity": ATOMICITY, "requested_at": _utc_now(),
            }
            if traj_path is not None:  # beyond the contract: what the safety check saw, sample by sample
                record.update(joint_trajectory=str(traj_path), joint_trajectory_sha256=traj_digest)
            atomic_write_json(req_path, record)
            # A copy in the inbox, where a controller watching only the handoff directory finds it.
            atomic_write_json(inbox / REQUEST_COPY, record)
        self.last_request = HandoffRequest(int(step), obs_id, request_id, req_path, inbox, tf_path, digest, reused)
        return self.last_request

    def wait_for_observation(self, request: HandoffRequest) -> Observation:
        """Poll for READY with ``request.request_id``, read the bundle and mark the request consumed."""
        deadline = time.monotonic() + self.wait_s
        while not self._ready(request):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BackendTimeout(
                    f"no READY with request_id {request.request_id} in {request.inbox_dir} within {self.wait_s:g} s; "
                    f"request {request.request_path} stays pending and a later call resumes it")
            time.sleep(min(self.poll_s, remaining))
        obs = read_bundle(request.inbox_dir, BUNDLE, T_world_cam=self.T_world_cam, intrinsics=self.intrinsics)
        record = _read_json(request.request_path)
        record = record if isinstance(record, dict) else {}
        record.update(status=STATUS_CONSUMED, consumed_at=_utc_now())
        atomic_write_json(request.request_path, record)
        copy = request.inbox_dir / REQUEST_COPY
        if copy.is_file():
            atomic_write_json(copy, record)
        return obs

    @staticmethod
    def _ready(request: HandoffRequest) -> bool:
        marker = _read_json(request.inbox_dir / "READY")
        return isinstance(marker, dict) and marker.get("request_id") == request.request_id

    def start_episode(self, task: str, seed: int) -> Observation:
        """Ask the controller to lay out ``task`` for ``seed`` and return its initial sample.

        Writes ``<root>/episode/reset_request.json`` (``{"request_id", "task", "seed"}``) and waits,
        up to ``wait_s``, for ``<root>/episode/READY`` naming that id; then reads the initial sample
        from ``<root>/episode`` (``step_001/start.png``, ``start_depth.npy``, ``config.json``). A
        simulated controller resets its world; a real cell's operator sets the scene up by hand.

        Raises:
            BackendTimeout: no matching READY within ``wait_s``.
            BackendPayloadError: a sample that breaks the contract.
        """
        episode = self.root_dir / EPISODE_DIR
        request_id = uuid.uuid4().hex
        atomic_write_json(episode / RESET_REQUEST, {"request_id": request_id, "task": str(task), "seed": int(seed),
                                                   "requested_at": _utc_now()})
        self.episode_request_id = request_id
        deadline = time.monotonic() + self.wait_s
        while True:
            marker = _read_json(episode / "READY")
            if isinstance(marker, dict) and marker.get("request_id") == request_id:
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise BackendTimeout(f"no READY with request_id {request_id} in {episode} within {self.wait_s:g} s: "
                                     "is the controller running (novaplan sim serve --handoff-dir "
                                     f"{self.root_dir})?")
            time.sleep(min(self.poll_s, remaining))
        return self.initial_observation(episode)

    def evaluation(self) -> dict | None:
        """The controller's ground-truth report for the current episode (``episode/evaluation.json``), if any.

        Only a simulator writes one; it is reported beside the run summary and never decides anything.
        """
        record = _read_json(self.root_dir / EPISODE_DIR / EVALUATION_FILE)
        if isinstance(record, dict) and record.get("request_id") == getattr(self, "episode_request_id", None):
            return record
        return None

    def initial_observation(self, sample_root: str | Path) -> Observation:
        """``read_initial_observation`` with this robot's camera pose and fallback intrinsics."""
        return read_initial_observation(sample_root, T_world_cam=self.T_world_cam, intrinsics=self.intrinsics)
