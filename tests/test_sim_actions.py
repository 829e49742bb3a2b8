"""Simulated video model beyond block stacking: props, drawer / insertion / pour / poke actions,
first-last-frame mode and the failure modes of those actions, checked against ground truth and,
where the pixels allow, measured from the video itself (colour masks + calibrated depth)."""

from __future__ import annotations

import cv2
import mujoco
import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.perception.depth_calibration import calibrate_depth
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.sim.action_text import parse_action
from novaplan_core.sim.flaws import FlawRates
from novaplan_core.sim.hand import FINGERTIP_IDS
from novaplan_core.sim.props import (
    PART_GRASP_FACE,
    PART_HEIGHT,
    Container,
    DrawerUnit,
    FmbBase,
    FmbPart,
    PlantPot,
    SlotBase,
    WateringCan,
    example_props,
)
from novaplan_core.sim.render import RGBDCamera
from novaplan_core.sim.scene import BLOCK_COLORS, BLOCK_SIZE, CAMERA_FY, GRIPPER_STROKE, CameraIntrinsics, compile_scene
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal

RES = (320, 240)
K_RES = CameraIntrinsics(fx=CAMERA_FY / 2, fy=CAMERA_FY / 2, cx=159.5, cy=119.5, width=320, height=240)
HALF = BLOCK_SIZE / 2
HSV_CYAN = ((86, 120, 40), (100, 255, 255))
HSV_MAGENTA = ((148, 160, 40), (168, 255, 255))


def _blocks(*colours: str) -> dict:
    return {c: BLOCK_COLORS[c] for c in colours}


def hsv_mask(rgb: np.ndarray, box) -> np.ndarray:
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    m = cv2.inRange(hsv, np.array(box[0], np.uint8), np.array(box[1], np.uint8))
    return cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


class Bench:
    """One scene, its world, a 320x240 sensor and one video model per flaw."""

    def __init__(self, props, colours, layout, openings=None):
        self.scene = compile_scene(block_colors=_blocks(*colours), props=props)
        self.world = SimWorld(0, self.scene, layout, openings)
        self.camera = RGBDCamera(self.world.model, self.scene.camera_id, *RES)
        self._videos: dict = {}

    def video(self, flaw: str | None = None) -> SimVideoModel:
        if flaw not in self._videos:
            rates = FlawRates.none() if flaw is None else FlawRates.only(flaw)
            self._videos[flaw] = SimVideoModel(self.world, rates, resolution=RES)
        return self._videos[flaw]

    def run(self, action: str, track: str, flaw: str | None = None, seed: int = 7, state=None, **kw):
        r = self.video(flaw).generate(state or self.world.copy_data(), Proposal(action=action, track_object=track),
                                      seed, **kw)
        s = r.sidecar
        assert s is not None
        if flaw is not None and s["flaw_not_applicable"] != flaw:
            assert s["flaw"] == flaw
        return r

    def points(self, r, mask_fn, state=None) -> list[np.ndarray]:
        """Per-frame world points (N_t, 3) of the masked pixels, from the video's depth calibrated on frame 0."""
        _, sensor = self.camera.render(state or self.world.copy_data())
        cal = calibrate_depth(r.depth[0], sensor, NovaPlanConfig().depth)
        depth = cal.apply(r.depth)
        out = []
        for t in range(len(r.frames)):
            pts, _ = depth_to_points(np.nan_to_num(depth[t]), K_RES, mask=mask_fn(r.frames[t]))
            out.append(transform_points(self.scene.T_world_cam, pts))
        return out

    def centroids(self, r, mask_fn, state=None, min_px: int = 15) -> list:
        """Per-frame world centroid of the masked pixels, from the video's depth calibrated on frame 0."""
        return [P.mean(axis=0) if len(P) >= min_px else None for P in self.points(r, mask_fn, state)]


def box_distance(model: mujoco.MjModel, body: str, pose7, point) -> float:
    """Distance from a world point to the union of a body's box geoms at ``pose7`` (pos, quat wxyz)."""
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    r9 = np.zeros(9)
    mujoco.mju_quat2Mat(r9, np.asarray(pose7[3:], float))
    R = r9.reshape(3, 3)
    best = np.inf
    for g in np.nonzero(model.geom_bodyid == b)[0]:
        g9 = np.zeros(9)
        mujoco.mju_quat2Mat(g9, model.geom_quat[g])
        Rg = R @ g9.reshape(3, 3)
        local = Rg.T @ (np.asarray(point) - (R @ model.geom_pos[g] + pose7[:3]))
        best = min(best, float(np.linalg.norm(np.maximum(np.abs(local) - model.geom_size[g], 0.0))))
    return best


# ------------------------------------------------------------------ scenes

GREEN_DRAWER = DrawerUnit("green", (0.42, 0.15), yaw_deg=90.0)
BLACK_DRAWER = DrawerUnit("black", (0.42, -0.20), yaw_deg=-90.0)


