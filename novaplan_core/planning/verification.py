"""Post-execution check: does the observed object state match the rollout's last frame?"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.perception.rollout_analysis import RolloutAnalysis
from novaplan_core.perception.scene_state import perceive_object
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.types import Observation, Proposal

VERIFY_TOLERANCE_M = 0.02
"""Observed vs imagined final object position (visible-surface centroids) within this, metres."""
VERIFY_TOP_TOLERANCE_M = 0.015
"""The observed object's top may stand at most this much above the imagined one, metres: a block wedged
tilted in a slot or perched on a rim has its centroid in place but its top 2-3 cm too high."""


@dataclass(frozen=True)
class Verdict:
    """The critic's answer for one step."""

    success: bool
    reason: str
    error_m: float | None = None


def verify_step(after: Observation, proposal: Proposal, target: RolloutAnalysis, target_obs: Observation) -> Verdict:
    """Compare the tracked object in ``after`` with where the last generated frame put it."""
    want = target.object_surface_centroid(len(target.masks) - 1, target_obs.T_world_cam, target_obs.intrinsics)
    if want is None:
        return Verdict(False, "the target frame does not show the object")
    got = perceive_object(after, proposal.track_object, colour_of(proposal.track_object))
    if got is None:
        return Verdict(False, f"the {proposal.track_object} is not visible after execution")
    err = float(np.linalg.norm(got.centroid - want))
    top = target.object_top_z(len(target.masks) - 1, target_obs.T_world_cam, target_obs.intrinsics)
    if err <= VERIFY_TOLERANCE_M and top is not None and got.top_z - top > VERIFY_TOP_TOLERANCE_M:
        return Verdict(False, f"the {proposal.track_object} is {err * 100:.1f} cm from the target state but its top "
                              f"stands {(got.top_z - top) * 100:.1f} cm higher than planned (tilted, jammed or "
                              "resting on a rim)", err)
    if err <= VERIFY_TOLERANCE_M:
        return Verdict(True, f"the {proposal.track_object} is {err * 100:.1f} cm from the target state", err)
    return Verdict(False, f"the {proposal.track_object} is {err * 100:.1f} cm from the target state "
                          f"(tolerance {VERIFY_TOLERANCE_M * 100:.0f} cm)", err)
