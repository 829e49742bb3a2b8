"""The simulated task suite: scenes that compile and rest, seeded layouts in bounds, and success
predicates checked on hand-built ground-truth states (poses set in qpos, settled where physical)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from novaplan_core.errors import ConfigError
from novaplan_core.sim.imagined_motion import quat_of, rot
from novaplan_core.sim.props import PART_HEIGHT, Container, DrawerUnit, FmbBase, PlantPot, SlotBase, WateringCan
from novaplan_core.sim.scene import BLOCK_SIZE, IMAGE_HEIGHT, IMAGE_WIDTH, camera_pose, default_intrinsics
from novaplan_core.sim.tasks import TASKS, make_task, make_world, world_for
from novaplan_core.sim.tasks.block_insertion import BlockInsertion
from novaplan_core.sim.tasks.color_sorting import ColorSorting
from novaplan_core.sim.tasks.fmb_assembly import ARCH, BAR, BASE, FmbAssembly, U
from novaplan_core.sim.tasks.hidden_object_search import BLOCK, CUP, HiddenObjectSearch
from novaplan_core.sim.tasks.layouts import (
    FIXED_GAP_M,
    MOVABLE_GAP_M,
    TABLE_BOUNDS,
    Item,
    Rect,
    footprint,
    footprint_local,
    place,
    separation,
)
from novaplan_core.sim.tasks.open_drawer import OpenDrawer
from novaplan_core.sim.tasks.predicates import (
    DRAWER_OPEN_FRACTION,
    bar_across_u,
    block_in_container,
    block_in_slot,
    can_pouring,
    drawer_open,
    part_seated,
    u_arms_top_local,
)
from novaplan_core.sim.tasks.water_plant import CAN, POT, WaterPlant
from novaplan_core.sim.world import SimWorld

HALF = BLOCK_SIZE / 2
PROP_TASKS = [n for n in TASKS if n != "block_stacking"]
Z = np.array([0.0, 0.0, 1.0])


# ------------------------------------------------------------------ helpers


def hold(world: SimWorld, seconds: float) -> None:
    """Step the physics with the arm held where it is (PD + gravity compensation)."""
    m, d, sc = world.model, world.data, world.scene
    q_d = d.qpos[sc.arm_qpos_adr].copy()
    for _ in range(int(round(seconds / m.opt.timestep))):
        mujoco.mj_step1(m, d)
        tau = 2000.0 * (q_d - d.qpos[sc.arm_qpos_adr]) - 60.0 * d.qvel[sc.arm_dof_adr] + d.qfrc_bias[sc.arm_dof_adr]
        d.ctrl[sc.arm_actuators] = tau
        mujoco.mj_step2(m, d)


def put(world: SimWorld, name: str, pos, R: np.ndarray | None = None) -> None:
    """Set a movable object's pose (world frame) in qpos, at rest."""
    adr = world.scene.free_qpos_adr[name]
    world.data.qpos[adr:adr + 3] = pos
    world.data.qpos[adr + 3:adr + 7] = quat_of(np.eye(3) if R is None else R)
    dof = world.model.jnt_dofadr[world.model.body_jntadr[world.scene.object_body_ids[name]]]
    world.data.qvel[dof:dof + 6] = 0.0
    mujoco.mj_forward(world.model, world.data)


def set_opening(world: SimWorld, drawer: str, opening: float) -> None:
    world.data.qpos[world.scene.slide_qpos_adr[drawer]] = opening
    mujoco.mj_forward(world.model, world.data)


def Rz(deg: float) -> np.ndarray:
    return rot(Z, math.radians(deg))


def in_frame(prop, local) -> np.ndarray:
    """World point of a point given in a fixed prop's frame (origin on the table, turned by its yaw)."""
    return np.array([*prop.xy, 0.0]) + Rz(prop.yaw_deg) @ np.asarray(local, float)


def root_object(world: SimWorld, geom: int) -> str:
    """Name of the scene object a geom belongs to: "world" for the table, "robot" for the arm and gripper."""
    m = world.model
    names = {v: k for k, v in world.scene.object_body_ids.items()}
    for n, p in world.scene.props.items():
        if isinstance(p, DrawerUnit):
            names[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, p.cabinet)] = n
    b = int(m.geom_bodyid[geom])
    if b == 0:
        return "world"
    while b != 0:
        if b in names:
            return names[b]
        b = int(m.body_parentid[b])
    return "robot"


