"""The watering can in the safety check: its dark spout (outside the can's colour mask) is part of
the can, so it is not an obstacle where the can stood; and the jaws' half turn about their approach
keeps the carried object's path. Checked against the simulator's
true can pose."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.spatial import cKDTree

from novaplan_core.config import NovaPlanConfig
from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.can import can_attachment_points, perceive_can
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.planning.grounding import JAW_HALF_TURN, GroundedMotion, half_turned
from novaplan_core.robot.collision_model import PerceivedCollisionModel, RobotGeometry
from novaplan_core.sim.imagined_motion import mat_of
from novaplan_core.sim.props import WateringCan
from novaplan_core.sim.tasks.water_plant import CAN, POT
from tests.helpers import water_plant_layout

CAN_NAME = "cyan watering can"
SPOUT_RADIUS_M = 0.008
"""The spout capsule's radius (``sim.props.WateringCan``), metres."""
ROSE_REACH_M = 0.021
"""The rose (a 14 mm-radius disc, 6 mm half-thick, at the spout's tip) lies within this of the spout's axis, metres."""
ON_SPOUT_TOL_M = 0.006
"""A spout point lies this close to the capsule's surface (the points are its visible surface), metres."""
ON_BODY_TOL_M = 0.005
"""A body point (a dark speckle the colour mask leaves out) lies this close to the body's cylinder, metres."""


_layout = functools.cache(water_plant_layout)
"""(world, observation) of the task's layout for a seed, once per seed in this file."""