@pytest.fixture(scope="module")
def drawers():
    """Two drawer units, the red block inside the green one, the blue block on the table."""
    inside = np.array([0.42, 0.15 + 0.05, GREEN_DRAWER.floor_z + HALF])
    return Bench((GREEN_DRAWER, BLACK_DRAWER), ("red", "blue"),
                 {"block_red": inside, "block_blue": np.array([0.64, 0.0, HALF])})


@pytest.fixture(scope="module")
def tabletop():
    """Slot base, tight yellow cup, the watering can and pot, three blocks."""
    props = (SlotBase("blue", (0.60, 0.14)), Container.tight("yellow", (0.62, -0.12)),
             WateringCan("cyan", (0.40, -0.22), yaw_deg=90.0), PlantPot("white", (0.40, 0.12)))
    layout = {"block_red": np.array([0.50, -0.02, HALF]), "block_yellow": np.array([0.66, 0.30, HALF]),
              "block_green": np.array([0.52, 0.30, HALF])}
    return Bench(props, ("red", "yellow", "green"), layout)


@pytest.fixture(scope="module")
def fmb():
    props = example_props("fmb_assembly")  # its base is red: the block is blue
    return Bench(props, ("blue",), {"block_blue": np.array([0.64, 0.24, HALF])})


# ------------------------------------------------------------------ props


@pytest.mark.parametrize("task", ["color_sorting", "hidden_object_search", "block_insertion", "water_plant",
                                  "fmb_assembly"])
def test_props_settle_stably_for_1s(task):
    props = example_props(task)
    layout: dict = {}
    openings: dict = {}
    # hard cases: a block seated in the tight cup, in a slot, in a drawer; parts in their sockets
    for p in props:
        if isinstance(p, Container) and p.clearance < 0.01:
            layout["block_red"] = np.array([*p.xy, p.floor + HALF + 0.002])
        if isinstance(p, SlotBase):
            layout["block_red"] = np.array([*p.xy, p.slot_bottom_z + HALF + 0.002])
        if isinstance(p, DrawerUnit) and p.yaw_deg > 0:
            openings[p.name] = 0.06
            layout["block_red"] = np.array([p.xy[0], p.xy[1] + 0.05, p.floor_z + HALF + 0.002])
        if isinstance(p, FmbBase):
            sx, sy = p.socket_xy("u")
            layout["u_purple"] = np.array([p.xy[0] + sx, p.xy[1] + sy, p.socket_bottom_z + PART_HEIGHT / 2 + 0.002, 1, 0, 0, 0])
            sx, sy = p.socket_xy("block")
            layout["block_red"] = np.array([p.xy[0] + sx, p.xy[1] + sy, p.socket_bottom_z + HALF + 0.002])
    if task == "water_plant":
        layout["block_red"] = np.array([0.62, -0.2, HALF + 0.002])
    scene = compile_scene(block_colors=_blocks("red"), props=props)
    world = SimWorld(0, scene, layout, openings)
    m, d = world.model, world.data
    for _ in range(100):  # 0.2 s: the 2 mm drops land
        mujoco.mj_step(m, d)
    q0 = d.qpos.copy()
    for _ in range(500):  # then 1 s at rest
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))
    for name, adr in scene.free_qpos_adr.items():
        drift = np.linalg.norm(d.qpos[adr:adr + 3] - q0[adr:adr + 3])
        turn = 2 * np.degrees(np.arccos(min(1.0, abs(float(np.dot(d.qpos[adr + 3:adr + 7], q0[adr + 3:adr + 7]))))))
        assert drift < 0.001 and turn < 1.0, (task, name, drift, turn)
        assert d.qpos[adr + 2] > -0.001, (task, name)  # on the table, not through it (the can's origin is its base)
        assert np.abs(d.qvel[m.jnt_dofadr[m.body_jntadr[scene.object_body_ids[name]]]:][:6]).max() < 0.02
    for name, adr in scene.slide_qpos_adr.items():
        assert abs(d.qpos[adr] - q0[adr]) < 5e-4, (task, name)
    # the seated objects stay seated
    if "u_purple" in layout:
        adr = scene.free_qpos_adr["u_purple"]
        assert d.qpos[adr + 2] == pytest.approx(layout["u_purple"][2] - 0.002, abs=0.001)


def test_props_are_graspable_and_plausibly_heavy():
    pad = 0.008  # thickness of a gripper pad (robot_model.description.add_gripper)
    assert 2 * DrawerUnit.HANDLE_HALF[0] < GRIPPER_STROKE - 2 * pad
    assert DrawerUnit.HANDLE_STANDOFF > pad + 0.01  # a pad (or fingers) fits behind the bar
    assert 2 * WateringCan.HANDLE_RADIUS < GRIPPER_STROKE - 2 * pad
    assert -WateringCan.RADIUS - WateringCan.HANDLE_X - WateringCan.HANDLE_RADIUS > pad + 0.02
    for shape, (_, half) in PART_GRASP_FACE.items():
        assert 2 * half < GRIPPER_STROKE - 2 * pad, shape
    props = (*example_props("fmb_assembly"), WateringCan("cyan", (0.4, -0.3)), GREEN_DRAWER)
    scene = compile_scene(block_colors=_blocks("red"), props=props)
    mass = {n: float(scene.model.body_subtreemass[b]) for n, b in scene.object_body_ids.items()}
    assert 0.05 < mass["u_purple"] < 0.3 and 0.05 < mass["bar_yellow"] < 0.3 and 0.05 < mass["arch_green"] < 0.3
    assert 0.2 < mass["can_cyan"] < 0.5 and 0.5 < mass["drawer_green"] < 1.5
    assert mass["block_red"] == pytest.approx(0.06)
    assert scene.object_kinds["u_purple"] == "u" and scene.slide_qpos_adr.keys() == {"drawer_green"}
    assert scene.block_qpos_adr["block_red"] == scene.free_qpos_adr["block_red"]


