"""The loop with rollouts from NovaPlan's video service and depth from its object-flow service (fakes)."""

import base64
import json

import cv2
import numpy as np
import pytest

from novaplan_core.backends.novaplan_services import NovaPlanObjectFlowClient, NovaPlanVideoClient
from novaplan_core.config import NovaPlanConfig
from novaplan_core.planning.imagination import ServiceImaginer, video_prompt
from novaplan_core.planning.loop import EpisodeRunner
from novaplan_core.sim.tasks import make_task
from novaplan_core.sim.world import SimWorld
from novaplan_core.supervisor import Decision, DecisionRequest
from tests.fakes.novaplan_flow_hand import make_object_flow_app
from tests.fakes.novaplan_services import make_video_app, serve


class FirstChoiceThenAbort:
    """Records the first rollout decision and aborts there."""

    def __init__(self):
        self.seen: list[DecisionRequest] = []

    def decide(self, request: DecisionRequest) -> Decision:
        if request.kind == "review_proposal":
            return request.default
        self.seen.append(request)
        return Decision("abort", note="test")


@pytest.mark.slow
def test_loop_imagines_through_the_video_and_depth_services(tmp_path):
    video_app, video_state = make_video_app()
    flow_app, flow_state = make_object_flow_app()
    with serve(video_app) as video_url, serve(flow_app) as flow_url:
        imaginer = ServiceImaginer(
            NovaPlanVideoClient(base_url=video_url, timeout_s=10.0, poll_initial_s=0.05, poll_max_s=0.1, max_wait_s=20.0),
            NovaPlanObjectFlowClient(base_url=flow_url, timeout_s=10.0, poll_initial_s=0.05, poll_max_s=0.1,
                                     max_wait_s=20.0),
        )
        cfg = NovaPlanConfig()
        world = SimWorld(0)
        sup = FirstChoiceThenAbort()
        runner = EpisodeRunner(world, make_task("block_stacking", 0), sup, cfg, runs_root=tmp_path, seed=0,
                               imaginer=imaginer)
        res = runner.run(max_steps=1)
        submissions = list(video_state.submissions)
    L = cfg.planner.rollouts_per_proposal
    assert res.error is not None and "aborted" in res.error
    assert len(submissions) == L
    first = submissions[0]
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(first["first_frame_base64"]), np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (480, 640, 3)  # the live observation went out as the first frame
    assert first["frames"] == cfg.planner.num_frames and first["mode"] == "full"
    assert "blue block" in first["prompt"]
    assert len({s["seed"] for s in submissions}) == L
    assert len(flow_state.requests) >= L  # every video's depth came from the depth service
    log = [json.loads(line) for line in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    scored = next(e for e in log if e["kind"] == "rollouts_scored")
    assert len(scored["scores"]) == L
    assert sup.seen and sup.seen[0].kind == "choose_rollout"
    assert (runner.log.dir / "step_001" / "grid.png").exists()


def test_video_prompt_names_the_object_and_the_rules():
    from novaplan_core.types import Proposal

    p = video_prompt(Proposal(action="Reach to the green block, grasp it.", track_object="green block"))
    assert p.startswith("One right human hand") and "green block in view" in p and "no new objects" in p
