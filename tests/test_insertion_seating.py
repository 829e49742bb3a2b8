"""Precise insertions: the grounded carry ends seated in the perceived slot, and a slot a wedged block
covers is located from the episode's memory of it (numbers against the props' true geometry)."""

import mujoco
import numpy as np
import pytest

from novaplan_core.grasping.top_grasp import Grasp
from novaplan_core.perception.props import PerceivedReceptacle, perceive_receptacle
from novaplan_core.perception.receptacle_map import ReceptacleMap, covering_blocks
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.grounding import GRIPPER_OPEN, GroundedMotion, narrow_release
from novaplan_core.planning.scorer import RECEPTACLE_SURFACE_HEIGHT, intended_destination
from novaplan_core.planning.seating import (
    DESCENT_XY_M,
    RELEASE_GAP_M,
    SEAT_CLEARANCE_M,
    held_centre,
    release_opening,
    seat_in_receptacle,
    seats,
    stands_flat,
    with_block_bottom,
)
from novaplan_core.sim.imagined_motion import mat_of, yaw_of
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks import make_task, make_world
from novaplan_core.types import Proposal

HALF = BLOCK_SIZE / 2


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _rx(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])


def _T(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _cube_points(centre: np.ndarray, yaw_deg: float) -> np.ndarray:
    """(N, 3) top face and the camera-facing (-x) side of a block, world frame, metres."""
    g = np.linspace(-HALF, HALF, 15)
    top = np.array([[x, y, HALF] for x in g for y in g])
    side = np.array([[-HALF, y, z] for y in g for z in g])
    return np.vstack([top, side]) @ _rz(yaw_deg).T + centre


SLOT = PerceivedReceptacle(name="blue slot", centre=np.array([0.55, 0.05, 0.02]), yaw_rad=np.radians(20.0),
                           half_extent=(0.0284, 0.0284), rim_z=0.05, floor_z=0.02, floor_seen=True,
                           points=np.zeros((0, 3)))


def _carry(end_xy_off, end_yaw_deg: float, end_tilt_deg: float, start: np.ndarray) -> np.ndarray:
    """Object motions: lift 10 cm, transfer over the slot, descend; the end off by the given error."""
    top = 0.12
    over = np.array([SLOT.centre[0] + end_xy_off[0], SLOT.centre[1] + end_xy_off[1]])
    centres = [start, start + [0, 0, top - start[2]]]
    for s in np.linspace(0.2, 1.0, 5):
        centres.append(np.array([*(start[:2] + s * (over - start[:2])), top]))
    for z in np.linspace(top, SLOT.floor_z + HALF + 0.003, 5)[1:]:
        centres.append(np.array([over[0], over[1], z]))
    n = len(centres)
    Ms = []
    for k, c in enumerate(centres):
        w = k / (n - 1)
        R = _rz(w * end_yaw_deg) @ _rx(w * end_tilt_deg)
        Ms.append(_T(R, c - R @ start))  # turns about the block's centre
    return np.array(Ms)


def test_the_carry_ends_square_flat_and_centred_in_the_slot():
    start = np.array([0.40, -0.10, HALF])
    block_yaw = 7.0
    pts = _cube_points(start, block_yaw)
    # a top grasp 1.5 mm off the block's centre along the closing axis, 2 mm along the fingers, and
    # 3 deg off square to its faces
    R_tcp = _rz(block_yaw + 3.0) @ np.diag([1.0, -1.0, -1.0])
    grasp = Grasp(T_world_tcp=_T(R_tcp, start + R_tcp @ [0.0015, 0.002, 0.0] + [0, 0, 0.003]),
                  width_m=BLOCK_SIZE, confidence=1.0)
    # the flow's end: 5 mm off, the closing axis 12 deg from square to the slot, 6 deg of tilt
    slot_yaw = np.degrees(SLOT.yaw_rad)
    turn = slot_yaw - (block_yaw + 3.0) + 12.0
    Ms = _carry((0.004, -0.003), turn, 6.0, start)
    out = seat_in_receptacle(Ms, grasp, pts, SLOT)
    c_hand = held_centre(grasp, pts)
    # the closing jaws centre the block on the TCP along the closing axis; along the fingers it stays
    assert np.linalg.norm(c_hand[:2] - (start[:2] + R_tcp[:2, 0] * 0.0015)) < 5e-4
    assert abs(c_hand[2] - BLOCK_SIZE) < 1e-9  # the top face
    end = out[-1]
    c_end = end[:3, :3] @ c_hand + end[:3, 3]
    assert np.linalg.norm(c_end[:2] - SLOT.centre[:2]) < 1e-4
    x_end = end[:3, :3] @ R_tcp[:, 0]
    off = (np.degrees(np.arctan2(x_end[1], x_end[0])) - slot_yaw + 45.0) % 90.0 - 45.0
    assert abs(off) < 0.05  # square to the slot (modulo a quarter turn)
    assert np.degrees(np.arccos(np.clip(end[2, 2], -1, 1))) < 1e-6  # flat
    assert abs((c_end[2] - BLOCK_SIZE) - (SLOT.floor_z + SEAT_CLEARANCE_M)) < 1e-6  # bottom just over the floor
    # the descent is vertical over the slot centre, and the carry starts where the grasp is
    path = out[:, :3, :3] @ c_hand + out[:, :3, 3]
    raw = Ms[:, :3, :3] @ c_hand + Ms[:, :3, 3]
    descent = np.linalg.norm(raw[:, :2] - raw[-1, :2], axis=1) <= DESCENT_XY_M
    assert descent.sum() >= 4
    assert np.abs(path[descent, :2] - SLOT.centre[:2]).max() < 1e-4
    assert np.all(np.diff(path[descent, 2]) <= 1e-9)
    np.testing.assert_allclose(out[0], Ms[0], atol=1e-9)


def test_a_carry_that_ends_away_from_the_slot_is_left_alone():
    start = np.array([0.40, -0.10, HALF])
    pts = _cube_points(start, 0.0)
    grasp = Grasp(T_world_tcp=_T(np.diag([1.0, -1.0, -1.0]), start), width_m=BLOCK_SIZE, confidence=1.0)
    Ms = _carry((0.05, 0.0), 10.0, 0.0, start)
    np.testing.assert_array_equal(seat_in_receptacle(Ms, grasp, pts, SLOT), Ms)
    assert seats(SLOT) and not seats(None)
    assert not seats(PerceivedReceptacle(**{**SLOT.__dict__, "floor_seen": False}))


def _wedge(world, slot: str, block: str, off_mm: float, tilt_deg: float) -> None:
    """Put ``block`` tilted on the rim of ``slot`` (as a failed insertion leaves it) and render the scene."""
    p_s, q_s = world.object_pose(slot)
    R_s = mat_of(q_s)
    R = R_s @ _rx(tilt_deg)
    p = p_s + R_s @ np.array([0.0, -off_mm / 1000, 0.062])
    adr = world.scene.free_qpos_adr[block]
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    world.data.qpos[adr:adr + 3] = p
    world.data.qpos[adr + 3:adr + 7] = q
    mujoco.mj_forward(world.model, world.data)


@pytest.mark.parametrize("seed", [1, 4])
def test_a_wedged_block_does_not_move_the_remembered_slot(seed):
    task = make_task("block_insertion", seed)
    world = make_world(task, seed)
    true_xy = world.object_pose("slot_blue")[0][:2]
    true_yaw = np.degrees(yaw_of(mat_of(world.object_pose("slot_blue")[1])))
    slots = ReceptacleMap()
    obs = world.observe()
    first = slots.see(obs, "blue slot")
    assert first is not None and not slots.remembered("blue slot")
    assert np.linalg.norm(first.centre[:2] - true_xy) < 0.002
    assert stands_flat(perceive_blocks(obs)["red"].points)
    _wedge(world, "slot_blue", "block_red", off_mm=5.0, tilt_deg=30.0)
    obs = world.observe()
    blocks = perceive_blocks(obs)
    assert not stands_flat(blocks["red"].points)  # a wedged block is left to the flow's own levelling
    live = perceive_receptacle(obs, "blue slot")
    assert live is not None and covering_blocks(live, blocks) == ["red"]
    assert np.linalg.norm(live.centre[:2] - true_xy) > 0.01  # the live outline is off (measured: 2 cm)
    seen = slots.see(obs, "blue slot", blocks)
    assert slots.remembered("blue slot") and seen is first
    assert np.linalg.norm(seen.centre[:2] - true_xy) < 0.002
    assert abs((np.degrees(seen.yaw_rad) - true_yaw + 45.0) % 90.0 - 45.0) < 1.0
    # the rubric's intended place: over the true slot centre, at the seated block's surface height
    proposal = Proposal(action="insert the red block into the blue slot", track_object="red block",
                        target_object="blue slot")
    dest = intended_destination(proposal, blocks, obs, slots)
    assert dest is not None
    assert np.linalg.norm(dest[:2] - true_xy) < 0.002
    assert abs(dest[2] - (first.floor_z + RECEPTACLE_SURFACE_HEIGHT * BLOCK_SIZE)) < 1e-9


def test_a_clear_view_replaces_the_kept_one():
    task = make_task("block_insertion", 0)
    world = make_world(task, 0)
    slots = ReceptacleMap()
    obs = world.observe()
    a = slots.see(obs, "blue slot")
    b = slots.see(world.observe(), "blue slot")
    assert a is not None and b is not None and b is not a and not slots.remembered("blue slot")
    assert slots.kept("blue slot") is b


def test_a_block_seen_only_from_above_gets_its_bottom_back():
    centre = np.array([0.5, 0.0, 0.015 + HALF])  # on a drawer floor 15 mm up
    pts = _cube_points(centre, 10.0)
    upper = pts[pts[:, 2] > centre[2]]  # the drawer's front hides the lower half
    full = with_block_bottom(upper)
    assert abs(float(full[:, 2].min()) - (centre[2] - HALF)) < 1e-6
    assert len(full) > len(upper)
    tilted = upper @ _rx(20.0).T
    np.testing.assert_array_equal(with_block_bottom(tilted), tilted)  # no level top face: as it is


def test_into_a_cup_the_jaws_open_just_wider_than_the_block():
    grasp = Grasp(T_world_tcp=np.eye(4), width_m=BLOCK_SIZE, confidence=1.0)
    cup = PerceivedReceptacle(**{**SLOT.__dict__, "name": "white cup"})
    assert release_opening(grasp, cup) == pytest.approx(HALF + RELEASE_GAP_M)
    assert release_opening(grasp, SLOT) is None and release_opening(grasp, None) is None
    labels = ("pregrasp", "grasp", "close", "transport", "release", "retreat", "park")
    open_, shut = GRIPPER_OPEN, 0.0
    motion = GroundedMotion("object", grasp, np.tile(np.eye(4), (7, 1, 1)),
                            np.array([open_, open_, shut, shut, open_, open_, open_]), labels,
                            np.arange(2), np.tile(np.eye(4), (2, 1, 1)), {})
    narrow = narrow_release(motion, HALF + RELEASE_GAP_M)
    np.testing.assert_allclose(narrow.gripper, [open_, open_, shut, shut, HALF + RELEASE_GAP_M,
                                                HALF + RELEASE_GAP_M, open_])
