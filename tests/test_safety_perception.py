"""The perception-built collision model: static cell + perceived points + the held object's points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import novaplan_core.sim.scene as scene_mod
from novaplan_core.config import MotionConfig, SafetyConfig
from novaplan_core.robot.collision_model import PerceivedCollisionModel, RobotGeometry
from novaplan_core.robot.ik import solve_ik
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.safety import check_motion
from novaplan_core.robot.safety_fuzz import block_points
from novaplan_core.robot.trajectory import GRIPPER_MAX, JointTrajectory, plan_joint_trajectory
from novaplan_core.robot_model.fr3 import HOME_QPOS

MOTION = MotionConfig()
SAFETY = SafetyConfig()
S = 0.0508
BLOCK = np.array([0.50, 0.0, S / 2])
"""A block that only the perceived points contain (the static cell is the table)."""


@pytest.fixture(scope="module")
def scene():
    return scene_mod.compile_scene()


@pytest.fixture(scope="module")
def kin(scene):
    return Fr3Kinematics(scene.model)


@pytest.fixture(scope="module")
def robot(scene):
    return RobotGeometry(scene.model)


def _down(kin: Fr3Kinematics, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = kin.fk(HOME_QPOS)[:3, :3]
    T[:3, 3] = p
    return T


def _world(robot, points, **kw) -> PerceivedCollisionModel:
    return PerceivedCollisionModel.from_observation(robot, SAFETY, points, HOME_QPOS, GRIPPER_MAX, **kw)


def _descend(kin, p_to, gripper=0.0) -> JointTrajectory:
    wps = np.array([_down(kin, p_to + [0, 0, 0.15]), _down(kin, p_to)])
    return plan_joint_trajectory(kin, wps, np.full(2, gripper), HOME_QPOS, MOTION)


def test_a_trajectory_through_a_perceived_block_the_static_cell_lacks_is_refused(kin, robot):
    """Closed jaws lowered 2 cm into a block that only the observation's points contain."""
    tr = _descend(kin, BLOCK + [0, 0, S / 2 - 0.02])
    static_only = check_motion(kin, tr, MOTION, SAFETY, _world(robot, np.zeros((0, 3))))
    assert static_only.ok, static_only.violations  # the static cell (table, no fixtures) has no block there
    rep = check_motion(kin, tr, MOTION, SAFETY, _world(robot, block_points(BLOCK)))
    assert not rep.ok
    hits = [v for v in rep.details if v.kind == "collision"]
    assert hits and {v.joint for v in hits} <= {"finger_left_body", "finger_right_body", "gripper"}
    # the block's surface points lie inside the fingers (up to their half thickness), not a graze
    assert all(v.value > 0.002 for v in hits), [v.message for v in hits]
    assert "perceived points" in hits[0].message and f"sample {hits[0].sample}" in hits[0].message
    drop = _drop(kin, robot)
    assert all(kin.fk(tr.q[v.sample])[2, 3] - drop < S for v in hits)  # where the fingertips are in the block


def test_the_grasped_object_is_excluded_and_the_neighbour_is_not(kin, robot):
    """Open jaws descend around the grasped block: accepted; the same descent onto a block 6 cm away,
    perceived but not grasped, is refused."""
    tr = _descend(kin, BLOCK + [0, 0, 0.0], gripper=GRIPPER_MAX)
    grasped = block_points(BLOCK)
    rep = check_motion(kin, tr, MOTION, SAFETY, _world(robot, grasped, grasped_points=grasped))
    assert rep.ok, rep.violations
    neighbour = block_points(BLOCK + [0.0, 0.065, 0.0])
    rep = check_motion(kin, tr, MOTION, SAFETY, _world(robot, np.concatenate([grasped, neighbour]),
                                                        grasped_points=grasped))
    assert not rep.ok and any("finger" in (v.joint or "") for v in rep.details if v.kind == "collision")


def test_support_contact_is_tolerated_within_its_margin(kin, robot):
    """Placing presses the jaws onto the support: its points may lie up to 8 mm inside the robot's geometry.
    The gripper housing 5 mm into the support (a stack) passes, 15 mm is refused (the fingers, 4-6 mm thick
    per half, are inside it all along); the same 5 mm into a block that is not the support is refused."""
    sup = np.concatenate([block_points(BLOCK + [0, 0, k * S]) for k in range(3)])  # a stack of three
    for depth, ok in ((0.005, True), (0.015, False)):
        tr = _descend(kin, BLOCK + [0, 0, 2.5 * S - depth + _drop(kin, robot, "gripper")])
        rep = check_motion(kin, tr, MOTION, SAFETY, _world(robot, sup, support_points=sup))
        assert rep.ok is ok, (depth, rep.violations)
        if not ok:
            assert any("gripper <-> support points" in v.message and "allowed 8.0 mm" in v.message
                       for v in rep.details), rep.violations
    rep = check_motion(kin, tr, MOTION, SAFETY, _world(robot, sup))
    assert not rep.ok and any("perceived points" in v.message for v in rep.details)


def _drop(kin, robot, prefix: str = "finger") -> float:
    """How far the lowest vertex of the parts named ``prefix``... lies below the TCP, jaws closed, pointing
    down, metres."""
    R, t = robot.poses(solve_ik(kin, _down(kin, [0.5, 0.0, 0.3]), HOME_QPOS, MOTION), 0.0)
    z = min(float((p.vertices @ Rp.T + tp)[:, 2].min()) for p, Rp, tp in zip(robot.parts, R, t)
            if p.name.startswith(prefix))
    return 0.3 - z


