"""Kit-part grasps and the seated end of a part's carry, against the parts' and sockets' true geometry."""

import numpy as np
import pytest

from novaplan_core.config import GraspConfig
from novaplan_core.errors import GraspError
from novaplan_core.grasping.gripper_model import collision_free
from novaplan_core.grasping.part_grasp import part_shape_of, propose_part_grasps
from novaplan_core.grasping.selection import select_grasp
from novaplan_core.perception.fmb import PerceivedPart, perceive_part
from novaplan_core.planning.assembly_plan import AssemblyPlan
from novaplan_core.planning.part_seating import SEAT_CLEARANCE_M, PartPlace, part_origin, seat_part
from novaplan_core.sim.props import PART_BOXES, FmbBase, FmbPart, part_bottom
from novaplan_core.sim.tasks import make_world
from novaplan_core.sim.tasks.fmb_assembly import FmbAssembly
from novaplan_core.types import Proposal

CFG = GraspConfig()


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_cloud(shape: str, xy: np.ndarray, yaw: float, step: float = 0.002) -> np.ndarray:
    """Points filling the part's CAD boxes at a pose on the table (ground truth), world frame."""
    out = []
    for c, h in PART_BOXES[shape]:
        axes = [np.arange(c[i] - h[i], c[i] + h[i] + 1e-9, step) for i in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        out.append(g)
    local = np.vstack(out)
    local[:, 2] -= part_bottom(shape)
    return local @ _rot_z(yaw).T + np.array([xy[0], xy[1], 0.0])


def _part(shape: str, xy=(0.5, -0.1), yaw_deg=12.0) -> PerceivedPart:
    top = max(c[2] + h[2] for c, h in PART_BOXES[shape]) - part_bottom(shape)
    return PerceivedPart(shape, np.array([*xy, top]), float(np.radians(yaw_deg)), (0.08, 0.06), top, 0.0,
                         np.zeros((50, 3)))


def test_track_names_map_to_kit_shapes():
    assert part_shape_of("purple U-shaped part") == "u"
    assert part_shape_of("yellow bar") == "bar"
    assert part_shape_of("the green arch") == "arch"
    assert part_shape_of("red block") is None
    assert part_shape_of("watering can") is None


@pytest.mark.parametrize("shape", ["u", "bar", "arch"])
def test_part_grasps_close_across_the_thin_side_and_clear_the_part(shape):
    part = _part(shape)
    gs = propose_part_grasps(part, CFG)
    yaw = part.yaw_rad
    y_axis = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    # closing along the part's y, approach straight down
    assert np.abs(gs.Ts_world_tcp[:, :3, 0] @ y_axis) == pytest.approx(np.ones(len(gs)), abs=1e-9)
    assert gs.Ts_world_tcp[:, :3, 2] @ [0, 0, 1.0] == pytest.approx(-np.ones(len(gs)), abs=1e-9)
    # the middle grasp sits on the part's grasp face centre (the U's base is 20 mm behind its centre)
    want_y = {"u": -0.02, "bar": 0.0, "arch": 0.0}[shape]
    local = _rot_z(-yaw) @ (gs.Ts_world_tcp[0, :3, 3] - np.array([0.5, -0.1, 0.0]))
    assert local[:2] == pytest.approx([0.0, want_y], abs=1e-9)
    # the open gripper comes down around the true part without touching it, and the jaws close on it
    cloud = _box_cloud(shape, np.array([0.5, -0.1]), yaw)
    free = collision_free(gs.Ts_world_tcp, np.full(len(gs), CFG.max_opening_m), cloud, 0.001)
    assert free.all()
    sel = select_grasp(gs, cloud, np.zeros((0, 3)), CFG)
    assert sel.num_kept == len(gs)
    # the U's base is 80 mm long but its arms stand next to it: only the middle clears them
    assert len(gs) == (1 if shape == "u" else 5)


def test_a_shape_without_a_grasp_face_is_refused_by_name():
    block = PerceivedPart("block", np.zeros(3), 0.0, (0.05, 0.05), 0.05, 0.0, np.zeros((1, 3)))
    with pytest.raises(GraspError, match="no grasp face for part shape 'block'; known: \\['arch', 'bar', 'u'\\]"):
        propose_part_grasps(block, CFG)


def _carry(part: PerceivedPart, end_xy, end_yaw_deg: float, tilt_deg: float, end_z: float, n: int = 30) -> np.ndarray:
    """Motions of a carry: lift, move over, lower; ends turned, tilted about x and at ``end_z`` (origin height)."""
    o0 = part_origin(part)
    out = []
    for k in range(n):
        a = k / (n - 1)
        lift = 0.08 * np.sin(np.pi * min(1.0, a * 1.25))
        xy = o0[:2] + min(1.0, a * 1.25) * (np.asarray(end_xy) - o0[:2])
        z = o0[2] + lift + a * (end_z - o0[2])
        t = np.radians(tilt_deg) * a
        Rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
        R = _rot_z(np.radians(end_yaw_deg) * a) @ Rx
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = np.array([xy[0], xy[1], z]) - R @ o0
        out.append(M)
    return np.array(out)


def test_a_carry_ending_near_the_socket_ends_seated_flat_and_square():
    part = _part("arch", yaw_deg=10.0)
    place = PartPlace(np.array([0.45, 0.05]), float(np.radians(-5.0)), 2, 0.025)
    # the flow ends 5 mm off, turned -12 deg (7 deg past the socket), tilted 4 deg, 3 mm too low
    Ms = _carry(part, (0.454, 0.053), -22.0, 4.0, 0.025 - part_bottom("arch") - 0.003)
    out, record = seat_part(Ms, part, place)
    assert record["seated"] and record["end_offset_m"] == pytest.approx(0.005, abs=1e-6)
    assert record["turn_deg"] == pytest.approx(7.0, abs=0.1)  # -12 deg at the end, the socket at -5
    o0 = part_origin(part)
    end = out[-1, :3, :3] @ o0 + out[-1, :3, 3]
    assert end[:2] == pytest.approx(place.xy, abs=1e-9)
    x_end = out[-1, :3, :3] @ _rot_z(part.yaw_rad)[:, 0]
    assert np.degrees(np.arctan2(x_end[1], x_end[0])) == pytest.approx(-5.0, abs=1e-6)
    assert out[-1, 2, :3] == pytest.approx([0, 0, 1], abs=1e-9)  # flat
    lowest = end[2] + part_bottom("arch")
    assert lowest == pytest.approx(place.floor_z + SEAT_CLEARANCE_M, abs=1e-9)
    # the descent is straight down over the socket, and the grasp frame is untouched
    path = out[:, :3, :3] @ o0 + out[:, :3, 3]
    desc = np.linalg.norm(path[:, :2] - place.xy, axis=1) < 1e-9
    assert desc.sum() >= 3 and np.all(np.diff(path[desc, 2]) <= 1e-12)
    assert out[0] == pytest.approx(Ms[0], abs=1e-12)


def test_a_carry_ending_elsewhere_is_left_as_imagined():
    part = _part("u")
    place = PartPlace(np.array([0.45, 0.05]), 0.0, 1, 0.025)
    Ms = _carry(part, (0.40, 0.05), 0.0, 0.0, 0.1)  # 5 cm short of the socket
    out, record = seat_part(Ms, part, place)
    assert out is Ms and not record["seated"] and record["end_offset_m"] == pytest.approx(0.05, abs=1e-6)


@pytest.fixture(scope="module")
def fmb_scene():
    task = FmbAssembly(0)
    return task, make_world(task, 0)


def test_the_part_grasp_on_the_rendered_u_lands_on_its_base(fmb_scene):
    task, world = fmb_scene
    u = next(p for p in task.props() if isinstance(p, FmbPart) and p.shape == "u")
    seen = perceive_part(world.observe(), "u", u.color)
    assert seen is not None
    gs = propose_part_grasps(seen, CFG)
    yaw = np.radians(u.yaw_deg)
    local = _rot_z(-yaw) @ (gs.Ts_world_tcp[0, :3, 3] - np.array([*u.xy, 0.0]))
    assert 1000 * np.linalg.norm(local[:2] - [0.0, -0.02]) < 3.0  # the base's middle, within 3 mm
    cloud = _box_cloud("u", np.array(u.xy), yaw)
    assert collision_free(gs.Ts_world_tcp[:1], np.array([CFG.max_opening_m]), cloud, 0.001).all()


def test_the_assembly_places_each_step_where_the_board_has_its_socket(fmb_scene):
    task, world = fmb_scene
    base = next(p for p in task.props() if isinstance(p, FmbBase))
    plan = AssemblyPlan.from_goal(task.goal)
    obs = world.observe()
    yaw = np.radians(base.yaw_deg)
    for step in plan.steps:
        if step.relation != "seat":
            continue
        place = plan.place_for(obs, Proposal(action="x", track_object=step.part))
        assert place is not None
        sx, sy = base.socket_xy(step.shape)
        true_xy = np.array(base.xy) + _rot_z(yaw)[:2, :2] @ [sx, sy]
        assert 1000 * np.linalg.norm(place.xy - true_xy) < 2.5, step.part
        assert abs(place.floor_z - base.socket_bottom_z) < 0.002
        period = 2 * np.pi / place.turns
        d = (place.yaw_rad - yaw) % period
        assert np.degrees(min(d, period - d)) < 2.0


def test_a_u_seen_as_a_strip_of_top_is_carried_as_imagined_not_seated():
    """Lying flat, the U's carry is seated on its socket; tilted -35 deg (its centre and turn unknown) it
    is not (its top band is too flat to read as tilted): the seat would be placed from a wrong origin."""
    import mujoco

    from novaplan_core.planning.loop_grounding import _part_seat
    from novaplan_core.sim.imagined_motion import quat_of as _quat_of
    from novaplan_core.sim.imagined_motion import rot
    from novaplan_core.sim.tasks.fmb_assembly import U

    task = FmbAssembly(0)
    world = make_world(task, 0)
    plan = AssemblyPlan.from_goal(task.goal)
    step = next(s for s in plan.steps if s.shape == "u")
    proposal = Proposal(action="x", track_object=step.part)
    seat = _part_seat(world.observe(), proposal, plan)
    assert seat is not None and not seat[0].yaw_ambiguous
    adr = world.scene.free_qpos_adr[U]
    R = rot([0.0, 0.0, 1.0], np.radians(100.0)) @ rot([1.0, 0.0, 0.0], np.radians(-35.0))
    world.data.qpos[adr + 2] += 0.03
    world.data.qpos[adr + 3:adr + 7] = _quat_of(R)
    mujoco.mj_forward(world.model, world.data)
    assert _part_seat(world.observe(), proposal, plan) is None


def test_the_carry_turn_follows_the_motion_past_a_half_turn():
    """190 deg in 41 frames reads 190 (not -170); with the camera turned about its axis the same."""
    from novaplan_core.planning.loop_grounding import _carry_turn_rad

    def motion(a):
        M = np.eye(4)
        M[:3, :3] = _rot_z(a)
        return M

    Ts = np.array([motion(a) for a in np.linspace(0.0, np.radians(190.0), 41)])
    assert np.degrees(_carry_turn_rad(Ts, np.eye(4))) == pytest.approx(190.0, abs=1e-9)
    assert np.degrees(_carry_turn_rad(Ts[::-1], np.eye(4))) == pytest.approx(-190.0, abs=1e-9)
    T_wc = np.eye(4)
    T_wc[:3, :3] = _rot_z(0.7)
    assert np.degrees(_carry_turn_rad(Ts, T_wc)) == pytest.approx(190.0, abs=1e-9)
