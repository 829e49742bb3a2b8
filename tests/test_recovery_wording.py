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


def test_a_grasp_recovery_does_the_failed_step_again_when_the_planner_moved_on():
    """The critic found the green block 2.9 cm off; the planner, reading it as stacked, proposes the
    yellow block next. The recovery re-does the green step, not the yellow one."""
    from novaplan_core.planning.loop import regrasp_proposal
    from novaplan_core.planning.postprocess import RecoveryPlan

    failed = Proposal(action=ACTION, track_object="green block", target_object="blue block")
    yellow = Proposal(action="Reach to the yellow block, grasp it, move it above the green block, and lower it.",
                      track_object="yellow block", target_object="green block")
    plan = RecoveryPlan("grasp", ACTION, "the green block is 2.9 cm from its planned place", "re-grasp")
    again = regrasp_proposal(plan, failed, yellow, 1)
    assert (again.track_object, again.target_object, again.action) == ("green block", "blue block", ACTION)
    assert again.reasoning.startswith("recovery attempt 1: the green block is 2.9 cm")
    # the planner's own proposal for the failed object is run, in the recovery's words when reworded
    regular = Proposal(action=ACTION, track_object="green block", target_object="blue block", reasoning="mine")
    assert regrasp_proposal(plan, failed, regular, 1) is regular
    reworded = RecoveryPlan("grasp", _relevel(failed), "fell", "re-grasp")
    assert regrasp_proposal(reworded, failed, regular, 1).action == _relevel(failed)
