"""``sim.render.RGBDCamera``'s cached layer gives the single pass's image, pixel for pixel.

While the FR3's visual meshes (group 2) stand still, each frame draws only the rest of the scene and
keeps the nearer of it and the cached arm per pixel. These tests render the same states through a
layered camera and a one-pass camera (``layer_group=None``) and compare colour and metric depth: a
block and a simulated hand moving in front of and behind the still arm, the arm moving (the layer
must be redrawn), and a see-through hand (no layer may be used).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from novaplan_core.geometry.hand_model import hand_joints_local
from novaplan_core.sim.hand import SKIN_RGBA, add_hand_to_scene
from novaplan_core.sim.render import LAYER_GROUP, RGBDCamera
from novaplan_core.sim.tasks.block_stacking import BlockStacking
from novaplan_core.sim.world import SimWorld

WIDTH, HEIGHT = 320, 240
"""The video model's default test size."""
FRAMES = 8
"""Frames of each moving sequence."""


@pytest.fixture(scope="module")
def world() -> SimWorld:
    w = SimWorld(0)
    if not np.any(w.model.geom_group == LAYER_GROUP):
        pytest.skip(f"the {w.scene.info.robot_source} FR3 has no group-{LAYER_GROUP} meshes to cache")
    w.reset(500, BlockStacking(500).layout())
    return w


@pytest.fixture()
def cameras(world: SimWorld):
    layered = RGBDCamera(world.model, world.scene.camera_id, WIDTH, HEIGHT)
    single = RGBDCamera(world.model, world.scene.camera_id, WIDTH, HEIGHT, layer_group=None)
    yield layered, single
    layered.close()
    single.close()


def _hand(origin: np.ndarray, rgba=SKIN_RGBA):
    """An open simulated hand, palm down, its root at ``origin`` (world, metres)."""
    joints = hand_joints_local(0.2) @ np.diag([1.0, 1.0, -1.0]) + origin

    def draw(scene: mujoco.MjvScene) -> None:
        add_hand_to_scene(scene, joints, 1.0, rgba)
    return draw


def _same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> tuple[float, float]:
    """(share of pixels whose colour differs, largest depth difference in metres)."""
    return float(np.any(a[0] != b[0], axis=2).mean()), float(np.abs(a[1] - b[1]).max())


@pytest.fixture(scope="module")
def rest_camera(world: SimWorld):
    """A one-pass camera that hides the layer's geoms (group 2)."""
    cam = RGBDCamera(world.model, world.scene.camera_id, WIDTH, HEIGHT, layer_group=None)
    cam._option.geomgroup[LAYER_GROUP] = 0
    yield cam
    cam.close()


def _arm_pixel(world: SimWorld, d: mujoco.MjData, single: RGBDCamera,
               rest: RGBDCamera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the arm's pixel mask, the world point seen at its median pixel, the camera's centre)."""
    rgb, depth = single.render(d)
    arm = np.any(rgb != rest.render(d)[0], axis=2) & (depth > 0)
    assert arm.mean() > 0.01, arm.mean()  # the arm is in the image
    vs, us = np.nonzero(arm)
    k = np.argsort(us)[len(us) // 2]
    K = world.scene.intrinsics
    sx, sy = WIDTH / K.width, HEIGHT / K.height
    z = float(depth[vs[k], us[k]])
    p_cam = np.array([(us[k] + 0.5 - K.cx * sx) * z / (K.fx * sx), (vs[k] + 0.5 - K.cy * sy) * z / (K.fy * sy), z])
    T = world.scene.T_world_cam
    return arm, T[:3, :3] @ p_cam + T[:3, 3], T[:3, 3].copy()


def test_a_still_arm_is_drawn_from_the_layer_with_the_single_pass_image(world, cameras, rest_camera):
    layered, single = cameras
    d = world.copy_data()
    arm, point, eye = _arm_pixel(world, d, single, rest_camera)
    adr = world.scene.free_qpos_adr["block_blue"]
    covered = {"front": 0, "behind": 0}  # arm pixels the hand hid
    hidden = {"front": 0, "behind": 0}  # hand pixels the arm hid
    for k in range(FRAMES):
        d.qpos[adr:adr + 3] += (0.02, 0.0, 0.015)  # a block rises and slides
        mujoco.mj_kinematics(world.model, d)
        # the hand walks along the ray through an arm pixel, from in front of the arm to behind it
        t = 0.35 - 0.8 * k / (FRAMES - 1)
        hand = _hand(point + t * (eye - point) + (0.0, -0.03, -0.02))
        out, ref = layered.render(d, hand), single.render(d, hand)
        diff, depth = _same(out, ref)
        assert diff == 0.0 and depth == 0.0, (k, diff, depth)
        side = "front" if t > 0 else "behind"
        over_arm = np.any(ref[0] != single.render(d)[0], axis=2) & arm  # the hand seen on the arm
        behind_arm = np.any(rest_camera.render(d, hand)[0] != rest_camera.render(d)[0], axis=2) & arm & ~over_arm
        covered[side] += int(over_arm.sum())
        hidden[side] += int(behind_arm.sum())
    assert layered.layer_hits == FRAMES - 2  # the first frame sees the arm once, the second draws the layer
    # in front the hand hid the arm, behind the arm hid the hand: both sides of the composite's depth test
    assert covered["front"] > 50 and covered["front"] > 3 * hidden["front"], (covered, hidden)
    assert hidden["behind"] > 50 and hidden["behind"] > 3 * covered["behind"], (covered, hidden)


def test_a_moving_arm_redraws_the_layer(world, cameras):
    layered, single = cameras
    d = world.copy_data()
    for _ in range(3):
        layered.render(d)
    hits = layered.layer_hits
    before = layered.render(d)
    assert layered.layer_hits == hits + 1
    d.qpos[world.scene.arm_qpos_adr[0]] += 0.4  # the base joint turns the whole arm
    mujoco.mj_kinematics(world.model, d)
    after = layered.render(d)
    assert layered.layer_hits == hits + 1  # not from the stale layer
    assert _same(after, single.render(d)) == (0.0, 0.0)
    moved = np.any(after[0] != before[0], axis=2).mean()
    assert moved > 0.01, moved
    # still again: the layer is drawn anew for the new pose and matches the single pass
    for _ in range(2):
        out = layered.render(d)
    assert layered.layer_hits == hits + 2
    assert _same(out, single.render(d)) == (0.0, 0.0)


def test_a_see_through_geom_is_drawn_in_one_pass(world, cameras):
    layered, single = cameras
    d = world.copy_data()
    gripper = d.xpos[mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, "gripper")]
    ghost = _hand(gripper + (0.0, -0.06, 0.0), rgba=(*SKIN_RGBA[:3], 0.4))
    for _ in range(4):
        diff, depth = _same(layered.render(d, ghost), single.render(d, ghost))
        assert diff == 0.0 and depth == 0.0
    assert layered.layer_hits == 0


def test_no_layer_without_geoms_in_its_group(world):
    cam = RGBDCamera(world.model, world.scene.camera_id, WIDTH, HEIGHT, layer_group=5)
    try:
        d = world.copy_data()
        for _ in range(3):
            cam.render(d)
        assert cam.layer_hits == 0
    finally:
        cam.close()