def contacts(world: SimWorld) -> list[tuple[str, str, float]]:
    d = world.data
    return [(root_object(world, c.geom1), root_object(world, c.geom2), float(c.dist)) for c in d.contact[:d.ncon]]


@pytest.fixture(scope="module")
def worlds():
    """One world per prop task at seed 0 (built once; tests put the state they need)."""
    cache: dict[tuple[str, int], tuple] = {}

    def get(name: str, seed: int = 0):
        if (name, seed) not in cache:
            task = make_task(name, seed)
            cache[name, seed] = (task, make_world(task, seed))
        task, world = cache[name, seed]
        world.reset(seed, task.layout(), task.drawer_openings())
        return TASKS[name](seed), world  # a fresh task: nothing watched yet

    return get


# ------------------------------------------------------------------ registry and layouts


def test_registry_and_bad_input():
    assert set(TASKS) == {"block_stacking", "color_sorting", "hidden_object_search", "block_insertion",
                          "open_drawer", "water_plant", "fmb_assembly"}
    assert [make_task(n, 3).steps_total for n in ("color_sorting", "block_insertion", "open_drawer",
                                                  "water_plant", "fmb_assembly")] == [3, 1, 1, 1, 3]
    with pytest.raises(ConfigError, match="known tasks.*color_sorting"):
        make_task("colour_sorting", 0)
    with pytest.raises(ConfigError, match=r"seed=-1 must be an integer >= 0"):
        make_task("open_drawer", -1)
    with pytest.raises(ConfigError, match="TABLE_BOUNDS"):
        place([Item("block_red", footprint_local("block"), (0.2, 0.5), (0.0, 0.1))], np.random.default_rng(0))
    with pytest.raises(ConfigError, match="'block'"):
        footprint_local("cube")


def test_separation_of_known_rectangles():
    a = Rect(0.0, 0.0, 1.0, 1.0, 0.0)
    assert separation(a, Rect(3.0, 0.0, 1.0, 1.0, 0.0)) == pytest.approx(1.0)
    assert separation(a, Rect(3.0, 0.0, 1.0, 1.0, 45.0)) == pytest.approx(2.0 - math.sqrt(2.0))  # corner first
    assert separation(a, Rect(1.5, 0.0, 1.0, 1.0, 0.0)) == pytest.approx(-0.5)
    assert separation(a, Rect(0.0, 2.5, 2.0, 0.5, 90.0)) == pytest.approx(-0.5)  # turned: 1 x 4 along y


@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-0.3, 0.3)] * 2, *[st.floats(0.01, 0.15)] * 2, st.floats(-180, 180)),
       st.tuples(*[st.floats(-0.3, 0.3)] * 2, *[st.floats(0.01, 0.15)] * 2, st.floats(-180, 180)))
def test_separation_never_exceeds_the_true_distance(ra, rb):
    a, b = Rect(*ra), Rect(*rb)
    sep = separation(a, b)
    t = np.linspace(0.0, 1.0, 200)

    def boundary(r: Rect) -> np.ndarray:
        c = r.corners()
        return np.concatenate([c[i] + np.outer(t, c[(i + 1) % 4] - c[i]) for i in range(4)])

    pa, pb = boundary(a), boundary(b)
    dist = np.sqrt(((pa[:, None] - pb[None]) ** 2).sum(-1)).min()
    assert sep <= dist + 1e-6
    if sep > 1e-6:  # apart: neither holds a point of the other's boundary (nor the other inside it)

        def holds(r: Rect, pts: np.ndarray) -> bool:
            local = (pts - [r.cx, r.cy]) @ r.axes().T
            return bool(np.any(np.all(np.abs(local) < [r.hx, r.hy], axis=1)))

        assert not holds(a, pb) and not holds(b, pa)


