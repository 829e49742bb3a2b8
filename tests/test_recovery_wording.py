"""A re-grasp after a fall asks to set the object down square to its target (so its turn back is asked for)."""

from novaplan_core.planning.planner import _relevel
from novaplan_core.sim.video_model import asks_alignment
from novaplan_core.types import Proposal

ACTION = "Reach to the green block, grasp it from the top, lift it, move it above the blue block, and lower it."


def test_a_regrasp_of_a_fallen_block_asks_for_the_alignment_turn():
    p = Proposal(action=ACTION, track_object="green block", target_object="blue block")
    assert not asks_alignment(ACTION)
    again = _relevel(p)
    assert again.startswith(ACTION[:-1]) and again.endswith("set it down square to the blue block.")
    assert asks_alignment(again)
    # asked once only, and a step with no target is left as it was
    assert _relevel(Proposal(action=again, track_object="green block", target_object="blue block")) == again
    assert _relevel(Proposal(action=ACTION, track_object="green block")) == ACTION
