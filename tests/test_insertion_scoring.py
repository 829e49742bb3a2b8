"""Clean insertions into a slot score as successes: squaring the block to the slot is an alignment, not a set turn."""

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.planner import OfflinePlanner
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.flaws import FlawRates
from novaplan_core.sim.tasks import make_task, make_world
from novaplan_core.sim.video_model import SimVideoModel, asks_alignment, requested_turn_deg


def test_alignment_wording_asks_no_set_angle():
    assert asks_alignment("carry it above the blue slot, turn it square to the blue slot and insert it")
    assert asks_alignment("align it with the U-shaped socket")
    assert requested_turn_deg("turn it square to the blue slot and insert it") == 0.0
    assert requested_turn_deg("pick it up, give it a quarter turn and put it down") == 90.0
    assert requested_turn_deg("turn it half a turn") == 180.0 or requested_turn_deg("a half turn") == 180.0
    assert not asks_alignment("put the red block on the blue block")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3])
def test_clean_insertion_rollouts_pass_the_scorer(seed):
    task = make_task("block_insertion", seed)
    world = make_world(task, seed)
    obs = world.observe()
    proposal = OfflinePlanner(task.goal).propose(obs, 1).proposals[0]
    video = SimVideoModel(world, FlawRates.none())
    cfg = NovaPlanConfig()
    blocks = perceive_blocks(obs)
    turns, passed = [], 0
    for k in range(3):
        r = video.generate(world.copy_data(), proposal, 100 + k, num_frames=cfg.planner.num_frames,
                           fps=cfg.planner.fps, rollout_id=k)
        yaw = np.degrees(np.asarray(r.sidecar["object_yaw_rad"]))
        turns.append(abs(float(yaw[-1] - yaw[0])))
        s = score_rollout(r, analyze_rollout(r, obs, cfg), obs, blocks)
        passed += s.success
    assert passed >= 2, (turns, passed)  # clean rollouts whatever alignment turn they needed (degrees in turns)
