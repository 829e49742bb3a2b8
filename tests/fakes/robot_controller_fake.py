"""A stand-in for the external robot controller on the other side of the file handoff (contract §4).

A background thread watches ``<run>/step_*/observation_request.json``. For each pending
request it has not served, it reads the transforms (checking their sha256), "executes"
them by rendering a small RGB-D image of a square displaced by the summed translation,
writes the bundle into the request's ``write_bundle_to`` and, last, READY through a temp
file and ``os.replace``. Everything it wrote is kept in ``bundles[request_id]`` so a test
can compare it with what the planner side read.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np

PX_PER_M = 200.0
"""Image displacement of the square per metre of summed translation (camera x right, y down)."""
BACKGROUND_RGB = (30, 60, 90)
SQUARE_RGB = (220, 40, 10)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def render(rel: np.ndarray, size: tuple[int, int], fill: tuple[int, int, int] = SQUARE_RGB
           ) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(H, W, 3) uint8 RGB, (H, W) float32 depth and the square's (u, v) centre for transforms (T, 4, 4)."""
    h, w = size
    shift = rel[:, :3, 3].sum(axis=0)
    u = int(np.clip(round(w / 2 + shift[0] * PX_PER_M), 5, w - 6))
    v = int(np.clip(round(h / 2 + shift[1] * PX_PER_M), 5, h - 6))
    rgb = np.empty((h, w, 3), np.uint8)
    rgb[:] = BACKGROUND_RGB
    rgb[v - 5:v + 5, u - 5:u + 5] = fill
    depth = np.full((h, w), 0.8, np.float32) + np.linspace(0.0, 0.05, w, dtype=np.float32)[None]
    depth[v - 5:v + 5, u - 5:u + 5] = 0.7
    return rgb, depth, (u, v)


