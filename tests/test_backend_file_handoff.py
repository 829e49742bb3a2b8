"""FileHandoffRobot against the in-process fake robot controller (contract §4, §5)."""

from __future__ import annotations

import hashlib
import json
import re
import time
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import pytest

from novaplan_core.backends.file_handoff import (
    REQUEST_KEYS,
    FileHandoffRobot,
    read_initial_observation,
)
from novaplan_core.backends.protocols import Robot
from novaplan_core.errors import BackendPayloadError, BackendTimeout, ConfigError
from novaplan_core.sim.scene import CameraIntrinsics
from tests.fakes.robot_controller_fake import FakeRobotController

CONTRACT_KEYS = {
    "status", "step", "observation_id", "request_id", "relative_ee_transforms", "relative_ee_transforms_sha256",
    "write_bundle_to", "required", "optional", "depth_requirement", "atomicity", "requested_at",
}
T_WORLD_CAM = np.array([[0.0, -1.0, 0.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.2], [0.0, 0.0, 0.0, 1.0]])


def transforms(n: int = 5, step_m: tuple[float, float, float] = (0.01, 0.02, 0.0)) -> np.ndarray:
    """(n, 4, 4) left deltas: identity, then constant small translations."""
    rel = np.tile(np.eye(4), (n, 1, 1))
    rel[1:, :3, 3] = step_m
    return rel


def robot(tmp_path: Path, wait_s: float = 5.0) -> FileHandoffRobot:
    return FileHandoffRobot(None, tmp_path / "run", wait_s, poll_s=0.02, T_world_cam=T_WORLD_CAM)


def request_json(tmp_path: Path, step: int = 1) -> dict:
    return json.loads((tmp_path / "run" / f"step_{step:03d}" / "observation_request.json").read_text())


def test_round_trip(tmp_path):
    r = robot(tmp_path)
    assert isinstance(r, Robot) and r.name == "file_handoff"
    rel = transforms()
    with FakeRobotController(tmp_path / "run") as fake:
        obs = r.execute(1, rel, np.arange(0, 10, 2))
    assert not fake.errors
    req = request_json(tmp_path)
    assert set(req) == CONTRACT_KEYS | {"consumed_at"}
    assert req["status"] == "observation_consumed" and req["step"] == 1 and req["observation_id"] == "step_001"
    assert re.fullmatch(r"[0-9a-f]{32}", req["request_id"])
    inbox = tmp_path / "run" / "external_observations" / "step_001"
    assert req["write_bundle_to"] == str(inbox.resolve()) and Path(req["write_bundle_to"]).is_absolute()
    assert "rgb.png" in req["required"] and {"depth.npy", "depth.png", "config.json"} <= set(req["optional"])
    assert "READY" in req["atomicity"] and req["depth_requirement"]
    for key in ("requested_at", "consumed_at"):
        assert datetime.fromisoformat(req[key]).utcoffset().total_seconds() == 0
    # transforms on disk: float64 (T, 4, 4), entry 0 identity, hash as announced
    tf_path = Path(req["relative_ee_transforms"])
    assert tf_path == (tmp_path / "run" / "step_001" / "execution_step" / "relative_ee_transforms.npy").resolve()
    saved = np.load(tf_path)
    assert saved.dtype == np.float64 and np.array_equal(saved, rel) and np.array_equal(saved[0], np.eye(4))
    assert hashlib.sha256(tf_path.read_bytes()).hexdigest() == req["relative_ee_transforms_sha256"]
    assert np.array_equal(np.load(tf_path.parent / "relative_ee_frame_indices.npy"), [0, 2, 4, 6, 8])
    # the observation is what the fake wrote
    b = fake.bundles[req["request_id"]]
    assert b["sha_ok"]
    assert obs.rgb.dtype == np.uint8 and np.array_equal(obs.rgb, b["rgb"])
    assert obs.depth.dtype == np.float32 and np.array_equal(obs.depth, b["depth"])
    K = obs.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (80.0, 81.0, 31.5, 23.5, 64, 48)
    assert np.array_equal(obs.T_world_cam, T_WORLD_CAM)
    assert np.allclose(obs.q, fake.joint_positions) and obs.gripper == pytest.approx(0.02)
    u, v = b["centre"]  # the square moved by the summed translation
    assert (u, v) == (32 + 8, 24 + 16) and tuple(obs.rgb[v, u]) == (220, 40, 10)


def test_pending_request_keys_exactly_the_contract(tmp_path):
    with pytest.raises(BackendTimeout):
        robot(tmp_path, wait_s=0.0).execute(2, transforms(), None)
    req = request_json(tmp_path, 2)
    assert list(req) == list(REQUEST_KEYS) and set(req) == CONTRACT_KEYS
    assert req["status"] == "awaiting_external_execution" and req["observation_id"] == "step_002"