@pytest.mark.parametrize("name", PROP_TASKS)
def test_layouts_differ_across_seeds_stay_in_bounds_and_apart(name):
    (x0, x1), (y0, y1) = TABLE_BOUNDS
    K, T_cam_world = default_intrinsics().K, np.linalg.inv(camera_pose())
    tasks = [make_task(name, s) for s in range(12)]
    assert tasks[0].layout().keys() == make_task(name, 0).layout().keys()
    for a in tasks[0].layout():  # same seed, same layout; other seeds, other layouts
        np.testing.assert_array_equal(tasks[0].layout()[a], make_task(name, 0).layout()[a])
    for i, ti in enumerate(tasks):
        rects = []
        for p in ti.props():
            assert x0 <= p.xy[0] <= x1 and y0 <= p.xy[1] <= y1, (name, p)
            rects.append((p.name, footprint(footprint_local(p), *p.xy, getattr(p, "yaw_deg", 0.0)), p.movable))
        for n, q in ti.layout().items():
            assert q.shape == (7,) and x0 <= q[0] <= x1 and y0 <= q[1] <= y1, (name, n, q)
            assert abs(np.linalg.norm(q[3:]) - 1) < 1e-9 and abs(q[4]) < 1e-12 and abs(q[5]) < 1e-12  # upright
            if n.startswith("block_") and name != "hidden_object_search":  # that block is in a drawer
                assert q[2] == pytest.approx(HALF)
                rects.append((n, footprint(footprint_local("block"), q[0], q[1], 2 * math.degrees(math.atan2(q[6], q[3]))),
                              True))
        for na, r, _ in rects:  # the front camera sees every footprint, 20 px inside the image
            pts = (T_cam_world[:3, :3] @ np.c_[r.corners(), np.zeros(4)].T).T + T_cam_world[:3, 3]
            uv = (K @ pts.T).T
            uv = uv[:, :2] / uv[:, 2:]
            assert np.all(uv >= 20) and np.all(uv <= [IMAGE_WIDTH - 21, IMAGE_HEIGHT - 21]), (name, i, na, uv)
        for k, (na, ra, ma) in enumerate(rects):
            for nb, rb, mb in rects[k + 1:]:
                assert separation(ra, rb) >= (MOVABLE_GAP_M if ma or mb else FIXED_GAP_M) - 1e-9, (name, i, na, nb)
        for tj in tasks[i + 1:]:
            moved = [np.linalg.norm(ti.layout()[n][:2] - tj.layout()[n][:2]) for n in ti.layout()]
            shifted = [np.hypot(pa.xy[0] - pb.xy[0], pa.xy[1] - pb.xy[1]) for pa, pb in zip(ti.props(), tj.props())]
            assert max(moved + shifted) > 0.01, (name, ti.seed, tj.seed)


def test_hidden_block_lies_in_the_drawer_it_is_said_to_and_sets_steps_total():
    totals = set()
    for s in range(12):
        t = HiddenObjectSearch(s)
        unit = next(p for p in t.props() if p.name == t.hidden_in)
        other = next(p for p in t.props() if isinstance(p, DrawerUnit) and p.name != t.hidden_in)
        local = Rz(unit.yaw_deg).T @ (t.layout()[BLOCK][:3] - np.array([*unit.xy, 0.0]))
        c, h = unit.interior_local
        assert np.all(np.abs(local - c) <= h - [HALF, HALF, 0.0] + 1e-9)  # inside the closed drawer
        assert local[2] == pytest.approx(unit.floor_z + HALF)
        assert t.steps_total == (2 if unit.color == "black" else 3) == len(t.search) + 1
        assert other.yaw_deg * unit.yaw_deg < 0  # opposite sides, opening outward
        totals.add(t.steps_total)
    assert totals == {2, 3}


# ------------------------------------------------------------------ scenes at rest