class FakeRobotController:
    """The robot side of the handoff, on a thread.

    Args:
        run_dir: the planner's run directory to watch.
        delay_s: "execution" time before the bundle is written, seconds.
        bad_ready_first: first write an unparsable READY (with a decoy bundle).
        wrong_id_first: first write a READY naming another request (with a decoy bundle).
        decoy_hold_s: how long each decoy READY stays before the next write, seconds.
        omit_rgb: leave rgb.png out of the bundle.
        depth_format: "npy" (float metres), "png" (uint16 units of ``depth_scale``) or "none".
        intrinsics_key: "intrinsics", "depth_intrinsics" or "nested"
            (``camera_intrinsics_and_extrinsics.depth_intrinsics``).
        principal_keys: ("cx", "cy") or ("ppx", "ppy").
        depth_scale: written to config.json (under the nested key when ``intrinsics_key`` is "nested").
        depth_shape_delta: extra depth columns, to make depth and RGB disagree.
        size: (H, W) of the images, pixels.
        lifetime_s: the thread stops on its own after this long.
    """

    def __init__(self, run_dir: str | Path, *, delay_s: float = 0.0, bad_ready_first: bool = False,
                 wrong_id_first: bool = False, decoy_hold_s: float = 0.3, omit_rgb: bool = False,
                 depth_format: str = "npy", intrinsics_key: str = "intrinsics",
                 principal_keys: tuple[str, str] = ("cx", "cy"), depth_scale: float = 0.001,
                 depth_shape_delta: int = 0, size: tuple[int, int] = (48, 64), lifetime_s: float = 20.0,
                 poll_s: float = 0.02) -> None:
        self.run_dir = Path(run_dir)
        self.delay_s, self.decoy_hold_s = delay_s, decoy_hold_s
        self.bad_ready_first, self.wrong_id_first, self.omit_rgb = bad_ready_first, wrong_id_first, omit_rgb
        self.depth_format, self.intrinsics_key, self.principal_keys = depth_format, intrinsics_key, principal_keys
        self.depth_scale, self.depth_shape_delta, self.size = depth_scale, depth_shape_delta, size
        self.lifetime_s, self.poll_s = lifetime_s, poll_s
        self.intrinsics = {"fx": 80.0, "fy": 81.0, principal_keys[0]: 31.5, principal_keys[1]: 23.5}
        self.joint_positions = [0.0, -0.5, 0.1, -2.0, 0.0, 1.6, 0.8]
        self.gripper_opening = 0.02
        self.bundles: dict[str, dict] = {}
        """request_id -> what was written (rgb, depth, intrinsics, sha_ok, ready_at, request)."""
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="fake-robot", daemon=True)

    def start(self) -> FakeRobotController:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def __enter__(self) -> FakeRobotController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _watch(self) -> None:
        deadline = time.monotonic() + self.lifetime_s
        while not self._stop.is_set() and time.monotonic() < deadline:
            for path in sorted(self.run_dir.glob("step_*/observation_request.json")):
                try:
                    request = json.loads(path.read_text())
                except (OSError, ValueError):
                    continue
                rid = request.get("request_id")
                if request.get("status") == "awaiting_external_execution" and rid not in self.bundles:
                    try:
                        self._serve(request)
                    except Exception as exc:  # noqa: BLE001 - surfaced to the test through .errors
                        self.errors.append(f"{type(exc).__name__}: {exc}")
                        self.bundles[rid] = {"failed": True}
            self._stop.wait(self.poll_s)

    def _write_bundle(self, inbox: Path, rgb: np.ndarray, depth: np.ndarray) -> dict:
        """Write rgb / depth / config; what the planner should read back."""
        if not self.omit_rgb:
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            _atomic_write(inbox / "rgb.png", png.tobytes())
        if self.depth_shape_delta:
            depth = np.pad(depth, ((0, 0), (0, self.depth_shape_delta)))
        read_depth = np.zeros(depth.shape, np.float32)
        (inbox / "depth.npy").unlink(missing_ok=True)
        (inbox / "depth.png").unlink(missing_ok=True)
        if self.depth_format == "npy":
            np.save(inbox / "depth.npy", depth[..., None].repeat(2, axis=2))  # 3-D: the reader takes channel 0
            read_depth = depth
        elif self.depth_format == "png":
            units = np.round(depth / self.depth_scale).astype(np.uint16)
            ok, png = cv2.imencode(".png", units)
            _atomic_write(inbox / "depth.png", png.tobytes())
            read_depth = (units * self.depth_scale).astype(np.float32)
        config: dict = {"joint_positions": self.joint_positions, "gripper_opening": self.gripper_opening}
        if self.intrinsics_key == "nested":
            config["camera_intrinsics_and_extrinsics"] = {"depth_intrinsics": self.intrinsics,
                                                          "depth_scale": self.depth_scale}
        else:
            config[self.intrinsics_key] = self.intrinsics
            config["depth_scale"] = self.depth_scale
        _atomic_write(inbox / "config.json", json.dumps(config).encode())
        return {"rgb": rgb, "depth": read_depth}

    def _pause(self, seconds: float) -> None:
        self._stop.wait(seconds)

    def _serve(self, request: dict) -> None:
        rid = request["request_id"]
        tf_path = Path(request["relative_ee_transforms"])
        sha_ok = hashlib.sha256(tf_path.read_bytes()).hexdigest() == request["relative_ee_transforms_sha256"]
        rel = np.load(tf_path)
        inbox = Path(request["write_bundle_to"])
        inbox.mkdir(parents=True, exist_ok=True)
        self._pause(self.delay_s)
        decoy_rgb, decoy_depth, _ = render(rel, self.size, fill=(0, 255, 0))
        if self.bad_ready_first:
            self._write_bundle(inbox, decoy_rgb, decoy_depth)
            _atomic_write(inbox / "READY", b"{not json")
            self._pause(self.decoy_hold_s)
        if self.wrong_id_first:
            self._write_bundle(inbox, decoy_rgb, decoy_depth)
            _atomic_write(inbox / "READY", json.dumps({"request_id": "f" * 32}).encode())
            self._pause(self.decoy_hold_s)
        rgb, depth, centre = render(rel, self.size)
        written = self._write_bundle(inbox, rgb, depth)
        self.bundles[rid] = {**written, "intrinsics": dict(self.intrinsics), "sha_ok": sha_ok, "centre": centre,
                             "transforms": rel, "ready_at": time.monotonic(), "request": request}
        _atomic_write(inbox / "READY", json.dumps({"request_id": rid}).encode())  # last
