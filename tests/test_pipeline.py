"""One autonomous block-stacking step through the whole pipeline, checked on ground truth."""

import json
import subprocess
import sys

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.recording_artifacts import read_grounding
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.tasks.block_stacking import is_on
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor


@pytest.mark.slow
def test_one_autonomous_stacking_step(tmp_path):
    task = make_task("block_stacking", 0)
    world = SimWorld(0)
    events = []
    runner = EpisodeRunner(world, task, AutoSupervisor(), NovaPlanConfig(), runs_root=tmp_path, seed=0,
                           listeners=[events.append])
    res = runner.run(max_steps=1)
    assert res.error is None
    assert is_on(world, "blue", "red")  # simulator ground truth
    assert res.steps_completed == 1
    d = runner.log.dir
    log = [json.loads(line) for line in (d / "events.jsonl").read_text().splitlines()]
    kinds = [e["kind"] for e in log]
    for k in ("episode_started", "proposal", "rollouts_scored", "decision_made", "grounded",
              "trajectory_planned", "executed", "verified", "episode_done"):
        assert k in kinds, k
    step = d / "step_001"
    for f in ("grid.png", "flow.png", "trajectory.npz", "start.png", "after.png",
              "execution_step/relative_ee_transforms.npy", "execution_step/execution_step.json"):
        assert (step / f).exists(), f
    rel = np.load(step / "execution_step/relative_ee_transforms.npy")
    assert rel.shape[1:] == (4, 4) and np.allclose(rel[0], np.eye(4))
    meta = json.loads((step / "execution_step/execution_step.json").read_text())
    assert meta["selected_flow"] == "object" and meta["flow_switch"]["selected_flow"] == "object"
    traj = np.load(step / "trajectory.npz")
    assert np.all(np.diff(traj["times"]) > 0)
    verified = next(e for e in log if e["kind"] == "verified")
    assert verified["success"] and verified["error_m"] < 0.02
    # the critic said done and the simulator's truth agrees: one true positive, reported, nothing else counted
    assert verified["critic_vs_truth"] == "true_pos"
    assert res.critic == {"true_pos": 1, "false_pos": 0, "false_neg": 0, "true_neg": 0}
    assert res.to_json()["critic"] == res.critic


def test_cli_help_and_bad_task():
    out = subprocess.run([sys.executable, "-m", "app.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "run" in out.stdout and "console" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "app.cli", "run", "--task", "juggling"], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2
    assert "unknown task 'juggling'; known tasks: [" in bad.stderr and "'block_stacking'" in bad.stderr


@pytest.mark.slow
def test_fast_turn_switches_to_hand_flow_and_executes(tmp_path, monkeypatch):
    """A quarter turn done at ~60 degrees per frame: object flow breaks, the hand carries the step."""
    from novaplan_core.planning import planner

    monkeypatch.setattr(
        planner, "action_text",
        lambda o, t: f"Reach to the {o} block, grasp it from the top, lift it, rotate it a quarter turn, "
                     f"move it above the {t} block, and lower until seated.",
    )
    task = make_task("block_stacking", 0)
    world = SimWorld(0)
    runner = EpisodeRunner(world, task, AutoSupervisor(), NovaPlanConfig(), runs_root=tmp_path, seed=0)
    res = runner.run(max_steps=1)
    assert res.error is None
    log = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    switches = [e for e in log if e["kind"] == "flow_switch"]
    executed = switches[-1]
    assert executed["selected_flow"] == "hand"
    assert executed["object_flow"]["max_rotation_deg"] > 45.0 or not executed["object_flow"]["valid"]
    assert executed["hand_flow"]["valid"]
    assert is_on(world, "blue", "red")  # ground truth: the turned block sits on the red one
    # the gripper turned the block: the planned TCP yaw changes by about a quarter turn
    wp = np.load(runner.log.dir / "step_001/trajectory.npz")["waypoints_world_tcp"]
    R = wp[-4][:3, :3] @ wp[1][:3, :3].T  # release vs grasp
    assert abs(np.degrees(np.arctan2(R[1, 0], R[0, 0]))) == pytest.approx(90.0, abs=20.0)
    meta = json.loads((runner.log.dir / "step_001/execution_step/execution_step.json").read_text())
    assert meta["selected_flow"] == "hand" and np.all(np.diff(meta["frame_indices"]) > 0)


@pytest.mark.slow
def test_step_with_graspgen_backend_against_its_fake_server(tmp_path, monkeypatch):
    """--grasp graspgen: the step's grasp comes over ZMQ from a GraspGen-protocol server."""
    from novaplan_core.backends.registry import make_grasp_proposer
    from tests.fakes.graspgen_fake import FakeGraspGenServer

    with FakeGraspGenServer(lifetime_s=900.0) as server:  # bounded; a loaded machine plans slowly
        monkeypatch.setenv("NOVAPLAN_GRASPGEN_ENDPOINT", server.endpoint)
        cfg = NovaPlanConfig()
        proposer = make_grasp_proposer("graspgen", cfg.grasp)
        task = make_task("block_stacking", 1)
        world = SimWorld(1)
        runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=tmp_path, seed=1,
                               grasp_proposer=proposer)
        res = runner.run(max_steps=1)
        infers = [r for r in server.requests if r.get("action") == "infer"]
    assert res.error is None
    assert infers, "no grasp request reached the GraspGen server"
    assert is_on(world, "blue", "red")
    log = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    grasp = next(e for e in log if e["kind"] == "grasp")
    # one of GraspGen's grasps was used, not the top-down fallback for when every one of them is dropped
    assert grasp["method"] == "proposer"
    kept = read_grounding(runner.log.dir / "step_001")
    assert kept is not None and len(kept.grasp_Ts_world_tcp) == infers[0]["topk_num_grasps"]
    k = grasp["index"]
    assert kept.grasp_removed_by[k] == ""  # it passed the collision, own-object and support filters
    # the executed grasp is that candidate (at most turned half a turn about its approach for the wrist)
    assert np.allclose(kept.chosen_T_world_tcp[:3, 3], kept.grasp_Ts_world_tcp[k][:3, 3], atol=1e-5)
    assert np.allclose(kept.chosen_T_world_tcp[:3, 2], kept.grasp_Ts_world_tcp[k][:3, 2], atol=1e-5)


def test_unknown_grasp_backend_is_a_clear_error():
    out = subprocess.run([sys.executable, "-m", "app.cli", "run", "--grasp", "dexnet"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "invalid choice: 'dexnet'" in out.stderr and "graspgen" in out.stderr
