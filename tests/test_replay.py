"""Replay mode: a recorded run read back step by step, its arm drawn where MuJoCo had it, shown in the browser."""

from __future__ import annotations

import dataclasses
import socket

import numpy as np
import pytest

from app.console.replay import ReplayPanel, RunReplay, list_runs
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor
from tests.helpers import CHROMIUM, CHROMIUM_ARGS, UI_CEILING_MS, UI_CEILING_S, wait_for

PAGE_LOAD_TIMEOUT_MS = UI_CEILING_MS


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    base = NovaPlanConfig()
    cfg = dataclasses.replace(base, planner=dataclasses.replace(base.planner, rollouts_per_proposal=2))
    world = SimWorld(0)
    runner = EpisodeRunner(world, make_task("block_stacking", 0), AutoSupervisor(), cfg, runs_root=root / "runs",
                           seed=0)
    res = runner.run(max_steps=1)
    assert res.executed_steps == 1, res
    with world.lock:
        final = {name: (world.data.xpos[world.model.body(name).id].copy(),
                        world.data.xmat[world.model.body(name).id].reshape(3, 3).copy())
                 for name in ("fr3_link4", "gripper")}
    return root, runner.log.dir, world, final


def test_not_a_run_directory_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="has no events.jsonl"):
        RunReplay(tmp_path)


@pytest.mark.slow
def test_replay_reads_the_steps_and_poses_the_arm_like_mujoco(recorded):
    root, run, world, final = recorded
    assert list_runs(root / "runs") == [run]
    replay = RunReplay(run)
    assert replay.steps == [1]
    s = replay.step(1)
    assert {"grid_scored.png", "flow.png", "start.png", "after.png"} <= set(s.images)
    assert any("choose_rollout: approve" in line for line in s.lines)
    assert any("approve_motion: execute" in line for line in s.lines)
    assert s.points is not None and len(s.points) > 10_000 and s.colors.shape == s.points.shape
    # the cloud is the scene in the world frame: most of it is the table top (z = 0 within 5 mm)
    assert np.mean(np.abs(s.points[:, 2]) < 0.005) > 0.3
    assert s.planned_tcp is not None and len(s.q) > 10
    with pytest.raises(ConfigError, match="step 9 is not in"):
        replay.step(9)
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        panel = ReplayPanel(server, root / "runs", world.model)
        panel.load(run)
        q = panel.show_time(1e9)  # the end of the executed motion
        assert q is not None and np.allclose(q, s.q[-1])
        poses = panel._robot.poser.poses(q[None], np.array([0.04]))
        for name, (pos, R) in final.items():
            # the replayed link is where MuJoCo left it at the end of the step (mm, deg)
            assert np.linalg.norm(poses[name][0][:3, 3] - pos) < 0.002, name
            cos = (np.trace(poses[name][0][:3, :3].T @ R) - 1) / 2
            assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 1.0, name
    finally:
        server.stop()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.browser
def test_replay_shows_the_runs_steps_in_the_browser(recorded):
    import viser
    from playwright.sync_api import sync_playwright

    root, run, world, _ = recorded
    port = _free_port()
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        panel = ReplayPanel(server, root / "runs", world.model)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS))
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}", timeout=PAGE_LOAD_TIMEOUT_MS)
            page.get_by_text("Replay").first.click()  # the folder starts collapsed
            page.get_by_role("button", name="Open run").click(timeout=PAGE_LOAD_TIMEOUT_MS)
            wait_for(lambda: panel.replay is not None, "the replay panel to open the run", ceiling_s=UI_CEILING_S,
                     poll_s=0.2)
            assert panel.replay is not None and panel.replay.dir == run
            page.get_by_text("block_stacking").first.wait_for(timeout=UI_CEILING_MS)  # the run's summary
            page.get_by_text("choose_rollout: approve").first.wait_for(timeout=UI_CEILING_MS)  # step 1's decisions
            browser.close()
    finally:
        server.stop()
