"""The VLM path executes: one whole step planned by an OpenAI-compatible VLM (the in-process fake).

The fake answers in the section-7 schemas: task structure, proposals, a ranking of the
grid and, after execution, the state verification. The loop grounds the VLM's pick,
plans and executes it on the simulated FR3 and asks the VLM to verify with the start,
current and target images; the outcome is checked on the simulator's ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from novaplan_core.backends.openai_vlm import OpenAICompatibleVLM
from novaplan_core.config import NovaPlanConfig
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.planning.planner import VLMPlanner
from novaplan_core.sim.imaginer import SimImaginer
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import AutoSupervisor
from tests.fakes.openai_fake import running
from tests.test_vlm_planner_in_loop import PROPOSALS, STRUCTURE

VERDICT = {"success": True, "reason": "the blue block rests centred on the red block"}


@pytest.mark.slow
def test_a_vlm_planned_step_is_grounded_executed_and_verified(tmp_path) -> None:
    cfg = NovaPlanConfig()
    L = cfg.planner.rollouts_per_proposal
    ranking = {"rankings": [{"candidate_id": i, "success": True, "score": round(0.9 - 0.1 * i, 2),
                             "reason": f"candidate {i} ends with blue on red"} for i in range(L)]}
    with running() as (fake, url):
        fake.chat_script = [STRUCTURE, PROPOSALS, ranking]
        fake.chat_default = VERDICT  # every later call (verification) answers this
        vlm = OpenAICompatibleVLM(base_url=url, model="fake-vlm", api_key="test", timeout_s=30)
        task = make_task("block_stacking", 0)
        world = SimWorld(0)
        # Clean rollouts: what is under test is the VLM path through every stage, not the scorer.
        imaginer = SimImaginer(SimVideoModel(world, flaw_rates=FlawRates.none()))
        runner = EpisodeRunner(world, task, AutoSupervisor(), cfg, runs_root=tmp_path, seed=0,
                               planner=VLMPlanner(vlm, task.goal, cfg.planner), imaginer=imaginer)
        res = runner.run(max_steps=1)
        requests = list(fake.chat_requests)
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    kinds = [e["kind"] for e in events]
    for stage in ("proposal", "rollouts_scored", "grounded", "executed", "verified"):
        assert stage in kinds, f"no {stage!r} event; the step's events: {kinds}"
    scored = next(e for e in events if e["kind"] == "rollouts_scored")
    assert scored["ranked_by"] == "vlm"
    verified = next(e for e in events if e["kind"] == "verified")
    assert verified["success"] is True and verified["reason"] == VERDICT["reason"]
    # The verification call carried the start, current and target images.
    verify_request = requests[-1]
    assert len(verify_request["_images"]) == 3, f"verification sent {len(verify_request['_images'])} images"
    # Ground truth: the blue block now rests on the red one (centres within 2.5 cm in xy, one block up).
    blue, _ = world.block_pose("block_blue")
    red, _ = world.block_pose("block_red")
    assert float(np.linalg.norm(blue[:2] - red[:2])) < 0.025
    assert abs(float(blue[2] - red[2]) - 0.0508) < 0.008
    assert res.steps_completed == 1
