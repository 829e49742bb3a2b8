"""FMB assembly: socket and part perception against the board's true geometry, the ordering rule, the plan."""

import mujoco
import numpy as np
import pytest

from novaplan_core.backends.schemas import FINISH_ACTION
from novaplan_core.errors import BackendPayloadError
from novaplan_core.perception.fmb import perceive_board, perceive_part, yaw_gap_deg
from novaplan_core.planning.assembly_plan import AssemblyPlan, assembly_goal, step_action
from novaplan_core.planning.planner import OfflinePlanner
from novaplan_core.planning.postprocess import postprocess_proposals
from novaplan_core.sim.action_text import parse_action
from novaplan_core.sim.props import PART_HEIGHT, FmbBase, FmbPart, part_bottom
from novaplan_core.sim.tasks import make_world
from novaplan_core.sim.tasks.fmb_assembly import ARCH, BAR, BASE, FmbAssembly, U
from novaplan_core.sim.tasks.layouts import pose
from novaplan_core.sim.tasks.predicates import part_seated

TURNS = {"u": 1, "bar": 2, "arch": 2, "block": 4}


def _put(world, name: str, pose7: np.ndarray) -> None:
    """Set a movable part's pose (position, quat wxyz; world frame) at rest (ground truth set-up only)."""
    adr = world.scene.free_qpos_adr[name]
    world.data.qpos[adr:adr + 7] = pose7
    mujoco.mj_forward(world.model, world.data)


def _seat(world, base: FmbBase, part: str, shape: str) -> None:
    sx, sy = base.socket_xy(shape)
    yaw = np.radians(base.yaw_deg)
    c, s = np.cos(yaw), np.sin(yaw)
    xy = np.array(base.xy) + [c * sx - s * sy, s * sx + c * sy]
    _put(world, part, pose(float(xy[0]), float(xy[1]), base.socket_bottom_z - part_bottom(shape), base.yaw_deg))


@pytest.fixture(scope="module", params=[0, 3, 7])
def scene(request):
    task = FmbAssembly(request.param)
    world = make_world(task, request.param)
    return task, world


def test_sockets_are_found_where_the_board_has_them(scene):
    task, world = scene
    base = next(p for p in task.props() if isinstance(p, FmbBase))
    board = perceive_board(world.observe(), "red")
    assert board is not None and set(board.sockets) == {"u", "bar", "arch", "block"}
    yaw = np.radians(base.yaw_deg)
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    for shape, sx, sy in base.sockets:
        s = board.sockets[shape]
        err_mm = 1000 * np.linalg.norm(s.centre[:2] - (np.array(base.xy) + R @ [sx, sy]))
        assert err_mm < 2.5, (shape, err_mm)
        assert yaw_gap_deg(s.yaw_rad, yaw, TURNS[shape]) < 2.0, shape
        assert abs(s.centre[2] - base.socket_bottom_z) < 0.002
    assert abs(board.top_z - base.height) < 0.002


def test_parts_are_found_with_their_turn(scene):
    task, world = scene
    obs = world.observe()
    for p in task.props():
        if isinstance(p, FmbPart):
            got = perceive_part(obs, p.shape, p.color)
            assert got is not None, p.name
            assert 1000 * np.linalg.norm(got.centre[:2] - np.array(p.xy)) < 3.0, p.name
            assert yaw_gap_deg(got.yaw_rad, np.radians(p.yaw_deg), TURNS[p.shape]) < 3.0, p.name
            assert got.tilt_spread_m < 0.008


def test_the_goal_parses_into_three_ordered_steps():
    board, steps = assembly_goal(FmbAssembly(0).goal)
    assert board == "red board"
    assert [(s.part, s.relation, s.onto) for s in steps] == [
        ("purple U-shaped part", "seat", "red board"), ("yellow bar", "across", "purple U-shaped part"),
        ("green arch", "seat", "red board")]
    assert assembly_goal("Stack the red block on the blue block.") is None


def test_step_actions_resolve_to_the_parts_and_the_socket(scene):
    task, world = scene
    sc = world.scene
    kinds, colours = sc.object_kinds, sc.object_colors
    _, steps = assembly_goal(task.goal)
    u = parse_action(step_action(steps[0]), steps[0].part, kinds, colours)
    assert (u.verb, u.obj, u.target, u.target_part) == ("insert", U, BASE, "u")
    bar = parse_action(step_action(steps[1], 1), steps[1].part, kinds, colours)
    assert (bar.verb, bar.obj, bar.target) == ("pick_place", BAR, U)
    arch = parse_action(step_action(steps[2], 2), steps[2].part, kinds, colours)
    assert (arch.verb, arch.obj, arch.target, arch.target_part) == ("insert", ARCH, BASE, "arch")


