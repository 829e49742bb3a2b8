"""Watering the plant: the imagined pour, why object flow gives way to hand flow on it, the hand's
contact prior on the handle, the grasp across the handle bar, and an executed pour, all checked
against the simulator's ground truth (sidecar, body poses)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.geometry.kabsch import rotation_angle_deg
from novaplan_core.grasping.handle_grasp import fit_handle_bar
from novaplan_core.perception.can import is_can, perceive_can, perceive_track_object
from novaplan_core.perception.hand_flow import HandTrack, calibrate_hand_flow
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.planning.grasp_choice import choose_grasp
from novaplan_core.planning.hand_grounding import contact_points_world, ground_hand_flow, motion_onset
from novaplan_core.planning.placement_rules import pour_action
from novaplan_core.planning.switching import flow_switch_record
from novaplan_core.robot.controller import SimArmController
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import plan_joint_trajectory
from novaplan_core.sim.hand_estimator import SimHandEstimator
from novaplan_core.sim.imagined_motion import mat_of, tilt_deg
from novaplan_core.sim.props import WateringCan
from novaplan_core.sim.tasks import make_task, world_for
from novaplan_core.sim.tasks.water_plant import CAN
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.types import Proposal
from tests.helpers import water_plant_layout

SEEDS = (1000, 1001, 1003)
"""Rollout seeds of clean pours on the task's seed-0 layout (1002 is an occlusion flaw)."""
HANDLE_CONTACT_TOL_M = 0.035
"""The contact prior lies this close to the handle bar's axis (the true fingertips sit ~2 cm from it), metres."""
BAR_FIT_TOL_M = 0.003
"""The fitted bar's centre lies this close to the true axis (measured: < 0.5 mm), metres."""
GRASP_AXIS_TOL_M = 0.005
"""The chosen grasp's TCP lies this close to the true bar axis, metres."""
SPARSE_TILT = ((1, 101000), (8, 801000))
"""(task seed, rollout seed) of clean pours whose tilt keeps 6-9 tracked points on a step, which the
contract's fit turns into 26-34 deg (under theta_max): the flow is valid by the contract's rule."""
HANDLE_BEHIND_BODY = ((2, 201000), (5, 501000))
"""(task seed, rollout seed) of clean pours where the camera sees the handle just behind the can's body:
the contact tip's disc spans the body (7-10 cm nearer) and the handle."""


@pytest.fixture(scope="module")
def scene():
    task = make_task("water_plant", 0)
    world = world_for(task, 0, None)
    world.reset(0, layout=task.layout())
    obs = world.observe()
    video = SimVideoModel(world)
    proposal = Proposal(action=pour_action("cyan watering can"), track_object="cyan watering can")
    cfg = NovaPlanConfig()
    out = []
    for seed in SEEDS:
        r = video.generate(world.copy_data(), proposal, seed, num_frames=41, fps=16, rollout_id=0)
        out.append((r, analyze_rollout(r, obs, cfg)))
    return world, obs, cfg, out


_layout = functools.cache(water_plant_layout)
"""(world, observation) of the task's layout for a seed, once per seed in this file."""


def _pour(task_seed: int, rollout_seed: int):
    """(world, obs, cfg, rollout, analysis, hand flow) of one imagined pour on a task seed's layout."""
    world, obs = _layout(task_seed)
    cfg = NovaPlanConfig()
    proposal = Proposal(action=pour_action("cyan watering can"), track_object="cyan watering can")
    r = SimVideoModel(world).generate(world.copy_data(), proposal, rollout_seed, num_frames=41, fps=16, rollout_id=0)
    a = analyze_rollout(r, obs, cfg)
    return world, obs, cfg, r, a, _hand(r, a, obs, cfg)


