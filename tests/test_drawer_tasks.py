"""Drawer tasks: handle grasps that clear the drawer front, black/white perception, the conditional search plan.

Numbers are checked against the simulated cell's ground truth (prop poses, the hidden block's drawer);
the code under test sees only the camera observation and the goal text.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.grasping.footprint import Footprint
from novaplan_core.grasping.gripper_model import BOX_HALVES, MAX_OPENING_M, box_centres
from novaplan_core.grasping.proposer import AntipodalGraspProposer, estimate_normals
from novaplan_core.grasping.selection import select_grasp
from novaplan_core.perception.props import perceive_receptacle
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.planning.drawer_plan import search_target
from novaplan_core.planning.grasp_choice import scene_points_without
from novaplan_core.planning.planner import OfflinePlanner, StepTarget
from novaplan_core.sim.props import DrawerUnit
from novaplan_core.sim.tasks import make_task, make_world
from novaplan_core.sim.tasks.hidden_object_search import HiddenObjectSearch
from novaplan_core.types import Proposal

CFG = NovaPlanConfig()
OPENED_M = 0.11
"""How far a test pulls a drawer out (80% of the travel is 96 mm)."""


def _unit(task, colour: str) -> DrawerUnit:
    return next(p for p in task.props() if isinstance(p, DrawerUnit) and p.color == colour)


def _handle_world(unit: DrawerUnit) -> np.ndarray:
    return np.r_[unit.xy, 0.0] + unit.R_world_unit() @ unit.handle_local


def _world(task, seed: int, opened: tuple[str, ...] = (), block_xyz: np.ndarray | None = None):
    """The task's world with ``opened`` drawers pulled out (a hidden block moves out with its drawer)."""
    world = make_world(task, seed)
    layout = {k: v.copy() for k, v in task.layout().items()}
    openings = task.drawer_openings()
    for name in opened:
        openings[name] = OPENED_M
        if getattr(task, "hidden_in", None) == name:
            layout["block_red"][:2] += next(p for p in task.props() if p.name == name).R_world_unit()[:2, 0] * OPENED_M
    if block_xyz is not None:
        layout["block_red"][:3] = block_xyz
    world.reset(seed, layout=layout, drawer_openings=openings)
    return world


# -- grasping the handle ---------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 2, 4])
def test_handle_grasp_straddles_the_bar_and_clears_the_drawer_front(seed):
    """With the gripper fully open (as the loop approaches), the chosen grasp closes along the pull
    axis around the bar, and every jaw box stays >= 2 mm out of the drawer front (true geometry)."""
    task = make_task("open_drawer", seed)
    obs = make_world(task, seed).observe()
    obj = perceive_blocks(obs)["green"]
    unit = _unit(task, "green")
    R, h = unit.R_world_unit(), _handle_world(unit)
    cands = AntipodalGraspProposer.from_config(CFG.grasp).propose(obj.points, num_candidates=5000, rng=seed)
    sel = select_grasp(cands, obj.points, scene_points_without(obs, obj), CFG.grasp)
    T = sel.best.T_world_tcp
    assert abs(T[:3, 0] @ R[:, 0]) > 0.97  # closes along the opening axis
    assert T[:3, 2] @ np.array([0.0, 0.0, -1.0]) > 0.8  # from above
    tcp = (T[:3, 3] - h) @ R  # handle frame: +x out of the drawer
    bar_half = DrawerUnit.HANDLE_HALF[0]
    assert abs(tcp[1]) < DrawerUnit.HANDLE_HALF[1] - 0.02 and abs(tcp[2]) < 0.012
    # the bar lies between the open pads
    assert abs(tcp[0]) + bar_half < MAX_OPENING_M / 2 - 0.002
    # no jaw box reaches the drawer front (the plane at -standoff - bar_half in the handle frame)
    front = -(DrawerUnit.HANDLE_STANDOFF + bar_half)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    centres = box_centres(MAX_OPENING_M)[0]
    lowest = np.inf
    for c, half in zip(centres[:4], BOX_HALVES[:4]):  # pads and fingers
        corners_world = (c + corners * half) @ T[:3, :3].T + T[:3, 3]
        lowest = min(lowest, float(((corners_world - h) @ R[:, 0]).min()))
    assert lowest > front + 0.002, f"a jaw reaches {1000 * (front - lowest):.1f} mm into the drawer front"


