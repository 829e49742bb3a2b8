"""Goals in the operator's words: the grammar's steps, refusals, the suite goals, and a free goal run."""

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import GoalError
from novaplan_core.planning.goal_grammar import (
    GoalPlan,
    GoalStep,
    ObjectRef,
    check_in_view,
    offline_branch,
    parse_goal,
    render_goal,
)
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.planning.planner import OfflinePlanner
from novaplan_core.priors.blocks import BLOCK_SIZE
from novaplan_core.sim.tasks import make_task, make_world
from novaplan_core.sim.tasks.block_stacking import is_on
from novaplan_core.sim.tasks.goal_task import GoalTask, check_goal_in_scene
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor


def block(c: str) -> ObjectRef:
    return ObjectRef(c, "block")


def steps(text: str) -> list[tuple]:
    """(verb, object name, relation, target name, direction, distance) of each step."""
    return [(s.verb, s.obj.name, s.relation, s.target.name if s.target else None, s.direction, s.distance_m)
            for s in parse_goal(text).steps]


# ------------------------------------------------------------------------------------------ verbs


@pytest.mark.parametrize("text, want", [
    ("put the green block on the red block", ("place", "green block", "on", "red block")),
    ("place the green block onto the red block", ("place", "green block", "on", "red block")),
    ("move the green block on top of the red block", ("place", "green block", "on", "red block")),
    ("put the green block next to the red block", ("place", "green block", "next_to", "red block")),
    ("set the green block beside the red block", ("place", "green block", "next_to", "red block")),
    ("drop the blue block into the red container", ("place", "blue block", "into", "red container")),
    ("put the blue block in the yellow cup", ("place", "blue block", "into", "yellow cup")),
    ("lay the yellow bar across the purple U", ("place", "yellow bar", "across", "purple U-shaped part")),
    ("insert the red block into the slot of the blue base", ("insert", "red block", "into", "blue slot")),
    ("insert the green arch into its socket on the red board", ("insert", "green arch", "into", "red board")),
    ("open the drawer with the black handle", ("open", "black drawer", None, None)),
    ("pull the green drawer open", ("open", "green drawer", None, None)),
    ("close the black drawer", ("close", "black drawer", None, None)),
    ("push the green drawer in", ("close", "green drawer", None, None)),
    ("water the plant with the cyan watering can", ("pour", "cyan watering can", "over", "plant pot")),
    ("pour the cyan watering can over the white plant pot", ("pour", "cyan watering can", "over",
                                                              "white plant pot")),
])
def test_each_verb_and_relation(text, want):
    assert [s[:4] for s in steps(text)] == [want]


def test_stack_in_an_order_bottom_first_or_from_the_top():
    assert steps("stack the red, blue and green blocks") == [
        ("place", "blue block", "on", "red block", None, None), ("place", "green block", "on", "blue block", None, None)]
    assert [s[1] for s in steps("stack the red, blue and green blocks from the top")] == ["blue block", "red block"]


def test_push_direction_and_length():
    assert steps("push the red block to the left by 5 cm") == [("push", "red block", None, None, "left", 0.05)]
    assert steps("nudge the blue block away from the camera") == [("push", "blue block", None, None, "away", None)]
    assert steps("poke the blue block toward the camera by 30 mm")[0][4:] == ("toward the camera", pytest.approx(0.03))
    assert steps("push the red block toward the green block")[0][3:5] == ("green block", "toward")
    with pytest.raises(GoalError, match="which way to push"):
        parse_goal("push the red block")
    with pytest.raises(GoalError, match="outside 1-25 cm"):
        parse_goal("push the red block left by 40 cm")


# -------------------------------------------------------------------------------- sequences, words


def test_then_orders_the_steps_and_an_elided_verb_repeats():
    p = parse_goal("put the green block on the red block, then the yellow block on the green block")
    assert p.ordered
    assert [(s.obj.colour, s.target.colour) for s in p.steps if s.target] == [("green", "red"), ("yellow", "green")]
    # the yellow block goes on the green one: physically the green one goes first too
    assert [(o.first, o.then) for o in p.orderings] == [(0, 1)]


