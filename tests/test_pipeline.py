"""One autonomous block-stacking step through the whole pipeline, checked on ground truth."""

import json
import subprocess
import sys

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor
from novaplan_core.tasks import make_task
from novaplan_core.tasks.block_stacking import is_on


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


def test_cli_help_and_bad_task():
    out = subprocess.run([sys.executable, "-m", "app.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "run" in out.stdout and "console" in out.stdout
    bad = subprocess.run([sys.executable, "-m", "app.cli", "run", "--task", "juggling"], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode == 2
    assert "unknown task 'juggling'; known tasks: ['block_stacking']" in bad.stderr
