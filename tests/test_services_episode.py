"""A whole episode through the real adapters against ``novaplan sim serve``, no simulator in the planner.

The services run in this process (``SimServe`` on free ports); the planning process is a
separate ``novaplan run --backends services`` whose only way to the world is the adapters:
NovaPlan's video, object-flow and hand-flow services, GraspGen's ZMQ server and the file
handoff. It must finish the stacking episode on the simulator's ground truth and report that
it imported no ``novaplan_core.sim`` module.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from app.sim_serve.ports import ServePorts
from app.sim_serve.serve import SimServe
from novaplan_core.backends.handoff_cell import HandoffCell
from novaplan_core.sim.tasks import make_task, make_world
from tests.helpers import LEAN_ROLLOUTS, STAGE_CEILING_S

pytestmark = pytest.mark.slow


def test_a_stacking_episode_runs_through_the_services_without_the_simulator(tmp_path) -> None:
    serve = SimServe(handoff_dir=tmp_path / "handoff", task_name="block_stacking", seed=1,
                     ports=ServePorts(video=0, flow=0, hand=0, graspgen=0)).start()
    try:
        env = {**os.environ, "NOVAPLAN_VIDEO_SERVER_URL": serve.urls["video"],
               "NOVAPLAN_OBJECT_FLOW_SERVER_URL": serve.urls["flow"],
               "NOVAPLAN_HAND_FLOW_SERVER_URL": serve.urls["hand"], "NOVAPLAN_GRASPGEN_ENDPOINT": serve.urls["graspgen"]}
        proc = subprocess.run(
            [sys.executable, "-m", "app.cli", "run", "--task", "block_stacking", "--episodes", "1", "--seed", "1",
             "--rollouts", str(LEAN_ROLLOUTS),
             "--backends", "services", "--handoff-dir", serve.urls["handoff"], "--runs-dir", str(tmp_path / "runs"),
             "--json"], env=env, capture_output=True, text=True, timeout=3 * STAGE_CEILING_S)
    finally:
        serve.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["planning_process_sim_modules"] == []
    assert summary["roles"] == {"video": "novaplan", "depth": "novaplan", "hand": "novaplan", "grasp": "graspgen",
                                "robot": "handoff", "vlm": "offline"}
    episode = summary["episodes"][0]
    assert episode["error"] is None
    assert episode["executed_steps"] >= 3, f"{episode['executed_steps']} steps executed"
    # Judged by the controller's ground truth (the simulator's evaluator), reported into the summary.
    assert episode["evaluation"]["steps_succeeded"] == 3 and episode["success"] is True
    events = [json.loads(line) for line in open(os.path.join(episode["dir"], "events.jsonl"))]
    handoffs = [e for e in events if e["kind"] == "handoff"]
    assert len(handoffs) == episode["executed_steps"]


def test_the_handoff_cell_declares_the_tasks_objects_as_the_simulator_builds_them() -> None:
    for name in ("block_stacking", "color_sorting", "hidden_object_search", "block_insertion", "open_drawer",
                 "water_plant", "fmb_assembly"):
        world = make_world(make_task(name, 0), 0)
        cell = HandoffCell("unused-handoff-dir", name)
        assert cell.scene.object_kinds == dict(world.scene.object_kinds), name
        assert cell.scene.object_colors == dict(world.scene.object_colors), name
        assert make_task(name, 0).steps_total == cell_steps(name)
    # The planner's kinematics: the robot's own description, identical to the simulated FR3's.
    cell = HandoffCell("unused-handoff-dir", "block_stacking")
    from novaplan_core.robot.kinematics import Fr3Kinematics
    from novaplan_core.robot_model.fr3 import HOME_QPOS

    world = make_world(make_task("block_stacking", 0), 0)
    assert np.allclose(Fr3Kinematics(cell.model).fk(HOME_QPOS), Fr3Kinematics(world.model).fk(HOME_QPOS), atol=1e-9)


def cell_steps(name: str) -> int:
    from novaplan_core.tasks import declared

    return declared(name).steps_total


def test_the_services_planning_process_imports_no_simulator_before_the_first_step() -> None:
    """The CLI's parser and everything ``run --backends services`` builds before its first step load no simulator.

    A fast guard for the slow test above: the parser once listed task names from the simulator's suite.
    """
    code = (
        "import sys\n"
        "from app.cli import build_parser\n"
        "args = build_parser().parse_args(['run', '--backends', 'services'])\n"
        "from app.services_run import services_roles\n"
        "from novaplan_core.backends.handoff_cell import DeclaredTask, HandoffCell\n"
        "from novaplan_core.backends.registry import make_grasp_proposer, make_hand_estimator, make_imaginer, "
        "make_planner, make_robot_factory\n"
        "from novaplan_core.config import NovaPlanConfig\n"
        "from novaplan_core.planning.loop import EpisodeRunner\n"
        "from novaplan_core.supervisor import AutoSupervisor\n"
        "from novaplan_core.tasks import declared\n"
        "roles = services_roles(args)\n"
        "cfg = NovaPlanConfig()\n"
        "cell = HandoffCell('unused-handoff-dir', declared('block_stacking'))\n"
        "task = DeclaredTask.of(declared('block_stacking'), 0)\n"
        "make_planner('offline', task.goal, cfg); make_imaginer(roles['video'], roles['depth'], None)\n"
        "make_hand_estimator(roles['hand']); make_grasp_proposer(roles['grasp'], cfg.grasp)\n"
        "make_robot_factory('handoff', 'unused-handoff-dir', 1.0, None)\n"
        "print(sorted(m for m in sys.modules if m.startswith('novaplan_core.sim')))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "[]"