@pytest.mark.parametrize("name", PROP_TASKS)
def test_scene_compiles_and_rests_for_1s_without_drift_or_interpenetration(name):
    for seed in (0, 1):
        task = make_task(name, seed)
        world = make_world(task, seed)
        sc = world.scene
        assert set(sc.free_qpos_adr) == set(task.layout())  # every movable object is laid out
        assert set(sc.props) == {p.name for p in task.props()}
        for n, q in task.layout().items():  # the world starts at the layout
            p, _ = world.object_pose(n)
            assert np.linalg.norm(p - q[:3]) < 5e-4, (name, n)
        for a, b, dist in contacts(world):
            assert dist > -0.001, (name, seed, a, b, dist)
            assert "robot" not in (a, b), (name, seed, a, b)
            if a != "world" and b != "world":  # objects touch only a drawer they lie in
                assert {a, b} == {BLOCK, "drawer_black"} or {a, b} == {BLOCK, "drawer_green"}, (name, a, b)
        q0 = world.data.qpos.copy()
        hold(world, 1.0)
        d = world.data
        assert np.all(np.isfinite(d.qpos))
        for n, adr in sc.free_qpos_adr.items():
            assert np.linalg.norm(d.qpos[adr:adr + 3] - q0[adr:adr + 3]) < 0.002, (name, seed, n)
        for n, adr in sc.slide_qpos_adr.items():
            assert abs(d.qpos[adr] - q0[adr]) < 0.0005, (name, seed, n)
        assert min(dist for _, _, dist in contacts(world)) > -0.001
        assert task.steps_succeeded(world) == 0
    for seed in range(2, 10):  # more seeds, at their initial state
        world = make_world(make_task(name, seed), seed)
        for a, b, dist in contacts(world):
            assert dist > -0.001 and "robot" not in (a, b), (name, seed, a, b, dist)
            assert "world" in (a, b) or {a, b} in ({BLOCK, "drawer_black"}, {BLOCK, "drawer_green"}), (name, a, b)


def test_world_for_reuses_a_world_only_for_the_same_scene(worlds):
    task, world = worlds("color_sorting", 0)
    assert world_for(ColorSorting(0), 0, world) is world
    other = world_for(ColorSorting(1), 1, world)
    assert other is not world and other.scene.props["cup_red"] == ColorSorting(1).props()[0]
    assert world_for(make_task("block_stacking", 0), 0, world) is not world


# ------------------------------------------------------------------ predicates per task


def cup_seat(cup: Container, lift: float = 0.001) -> np.ndarray:
    return in_frame(cup, [0.0, 0.0, cup.floor + HALF + lift])


def test_color_sorting_counts_blocks_in_their_cups_in_order(worlds):
    task, world = worlds("color_sorting")
    cups = {p.color: p for p in task.props()}
    beside = {c: in_frame(p, [0.0, p.inner_half + p.wall + 0.04, HALF]) for c, p in cups.items()}
    for c, p in cups.items():  # all in, settled
        put(world, f"block_{c}", cup_seat(p), Rz(p.yaw_deg))
    hold(world, 0.3)
    assert all(block_in_container(world, f"block_{c}", f"cup_{c}") for c in cups)
    assert task.steps_succeeded(world) == 3
    put(world, "block_yellow", beside["yellow"], Rz(cups["yellow"].yaw_deg))  # beside the tight cup
    assert task.steps_succeeded(world) == 2
    put(world, "block_red", beside["red"])
    assert block_in_container(world, "block_blue", "cup_blue")
    assert task.steps_succeeded(world) == 0  # blue is in, but red comes first
    put(world, "block_blue", beside["blue"])
    put(world, "block_red", cup_seat(cups["blue"], 0.0), Rz(cups["blue"].yaw_deg))
    assert not block_in_container(world, "block_red", "cup_red")  # in the wrong cup
    assert block_in_container(world, "block_red", "cup_blue") and task.steps_succeeded(world) == 0
    # tilted 25 deg on the tight cup's rim, and squarely on it but turned 15 deg (jammed)
    y = cups["yellow"]
    R_tilt = Rz(y.yaw_deg) @ rot([1.0, 0.0, 0.0], math.radians(25.0))
    put(world, "block_yellow", in_frame(y, [0.0, 0.012, y.wall_height + 0.012]), R_tilt)
    assert not block_in_container(world, "block_yellow", "cup_yellow")
    put(world, "block_yellow", in_frame(y, [0.0, 0.0, y.wall_height + HALF]), Rz(y.yaw_deg + 15.0))
    assert not block_in_container(world, "block_yellow", "cup_yellow")
    r = cups["red"]
    put(world, "block_red", cup_seat(r, 0.0), Rz(r.yaw_deg) @ rot([1.0, 0.0, 0.0], math.pi / 2))
    assert block_in_container(world, "block_red", "cup_red")  # rolled onto another face: still in
    put(world, "block_red", cup_seat(r, 0.0), Rz(r.yaw_deg) @ rot([1.0, 0.0, 0.0], math.radians(12.0)))
    assert not block_in_container(world, "block_red", "cup_red")  # the tilt bound alone (at seat height)
    with pytest.raises(ConfigError, match=r"not a Container.*cup_blue"):
        block_in_container(world, "block_red", "block_blue")


