"""``novaplan sim serve``: the simulated world answers the real adapters over the real contracts.

Every service is reached through the adapter a real deployment uses (the NovaPlan video,
object-flow and hand-flow clients, the GraspGen ZMQ client, the file handoff), and each
answer is checked against the simulator's ground truth in metres and pixels.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from app.sim_serve.ports import ServePorts
from app.sim_serve.serve import SimServe, check_ports_free
from novaplan_core.backends.file_handoff import FileHandoffRobot
from novaplan_core.backends.graspgen_zmq import GraspGenZMQClient
from novaplan_core.backends.novaplan_flow import NovaPlanObjectFlowClient
from novaplan_core.backends.novaplan_hand import NovaPlanHandFlowClient
from novaplan_core.backends.novaplan_video import NovaPlanVideoClient
from novaplan_core.backends.protocols import VideoRequest
from novaplan_core.errors import ConfigError
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.planning.imagination import video_prompt
from novaplan_core.robot.trajectory import JointTrajectory
from tests.helpers import UI_CEILING_S, stacking_proposal, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    serve = SimServe(handoff_dir=tmp_path_factory.mktemp("handoff"), task_name="block_stacking", seed=3,
                     ports=ServePorts(video=0, flow=0, hand=0, graspgen=0)).start()
    try:
        yield serve
    finally:
        serve.stop()


@pytest.fixture(scope="module")
def rollout(served):
    """One rollout imagined through the video service, and the observation it started from."""
    obs = served.services.observe()
    client = NovaPlanVideoClient(base_url=served.urls["video"], timeout_s=30.0, poll_initial_s=0.05, poll_max_s=0.2,
                                 max_wait_s=300.0)
    videos = client.generate(VideoRequest(first_frame=obs.rgb, prompt=video_prompt(stacking_proposal()), seed=5,
                                          num_frames=41, fps=16, width=640, height=480))
    return obs, videos[0]


def test_video_service_imagines_the_pick_and_place_in_the_served_world(served, rollout) -> None:
    obs, video = rollout
    assert video.frames.shape == (41, 480, 640, 3)
    assert video.flow_image is not None and video.flow_image.shape == (480, 640, 3)
    # The first frame is the served world's camera; the blue block then moves by several centimetres.
    assert np.abs(video.frames[0].astype(float) - obs.rgb.astype(float)).mean() < 4.0

    def blue_centroid(frame: np.ndarray) -> np.ndarray:
        v, u = np.nonzero(colour_mask(frame, "blue"))
        return np.array([u.mean(), v.mean()])

    moved_px = float(np.linalg.norm(blue_centroid(video.frames[-1]) - blue_centroid(video.frames[0])))
    assert moved_px > 20.0, f"the blue block moved only {moved_px:.1f} px in the imagined video"


def test_depth_service_calibrates_the_simulated_depth_to_the_sensor(served, rollout) -> None:
    obs, video = rollout
    client = NovaPlanObjectFlowClient(base_url=served.urls["flow"], timeout_s=30.0, poll_initial_s=0.05,
                                      poll_max_s=0.2, max_wait_s=300.0)
    depth = client.estimate_depth(video.frames, obs.depth, obs.intrinsics)
    assert depth.shape == (41, 480, 640) and depth.dtype == np.float32
    valid = (obs.depth > 0.3) & np.isfinite(depth[0])
    err = np.abs(depth[0][valid] - obs.depth[valid])
    assert valid.mean() > 0.5
    assert float(np.median(err)) < 0.01, f"median frame-0 depth error {np.median(err) * 1000:.1f} mm"
    # The same affine map holds on the last frame: the table far from the action keeps its depth.
    corner = (slice(400, 470), slice(20, 120))
    last = depth[-1][corner]
    sensor = obs.depth[corner]
    both = np.isfinite(last) & (sensor > 0)
    assert float(np.median(np.abs(last[both] - sensor[both]))) < 0.01


def test_depth_service_refuses_a_video_it_did_not_render(served, rollout) -> None:
    obs, video = rollout
    client = NovaPlanObjectFlowClient(base_url=served.urls["flow"], timeout_s=30.0, poll_initial_s=0.05,
                                      poll_max_s=0.2, max_wait_s=120.0)
    noise = np.random.default_rng(0).integers(0, 255, size=(9, 480, 640, 3), dtype=np.uint8)
    with pytest.raises(Exception, match="not one the simulated video model rendered"):
        client.estimate_depth(noise, obs.depth, obs.intrinsics)


def test_hand_service_returns_the_hand_where_the_video_shows_it(served, rollout) -> None:
    obs, video = rollout
    client = NovaPlanHandFlowClient(url=served.urls["hand"], timeout_s=120.0)
    hands = client.estimate(video.frames, obs.intrinsics)
    assert len(hands) >= 20, f"only {len(hands)} of 41 frames have a hand"
    found = served.services.memory.find_video(video.frames)
    assert found is not None
    truth_world = found.rollout.sidecar["hand_joints_world"]  # per frame (21, 3) or None (no hand drawn)
    T_cam_world = np.linalg.inv(obs.T_world_cam)
    K = obs.intrinsics
    errs = []
    for h in hands:
        if truth_world[h.frame_idx] is None:
            continue
        truth = transform_points(T_cam_world, np.asarray(truth_world[h.frame_idx], dtype=float))
        uv_true = np.c_[K.fx * truth[:, 0] / truth[:, 2] + K.cx, K.fy * truth[:, 1] / truth[:, 2] + K.cy]
        uv_est = np.c_[K.fx * h.joints[:, 0] / h.joints[:, 2] + K.cx, K.fy * h.joints[:, 1] / h.joints[:, 2] + K.cy]
        errs.append(np.median(np.linalg.norm(uv_est - uv_true, axis=1)))
    # Sizes are unknown (HaMeR's are), but the hand projects where the video draws it.
    assert float(np.median(errs)) < 6.0, f"median keypoint reprojection error {np.median(errs):.1f} px"


def test_graspgen_server_grasps_the_block_it_is_sent(served) -> None:
    world = served.services.world
    obs = served.services.observe()
    pts, _ = depth_to_points(obs.depth, obs.intrinsics, mask=colour_mask(obs.rgb, "blue"))
    pts = transform_points(obs.T_world_cam, pts)
    client = GraspGenZMQClient(served.urls["graspgen"], timeout_s=60.0)
    grasps = client.propose(pts, num_candidates=50)
    assert 10 <= len(grasps.Ts_world_tcp) <= 50
    centre, _ = world.block_pose("block_blue")
    dist = np.linalg.norm(grasps.Ts_world_tcp[:, :3, 3] - centre, axis=1)
    assert float(np.median(dist)) < 0.03, f"median TCP distance to the block centre {np.median(dist) * 1000:.0f} mm"


def test_file_handoff_robot_resets_executes_the_checked_trajectory_and_reads_the_evaluation(served, tmp_path) -> None:
    robot = FileHandoffRobot(served.urls["handoff"], tmp_path / "run", wait_s=UI_CEILING_S, poll_s=0.05)
    start = robot.start_episode("block_stacking", 4)
    world = served.services.world
    assert start.rgb.shape == (480, 640, 3) and float(np.median(start.depth[start.depth > 0])) > 0.3
    # The camera pose comes from the bundle (the cell's extrinsic calibration), not from a constant.
    assert np.allclose(start.T_world_cam, world.scene.T_world_cam, atol=1e-9)
    evaluation = robot.evaluation()
    assert evaluation is not None and evaluation["steps_succeeded"] == 0 and evaluation["success"] is False

    # A slow 0.2 rad turn of joint 1, handed over as the loop hands over its checked trajectory.
    q0 = start.q
    times = np.linspace(0.0, 2.0, 41)
    q = q0 + np.outer(0.5 - 0.5 * np.cos(np.pi * times / 2.0), [0.2, 0, 0, 0, 0, 0, 0])
    traj = JointTrajectory(times=times, q=q, qd=np.gradient(q, times, axis=0), gripper=np.full(41, 0.04),
                           Ts_world_tcp=np.tile(np.eye(4), (41, 1, 1)))
    after = robot.execute(1, np.tile(np.eye(4), (3, 1, 1)), None, trajectory=traj)
    assert abs(float(after.q[0] - q0[0]) - 0.2) < 0.02, f"joint 1 moved {after.q[0] - q0[0]:.3f} rad, asked 0.2"
    assert np.abs(after.q[1:] - q0[1:]).max() < 0.02
    assert robot.last_request is not None
    request = json.loads(robot.last_request.request_path.read_text())
    assert request["status"] == "observation_consumed" and request["joint_trajectory_sha256"]
    evaluation = robot.evaluation()
    assert evaluation is not None and evaluation["after_step"] == 1


def test_controller_refuses_a_trajectory_whose_digest_does_not_match(served, tmp_path) -> None:
    root = Path(served.urls["handoff"])
    path = tmp_path / "t.npz"
    np.savez(path, times=np.zeros(2), q=np.zeros((2, 7)), qd=np.zeros((2, 7)), gripper=np.zeros(2),
             Ts_world_tcp=np.tile(np.eye(4), (2, 1, 1)))
    inbox = root / "step_009"
    inbox.mkdir(parents=True, exist_ok=True)
    (inbox / "observation_request.json").write_text(json.dumps({
        "status": "awaiting_external_execution", "step": 9, "request_id": "bad-digest",
        "joint_trajectory": str(path), "joint_trajectory_sha256": "0" * 64}))
    wait_for(lambda: any("sha256" in e for e in served.controller.errors), "the controller to report the digest",
             ceiling_s=UI_CEILING_S)
    assert not (inbox / "READY").exists()


def test_a_port_in_use_is_refused_naming_it() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ConfigError, match=f"port {port} .*in use"):
            check_ports_free({"video": port})


def _ready(directory: Path, request_id: str) -> bool:
    try:
        return json.loads((directory / "READY").read_text()).get("request_id") == request_id
    except (OSError, ValueError):
        time.sleep(0.05)
        return False