def test_commas_and_and_leave_the_order_to_physics():
    p = parse_goal("put the yellow block on the green block, and put the green block on the red block")
    assert not p.ordered
    assert [(o.first, o.then) for o in p.orderings] == [(1, 0)]
    p = parse_goal("put the red block into the red cup, the blue block into the blue cup")
    assert not p.ordered and p.orderings == () and len(p.steps) == 2


def test_pronouns_and_colour_only_references():
    assert steps("pick up the red block and put it on the blue one") == [
        ("place", "red block", "on", "blue block", None, None)]
    assert steps("grasp the green handle of the drawer and pull the drawer open")[0][:2] == ("open", "green drawer")


def test_colour_synonyms_name_the_perceived_colours():
    p = parse_goal("put the crimson cube on the navy brick, then the lime block on the crimson one")
    assert [(s.obj.colour, s.target.colour) for s in p.steps if s.target] == [("red", "blue"), ("green", "red")]
    assert steps("put the golden block into the scarlet bowl")[0][1:4] == ("yellow block", "into", "red cup")
    assert steps("insert the violet U-shaped part into its socket on the crimson board")[0][1] == "purple U-shaped part"


def test_an_unknown_word_is_named_with_what_is_understood():
    with pytest.raises(GoalError) as e:
        parse_goal("juggle the red block on the blue block")
    msg = str(e.value)
    assert "'juggle'" in msg and "it understands: put/place/move" in msg and "colours: black, blue" in msg


def test_known_words_that_make_no_step_are_refused():
    with pytest.raises(GoalError, match="does not say where the red block goes"):
        parse_goal("put the red block")
    with pytest.raises(GoalError, match="'the red block': no verb says what to do with it"):
        parse_goal("the red block")
    with pytest.raises(GoalError, match="names no step"):
        parse_goal("gently lower it")
    with pytest.raises(GoalError, match=r"which drawer\? name its colour \(black, green\)"):
        parse_goal("open the drawer, then close the black drawer and the green drawer")
    with pytest.raises(GoalError, match="puts the red block on itself"):
        parse_goal("put the block on the red block")


def test_mixed_goals_are_understood_but_planned_one_kind_at_a_time():
    p = parse_goal("open the green drawer, then put the red block on the blue block")
    with pytest.raises(GoalError, match="one kind of goal at a time"):
        offline_branch(p)
    with pytest.raises(GoalError, match="mix drawer, receptacle"):  # no hidden block: not a search
        offline_branch(parse_goal("open the green drawer, then put the blue block into the white cup"))
    with pytest.raises(GoalError, match="does not plan push steps offline"):
        offline_branch(parse_goal("push the red block left"))


# ------------------------------------------------------------------------------------ suite goals

SUITE = {
    "block_stacking": [("place", "blue block", "on", "red block"), ("place", "green block", "on", "blue block"),
                       ("place", "yellow block", "on", "green block")],
    "color_sorting": [("place", f"{c} block", "into", f"{c} container") for c in ("red", "blue", "yellow")],
    "hidden_object_search": [("open", "black drawer", None, None), ("open", "green drawer", None, None),
                             ("place", "red block", "into", "white cup")],
    "block_insertion": [("insert", "red block", "into", "blue slot")],
    "open_drawer": [("open", "green drawer", None, None)],
    "water_plant": [("pour", "cyan watering can", "over", "white plant pot")],
    "fmb_assembly": [("insert", "purple U-shaped part", "into", "red board"),
                     ("place", "yellow bar", "across", "purple U-shaped part"),
                     ("insert", "green arch", "into", "red board")],
}


