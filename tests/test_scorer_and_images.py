"""The geometric scorer follows the paper's hierarchy on rollouts with known flaws."""

import re

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.images import CYAN, YELLOW, grid_image
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from tests.helpers import stacking_proposal, world_and_video


def _score(flaws: FlawRates, seed: int):
    world, video = world_and_video(seed=2, flaws=flaws)
    obs = world.observe()
    r = video.generate(world.copy_data(), stacking_proposal(), seed=seed)
    a = analyze_rollout(r, obs, NovaPlanConfig())
    return r, a, score_rollout(r, a, obs, perceive_blocks(obs))


def test_clean_rollout_passes_the_result_check():
    r, _, s = _score(FlawRates.none(), seed=11)
    assert r.sidecar["flaw"] is None
    assert s.success and 0.3 <= s.score <= 1.0, s.reason
    assert s.details["final_error_m"] < 0.02


def test_no_motion_scores_zero():
    r, _, s = _score(FlawRates.only("no_motion"), seed=12)
    assert r.sidecar["flaw"] == "no_motion"
    assert s.score == 0.0 and s.failed_check == "target"


@pytest.mark.parametrize("flaw", ["wrong_placement", "incomplete", "wrong_direction"])
def test_misplaced_or_incomplete_scores_at_most_02(flaw):
    r, _, s = _score(FlawRates.only(flaw), seed=13)
    assert r.sidecar["flaw"] == flaw
    assert s.score <= 0.2 and not s.success
    assert s.failed_check in ("motion", "result")


@pytest.mark.parametrize("off_x", [-0.016, 0.024])
def test_a_short_correction_needs_only_part_of_its_length(off_x):
    """The blue block rests on the red one 1.6 cm off centre away from the camera, or 2.4 cm toward it,
    hiding a third of the red block's front. A push that centres it passes: moving it 1.6 cm is enough
    (not the 2 cm a move needs elsewhere), and the red face it uncovers is not the red block moving. A
    rollout in which it stays put still fails the target."""
    from novaplan_core.sim.scene import BLOCK_SIZE
    from novaplan_core.types import Proposal

    world, video = world_and_video(seed=2)
    red = world.block_pose("block_red")[0]
    layout = {n: world.block_pose(n)[0] for n in world.scene.block_qpos_adr}
    layout["block_blue"] = red + np.array([off_x, 0.0, BLOCK_SIZE])
    world.reset(2, layout)
    obs = world.observe()
    goal = world.copy_data().qpos.copy()
    adr = world.scene.block_qpos_adr["block_blue"]
    goal[adr:adr + 2] = red[:2]
    way = "toward" if off_x < 0 else "away from"
    push = Proposal(action=f"Push the blue block with the index finger {way} the camera until the blue block "
                           "sits centred on the red block.", track_object="blue block", target_object="red block",
                    mode="non_prehensile", contact_finger="index")
    scene = perceive_blocks(obs)
    r = video.generate(world.copy_data(), push, seed=11, target_state=goal)
    s = score_rollout(r, analyze_rollout(r, obs, NovaPlanConfig()), obs, scene)
    assert s.success and 0.01 < s.details["moved_m"] < abs(off_x) + 0.005, (s.reason, s.details)
    r = SimVideoModel(world, FlawRates.only("no_motion")).generate(world.copy_data(), push, seed=11, target_state=goal)
    s = score_rollout(r, analyze_rollout(r, obs, NovaPlanConfig()), obs, scene)
    assert not s.success and s.failed_check == "target", s.reason
    assert re.search(r"needs (0\.[5-9]|1\.[0-9]) cm", s.reason), s.reason  # half the way, not 2 cm


def test_grid_image_layout():
    flows = [np.full((480, 640, 3), 10 * k, np.uint8) for k in range(5)]
    finals = [np.full((480, 640, 3), 200, np.uint8) for _ in range(5)]
    g = grid_image(flows, finals, [0, 1, 2, 3, 4], columns=4, tile_width=320)
    tile_h = 240 + 4 + 240
    assert g.shape == (2 * tile_h + 3 * 6, 4 * 320 + 5 * 6, 3)
    # cyan divider between the flow image and the final frame of tile 0
    assert tuple(g[6 + 240 + 1, 6 + 160]) == CYAN
    # yellow "ID: 0" label in the top-left corner of tile 0
    label = g[6 + 5:6 + 35, 6 + 5:6 + 90].reshape(-1, 3)
    assert (np.abs(label.astype(int) - YELLOW).sum(axis=1) < 60).sum() > 30
