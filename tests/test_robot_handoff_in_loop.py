"""The loop with an external robot behind NovaPlan's file handoff, and hand flow from a hand service."""

import json

import cv2
import numpy as np
import pytest

from novaplan_core.backends.file_handoff import FileHandoffRobot
from novaplan_core.backends.protocols import HandFrame
from novaplan_core.backends.registry import make_robot_factory
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import CalibrationError, ConfigError
from novaplan_core.perception.hand_frames import hand_track_from_frames
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.sim.scene import camera_pose
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.tasks.block_stacking import is_on
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor
from tests.fakes.robot_controller_fake import FakeRobotController


@pytest.mark.slow
def test_each_validated_step_goes_to_the_external_robot_and_its_observation_comes_back(tmp_path):
    world = SimWorld(0)
    runs = tmp_path / "runs"

    def factory(run_dir):
        return FileHandoffRobot(None, run_dir, wait_s=60.0, poll_s=0.02, T_world_cam=camera_pose())

    runner = EpisodeRunner(world, make_task("block_stacking", 0), AutoSupervisor(), NovaPlanConfig(),
                           runs_root=runs, seed=0, robot_factory=factory)
    with FakeRobotController(runner.log.dir, size=(480, 640), lifetime_s=900.0) as robot_side:
        res = runner.run(max_steps=1)
    assert not robot_side.errors
    assert len(robot_side.bundles) == 1
    (rid, bundle), = robot_side.bundles.items()
    step = runner.log.dir / "step_001"
    sent = np.load(step / "execution_step" / "relative_ee_transforms.npy")
    assert bundle["sha_ok"] and np.array_equal(bundle["transforms"], sent)
    assert np.allclose(sent[0], np.eye(4))
    request = json.loads((step / "observation_request.json").read_text())
    assert request["status"] == "observation_consumed" and request["request_id"] == rid
    # what the loop looked at after the step is the robot's picture, not the simulated twin's
    after = cv2.cvtColor(cv2.imread(str(step / "after.png")), cv2.COLOR_BGR2RGB)
    assert np.array_equal(after, bundle["rgb"])
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    handoff = next(e for e in events if e["kind"] == "handoff")
    assert handoff["request_id"] == rid and handoff["image_size"] == [640, 480] and handoff["has_depth"]
    verified = next(e for e in events if e["kind"] == "verified")
    # the robot's picture shows no stacked blocks: the critic must say the step failed
    assert verified["success"] is False
    # exactly the one validated step went out, and the twin ran it: on the twin's ground truth the blue block
    # now rests on the red one, which the summary reports although the critic (shown the robot's empty table)
    # failed the step
    assert res.executed_steps == 1 and not res.success
    assert res.steps_completed == 1 == verified["ground_truth_steps"]
    assert is_on(world, "blue", "red")


def test_robot_role_selection_validates_its_options(tmp_path):
    assert make_robot_factory("sim", None, 600.0, camera_pose()) is None
    with pytest.raises(ConfigError, match="--handoff-dir goes with --robot handoff"):
        make_robot_factory("sim", str(tmp_path), 600.0, camera_pose())
    with pytest.raises(ConfigError, match="--handoff-wait=0"):
        make_robot_factory("handoff", None, 0.0, camera_pose())
    with pytest.raises(ConfigError, match="unknown robot backend 'ur5'"):
        make_robot_factory("ur5", None, 1.0, camera_pose())
    robot = make_robot_factory("handoff", str(tmp_path / "inbox"), 5.0, camera_pose())(tmp_path / "run")
    assert robot.root_dir == (tmp_path / "inbox").resolve() and robot.wait_s == 5.0


def _frame(t: int, wrist: float, right: bool = True) -> HandFrame:
    J = np.zeros((21, 3))
    J[:, 2] = 0.5
    J[:, 0] = wrist + np.linspace(0, 0.08, 21)
    return HandFrame(frame_idx=t, joints=J, vertices=None, faces=None, is_right=right)


def test_hand_track_keeps_one_right_hand_per_frame_closest_to_the_last():
    hands = [_frame(0, 0.0), _frame(1, 0.30), _frame(1, 0.01), _frame(1, 0.0, right=False), _frame(3, 0.02)]
    track = hand_track_from_frames(hands, 5)
    assert track.valid.tolist() == [True, True, False, True, False]
    assert track.joints[1, 0, 0] == pytest.approx(0.01)  # the detection nearer the previous wrist
    assert track.joints[3, 0, 0] == pytest.approx(0.02)
    with pytest.raises(CalibrationError, match="frame_idx=7"):
        hand_track_from_frames([_frame(7, 0.0)], 5)
    with pytest.raises(CalibrationError, match="no right hand"):
        hand_track_from_frames([_frame(0, 0.0, right=False)], 5)



class ApproveOnceThenAbort:
    def __init__(self):
        self.kinds: list[str] = []

    def decide(self, request):
        from novaplan_core.supervisor import Decision

        self.kinds.append(request.kind)
        if request.kind != "choose_rollout" or self.kinds.count("choose_rollout") == 1:
            return request.default  # the proposal, the first rollout choice, the flow and the grasp
        return Decision("abort", note="test: one grounding is enough")


@pytest.mark.slow
def test_hand_flow_asks_the_hand_service_for_the_chosen_video(tmp_path, monkeypatch):
    from novaplan_core.backends.novaplan_hand import NovaPlanHandFlowClient
    from novaplan_core.planning import planner
    from novaplan_core.sim.flaws import FlawRates
    from novaplan_core.sim.imaginer import SimImaginer
    from novaplan_core.sim.video_model import SimVideoModel
    from tests.fakes.novaplan_flow_hand import HandKnobs, make_hand_app
    from tests.fakes.novaplan_services import serve

    # a turn forces hand flow (> 45 degrees per frame)
    monkeypatch.setattr(planner, "action_text",
                        lambda o, t: f"Pick up the {o} block, give it a quarter turn and place it on the {t} block.")
    world = SimWorld(0)
    app, state = make_hand_app(HandKnobs(require_bgr_marker=False))
    with serve(app) as url:
        runner = EpisodeRunner(world, make_task("block_stacking", 0), ApproveOnceThenAbort(), NovaPlanConfig(),
                               runs_root=tmp_path, seed=0,
                               imaginer=SimImaginer(SimVideoModel(world, flaw_rates=FlawRates.none())),
                               hand_estimator=NovaPlanHandFlowClient(url=url, timeout_s=20.0, retries=0))
        runner.run(max_steps=1)
    assert len(state.requests) == 1  # the chosen rollout's video went to the service, once
    assert state.requests[0]["camera_intrinsics"] == pytest.approx(world.scene.intrinsics.as_list())
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    switch = next(e for e in events if e["kind"] == "flow_switch")
    assert switch["object_flow"]["should_switch_to_hand"] or not switch["object_flow"]["valid"]
    # the fake's synthetic hand is nowhere near the block, so the calibration must refuse it
    assert switch["hand_flow"] is not None and switch["selected_flow"] == "none"
    failed = next(e for e in events if e["kind"] == "grounding_failed")
    assert "hand flow:" in failed["error"]