def test_tight_cup_takes_an_aligned_block_and_jams_a_turned_one(worlds):
    task, world = worlds("color_sorting")
    y = next(p for p in task.props() if p.color == "yellow")
    above = in_frame(y, [0.0, 0.0, y.wall_height + HALF + 0.003])
    put(world, "block_yellow", above, Rz(y.yaw_deg + 8.0))
    hold(world, 0.5)
    p, _ = world.object_pose("block_yellow")
    assert p[2] > y.wall_height + HALF - 0.003 and not block_in_container(world, "block_yellow", "cup_yellow")
    put(world, "block_yellow", above, Rz(y.yaw_deg + 90.0))  # square again (a cube's quarter turn)
    hold(world, 0.5)
    assert block_in_container(world, "block_yellow", "cup_yellow")


def test_hidden_object_search_counts_the_search_in_order():
    three = next(s for s in range(20) if HiddenObjectSearch(s).steps_total == 3)
    two = next(s for s in range(20) if HiddenObjectSearch(s).steps_total == 2)
    task = HiddenObjectSearch(three)
    world = make_world(task, three)
    cup = next(p for p in task.props() if p.name == CUP)
    travel = DrawerUnit.travel
    set_opening(world, "drawer_green", travel)  # the right drawer, but out of order
    assert task.steps_succeeded(world) == 0
    set_opening(world, "drawer_black", 0.5 * travel)  # half open is not open
    assert not drawer_open(world, "drawer_black") and task.steps_succeeded(world) == 0
    set_opening(world, "drawer_black", travel)
    assert task.steps_succeeded(world) == 2  # green was seen open before
    set_opening(world, "drawer_black", 0.0)  # closing the empty one after looking is fine
    assert task.steps_succeeded(world) == 2
    put(world, BLOCK, in_frame(cup, [0.09, 0.0, HALF]))  # taken out, but beside the cup
    assert task.steps_succeeded(world) == 2
    put(world, BLOCK, cup_seat(cup), Rz(cup.yaw_deg))
    hold(world, 0.3)
    assert task.steps_succeeded(world) == 3
    fresh = HiddenObjectSearch(three)  # a block in the cup completes every step
    assert fresh.steps_succeeded(world) == 3
    # the block in the black drawer: two steps
    task = HiddenObjectSearch(two)
    world = make_world(task, two)
    cup = next(p for p in task.props() if p.name == CUP)
    set_opening(world, "drawer_black", DRAWER_OPEN_FRACTION * travel - 0.001)
    assert task.steps_succeeded(world) == 0
    set_opening(world, "drawer_black", DRAWER_OPEN_FRACTION * travel)
    assert task.steps_succeeded(world) == 1
    put(world, BLOCK, cup_seat(cup), Rz(cup.yaw_deg))
    assert task.steps_succeeded(world) == 2 == task.steps_total


def test_block_insertion_needs_the_block_all_the_way_down(worlds):
    task, world = worlds("block_insertion")
    slot = task.props()[0]
    assert isinstance(slot, SlotBase)
    put(world, "block_red", in_frame(slot, [0.0, 0.0, slot.slot_bottom_z + HALF + 0.001]), Rz(slot.yaw_deg + 90.0))
    hold(world, 0.3)
    assert block_in_slot(world, "block_red", "slot_blue") and task.steps_succeeded(world) == 1
    on_top = in_frame(slot, [0.045, 0.0, slot.height + HALF])  # resting on the rim
    put(world, "block_red", on_top, Rz(slot.yaw_deg))
    assert task.steps_succeeded(world) == 0
    put(world, "block_red", in_frame(slot, [0.0, slot.size / 2 + 0.05, HALF]))  # beside the base
    assert task.steps_succeeded(world) == 0
    put(world, "block_red", in_frame(slot, [0.0, 0.0, slot.height + HALF]), Rz(slot.yaw_deg + 45.0))
    assert task.steps_succeeded(world) == 0  # turned 45 deg it cannot go in: it rests on the rim, centred
    R = Rz(slot.yaw_deg) @ rot([1.0, 0.0, 0.0], math.radians(6.0))  # leaning in the slot, risen 2.5 mm
    put(world, "block_red", in_frame(slot, [0.0, 0.0, slot.slot_bottom_z + HALF + 0.0025]), R)
    assert task.steps_succeeded(world) == 0
    # wedged 12 deg: one bottom edge in the slot, the body leaning on the rim
    R = Rz(slot.yaw_deg) @ rot([1.0, 0.0, 0.0], math.radians(12.0))
    put(world, "block_red", in_frame(slot, [0.0, 0.0, slot.slot_bottom_z + HALF + 0.012]), R)
    assert task.steps_succeeded(world) == 0


