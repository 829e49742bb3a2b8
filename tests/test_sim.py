"""The simulated world: model source, camera geometry, contact settings that hold a block."""

import mujoco
import numpy as np
import pytest

from novaplan_core.config import MotionConfig
from novaplan_core.perception.pointcloud import project
from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.robot.controller import SimArmController
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import plan_joint_trajectory
from novaplan_core.robot_model import description as fr3
from novaplan_core.robot_model.fr3 import HOME_QPOS
from novaplan_core.sim.scene import BLOCK_SIZE, GRIPPER_STROKE, compile_scene
from novaplan_core.sim.world import SimWorld


@pytest.fixture(scope="module")
def world():
    return SimWorld(seed=3)


def test_scene_uses_menagerie_fr3_when_available(world):
    assert world.scene.info.robot_source == "menagerie"
    assert world.model.nu == 9  # 7 torque motors + 2 jaw servos
    assert world.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert world.model.opt.impratio == pytest.approx(10.0)


def test_builtin_fallback_when_menagerie_is_missing(monkeypatch, caplog):
    def boom():
        raise OSError("no cache, no network")

    monkeypatch.setattr(fr3, "_menagerie_spec", boom)
    with caplog.at_level("WARNING"):
        scene = compile_scene()
    assert scene.info.robot_source == "builtin"
    assert sum("built-in FR3" in r.message for r in caplog.records) == 1
    kin = Fr3Kinematics(scene.model)
    d = mujoco.MjData(scene.model)
    d.qpos[scene.arm_qpos_adr] = HOME_QPOS
    mujoco.mj_forward(scene.model, d)
    assert np.allclose(kin.fk(HOME_QPOS)[:3, 3], d.site_xpos[scene.tcp_site_id], atol=1e-9)


def test_camera_projects_block_centres_onto_their_pixels(world):
    obs = world.observe()
    T_cw = np.linalg.inv(obs.T_world_cam)
    for colour in ("red", "blue", "green", "yellow"):
        p, _ = world.block_pose(f"block_{colour}")
        top = p + [0, 0, BLOCK_SIZE / 2]
        uv = project((T_cw @ np.append(top, 1))[None, :3], obs.intrinsics)[0]
        mask = colour_mask(obs.rgb, colour)
        v, u = np.nonzero(mask)
        # the top face centre lies inside the block's silhouette, near its upper half
        assert u.min() <= uv[0] <= u.max() and v.min() <= uv[1] <= v.max()
        # depth at the block's front face matches geometry within 5 mm
        front = p + [BLOCK_SIZE / 2, 0, 0]
        zc = (T_cw @ np.append(front, 1))[2]
        uvf = np.rint(project((T_cw @ np.append(front, 1))[None, :3], obs.intrinsics)[0]).astype(int)
        assert obs.depth[uvf[1], uvf[0]] == pytest.approx(zc, abs=0.005)


def test_grasped_block_slips_at_most_1mm_over_a_03m_move():
    world = SimWorld(seed=0)
    world.reset(0, layout={"block_red": np.array([0.45, -0.15, BLOCK_SIZE / 2]),
                           "block_blue": np.array([0.6, 0.2, BLOCK_SIZE / 2]),
                           "block_green": np.array([0.35, 0.2, BLOCK_SIZE / 2]),
                           "block_yellow": np.array([0.6, -0.25, BLOCK_SIZE / 2])})
    kin = Fr3Kinematics(world.model)
    ctrl = SimArmController(world.scene, world.data, kin)
    p, _ = world.block_pose("block_red")
    down = np.diag([1.0, -1.0, -1.0])
    def pose(xyz):
        T = np.eye(4)
        T[:3, :3] = down
        T[:3, 3] = xyz
        return T
    grasp = p + [0, 0, 0.004]
    opened, closed = GRIPPER_STROKE / 2, 0.0
    Ts = [pose(grasp + [0, 0, 0.1]), pose(grasp), pose(grasp), pose(grasp + [0, 0, 0.1]),
          pose(grasp + [0, 0.3, 0.1])]
    traj = plan_joint_trajectory(kin, np.array(Ts), np.array([opened, opened, closed, closed, closed]),
                                 world.data.qpos[world.scene.arm_qpos_adr].copy(), MotionConfig())
    samples = []
    def tick(_t):
        b, _ = world.block_pose("block_red")
        samples.append((b - world.data.site_xpos[world.scene.tcp_site_id]).copy())
    res = ctrl.execute(traj, on_tick=tick, tick_every_s=0.02)
    assert res.completed
    b, _ = world.block_pose("block_red")
    assert b[1] - p[1] == pytest.approx(0.3, abs=0.01)  # it travelled with the gripper
    # relative offset once lifted (last 40% of the run) stays within 1 mm
    rel = np.array(samples[int(len(samples) * 0.6):])
    assert np.linalg.norm(rel - rel[0], axis=1).max() < 0.001