def _spout_distance(world, pts: np.ndarray) -> np.ndarray:
    """(N,) distance of world points to the true spout's axis segment, metres."""
    p, q = world.object_pose(CAN)
    R = mat_of(q)
    a = p + R @ np.array(WateringCan.SPOUT_BASE)
    b = p + R @ np.array(WateringCan.SPOUT_TIP)
    t = np.clip((pts - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
    return np.linalg.norm(pts - (a + t[:, None] * (b - a)), axis=1)


def _on_body(world, pts: np.ndarray) -> np.ndarray:
    """(N,) whether world points lie on the can's true body cylinder (within ``ON_BODY_TOL_M``)."""
    p, q = world.object_pose(CAN)
    local = (pts - p) @ mat_of(q)
    return ((np.linalg.norm(local[:, :2], axis=1) < WateringCan.RADIUS + ON_BODY_TOL_M)
            & (local[:, 2] < WateringCan.BODY_HEIGHT + ON_BODY_TOL_M))


@pytest.mark.parametrize("task_seed", [0, 1, 2, 3])
def test_the_spout_joins_the_can_and_nothing_else_does(task_seed):
    world, obs = _layout(task_seed)
    cfg = NovaPlanConfig().safety
    spout = can_attachment_points(obs, CAN_NAME, cfg.table_top_z_m + cfg.table_band_m)
    d = _spout_distance(world, spout)
    assert np.all(_on_body(world, spout) | (d < ROSE_REACH_M))  # every joined point is the can
    assert int((d < SPOUT_RADIUS_M + ON_SPOUT_TOL_M).sum()) > 100  # the spout's visible surface, 12 cm long
    # and the whole of what the camera sees of the spout and the rose joins (none of it is left standing)
    pts, _ = depth_to_points(obs.depth, obs.intrinsics)
    P = transform_points(obs.T_world_cam, pts)
    seen = P[(_spout_distance(world, P) < ROSE_REACH_M) & ~_on_body(world, P)]
    gap, _ = cKDTree(spout).query(seen)
    assert float(np.mean(gap < 0.003)) > 0.97
    pot, _ = world.object_pose(POT)
    assert float(np.linalg.norm(spout[:, :2] - pot[:2], axis=1).min()) > 0.05  # not the pot, soil or plant


def test_the_spout_is_not_an_obstacle_where_the_can_stood():
    world, obs = _layout(1)
    cfg = NovaPlanConfig().safety
    can = perceive_can(obs, CAN_NAME)
    spout = can_attachment_points(obs, CAN_NAME, cfg.table_top_z_m + cfg.table_band_m)
    pts, _ = depth_to_points(obs.depth, obs.intrinsics, stride=cfg.cloud_stride_px)
    P = transform_points(obs.T_world_cam, pts)
    T_grasp = np.eye(4)
    T_grasp[:3, 3] = can.centroid
    robot = RobotGeometry(world.scene.model)

    def model(attached):
        return PerceivedCollisionModel.from_observation(robot, cfg, P, obs.q, obs.gripper, grasped_points=can.points,
                                                        T_world_tcp_grasp=T_grasp, attached_points=attached)

    without, whole = model(None), model(spout)
    near = SPOUT_RADIUS_M + ON_SPOUT_TOL_M
    # the colour mask alone leaves the spout standing where the can was: the carried can meets it
    assert int((_spout_distance(world, without.points) < near).sum()) > 50
    assert int((_spout_distance(world, whole.points) < ROSE_REACH_M).sum()) == 0
    # the carried points are the can's colour mask's either way (the spout is not carried)
    np.testing.assert_array_equal(whole.held.points_tcp, without.held.points_tcp)
    # nothing else left the world: every point removed is the spout or the rose
    kept = cKDTree(whole.points)
    gone = without.points[~np.isfinite(kept.query(without.points, distance_upper_bound=1e-9)[0])]
    assert np.all(_spout_distance(world, gone) < ROSE_REACH_M + cfg.grasped_exclusion_m)


def test_half_turned_jaws_carry_the_object_along_the_same_path():
    rng = np.random.default_rng(0)

    def pose(p):
        A = rng.normal(size=(3, 3))
        Q, _ = np.linalg.qr(A)
        T = np.eye(4)
        T[:3, :3] = Q * np.sign(np.linalg.det(Q))
        T[:3, 3] = p
        return T

    grasp = Grasp(T_world_tcp=pose([0.4, -0.2, 0.1]), width_m=0.02, confidence=1.0)
    Ms = [pose(rng.normal(scale=0.1, size=3)) for _ in range(4)]  # object motions, world frame
    back = np.eye(4)
    back[2, 3] = -0.1
    up = np.eye(4)
    up[2, 3] = 0.05
    park = pose([0.3, 0.0, 0.5])
    Ts = [grasp.T_world_tcp @ back, grasp.T_world_tcp, grasp.T_world_tcp, *[M @ grasp.T_world_tcp for M in Ms],
          Ms[-1] @ grasp.T_world_tcp, up @ Ms[-1] @ grasp.T_world_tcp, park]
    labels = ("pregrasp", "grasp", "close", *["transport"] * 4, "release", "retreat", "park")
    motion = GroundedMotion(flow_source="hand", grasp=grasp, Ts_world_tcp=np.array(Ts),
                            gripper=np.zeros(len(Ts)), labels=labels, frame_indices=np.arange(4),
                            Ts_motion_cam=np.tile(np.eye(4), (4, 1, 1)), switch_record={})
    turned = half_turned(motion)
    np.testing.assert_allclose(turned.grasp.T_world_tcp, grasp.T_world_tcp @ JAW_HALF_TURN)
    inv_a, inv_b = np.linalg.inv(grasp.T_world_tcp), np.linalg.inv(turned.grasp.T_world_tcp)
    for k in range(len(labels) - 1):
        # the object's pose at each waypoint (what the jaws hold) is the same
        np.testing.assert_allclose(turned.Ts_world_tcp[k] @ inv_b, motion.Ts_world_tcp[k] @ inv_a, atol=1e-12)
        # the approach axis and the TCP point are the same, the closing axis reversed
        np.testing.assert_allclose(turned.Ts_world_tcp[k][:3, 2:], motion.Ts_world_tcp[k][:3, 2:], atol=1e-12)
        np.testing.assert_allclose(turned.Ts_world_tcp[k][:3, 0], -motion.Ts_world_tcp[k][:3, 0], atol=1e-12)
    np.testing.assert_allclose(turned.Ts_world_tcp[-1], park)  # the park pose is the arm's, not the grasp's
    np.testing.assert_array_equal(turned.relative_ee_transforms, motion.relative_ee_transforms)