def test_only_order_that_works_is_enforced():
    """Two parts where only one order works: the goal names the bar first, the physics needs the U under it."""
    goal = ("Lay the yellow bar across the two arms of the purple U-shaped part, and insert the purple "
            "U-shaped part into its socket on the red board.")
    plan = AssemblyPlan.from_goal(goal)
    assert plan is not None and [s.part for s in plan.steps] == ["yellow bar", "purple U-shaped part"]
    assert [(o.first, o.then) for o in plan.orderings.orderings] == [("purple U-shaped part", "yellow bar")]
    task = FmbAssembly(0)
    world = make_world(task, 0)
    pset = plan.propose(world.observe(), 3, (), None)
    assert {p.track_object for p in pset.proposals} == {"purple U-shaped part"}
    # a proposal of the bar first (e.g. from a VLM) is refused by the same ordering filter
    reply = {"phase": "approaching", "dependency_analysis": "the bar first", "valid_objects": ["yellow bar"],
             "proposals": [{"action": step_action(plan.steps[0]), "track_object": "yellow bar", "reasoning": "x"}]}
    with pytest.raises(BackendPayloadError, match="must come first"):
        postprocess_proposals(reply, 1, carried=plan.orderings)
    # with the U seated (seen by the camera) the bar is next
    base = next(p for p in task.props() if isinstance(p, FmbBase))
    _seat(world, base, U, "u")
    obs = world.observe()
    assert part_seated(world, U, BASE)
    pset = plan.propose(obs, 2, (), pset.constraint)
    assert {p.track_object for p in pset.proposals} == {"yellow bar"}
    assert pset.proposals[0].target_object == "purple U-shaped part"


def test_offline_planner_structure_is_strategic_and_counts_seated_parts():
    task = FmbAssembly(3)
    world = make_world(task, 3)
    planner = OfflinePlanner(task.goal)
    s = planner.structure(world.observe())
    assert s.mode == "strategic" and s.planning_horizon == 3 and len(s.ordering_dependencies) == 2
    base = next(p for p in task.props() if isinstance(p, FmbBase))
    _seat(world, base, U, "u")
    _seat(world, base, ARCH, "arch")  # out of order: the arch does not count before the bar
    obs = world.observe()
    s = planner.structure(obs)
    assert s.completed == ("insert the purple U-shaped part into its socket on the red board",
                           "insert the green arch into its socket on the red board")
    pset = planner.propose(obs, 1)
    assert pset.proposals[0].track_object == "yellow bar" and not pset.finished
    # a U tilted on its socket's edge is not seated, from the camera
    p, q = world.object_pose(U)
    tilt = np.radians(20.0)
    _put(world, U, np.r_[p + [0.0, 0.0, 0.012], [np.cos(tilt / 2), np.sin(tilt / 2), 0.0, 0.0]])
    plan = planner.assembly
    assert not plan.check(world.observe(), plan.steps[0]).done
    # all three in place: FINISH
    p0, _ = world.object_pose(U)
    _seat(world, base, U, "u")
    yaw = np.radians(base.yaw_deg)
    arms = world.object_pose(U)[0] + np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * 0.01
    _put(world, BAR, pose(arms[0], arms[1], base.socket_bottom_z + 1.5 * PART_HEIGHT, base.yaw_deg))
    pset = planner.propose(world.observe(), 1)
    assert pset.finished and pset.proposals[0].action == FINISH_ACTION


@pytest.mark.slow
def test_one_autonomous_step_and_the_critic_agrees_with_the_ground_truth(tmp_path):
    """One closed-loop step (greedy, no look-ahead, to keep it short): the U step runs, and the camera critic's
    verdict matches the ground-truth predicate, whatever the physics made of it."""
    import dataclasses
    import json

    from novaplan_core.config import NovaPlanConfig
    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.supervisor import AutoSupervisor

    cfg = NovaPlanConfig()
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, max_horizon=1))
    task = FmbAssembly(1)
    world = make_world(task, 1)
    runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=tmp_path, seed=1)
    res = runner.run(max_steps=1)
    assert res.error is None and res.executed_steps == 1, res.error
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    assert next(e for e in events if e["kind"] == "proposal")["track_object"] == "purple U-shaped part"
    verdict = next(e for e in events if e["kind"] == "verified")
    assert verdict["success"] == part_seated(world, U, BASE)


@pytest.mark.parametrize("tilt_deg", [-35.0, 35.0])
def test_a_tilted_u_is_seen_with_its_yaw_known_modulo_a_half_turn(tilt_deg):
    """A U tilted 35 deg about its long side shows only a strip of its top, so which side is its base is
    not known: flagged, and the yaw is right modulo 180 deg. Lying flat, it is known all the way round."""
    from novaplan_core.sim.imagined_motion import quat_of as _quat_of
    from novaplan_core.sim.imagined_motion import rot

    world = make_world(FmbAssembly(0), 0)
    adr = world.scene.free_qpos_adr[U]
    p0 = world.data.qpos[adr:adr + 3].copy()
    yaw = np.radians(100.0)
    got = perceive_part(world.observe(), "u", "purple")
    assert not got.yaw_ambiguous
    R = rot([0.0, 0.0, 1.0], yaw) @ rot([1.0, 0.0, 0.0], np.radians(tilt_deg))
    _put(world, U, np.array([*(p0 + [0.0, 0.0, 0.03]), *_quat_of(R)]))
    got = perceive_part(world.observe(), "u", "purple")
    assert got.yaw_ambiguous
    assert yaw_gap_deg(got.yaw_rad, yaw, 2) < 3.0