def test_gripper_pulls_the_drawer_and_lifts_the_can_and_a_part():
    """The 85 mm gripper, driven by the real controller, opens a drawer by its handle and lifts the
    watering can by its handle and a U part: the props are graspable, not only good-looking."""
    from novaplan_core.config import MotionConfig
    from novaplan_core.robot.controller import SimArmController
    from novaplan_core.robot.kinematics import Fr3Kinematics
    from novaplan_core.robot.trajectory import plan_joint_trajectory

    unit = DrawerUnit("green", (0.45, 0.12), yaw_deg=90.0)
    can = WateringCan("cyan", (0.45, -0.08))
    scene = compile_scene(block_colors=_blocks("red"),
                          props=(unit, can, FmbPart("u", "purple", (0.50, -0.28))))
    world = SimWorld(0, scene, {"block_red": np.array([0.62, 0.30, HALF])})
    kin = Fr3Kinematics(world.model)
    ctrl = SimArmController(world.scene, world.data, kin)
    R = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # pointing down, closing along y

    def run(grasp, move, opening=0.03):
        Ts = []
        for p in (grasp + [0, 0, 0.1], grasp, grasp, grasp + move):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, p
            Ts.append(T)
        traj = plan_joint_trajectory(kin, np.array(Ts), np.array([opening, opening, 0.0, 0.0]),
                                     world.data.qpos[scene.arm_qpos_adr].copy(), MotionConfig())
        assert ctrl.execute(traj).completed

    handle = np.array([0.45, 0.12 + unit.handle_local[0], unit.handle_local[2]])
    run(handle, np.array([0.0, 0.09, 0.0]))
    assert world.drawer_opening("drawer_green") == pytest.approx(0.09, abs=0.01)
    for name, grasp in (("can_cyan", np.array([0.45 + can.HANDLE_X, -0.08, 0.105])),
                        ("u_purple", np.array([0.50, -0.30, 0.025]))):
        world.reset(0, {"block_red": np.array([0.62, 0.30, HALF])})
        p0 = world.object_pose(name)[0]
        run(grasp, np.array([0.0, 0.0, 0.1]))
        p1, q1 = world.object_pose(name)
        assert p1[2] - p0[2] == pytest.approx(0.1, abs=0.01), name
        assert 2 * np.degrees(np.arccos(min(1.0, abs(q1[0])))) < 5.0, name  # held level