def test_bar_handle_footprint_has_flush_directions_from_its_side_faces():
    """A bar with one post seen from above has no V-shaped width minimum; its side normals still give
    the bar's axes (within 3 deg), so footprint candidates close across the bar."""
    rng = np.random.default_rng(0)
    yaw = np.radians(25.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    parts = [((-0.01, 0.01), (-0.036, 0.06)), ((-0.05, -0.01), (0.046, 0.058))]  # bar, one post (x out, y across)
    top = np.concatenate([np.c_[rng.uniform(*xs, 600), rng.uniform(*ys, 600)] for xs, ys in parts])
    ends = np.c_[rng.uniform(-0.01, 0.01, 200), np.full(200, -0.036)]  # the bar's seen end face
    xy = np.concatenate([top, ends]) @ R.T
    z = np.r_[np.full(len(top), 0.11), rng.uniform(0.09, 0.11, len(ends))]
    pts = np.c_[xy, z] + rng.normal(0.0, 0.0005, (len(xy), 3))
    fp = Footprint.build(pts, estimate_normals(pts), 1500, rng)
    want = np.array([yaw, yaw + np.pi / 2]) % np.pi
    err = np.degrees(np.abs((fp.minima_yaw[:, None] - want[None, :] + np.pi / 2) % np.pi - np.pi / 2)).min(axis=0)
    assert len(fp.minima_yaw) < 10 and np.all(err < 3.0), (np.degrees(fp.minima_yaw), err)


# -- perception --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_black_and_green_handles_and_the_white_cup_are_located(seed):
    task = make_task("hidden_object_search", seed)
    obs = make_world(task, seed).observe()
    seen = perceive_blocks(obs)
    for colour in ("black", "green"):
        # the visible-surface centroid of bar and posts sits within 30 mm of the bar's centre
        err = np.linalg.norm(seen[colour].centroid - _handle_world(_unit(task, colour)))
        assert err < 0.03, f"{colour} handle {err * 1000:.1f} mm off"
    cup = next(p for p in task.props() if p.name == "cup_white")
    rec = perceive_receptacle(obs, "white cup")
    assert rec is not None and rec.floor_seen
    assert np.linalg.norm(rec.centre[:2] - np.array(cup.xy)) < 0.005  # the white robot is not taken for it
    assert rec.rim_z == pytest.approx(cup.wall_height, abs=0.008)
    assert "white" not in seen and "red" not in seen  # white is no block colour; the block is shut away


@pytest.mark.parametrize("name", ["block_stacking", "color_sorting", "block_insertion"])
def test_no_black_object_in_the_other_tasks(name):
    obs = make_world(make_task(name, 0), 0).observe()
    assert int(colour_mask(obs.rgb, "black").sum()) == 0
    assert colour_of("white cup") == "white" and colour_of("black drawer") == "black"


# -- the conditional plan -------------------------------------------------------------------------------

def _seeds_hiding_in(drawer: str, count: int = 2) -> list[int]:
    return [s for s in range(20) if HiddenObjectSearch(s).hidden_in == drawer][:count]


def test_goal_parses_into_the_search_order_and_the_placement():
    goal = make_task("hidden_object_search", 0).goal
    planner = OfflinePlanner(goal)
    assert planner.drawers == ["black drawer", "green drawer"]
    t = search_target(goal)
    assert t is not None and (t.block, t.into) == ("red block", "white cup")
    assert search_target(make_task("open_drawer", 0).goal) is None


@pytest.mark.parametrize("seed", _seeds_hiding_in("drawer_green") + _seeds_hiding_in("drawer_black"))
def test_search_plan_follows_what_the_camera_sees(seed):
    """Black first whatever the seed; then the block if it is seen, else the green drawer; done when in the cup."""
    task = HiddenObjectSearch(seed)
    planner = OfflinePlanner(task.goal)
    obs = _world(task, seed).observe()
    first = planner.propose(obs, 1).proposals[0]
    assert first.track_object == "black drawer"
    s = planner.structure(obs)
    assert s.mode == "greedy" and not s.plan_in_advance_allowed and len(s.pending) == 3

    history = (Proposal(action=first.action, track_object="black drawer"),)
    obs = _world(task, seed, ("drawer_black",)).observe()
    nxt = planner.propose(obs, 1, history).proposals[0]
    if task.hidden_in == "drawer_black":
        assert (nxt.track_object, nxt.target_object) == ("red block", "white cup")
    else:  # the black drawer was seen empty
        assert (nxt.track_object, nxt.target_object) == ("green drawer", None)
        history += (Proposal(action=nxt.action, track_object="green drawer"),)
        obs = _world(task, seed, ("drawer_black", "drawer_green")).observe()
        last = planner.propose(obs, 1, history).proposals[0]
        assert (last.track_object, last.target_object) == ("red block", "white cup")

    cup = next(p for p in task.props() if p.name == "cup_white")
    in_cup = np.array([*cup.xy, cup.floor + 0.025])
    obs = _world(task, seed, (task.hidden_in,), block_xyz=in_cup).observe()
    assert planner.propose(obs, 1, history).finished
    assert planner.structure(obs, history).mode == "done"


# -- autonomous episodes ---------------------------------------------------------------------------------

@pytest.mark.slow
def test_open_drawer_episode_opens_the_drawer(tmp_path):
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.supervisor import AutoSupervisor

    task = make_task("open_drawer", 3)
    world = make_world(task, 3)
    runner = EpisodeRunner(world, task, AutoSupervisor(), CFG, runs_root=tmp_path, seed=3)
    res = runner.run()
    assert res.error is None and res.success, res.error
    assert world.drawer_opening("drawer_green") >= 0.8 * _unit(task, "green").travel
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    grasp = next(e for e in events if e["kind"] == "grasp")
    axis = np.asarray(grasp["T_world_tcp"])[:3, 0]
    assert abs(axis @ _unit(task, "green").R_world_unit()[:, 0]) > 0.97


@pytest.mark.slow
def test_hidden_object_search_episode_looks_in_the_black_drawer_then_the_green_one(tmp_path):
    """Seed 1 hides the block in the green drawer: black (seen empty), green (block seen), block into the cup."""
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.supervisor import AutoSupervisor

    task = HiddenObjectSearch(1)
    assert task.hidden_in == "drawer_green"
    runner = EpisodeRunner(make_world(task, 1), task, AutoSupervisor(), CFG, runs_root=tmp_path, seed=1)
    res = runner.run()
    assert res.error is None and res.success and res.steps_completed == 3, res.error
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    tracked = [e["track_object"] for e in events if e["kind"] == "proposal" and e["track_object"] != "none"]
    assert tracked == ["black drawer", "green drawer", "red block"]


def test_a_short_pull_is_recovered_by_pulling_again():
    task = HiddenObjectSearch(0)
    planner = OfflinePlanner(task.goal)
    obs = _world(task, 0).observe()
    pull = planner.propose(obs, 1).proposals[0]
    plan = planner.recovery_mode(obs, StepTarget(frame=obs.rgb), pull)
    assert plan.mode == "grasp" and plan.action == pull.action


def test_a_drawer_seen_open_counts_as_searched_even_if_its_step_was_judged_failed():
    seed = _seeds_hiding_in("drawer_green", 1)[0]
    task = HiddenObjectSearch(seed)
    planner = OfflinePlanner(task.goal)
    assert planner.propose(_world(task, seed).observe(), 1).proposals[0].track_object == "black drawer"
    # no verified step in the history, but the black handle is seen 11 cm out: look in the green one next
    nxt = planner.propose(_world(task, seed, ("drawer_black",)).observe(), 1).proposals[0]
    assert nxt.track_object == "green drawer"
