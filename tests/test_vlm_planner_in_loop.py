"""The loop planned by a VLM behind an OpenAI-compatible endpoint (the in-process fake)."""

import json

import pytest

from novaplan_core.backends.openai_vlm import OpenAICompatibleVLM
from novaplan_core.config import NovaPlanConfig
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.planning.planner import VLMPlanner
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import Decision
from tests.fakes.openai_fake import running

STRUCTURE = {
    "visual_analysis": {"relevant_objects_detected": ["red block", "blue block", "green block", "yellow block"],
                        "completed_subtasks": [], "pending_subtasks": ["blue on red", "green on blue", "yellow on green"]},
    "subtasks": [{"index": 0, "description": "put the blue block on the red block", "target_object": "red block"}],
    "ordering_dependencies": [], "is_coupled": False, "plan_in_advance_allowed": False, "horizon": 1,
    "coupling_reason": "one placement at a time", "reasoning": "greedy",
}
PROPOSALS = {
    "phase": "approaching", "dependency_analysis": "ORDER: blue block before green block because green goes on blue",
    "valid_objects": ["blue block"],
    "proposals": [{"action": "The robot picks up the blue block and places it on the red block.",
                   "track_object": "the blue block", "reasoning": "the tower starts with blue on red"}],
}
RANKING = {"rankings": [
    {"candidate_id": 3, "success": True, "score": 0.9, "reason": "blue ends centred on red"},
    {"candidate_id": 0, "success": True, "score": 0.5, "reason": "a little off"},
]}


class ChooseThenAbort:
    def __init__(self):
        self.requests = []

    def decide(self, request):
        self.requests.append(request)
        if request.kind in ("review_proposal", "choose_rollout"):
            return request.default
        return Decision("abort", note="test: the ranking is what is under test")


@pytest.mark.slow
def test_the_vlm_proposes_and_ranks_and_the_loop_follows(tmp_path):
    with running() as (fake, url):
        fake.chat_script = [STRUCTURE, PROPOSALS, RANKING]
        vlm = OpenAICompatibleVLM(base_url=url, model="fake-vlm", api_key="test", timeout_s=10)
        task = make_task("block_stacking", 0)
        sup = ChooseThenAbort()
        runner = EpisodeRunner(SimWorld(0), task, sup, NovaPlanConfig(), runs_root=tmp_path, seed=0,
                               planner=VLMPlanner(vlm, task.goal))
        runner.run(max_steps=1)
        requests = list(fake.chat_requests)
    assert len(requests) >= 3  # structure, proposals, one ranking over the grid
    rank_images = requests[2]["_images"]
    assert len(rank_images) == 1 and rank_images[0].shape[0] > 300  # the grid image went to the VLM
    choose = next(r for r in sup.requests if r.kind == "choose_rollout")
    assert choose.kind == "choose_rollout" and choose.default.rollout_id == 3
    events = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    proposal = next(e for e in events if e["kind"] == "proposal")
    # post-processing turned the robot's action into a human-hand imperative on the tracked object
    assert not proposal["action"].lower().startswith("the robot") and proposal["track_object"] == "blue block"
    assert proposal["planner"] == "vlm" and "blue block before green block" in proposal["constraint"]
    scored = next(e for e in events if e["kind"] == "rollouts_scored")
    assert scored["ranked_by"] == "vlm" and len(scored["geometric_scores"]) == NovaPlanConfig().planner.rollouts_per_proposal
    by_id = {s["rollout_id"]: s["score"] for s in scored["scores"]}
    assert by_id[3] == pytest.approx(0.9) and by_id[1] == 0.0  # unranked candidates get the minimum