def test_props_are_neither_skin_nor_block_coloured(drawers):
    """No prop pixel looks like the hand's skin; containers stay out of their blocks' colour masks."""
    r = drawers.run("Pull the green drawer handle straight outward.", "green drawer handle")
    k = r.sidecar["frames"]["reach_end"] - 2  # the hand is in view, nothing has moved yet
    hand = np.abs(r.frames[k].astype(int) - r.frames[0].astype(int)).max(axis=-1) > 30
    hsv = cv2.cvtColor(r.frames[k], cv2.COLOR_RGB2HSV)[hand]
    assert len(hsv) > 200
    # a broad box of skin tones (hue up to 25, moderate saturation, not dark) that holds the hand
    lo, hi = np.array([0, 45, 60]), np.array([25, 125, 255])
    assert np.mean(np.all((hsv >= lo) & (hsv <= hi), axis=1)) > 0.95
    for task in ("color_sorting", "hidden_object_search", "block_insertion", "water_plant", "fmb_assembly"):
        scene = compile_scene(block_colors=_blocks("blue"), props=example_props(task))
        world = SimWorld(0, scene, {"block_blue": np.array([0.36, 0.28, HALF])})
        rgb, _ = RGBDCamera(world.model, scene.camera_id, *RES).render(world.copy_data())
        skin = cv2.inRange(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), lo.astype(np.uint8), hi.astype(np.uint8))
        skin = cv2.morphologyEx(skin, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
        assert skin.sum() < 10, (task, int(skin.sum()))
        if task == "color_sorting":  # red, yellow and blue containers; only the blue block is there
            assert colour_mask(rgb, "red").sum() == 0 and colour_mask(rgb, "yellow").sum() == 0
            assert colour_mask(rgb, "blue").sum() < 1.5 * colour_mask(drawers.camera.render(
                drawers.world.copy_data())[0], "blue").sum()  # the block alone, as in another scene


def test_default_scene_is_unchanged_by_props_support():
    plain, with_props = compile_scene(), compile_scene(props=(SlotBase("blue", (0.6, 0.1)),))
    assert plain.model.nq == with_props.model.nq and plain.block_qpos_adr == with_props.block_qpos_adr
    assert plain.model.ngeom < with_props.model.ngeom
    with pytest.raises(ConfigError, match="distinct colours"):
        compile_scene(props=(SlotBase("blue", (0.6, 0.1)), SlotBase("blue", (0.4, 0.1))))
    with pytest.raises(ConfigError, match="known"):
        compile_scene(props=(FmbPart("star", "red", (0.5, 0.0)),))


# ------------------------------------------------------------------ parsing


def test_action_parser_reads_the_supported_verbs_and_says_what_it_supports(drawers, tabletop, fmb):
    def parse(bench, action, track):
        return parse_action(action, track, bench.scene.object_kinds, bench.scene.object_colors)

    p = parse(drawers, "Grasp the right drawer's green handle and pull it straight outward.", "green drawer handle")
    assert (p.verb, p.obj) == ("open", "drawer_green")
    assert parse(drawers, "Push the black drawer closed.", "black drawer").verb == "close"
    where = {"drawer_black": (0.42, -0.20), "drawer_green": (0.42, 0.15), "block_red": (0.42, 0.2),
             "block_blue": (0.64, 0.0)}
    p = parse_action("Grasp the left drawer's handle and pull it straight outward.", "left drawer handle",
                     drawers.scene.object_kinds, drawers.scene.object_colors, None, where)
    assert (p.verb, p.obj) == ("open", "drawer_black")  # image left = world -y
    p = parse_action("Place the blue block onto the top surface of the right drawer.", "blue block",
                     drawers.scene.object_kinds, drawers.scene.object_colors, None, where)
    assert (p.verb, p.target, p.target_part) == ("pick_place", "drawer_green", "top")
    p = parse(tabletop, "Pick up the red block and insert it into the blue slot.", "red block")
    assert (p.verb, p.obj, p.target) == ("insert", "block_red", "slot_blue")
    p = parse(tabletop, "Water the plant with the watering can.", "watering can")
    assert (p.verb, p.obj, p.target) == ("pour", "can_cyan", "pot_white")
    p = parse(tabletop, "Poke the red block to the left by 4 cm with the ring finger.", "red block")
    assert (p.verb, p.finger, p.direction_xy, p.distance_m) == ("poke", "ring", (0.0, -1.0), pytest.approx(0.04))
    p = parse(tabletop, "Put the yellow block into the yellow container.", "yellow block")
    assert (p.verb, p.target) == ("pick_place", "cup_yellow")
    p = parse(fmb, "Insert the purple U-shaped block into its socket on the red base.", "purple U-shaped block")
    assert (p.verb, p.obj, p.target, p.target_part) == ("insert", "u_purple", "fmb_base_red", "u")
    with pytest.raises(ConfigError, match="supported: pick_place"):
        parse(tabletop, "Admire the watering can.", "watering can")
    with pytest.raises(ConfigError, match="objects:"):
        parse(tabletop, "Open the oven.", "oven door")
    with pytest.raises(ConfigError, match="no direction"):
        parse(tabletop, "Poke the red block.", "red block")
    with pytest.raises(ConfigError, match="supported"):
        tabletop.run("Admire the watering can.", "watering can")
    with pytest.raises(ConfigError, match="no direction"):  # a block too: no silent pick-and-place instead
        tabletop.run("Poke the red block.", "red block")


# ------------------------------------------------------------------ clean actions


def test_open_drawer_slides_it_out_and_carries_what_is_inside(drawers):
    r = drawers.run("Grasp the green drawer handle and pull it straight outward.", "green drawer handle")
    s = r.sidecar
    opening = np.asarray(s["drawer_opening_m"]["drawer_green"])
    assert opening[0] == pytest.approx(0.0, abs=1e-6) and opening[-1] >= 0.8 * GREEN_DRAWER.travel
    red = np.asarray(s["object_poses_world"]["block_red"])  # the block inside rides along
    assert red[-1, 1] - red[0, 1] == pytest.approx(opening[-1], abs=1e-6)
    # from the pixels: the green handle moves along the opening axis (world +y) by >= 80% of travel
    c = drawers.centroids(r, lambda f: colour_mask(f, "green"))
    d = c[-1] - c[0]
    assert d[1] >= 0.8 * GREEN_DRAWER.travel and np.degrees(np.arctan2(abs(d[0]), d[1])) < 20.0
    # the hand holds the handle while pulling: its finger tips stay within 2.5 cm of the bar
    fr = s["frames"]
    for k in range(fr["grasp_end"], fr["place"] + 1, 3):
        J = np.asarray(s["hand_joints_world"][k])
        handle_w = np.array([0.42, 0.15, 0.0]) + np.array([0.0, GREEN_DRAWER.handle_local[0] + opening[k],
                                                             GREEN_DRAWER.handle_local[2]])
        tips = J[[FINGERTIP_IDS[f] for f in ("index", "middle", "ring")]]
        assert np.linalg.norm((tips - handle_w)[:, [0, 2]], axis=1).min() < 0.025


def test_block_goes_onto_a_cabinet_top(drawers):
    r = drawers.run("Place the blue block onto the top surface of the left drawer.", "blue block")
    assert r.sidecar["target"] == "drawer_black"  # the action text was read as that cabinet
    # measured in the video (blue pixels lifted with its depth, calibrated on the first frame), not taken
    # from the simulator's script: the block ends on the cabinet's top, centred on it
    P = drawers.points(r, lambda f: colour_mask(f, "blue"))
    last = P[-1]
    assert len(last) >= 30
    z_top = np.percentile(last[:, 2], 95)  # its top face
    assert z_top == pytest.approx(BLACK_DRAWER.height + BLOCK_SIZE, abs=0.008)
    top_face = last[last[:, 2] > z_top - 0.006]  # (the side facing the camera would pull the centre toward it)
    assert np.linalg.norm(np.median(top_face[:, :2], axis=0) - BLACK_DRAWER.xy) < 0.015
    assert np.percentile(last[:, 2], 5) > BLACK_DRAWER.height - 0.008  # nothing of it below the top surface
    # carried over the cabinet, not through it: on the way its top rises 2 cm above where it ends
    tops = [np.percentile(p[:, 2], 95) for p in P if len(p) >= 30]
    assert max(tops) > z_top + 0.02


def test_pour_tilts_the_can_over_the_pot_and_sets_it_back(tabletop):
    r = tabletop.run("Grasp the watering can by its handle, carry it over the pot and water the plant.",
                     "watering can")
    s = r.sidecar
    tilt = np.asarray(s["object_tilt_deg"])
    hold = s["motion"]["pour_frames"]
    assert len(hold) >= 3 and tilt[hold].min() >= 60.0 and tilt.max() <= 105.0
    assert np.abs(np.diff(tilt)).max() >= 20.0  # large per-frame rotations
    tips = np.asarray(s["motion"]["spout_tip_world"])[hold]
    pot = np.array([0.40, 0.12])
    assert np.linalg.norm(tips[:, :2] - pot, axis=1).max() < PlantPot().radius
    assert tips[:, 2].min() > PlantPot().height
    poses = np.asarray(s["object_poses_world"]["can_cyan"])
    assert tilt[-1] < 1.0 and abs(poses[-1, 2]) < 1e-3  # set back upright on the table
    # from the pixels: the can's body axis (principal direction of its 3D points) tilts >= 50 deg
    _, sensor = tabletop.camera.render(tabletop.world.copy_data())
    depth = calibrate_depth(r.depth[0], sensor, NovaPlanConfig().depth).apply(r.depth)

    def axis_tilt(t):
        pts, _ = depth_to_points(np.nan_to_num(depth[t]), K_RES, mask=hsv_mask(r.frames[t], HSV_CYAN))
        P = transform_points(tabletop.scene.T_world_cam, pts)
        _, _, vt = np.linalg.svd(P - P.mean(axis=0), full_matrices=False)
        return np.degrees(np.arccos(abs(vt[0, 2])))

    assert axis_tilt(0) < 20.0
    assert max(axis_tilt(k) for k in hold) >= 50.0


@pytest.mark.parametrize("finger", ["index", "ring"])
def test_poke_pushes_in_a_straight_line_with_the_designated_finger(tabletop, finger):
    r = tabletop.run(f"Poke the red block to the right by 5 cm with the {finger} finger.", "red block")
    s = r.sidecar
    assert s["contact_finger"] == finger
    P = np.asarray(s["object_positions_world"])
    d = P[-1] - P[0]
    assert np.linalg.norm(d[:2]) >= 0.03 and abs(d[2]) < 1e-3
    assert np.degrees(np.arccos(d[1] / np.linalg.norm(d[:2]))) < 20.0  # +y is image right
    side = np.cross([0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    lateral = np.abs((P - P[0]) @ side).max()
    assert lateral < 0.002  # a straight line
    fr = s["frames"]
    poses = np.asarray(s["object_poses_world"]["block_red"])
    for k in (fr["grasp_end"], (fr["grasp_end"] + fr["place"]) // 2):
        J = np.asarray(s["hand_joints_world"][k])
        tip = J[FINGERTIP_IDS[finger]]
        assert box_distance(tabletop.world.model, "block_red", poses[k], tip) < 0.01
        assert tip[1] < poses[k][1] - HALF  # on the side facing away from the push
        others = [FINGERTIP_IDS[f] for f in FINGERTIP_IDS if f != finger]
        assert min(box_distance(tabletop.world.model, "block_red", poses[k], J[i]) for i in others) > 0.012
    # from the pixels
    c = tabletop.centroids(r, lambda f: colour_mask(f, "red"))
    dc = c[-1] - c[0]
    assert np.linalg.norm(dc[:2]) >= 0.03 and np.degrees(np.arccos(dc[1] / np.linalg.norm(dc[:2]))) < 20.0


def test_insertion_aligns_and_descends_vertically_into_the_slot(tabletop):
    r = tabletop.run("Pick up the red block and insert it into the slot.", "red block")
    s = r.sidecar
    slot = SlotBase("blue", (0.60, 0.14))
    P = np.asarray(s["object_positions_world"])
    assert np.linalg.norm(P[-1, :2] - slot.xy) < 0.005
    assert P[-1, 2] == pytest.approx(slot.slot_bottom_z + HALF, abs=1e-3)
    # the last slot_depth of the descent is vertical: no sideways motion once below the top
    top = int(np.argmax(P[:, 2]))
    inside = np.zeros(len(P), dtype=bool)
    inside[top:] = P[top:, 2] < slot.height + HALF
    assert inside.sum() >= 2 and np.linalg.norm(P[inside, :2] - P[-1, :2], axis=1).max() < 0.002
    yaw = np.degrees(np.asarray(s["object_yaw_rad"])[-1])
    assert abs(((yaw + 45) % 90) - 45) < 3.0  # square to the slot
    c = tabletop.centroids(r, lambda f: colour_mask(f, "red"))
    assert np.linalg.norm(c[-1][:2] - slot.xy) < 0.012  # the visible top of the block, from pixels


def test_tight_container_and_fmb_socket_seat_the_object(tabletop, fmb):
    r = tabletop.run("Put the yellow block into the yellow container.", "yellow block")
    P = np.asarray(r.sidecar["object_positions_world"])
    cup = Container.tight("yellow", (0.62, -0.12))
    assert np.linalg.norm(P[-1, :2] - cup.xy) < cup.clearance / 2
    assert P[-1, 2] == pytest.approx(cup.floor + HALF, abs=1e-3)  # on the floor, not jammed on the rim
    r = fmb.run("Insert the purple U-shaped block into its socket on the red base.", "purple U-shaped block")
    base = next(p for p in fmb.scene.props.values() if isinstance(p, FmbBase))
    sx, sy = base.socket_xy("u")
    # measured in the video, not from the script: the U's top face ends at the seated height, over its socket
    P = fmb.points(r, lambda f: colour_mask(f, "purple"))
    last = P[-1]
    assert len(last) >= 30
    z_top = np.percentile(last[:, 2], 95)
    assert z_top == pytest.approx(base.socket_bottom_z + PART_HEIGHT, abs=0.006)
    assert z_top < base.height + PART_HEIGHT - 0.5 * base.recess_depth  # sunk into the recess, not on the board
    top_face = last[last[:, 2] > z_top - 0.005]
    assert np.linalg.norm(np.median(top_face[:, :2], axis=0) - (np.array(base.xy) + [sx, sy])) < 0.02


# ------------------------------------------------------------------ first-last-frame


def _settled(bench: Bench, layout: dict, openings=None) -> mujoco.MjData:
    bench.world.reset(0, layout, openings)
    for _ in range(200):
        mujoco.mj_step(bench.world.model, bench.world.data)
    return bench.world.copy_data()


def test_first_last_frame_carries_pokes_and_slides_to_the_target(fmb, drawers):
    base = next(p for p in fmb.scene.props.values() if isinstance(p, FmbBase))
    sx, sy = base.socket_xy("u")
    seat = np.array([base.xy[0] + sx, base.xy[1] + sy, base.socket_bottom_z + PART_HEIGHT / 2, 1, 0, 0, 0])
    blue = np.array([0.64, 0.24, HALF])
    target = _settled(fmb, {"u_purple": seat, "block_blue": blue})
    # the U sits on the board 3 cm beside its socket (the paper's FMB recovery case)
    start = _settled(fmb, {"u_purple": seat + [0, 0.03, base.recess_depth, 0, 0, 0, 0], "block_blue": blue})
    adr = fmb.scene.free_qpos_adr["u_purple"]
    for action, finger in (("Poke the purple U toward its socket with the index finger.", "index"),
                           ("Grasp the purple U and seat it in its socket.", None)):
        r = fmb.run(action, "purple U", state=start, target_state=target)
        s = r.sidecar
        assert s["action"] == "first_last_frame" and s["moved_object"] == "u_purple"
        assert s["contact_finger"] == finger
        last = np.asarray(s["object_poses_world"]["u_purple"][-1])
        assert np.linalg.norm(last[:3] - target.qpos[adr:adr + 3]) < 0.01
    # a carried block reaches a far target (from the pixels too)
    target = _settled(fmb, {"u_purple": seat, "block_blue": np.array([0.34, 0.10, HALF])})
    start = _settled(fmb, {"u_purple": seat, "block_blue": blue})
    r = fmb.run("Move the blue block back where it was.", "blue block", state=start, target_state=target)
    adr = fmb.scene.free_qpos_adr["block_blue"]
    assert np.linalg.norm(np.asarray(r.sidecar["object_positions_world"][-1]) - target.qpos[adr:adr + 3]) < 0.01
    c = fmb.centroids(r, lambda f: colour_mask(f, "blue"), state=start)
    assert np.linalg.norm(c[-1][:2] - target.qpos[adr:adr + 2]) < 0.015
    with pytest.raises(ConfigError, match="matches the current state"):
        fmb.run("Fix it.", "blue block", state=start, target_state=start.qpos.copy())
    with pytest.raises(ConfigError, match="qpos"):
        fmb.run("Fix it.", "blue block", state=start, target_state=np.zeros(3))
    # a drawer is slid to the target opening
    inside = np.array([0.42, 0.20, GREEN_DRAWER.floor_z + HALF])
    layout = {"block_red": inside, "block_blue": np.array([0.64, 0.0, HALF])}
    target = _settled(drawers, layout, {"drawer_green": 0.07})
    start = _settled(drawers, layout)
    r = drawers.run("Open it a bit.", "green drawer", state=start, target_state=target)
    assert r.sidecar["drawer_opening_m"]["drawer_green"][-1] == pytest.approx(0.07, abs=0.01)


# ------------------------------------------------------------------ failure modes of the new actions


def test_new_object_appears_as_a_new_coloured_blob(drawers):
    r = drawers.run("Pull the green drawer handle straight outward.", "green drawer handle", flaw="new_object")
    new = r.sidecar["new_object"]
    assert new["color"] == "magenta"  # the first colour the scene lacks
    area = [int(hsv_mask(f, HSV_MAGENTA).sum()) for f in r.frames]
    t = new["frame"]
    assert max(area[:t]) == 0 and min(area[t:]) > 40
    assert len(r.frames) // 3 <= t <= 2 * len(r.frames) // 3


def test_hand_out_of_frame_pushes_the_hand_past_the_image_edge(drawers):
    action = "Pull the green drawer handle straight outward."
    r = drawers.run(action, "green drawer handle", flaw="hand_out_of_frame", seed=3)
    clean = drawers.run(action, "green drawer handle", seed=3)
    frames = r.sidecar["hand_out_of_frame_frames"]
    assert len(frames) >= 3 and frames == list(range(frames[0], frames[0] + len(frames)))
    T_cw = np.linalg.inv(drawers.scene.T_world_cam)

    def outside(joints) -> float:
        pc = (np.asarray(joints) @ T_cw[:3, :3].T) + T_cw[:3, 3]
        u = K_RES.fx * pc[:, 0] / pc[:, 2] + K_RES.cx
        v = K_RES.fy * pc[:, 1] / pc[:, 2] + K_RES.cy
        return float(np.mean((u < 0) | (u > K_RES.width - 1) | (v < 0) | (v > K_RES.height - 1)))

    assert all(outside(r.sidecar["hand_joints_world"][k]) > 0.3 for k in frames)
    assert sum(outside(clean.sidecar["hand_joints_world"][k]) > 0.3 for k in frames) <= 1
    assert all(r.sidecar["hand_out_of_frame_fraction"][k] > 0.3 for k in frames)
    assert min(r.sidecar["hand_out_of_frame_silhouette"]) > 0.3  # the silhouette too


def test_drawer_failure_modes(drawers):
    action, track = "Pull the green drawer handle straight outward.", "green drawer handle"
    r = drawers.run(action, track, flaw="wrong_object")
    assert r.sidecar["moved_object"] == "drawer_black"
    assert r.sidecar["drawer_opening_m"]["drawer_black"][-1] >= 0.8 * BLACK_DRAWER.travel
    c = drawers.centroids(r, lambda f: colour_mask(f, "green"))
    assert np.linalg.norm(c[-1] - c[0]) < 0.01  # the green drawer's handle never moves
    r = drawers.run(action, track, flaw="teleport")
    o = np.asarray(r.sidecar["drawer_opening_m"]["drawer_green"])
    t = r.sidecar["teleport_frame"]
    assert o[t] - o[t - 1] > 0.05
    c = drawers.centroids(r, lambda f: colour_mask(f, "green"))
    assert c[t][1] - c[t - 1][1] > 0.05  # the handle jumps > 5 cm between two frames
    r = drawers.run(action, track, flaw="incomplete")
    c = drawers.centroids(r, lambda f: colour_mask(f, "green"))  # from the pixels: the handle stops short
    assert c[-1][1] - c[0][1] < 0.5 * GREEN_DRAWER.travel
    r = drawers.run(action, track, flaw="vanish")  # a drawer cannot vanish: a clean rollout, labelled so
    assert r.sidecar["flaw"] is None and r.sidecar["flaw_not_applicable"] == "vanish"


def test_poke_failure_modes(tabletop):
    action, track = "Poke the red block to the right by 5 cm with the index finger.", "red block"
    r = tabletop.run(action, track, flaw="wrong_object")
    moved = r.sidecar["moved_object"]
    assert moved not in ("red", None)
    c_moved = tabletop.centroids(r, lambda f: colour_mask(f, moved))
    c_red = tabletop.centroids(r, lambda f: colour_mask(f, "red"))
    assert np.linalg.norm(c_moved[-1] - c_moved[0]) > 0.03 and np.linalg.norm(c_red[-1] - c_red[0]) < 0.005
    r = tabletop.run(action, track, flaw="wrong_direction")
    c = tabletop.centroids(r, lambda f: colour_mask(f, "red"))
    assert c[-1][1] - c[0][1] < -0.03  # went left, not right
    r = tabletop.run(action, track, flaw="vanish")
    t = r.sidecar["vanish_frame"]
    assert colour_mask(r.frames[0], "red").sum() > 100
    assert colour_mask(r.frames[t], "red").sum() == 0 and colour_mask(r.frames[-1], "red").sum() == 0
    r = tabletop.run(action, track, flaw="floating_hand")
    s = r.sidecar
    k = (s["frames"]["grasp_end"] + s["frames"]["place"]) // 2
    tip = np.asarray(s["hand_joints_world"][k])[FINGERTIP_IDS["index"]]
    assert box_distance(tabletop.world.model, "block_red", np.asarray(s["object_poses_world"]["block_red"][k]),
                        tip) > 0.02  # it moves without being touched


def test_pour_and_insertion_failure_modes(tabletop):
    pour = "Water the plant with the watering can."
    r = tabletop.run(pour, "watering can", flaw="no_motion")
    c = tabletop.centroids(r, lambda f: hsv_mask(f, HSV_CYAN))
    assert np.linalg.norm(c[-1] - c[0]) < 0.005 and max(r.sidecar["object_tilt_deg"]) < 1.0
    r = tabletop.run(pour, "watering can", flaw="wrong_direction")
    assert r.sidecar["motion"]["tilt_goal_deg"] < -60.0
    r = tabletop.run(pour, "watering can", flaw="wrong_placement")
    tips = np.asarray(r.sidecar["motion"]["spout_tip_world"])[r.sidecar["motion"]["pour_frames"]]
    assert np.linalg.norm(tips[:, :2] - [0.40, 0.12], axis=1).min() > PlantPot().radius  # misses the pot
    insert = "Pick up the red block and insert it into the slot."
    r = tabletop.run(insert, "red block", flaw="wrong_placement")
    P = np.asarray(r.sidecar["object_positions_world"])
    assert np.linalg.norm(P[-1, :2] - [0.60, 0.14]) > 0.035
    assert P[-1, 2] == pytest.approx(HALF, abs=1e-3) or P[-1, 2] == pytest.approx(0.05 + HALF, abs=1e-3)
    r = tabletop.run(insert, "red block", flaw="large_rotation")
    yaw = np.degrees(np.unwrap(np.asarray(r.sidecar["object_yaw_rad"])))
    assert np.abs(np.diff(yaw)).max() > 45.0


def test_a_rolled_cube_is_levelled_onto_the_face_that_is_up_not_turned_back():
    """A block lying on a side face, tipped 7 deg, is set down on that face: the least rotation (7 deg)
    that makes one of its axes vertical, not the 90 deg roll back onto its original bottom."""
    from novaplan_core.sim.action_scripts import level_cube
    from novaplan_core.sim.imagined_motion import rot

    R = rot([0.0, 0.0, 1.0], 0.4) @ rot([1.0, 0.0, 0.0], np.radians(97.0))
    L = level_cube(R)
    assert np.max(np.abs(L.T @ np.array([0.0, 0.0, 1.0]))) == pytest.approx(1.0, abs=1e-9)  # a face is up
    angle = np.degrees(np.arccos(np.clip((np.trace(L.T @ R) - 1.0) / 2.0, -1.0, 1.0)))
    assert angle == pytest.approx(7.0, abs=1e-6)
    flat = rot([0.0, 0.0, 1.0], 0.4)
    assert np.allclose(level_cube(flat), flat)


def test_a_block_is_squared_on_a_rolled_block_below_by_the_least_turn():
    """The block below rolled onto a side face and sits turned 70 deg. The carried block is squared on
    it by the smallest turn, -20 deg (a quarter turn maps a cube onto itself), not spun the full 70 deg."""
    from novaplan_core.geometry.rotations import rot_z
    from novaplan_core.sim.imagined_motion import mat_of, rot, yaw_of
    from novaplan_core.sim.imagined_motion import quat_of as _quat_of

    world = SimWorld(4)
    layout = {}
    for name in world.scene.block_qpos_adr:
        adr = world.scene.block_qpos_adr[name]
        layout[name] = world.data.qpos[adr:adr + 3].copy()
    rolled = rot_z(np.radians(70.0)) @ rot([1.0, 0.0, 0.0], np.pi / 2)
    layout["block_red"] = np.array([*layout["block_red"][:2], HALF, *_quat_of(rolled)])
    world.reset(4, layout)
    r = SimVideoModel(world, FlawRates.none(), resolution=RES).generate(world.copy_data(), Proposal(
        action="Reach to the blue block, grasp it from the top, lift it, move it above the red block, "
               "center it, and lower until seated.", track_object="blue block", target_object="red block"),
        seed=5, num_frames=20)
    yaw = np.degrees(np.unwrap(np.asarray(r.sidecar["object_yaw_rad"])))
    red_yaw = np.degrees(yaw_of(mat_of(world.block_pose("block_red")[1])))
    assert abs(yaw[-1] - yaw[0]) < 30.0
    assert abs(((yaw[-1] - red_yaw) + 45.0) % 90.0 - 45.0) < 10.0