@pytest.mark.parametrize("name", sorted(SUITE))
def test_the_seven_suite_goals(name):
    p = parse_goal(make_task(name, 0).goal)
    assert [(s.verb, s.obj.name, s.relation, s.target.name if s.target else None) for s in p.steps] == SUITE[name]
    assert p.ordered == (name in ("block_stacking", "color_sorting", "hidden_object_search", "fmb_assembly"))
    assert p.searched == (block("red") if name == "hidden_object_search" else None)
    offline_branch(p)  # each is planned by one offline branch


# ------------------------------------------------------------------------------ round trip property

_PLACEABLE = st.sampled_from(["red", "yellow", "green", "blue", "cyan", "purple"])


@st.composite
def plans(draw) -> GoalPlan:
    n = draw(st.integers(1, 4))
    out: list[GoalStep] = []
    for _ in range(n):
        kind = draw(st.sampled_from(["on", "next_to", "into", "slot", "part", "across", "open", "close", "pour",
                                     "push", "toward"]))
        a, b = draw(_PLACEABLE), draw(_PLACEABLE)
        if kind in ("on", "next_to", "toward") and a == b:
            b = "black" if a != "black" else "red"
        if kind in ("on", "next_to"):
            s = GoalStep("place", block(a), kind, block(b))
        elif kind == "into":
            s = GoalStep("place", block(a), "into", ObjectRef(b, "cup", draw(st.sampled_from(["cup", "container"]))))
        elif kind == "slot":
            s = GoalStep("insert", block(a), "into", ObjectRef(b, "slot"))
        elif kind == "part":
            s = GoalStep("insert", ObjectRef(a, draw(st.sampled_from(["u", "bar", "arch"]))), "into",
                         ObjectRef(b, "board"))
        elif kind == "across":
            s = GoalStep("place", ObjectRef(a, "bar"), "across", ObjectRef(b, "u"))
        elif kind in ("open", "close"):
            s = GoalStep(kind, ObjectRef(draw(st.sampled_from(["black", "green", "red"])), "drawer"))
        elif kind == "pour":
            s = GoalStep("pour", ObjectRef(a, "can"), "over", ObjectRef("white", "pot"))
        elif kind == "push":
            s = GoalStep("push", block(a), None, None, draw(st.sampled_from(["left", "right", "away",
                                                                             "toward the camera"])),
                         draw(st.sampled_from([None, 0.02, 0.05, 0.125])))
        else:
            s = GoalStep("push", block(a), None, block(b), "toward", None)
        if s not in out:
            out.append(s)
    return GoalPlan(tuple(out), draw(st.booleans()) and len(out) > 1)


@settings(max_examples=300, deadline=None)
@given(plans())
def test_a_rendered_plan_parses_back_to_that_plan(plan):
    text = render_goal(plan)
    assert parse_goal(text) == plan, text


# ----------------------------------------------------------------------------- the camera, the world


@pytest.fixture(scope="module")
def stacking_world():
    return SimWorld(0)


def test_an_object_not_in_view_is_refused(stacking_world):
    obs = stacking_world.observe()
    check_in_view(parse_goal("put the green block on the red block"), obs)  # all four blocks are in view
    with pytest.raises(GoalError) as e:
        check_in_view(parse_goal("put the cyan block on the red block, then the purple block on it"), obs)
    assert "does not see the cyan block, the purple block" in str(e.value)
    assert "in view: blue, green, red, yellow" in str(e.value)
    with pytest.raises(GoalError, match="does not see the red cup"):
        check_in_view(parse_goal("put the blue block into the red cup"), obs)


def test_the_searched_block_need_not_be_in_view():
    task = make_task("hidden_object_search", 0)
    world = make_world(task, 0)
    plan = check_goal_in_scene(GoalTask(task, task.goal), world, 0)
    assert plan.searched == block("red")