def test_timeout_then_resume_same_request(tmp_path):
    r = robot(tmp_path, wait_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(BackendTimeout) as err:
        r.execute(1, transforms(), np.arange(5))
    assert 0.3 <= time.monotonic() - t0 < 60.0  # it waited its deadline, and not without end
    first = request_json(tmp_path)["request_id"]
    assert first in str(err.value) and str(tmp_path / "run" / "external_observations" / "step_001") in str(err.value)
    assert r.last_request.reused is False
    with FakeRobotController(tmp_path / "run") as fake:
        r2 = robot(tmp_path)  # e.g. the planner restarted
        obs = r2.execute(1, transforms(), np.arange(5))
    assert r2.last_request.reused and r2.last_request.request_id == first
    req = request_json(tmp_path)
    assert req["request_id"] == first and req["status"] == "observation_consumed"
    assert list(fake.bundles) == [first] and np.array_equal(obs.rgb, fake.bundles[first]["rgb"])


def test_changed_transforms_get_a_new_request(tmp_path):
    r = robot(tmp_path, wait_s=0.0)
    with pytest.raises(BackendTimeout):
        r.execute(1, transforms(), None)
    first = r.last_request.request_id
    with pytest.raises(BackendTimeout):
        r.execute(1, transforms(step_m=(0.0, 0.0, 0.01)), None)
    assert r.last_request.request_id != first and not r.last_request.reused


def test_unparsable_and_mismatched_ready_are_ignored(tmp_path):
    r = robot(tmp_path)
    with FakeRobotController(tmp_path / "run", bad_ready_first=True, wrong_id_first=True, decoy_hold_s=0.25) as fake:
        t0 = time.monotonic()
        obs = r.execute(1, transforms(), None)
        elapsed = time.monotonic() - t0
    rid = r.last_request.request_id
    assert elapsed >= 0.5 and not fake.errors
    assert np.array_equal(obs.rgb, fake.bundles[rid]["rgb"])  # not the green decoy
    assert not np.any(np.all(obs.rgb == (0, 255, 0), axis=-1))


def test_ready_without_rgb_is_an_error(tmp_path):
    r = robot(tmp_path)
    with FakeRobotController(tmp_path / "run", omit_rgb=True), pytest.raises(BackendPayloadError, match="rgb.png"):
        r.execute(1, transforms(), None)
    assert request_json(tmp_path)["status"] == "awaiting_external_execution"


@pytest.mark.parametrize("key", ["intrinsics", "depth_intrinsics", "nested"])
def test_config_variants_and_png_depth(tmp_path, key):
    r = robot(tmp_path)
    with FakeRobotController(tmp_path / "run", intrinsics_key=key, principal_keys=("ppx", "ppy"),
                             depth_format="png", depth_scale=0.0005) as fake:
        obs = r.execute(1, transforms(), None)
    b = fake.bundles[r.last_request.request_id]
    assert (obs.intrinsics.cx, obs.intrinsics.cy) == (31.5, 23.5)
    assert np.allclose(obs.depth, b["depth"], atol=1e-6) and np.abs(obs.depth - 0.7).min() < 5e-4


@pytest.mark.parametrize(("knobs", "match"), [
    ({"depth_scale": -1.0}, "depth_scale"),
    ({"depth_shape_delta": 3}, r"\(48, 64\)"),
])
def test_bad_bundles(tmp_path, knobs, match):
    with FakeRobotController(tmp_path / "run", **knobs), pytest.raises(BackendPayloadError, match=match):
        robot(tmp_path).execute(1, transforms(), None)


def test_missing_depth_and_fallback_intrinsics(tmp_path):
    K = CameraIntrinsics(fx=70.0, fy=70.0, cx=31.5, cy=23.5, width=64, height=48)
    r = FileHandoffRobot(tmp_path / "inbox", tmp_path / "run", 5.0, poll_s=0.02, intrinsics=K)
    with FakeRobotController(tmp_path / "run", depth_format="none", intrinsics_key="unused_key"):
        obs = r.execute(3, transforms(), None)
    assert r.last_request.inbox_dir == (tmp_path / "inbox" / "step_003").resolve()
    assert obs.intrinsics == K and obs.depth.shape == (48, 64) and not obs.depth.any()


def test_bad_transforms_are_rejected(tmp_path):
    bad = transforms()
    bad[0, 0, 3] = 0.1
    with pytest.raises(ConfigError, match="not identity"):
        robot(tmp_path).execute(1, bad, None)
    with pytest.raises(ConfigError, match=r"\(T, 4, 4\)"):
        robot(tmp_path).execute(1, np.eye(4), None)


def test_initial_observation(tmp_path):
    step = tmp_path / "my_sample" / "step_001"
    step.mkdir(parents=True)
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[..., 0], rgb[5:9, 7:12] = 200, (1, 2, 3)
    cv2.imwrite(str(step / "start.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(step / "start_depth.png"), np.full((20, 30), 750, np.uint16))
    (step / "config.json").write_text(json.dumps({"depth_scale": 0.001,
                                                  "intrinsics": {"fx": 40, "fy": 41, "cx": 14.5, "cy": 9.5}}))
    obs = read_initial_observation(tmp_path / "my_sample")
    assert np.array_equal(obs.rgb, rgb) and np.allclose(obs.depth, 0.75)
    assert (obs.intrinsics.fx, obs.intrinsics.width, obs.intrinsics.height) == (40.0, 30, 20)
    np.save(step / "start_depth.npy", np.full((20, 30), 0.6, np.float32))  # preferred over the PNG
    obs = robot(tmp_path).initial_observation(tmp_path / "my_sample")
    assert np.allclose(obs.depth, 0.6) and np.array_equal(obs.T_world_cam, T_WORLD_CAM)
    assert np.array_equal(obs.q, np.zeros(7)) and obs.gripper == 0.0