def test_the_held_object_is_its_points_carried_with_the_grasp(kin, robot):
    """A grasped block carried down onto another perceived block is refused (the held object's points,
    posed by FK of q); set on the same block named as the support it is accepted."""
    src = np.array([0.45, -0.2, S / 2])
    held = block_points(src)
    other = block_points(BLOCK)
    T_grasp = _down(kin, src)
    onto = BLOCK + [0, 0, S + 0.001]
    wps = np.array([T_grasp, T_grasp, _down(kin, src + [0, 0, 0.12]), _down(kin, onto + [0, 0, 0.06]),
                    _down(kin, onto - [0, 0, 0.01])])
    # start at the grasp pose, jaws open, then close and carry
    q_grasp = solve_ik(kin, T_grasp, HOME_QPOS, MOTION)
    tr = plan_joint_trajectory(kin, wps, np.array([GRIPPER_MAX, 0.0, 0.0, 0.0, 0.0]), q_grasp, MOTION)
    pts = np.concatenate([held, other])
    kw = {"grasped_points": held, "T_world_tcp_grasp": T_grasp}
    world = PerceivedCollisionModel.from_observation(robot, SAFETY, pts, q_grasp, GRIPPER_MAX, **kw)
    rep = check_motion(kin, tr, MOTION, SAFETY, world)
    held_hits = [v for v in rep.details if v.joint == "held object"]
    assert held_hits and "held object <-> perceived points (clearance" in held_hits[0].message, rep.violations
    T = kin.fk(tr.q[held_hits[0].sample])  # where the carried block's bottom is at the other's top or below
    assert T[2, 3] - S / 2 < BLOCK[2] + S / 2 + SAFETY.held_clearance_m
    world = PerceivedCollisionModel.from_observation(robot, SAFETY, pts, q_grasp, GRIPPER_MAX,
                                                     support_points=other, **kw)
    rep = check_motion(kin, tr, MOTION, SAFETY, world)
    assert rep.ok, rep.violations
    # no support named (a seat): what the block touches where the jaws open is its support
    T_release = _down(kin, onto)
    world = PerceivedCollisionModel.from_observation(robot, SAFETY, pts, q_grasp, GRIPPER_MAX,
                                                     T_world_tcp_release=T_release, **kw)
    assert len(world.support_points) > 0 and len(world.points) < len(other)
    tr_place = plan_joint_trajectory(kin, np.array([*wps[:4], T_release]),
                                     np.array([GRIPPER_MAX, 0.0, 0.0, 0.0, 0.0]), q_grasp, MOTION)
    assert check_motion(kin, tr_place, MOTION, SAFETY, world).ok
    # released 10 cm to the side, the block's top is not its support: set 1 mm above it, refused
    world = PerceivedCollisionModel.from_observation(robot, SAFETY, pts, q_grasp, GRIPPER_MAX,
                                                     T_world_tcp_release=_down(kin, onto + [0, 0.1, 0]), **kw)
    assert not check_motion(kin, tr_place, MOTION, SAFETY, world).ok


def test_the_robot_own_points_are_not_obstacles(kin, robot):
    """Points on the arm's surface at the observed pose are the arm (removed), not something to avoid."""
    R, t = robot.poses(HOME_QPOS, GRIPPER_MAX)
    on_arm = np.concatenate([p.vertices @ Rp.T + tp for p, Rp, tp in zip(robot.parts, R, t)])
    world = _world(robot, on_arm)
    assert len(world.points) == 0
    tr = _descend(kin, np.array([0.45, 0.0, 0.2]), gripper=GRIPPER_MAX)
    assert check_motion(kin, tr, MOTION, SAFETY, world).ok


def _sweep(kin, y0: float, y1: float, z: float, duration_s: float) -> JointTrajectory:
    """Two samples, linear in q between them (what the controller interpolates), qd consistent."""
    qa = solve_ik(kin, _down(kin, [0.5, y0, z]), HOME_QPOS, MOTION)
    qb = solve_ik(kin, _down(kin, [0.5, y1, z]), qa, MOTION)
    qd = np.tile((qb - qa) / duration_s, (2, 1))
    return JointTrajectory(times=np.array([0.0, duration_s]), q=np.stack([qa, qb]), qd=qd,
                           gripper=np.zeros(2), Ts_world_tcp=np.stack([kin.fk(qa), kin.fk(qb)]))


def test_the_motion_between_samples_is_checked(kin, robot):
    """Both samples clear of the block, the straight joint-space motion between them through it: refused."""
    tr = _sweep(kin, -0.15, 0.15, S - 0.005, 20.0)
    world = _world(robot, block_points(BLOCK))
    margins, _ = world._margins(kin, tr.q, tr.gripper, np.zeros(2, bool))
    assert margins.min() > 0.02  # the samples alone see nothing
    rep = check_motion(kin, tr, MOTION, SAFETY, world)
    assert not rep.ok and any(v.kind == "collision" for v in rep.details), rep.violations


@settings(max_examples=25, deadline=None)
@given(y0=st.floats(-0.25, -0.06), y1=st.floats(0.06, 0.25), z=st.floats(0.03, 0.16))
def test_an_accepted_sweep_is_clear_at_every_intermediate_pose(kin, robot, y0, y1, z):
    """Soundness of the between-sample certificate: whatever it accepts is clear on a 400-pose dense
    resampling of the same linear motion."""
    tr = _sweep(kin, y0, y1, z, 20.0)
    world = _world(robot, block_points(BLOCK))
    rep = check_motion(kin, tr, MOTION, SAFETY, world)
    s = np.linspace(0.0, 1.0, 400)[:, None]
    Q = (1 - s) * tr.q[0] + s * tr.q[1]
    dense, _ = world._margins(kin, Q, np.zeros(len(Q)), np.zeros(len(Q), bool))
    if rep.ok:
        assert dense.min() >= 0.0, dense.min()
    if dense.min() < 0.0:
        assert not rep.ok