def test_a_free_goal_is_proposed_from_the_camera(stacking_world):
    goal = "put the green block on the red block, then the yellow block on the green block"
    planner = OfflinePlanner(goal)
    assert planner.order == ["red", "green", "yellow"]
    pset = planner.propose(stacking_world.observe(), 3)
    assert {(p.track_object, p.target_object) for p in pset.proposals} == {("green block", "red block")}


def test_the_goal_predicate_reads_ground_truth():
    task = GoalTask(make_task("block_stacking", 0),
                    "put the green block on the red block, then the yellow block next to the green block")
    world = SimWorld(0)
    h = BLOCK_SIZE / 2
    layout = {"block_red": np.array([0.50, 0.0, h]), "block_green": np.array([0.50, 0.0, 3 * h]),
              "block_yellow": np.array([0.50, 0.20, h]), "block_blue": np.array([0.40, -0.2, h])}
    world.reset(0, layout=layout)
    assert task.steps_total == 2 and is_on(world, "green", "red")
    assert task.steps_succeeded(world) == 1  # the yellow one is 20 cm away, not next to it
    layout["block_green"] = np.array([0.50, 0.14, h])
    layout["block_yellow"] = np.array([0.50, 0.21, h])  # 7 cm apart: a 2 cm gap
    world.reset(0, layout=layout)
    assert task.steps_succeeded(world) == 1  # next to now, but no longer on the red one


def test_headless_refusal_exits_2_naming_the_words():
    out = subprocess.run([sys.executable, "-m", "app.cli", "run", "--goal", "put the green block on the zorp",
                          "--json"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "cannot use the words 'zorp'" in out.stderr and out.stdout == ""
    out = subprocess.run([sys.executable, "-m", "app.cli", "run", "--goal", "put the cyan block on the red block"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and "does not see the cyan block" in out.stderr


@pytest.mark.slow
def test_a_free_two_step_goal_runs_to_success_on_the_stacking_scene(tmp_path):
    goal = "put the green block on the red block, then the yellow block on the green block"
    task = GoalTask(make_task("block_stacking", 0), goal)
    world = SimWorld(0)
    check_goal_in_scene(task, world, 0)
    runner = EpisodeRunner(world, task, AutoSupervisor(), NovaPlanConfig(), runs_root=tmp_path, seed=0)
    res = runner.run()
    assert res.error is None and res.success and res.steps_completed == 2
    assert is_on(world, "green", "red") and is_on(world, "yellow", "green")  # simulator ground truth
    assert not is_on(world, "blue", "red")


def test_console_goal_box_refuses_then_starts_the_edited_goal(tmp_path):
    import socket

    from app.console import ConsoleApp

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    app = ConsoleApp(host="127.0.0.1", port=port, task_name="block_stacking", seed=0, runs_root=tmp_path,
                     realtime_factor=0.0, goal="put the cyan block on the red block")
    try:
        app.start()  # autostart: the goal is refused before anything moves, the console stays up
        box = app._goal_box
        assert box is not None and app.runner is None and not app.episode_running
        assert "Goal refused" in box.note.content and "does not see the cyan block" in box.note.content
        assert not box.text.disabled
        box.text.value = "put the yellow block on the blue block"  # type: ignore[misc]  # viser's setter
        app.start_episode()
        assert app.runner is not None and app.runner.task.goal == "put the yellow block on the blue block"
        assert box.text.disabled and "Understood: put the yellow block on the blue block" in box.note.content
    finally:
        app.stop()


def test_a_one_part_assembly_is_proposed():
    """No ordering to state: the proposal set still carries a dependency analysis (the schema needs one)."""
    from novaplan_core.planning.assembly_plan import AssemblyPlan

    task = make_task("fmb_assembly", 0)
    plan = AssemblyPlan.from_goal("insert the violet U-shaped part into its socket on the red board")
    assert plan is not None and plan.orderings.orderings == ()
    pset = plan.propose(make_world(task, 0).observe(), 3, (), None)
    assert {p.track_object for p in pset.proposals} == {"purple U-shaped part"}