def test_open_drawer_needs_80_percent_of_the_travel(worlds):
    task, world = worlds("open_drawer")
    travel = task.props()[0].travel
    for opening, done in ((0.0, 0), (0.5 * travel, 0), (0.8 * travel - 0.001, 0), (0.8 * travel, 1), (travel, 1)):
        set_opening(world, "drawer_green", opening)
        assert task.steps_succeeded(world) == done, opening
    set_opening(world, "drawer_green", 0.8 * travel)
    hold(world, 0.3)  # a released drawer stays where it was left
    assert task.steps_succeeded(world) == 1
    with pytest.raises(ConfigError, match=r"fraction=1.5 must be in \(0, 1\]"):
        drawer_open(world, "drawer_green", 1.5)
    with pytest.raises(ConfigError, match=r"DrawerUnits here: \['drawer_green'\]"):
        drawer_open(world, "block_blue")


def can_tilted(can: WateringCan, tip_at: np.ndarray, tilt_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Pose of the can turned forward (spout down) by ``tilt_deg`` with its spout tip at ``tip_at``."""
    R = Rz(can.yaw_deg) @ rot([0.0, 1.0, 0.0], math.radians(tilt_deg))
    return tip_at - R @ np.array(can.SPOUT_TIP), R


def test_water_plant_needs_a_pour_over_the_pot_and_the_can_set_back_upright(worlds):
    task, world = worlds("water_plant")
    can = next(p for p in task.props() if isinstance(p, WateringCan))
    pot = next(p for p in task.props() if isinstance(p, PlantPot))
    start = task.layout()[CAN][:3]
    over = np.array([*pot.xy, pot.height + 0.03])

    def run(*states) -> int:
        t = WaterPlant(task.seed)
        for pos, R in states:
            put(world, CAN, pos, R)
            t.watch(world)
        put(world, CAN, start, Rz(can.yaw_deg))
        return t.steps_succeeded(world)

    assert run() == 0  # never tilted
    assert run(can_tilted(can, over, 60.0)) == 1
    assert run(can_tilted(can, over, 30.0)) == 0  # not far enough for water to leave the spout
    assert run(can_tilted(can, over, 43.0)) == 0  # the spout points down (40 deg rise) but the tilt is < 45
    assert run(can_tilted(can, over, 47.0)) == 1
    assert run(can_tilted(can, over, -60.0)) == 0  # tipped backward: spout up
    assert run(can_tilted(can, over + [0.15, 0.0, 0.0], 60.0)) == 0  # poured beside the pot
    pos, R = can_tilted(can, over, 50.0)
    put(world, CAN, pos, R)
    assert can_pouring(world, CAN, POT)
    t = WaterPlant(task.seed)
    t.watch(world)
    assert t.poured and t.max_tilt_over_pot_deg == pytest.approx(50.0, abs=1e-6)
    put(world, CAN, start + [0.0, 0.0, 0.05], Rz(can.yaw_deg))  # still held above the table
    assert t.steps_succeeded(world) == 0
    lying = Rz(can.yaw_deg) @ rot([1.0, 0.0, 0.0], math.radians(90.0))
    put(world, CAN, start + [0.0, 0.0, can.RADIUS], lying)  # dropped on its side
    assert t.steps_succeeded(world) == 0
    put(world, CAN, start + [0.0, 0.0, 0.001], Rz(can.yaw_deg + 5.0))
    hold(world, 0.3)
    assert t.steps_succeeded(world) == 1
    t.reset_watch()
    assert not t.poured and t.steps_succeeded(world) == 0


def test_fmb_assembly_counts_parts_in_dependency_order(worlds):
    task, world = worlds("fmb_assembly")
    base = next(p for p in task.props() if isinstance(p, FmbBase))
    Rb = Rz(base.yaw_deg)

    def socket(shape: str, z: float) -> np.ndarray:
        return in_frame(base, [*base.socket_xy(shape), z])

    u_seat = socket("u", base.socket_bottom_z + PART_HEIGHT / 2 + 0.001)
    arch_seat = socket("arch", base.socket_bottom_z + 0.03 + 0.001)
    bar_on_u = u_seat + Rb @ (u_arms_top_local() + [0.0, 0.0, PART_HEIGHT / 2 + 0.001])
    off_board = {n: task.layout()[n][:3] for n in (U, BAR, ARCH)}
    put(world, U, u_seat, Rb)
    put(world, BAR, bar_on_u, Rb @ Rz(180.0))  # the bar is symmetric end for end
    put(world, ARCH, arch_seat, Rb)
    hold(world, 0.3)
    assert part_seated(world, U, BASE) and bar_across_u(world, BAR, U) and part_seated(world, ARCH, BASE)
    assert task.steps_succeeded(world) == 3
    put(world, BAR, socket("bar", base.socket_bottom_z + PART_HEIGHT / 2), Rb)  # into its own socket instead
    assert part_seated(world, BAR, BASE) and task.steps_succeeded(world) == 1  # the arch does not count yet
    put(world, ARCH, off_board[ARCH])
    assert task.steps_succeeded(world) == 1
    put(world, BAR, bar_on_u, Rb)
    assert task.steps_succeeded(world) == 2
    put(world, BAR, bar_on_u + Rb @ [0.0, -0.03, 0.0], Rb)  # across the U's closed end, not its arms
    assert not bar_across_u(world, BAR, U) and task.steps_succeeded(world) == 1
    put(world, BAR, bar_on_u, Rb @ Rz(30.0))  # askew: on both arms, but 30 deg off the U's axis
    assert not bar_across_u(world, BAR, U) and task.steps_succeeded(world) == 1
    put(world, BAR, bar_on_u + [0.0, 0.0, 0.01], Rb)  # still held 1 cm above the arms
    assert not bar_across_u(world, BAR, U) and task.steps_succeeded(world) == 1
    # the bar laid across before the U: it rests on the board over the empty socket
    put(world, U, off_board[U])
    sx, sy = base.socket_xy("u")
    put(world, BAR, in_frame(base, [sx, sy + u_arms_top_local()[1], base.height + PART_HEIGHT / 2]), Rb)
    assert not bar_across_u(world, BAR, U) and task.steps_succeeded(world) == 0
    put(world, ARCH, arch_seat, Rb)
    assert task.steps_succeeded(world) == 0  # the arch alone is not the first step
    # wrong sockets and wrong turns
    sx, sy = base.socket_xy("u")
    put(world, U, in_frame(base, [sx + 0.003, sy, base.height + PART_HEIGHT / 2]), Rb)
    assert not part_seated(world, U, BASE)  # 3 mm off (twice the clearance): stuck on the socket's edge
    put(world, U, u_seat, Rb @ Rz(180.0))  # the U has no symmetry: turned, it cannot be seated
    assert not part_seated(world, U, BASE)
    put(world, U, socket("bar", base.socket_bottom_z + PART_HEIGHT / 2), Rb)  # (could it fit the bar socket)
    assert not part_seated(world, U, BASE, socket="bar") and not part_seated(world, U, BASE)
    put(world, ARCH, socket("block", base.height + 0.03), Rb)  # on top of the block socket
    assert not part_seated(world, ARCH, BASE) and not part_seated(world, ARCH, BASE, socket="block")
    with pytest.raises(ConfigError, match=r"no 'wheel' socket; sockets: \['u', 'bar', 'arch', 'block'\]"):
        part_seated(world, U, BASE, socket="wheel")
    with pytest.raises(ConfigError, match=r"not a u of this scene.*u_purple"):
        bar_across_u(world, BAR, ARCH)


def test_layouts_depend_only_on_the_task_and_the_seed():
    """Building every task for a seed draws nothing from the others' generators."""
    a = BlockInsertion(4).layout()
    _ = [make_task(n, 4) for n in TASKS]
    b = BlockInsertion(4).layout()
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert OpenDrawer(4).props() == OpenDrawer(4).props() and FmbAssembly(4).props() == FmbAssembly(4).props()