def _bar_distance(world, x: np.ndarray) -> float:
    p, q = world.object_pose(CAN)
    R = mat_of(q)
    a = p + R @ [WateringCan.HANDLE_X, 0.0, WateringCan.HANDLE_Z[0]]
    b = p + R @ [WateringCan.HANDLE_X, 0.0, WateringCan.HANDLE_Z[1]]
    t = np.clip((x - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return float(np.linalg.norm(x - (a + t * (b - a))))


def _bar_axis(world) -> np.ndarray:
    return mat_of(world.object_pose(CAN)[1])[:, 2]


def _x_ref(kin, obs) -> np.ndarray:
    """The loop's preferred closing axis: joint 7 mid-range."""
    q_mid = obs.q.copy()
    q_mid[6] = 0.5 * (kin.lower[6] + kin.upper[6])
    return kin.fk(q_mid)[:3, 0]


def _hand(r, a, obs, cfg):
    est = SimHandEstimator().estimate(r, obs.T_world_cam, seed=r.seed)
    track = HandTrack(joints=np.nan_to_num(est.joints), valid=est.valid)
    return calibrate_hand_flow(track, a.masks, a.depth_metric, obs.intrinsics, cfg.hand, mode="grasp")


def test_imagined_pour_turns_the_can_tens_of_degrees_between_frames(scene):
    _, _, _, rollouts = scene
    for r, _ in rollouts:
        poses = np.asarray(r.sidecar["object_poses_world"][CAN])
        steps = [rotation_angle_deg(mat_of(poses[t, 3:]) @ mat_of(poses[t - 1, 3:]).T) for t in range(1, len(poses))]
        goal = r.sidecar["motion"]["tilt_goal_deg"]
        assert 60.0 <= goal <= 100.0
        # a 3-frame min-jerk tilt: the middle step turns 58% of the tilt (35-58 deg)
        assert max(steps) == pytest.approx(0.58 * goal, abs=2.0)
        assert max(steps) > 35.0


def test_object_flow_loses_the_tilting_can_and_hand_flow_is_selected(scene):
    """The LK tracker keeps a handful of its points through a 40-55 deg step: that step is
    either a failed one (< 6 points: invalid flow) or its contract fit reports a rotation
    above theta_max. Either way the reference rule picks the (valid) hand flow."""
    _, obs, cfg, rollouts = scene
    for r, a in rollouts:
        hand = _hand(r, a, obs, cfg)
        assert hand.valid, hand.rejection_reason
        rec = flow_switch_record(a.flow, cfg.switch.theta_max_deg, hand.record())
        assert rec["selected_flow"] == "hand", rec["reason"]
        assert (not a.flow.valid) or a.flow.max_rotation_deg > cfg.switch.theta_max_deg
        # tracking collapses on the tilt: fewer than 12 of the 512 keypoints survive some step
        tilt = r.sidecar["motion"]["pour_frames"][0]
        assert min(a.flow.valid_point_counts[tilt - 4:tilt + 10]) < cfg.object_flow.min_points_for_rotation


def test_contact_prior_sits_on_the_handle(scene):
    world, obs, cfg, rollouts = scene
    for r, a in rollouts:
        hand = _hand(r, a, obs, cfg)
        onset = motion_onset(a, hand)
        assert onset == hand.t_rest
        c = contact_points_world(hand, obs.T_world_cam, onset)[0]
        assert _bar_distance(world, c) < HANDLE_CONTACT_TOL_M


def test_can_perception_keeps_the_handle(scene):
    world, obs, _, _ = scene
    assert is_can("cyan watering can") and not is_can("cyan block")
    can = perceive_can(obs, "cyan watering can")
    assert can is not None
    near = np.array([_bar_distance(world, x) for x in can.points]) < WateringCan.HANDLE_RADIUS + 0.004
    assert near.sum() > 100  # the handle's visible surface, which the block perception cuts away
    blocks = {}
    assert perceive_track_object(obs, "cyan watering can", blocks) is not None
    p, _ = world.object_pose(CAN)
    assert np.linalg.norm(can.centroid[:2] - p[:2]) < 0.06


def test_handle_bar_is_fitted_on_the_true_bar(scene):
    world, obs, cfg, rollouts = scene
    can = perceive_can(obs, "cyan watering can")
    for r, a in rollouts:
        hand = _hand(r, a, obs, cfg)
        c = contact_points_world(hand, obs.T_world_cam, motion_onset(a, hand))
        bar = fit_handle_bar(can.points, c, rng=0)
        assert bar is not None
        assert _bar_distance(world, bar.centre) < BAR_FIT_TOL_M
        assert np.degrees(np.arccos(abs(bar.axis @ _bar_axis(world)))) < 3.0
        assert bar.radius == pytest.approx(WateringCan.HANDLE_RADIUS, abs=0.002)
        # the seen bar runs between the posts (66 mm free of the 80 mm axis)
        assert 0.06 < 2.0 * bar.half_length < 0.10


def test_hand_guided_grasp_closes_across_the_handle(scene):
    """Not on the 9 cm body (wider than the 8.5 cm stroke): on the bar, the jaw closing across it."""
    world, obs, cfg, rollouts = scene
    kin = Fr3Kinematics(world.model)
    can = perceive_can(obs, "cyan watering can")
    u = _bar_axis(world)
    for r, a in rollouts:
        hand = _hand(r, a, obs, cfg)
        c = contact_points_world(hand, obs.T_world_cam, motion_onset(a, hand))
        choice = choose_grasp(obs, can, cfg, kin, x_ref=_x_ref(kin, obs), contact_points=c, seed=r.seed)
        T = choice.grasp.T_world_tcp
        assert choice.method == "hand_guided"
        assert _bar_distance(world, T[:3, 3]) < GRASP_AXIS_TOL_M
        assert abs(T[:3, 0] @ u) < np.sin(np.radians(10.0))  # closing across the bar
        assert abs(T[:3, 2] @ u) < np.sin(np.radians(10.0))  # approaching it from the side,
        # from outside the can: the palm behind the bar, facing the body (bar -> body is the can's +x)
        assert T[:3, 2] @ mat_of(world.object_pose(CAN)[1])[:, 0] > 0.5
        assert choice.grasp.width_m == pytest.approx(2 * WateringCan.HANDLE_RADIUS, abs=0.004)


def test_executed_pour_tilts_the_can_over_the_pot_and_sets_it_upright():
    """Ground one clean rollout through hand flow, plan, execute on the simulated FR3 and watch."""
    task = make_task("water_plant", 0)
    world = world_for(task, 0, None)
    world.reset(0, layout=task.layout())
    task.reset_watch()
    obs = world.observe()
    cfg = NovaPlanConfig()
    kin = Fr3Kinematics(world.model)
    proposal = Proposal(action=pour_action("cyan watering can"), track_object="cyan watering can")
    r = SimVideoModel(world).generate(world.copy_data(), proposal, SEEDS[0], num_frames=41, fps=16, rollout_id=0)
    a = analyze_rollout(r, obs, cfg)
    hand = _hand(r, a, obs, cfg)
    rec = flow_switch_record(a.flow, cfg.switch.theta_max_deg, hand.record())
    assert rec["selected_flow"] == "hand"
    can = perceive_can(obs, "cyan watering can")
    c = contact_points_world(hand, obs.T_world_cam, motion_onset(a, hand))
    choice = choose_grasp(obs, can, cfg, kin, x_ref=_x_ref(kin, obs), contact_points=c, seed=r.seed)
    grounded = ground_hand_flow(a, hand, obs, can, cfg, choice.grasp, rec)
    traj = plan_joint_trajectory(kin, grounded.Ts_world_tcp, grounded.gripper, obs.q, cfg.motion)
    assert all(kin.within_limits(q) for q in traj.q)  # the ~70-100 deg tilt stays inside the FR3's ranges
    tilts = []

    def tick(_t: float) -> None:
        task.watch(world)
        tilts.append(tilt_deg(mat_of(world.object_pose(CAN)[1])))

    result = SimArmController(world.scene, world.data, kin).execute(traj, on_tick=tick, tick_every_s=0.05)
    assert result.completed
    goal = r.sidecar["motion"]["tilt_goal_deg"]
    assert max(tilts) == pytest.approx(goal, abs=15.0)  # the can follows the hand's tilt in the jaw
    assert task.max_tilt_over_pot_deg >= 45.0
    assert task.poured
    assert task.steps_succeeded(world) == 1  # and stands upright on the table again
    # set down where the video puts it (the arrival anchor), not where the hand's drift would
    end = np.asarray(r.sidecar["object_poses_world"][CAN])[-1, :3]
    assert np.linalg.norm(world.object_pose(CAN)[0][:2] - end[:2]) < 0.03


@pytest.mark.parametrize("task_seed,rollout_seed", SPARSE_TILT)
def test_a_tilt_tracked_on_too_few_points_selects_hand_flow(task_seed, rollout_seed):
    """The contract's rule keeps object flow here (no failed step, fitted rotation < 45 deg), and object
    flow of the big tilt fails; too few points to verify the rotation make the flow invalid instead."""
    _, _, cfg, r, a, hand = _pour(task_seed, rollout_seed)
    assert hand.valid, hand.rejection_reason
    tilt = r.sidecar["motion"]["pour_frames"][0]
    assert a.flow.valid and a.flow.max_rotation_deg < cfg.switch.theta_max_deg  # measured: 25.8, 34.3 deg
    assert min(a.flow.valid_point_counts[tilt - 4:tilt + 10]) < cfg.switch.min_rotation_points  # measured: 6
    rec = flow_switch_record(a.flow, cfg.switch.theta_max_deg, hand.record(),
                             min_rotation_points=cfg.switch.min_rotation_points)
    assert rec["selected_flow"] == "hand" and not rec["switch_to_hand"]
    assert rec["reason"].startswith("object flow invalid: rotation unverified at steps")
    assert flow_switch_record(a.flow, cfg.switch.theta_max_deg, hand.record(), min_rotation_points=0)[
        "selected_flow"] == "object"  # the contract's rule alone


@pytest.mark.parametrize("task_seed,rollout_seed", HANDLE_BEHIND_BODY)
def test_contact_prior_on_a_handle_seen_behind_the_body(task_seed, rollout_seed):
    """Measured: the prior sits 1.9 / 2.0 cm from the bar's axis; the plain disc mean put it 5.2 / 6.1 cm
    off, on the body, and the contact filter then kept 3 / 0 of the 56 handle grasps."""
    world, obs, cfg, r, a, hand = _pour(task_seed, rollout_seed)
    onset = motion_onset(a, hand)
    c = contact_points_world(hand, obs.T_world_cam, onset)
    assert _bar_distance(world, c[0]) < HANDLE_CONTACT_TOL_M
    plain_cfg = dataclasses.replace(cfg.hand, occlusion_margin_m=float("inf"))
    est = SimHandEstimator().estimate(r, obs.T_world_cam, seed=r.seed)
    plain = calibrate_hand_flow(HandTrack(joints=np.nan_to_num(est.joints), valid=est.valid), a.masks,
                                a.depth_metric, obs.intrinsics, plain_cfg, mode="grasp")
    assert _bar_distance(world, contact_points_world(plain, obs.T_world_cam, onset)[0]) > 0.04
    kin = Fr3Kinematics(world.model)
    can = perceive_can(obs, "cyan watering can")
    choice = choose_grasp(obs, can, cfg, kin, x_ref=_x_ref(kin, obs), contact_points=c, seed=r.seed)
    assert choice.method == "hand_guided"
    assert _bar_distance(world, choice.grasp.T_world_tcp[:3, 3]) < GRASP_AXIS_TOL_M
    assert choice.grasp.width_m == pytest.approx(2 * WateringCan.HANDLE_RADIUS, abs=0.004)
