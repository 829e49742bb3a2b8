"""Object-flow / hand-flow switching, with the reference implementation's record (contract section 6).

The paper uses hand flow when the object turns more than theta_max between frames *or* its flow
is invalid. The contract calls a flow invalid only when a step fails outright (fewer than
``ObjectFlowConfig.min_visible_points`` points). Between that and ``SwitchConfig.min_rotation_points``
a step still gets a rotation, fitted on a handful of points, and that number is not evidence: a
watering can tilting 40-55 deg in one step keeps 6-11 of its 512 keypoints, and their fit reports
26-34 deg, under theta_max. Such a moving step "cannot verify its rotation", and here the object flow
counts as invalid for the switch. With no valid hand flow to switch to, the object flow is kept
(flagged ``used_fallback``), as before this rule: an unverified rotation is weaker evidence than
a failed step, which leaves nothing to execute.
"""

from __future__ import annotations

from novaplan_core.config import SwitchConfig
from novaplan_core.perception.object_flow import ObjectFlow

NOT_FITTED_METHODS = ("identity", "static", "failed_reused_previous")
"""``ObjectFlow.methods`` entries whose step has no fitted rotation to verify (frame 0, pixels that did
not move, and failed steps, which the contract's rule already makes invalid)."""


def unverified_steps(flow: ObjectFlow, min_rotation_points: int) -> tuple[int, ...]:
    """Frames t whose moving step (t-1 -> t) was fitted on fewer than ``min_rotation_points`` points."""
    counts, methods = flow.valid_point_counts, flow.methods
    return tuple(
        t for t in range(1, len(counts))
        if counts[t] < min_rotation_points and (t >= len(methods) or methods[t] not in NOT_FITTED_METHODS)
    )


def object_flow_evaluation(flow: ObjectFlow, theta_max_deg: float,
                           min_rotation_points: int = SwitchConfig.min_rotation_points) -> dict:
    """The contract's ``object_flow`` dict: validity, per-step rotations, the switch flag.

    Args:
        flow: the rollout's object flow.
        theta_max_deg: switching threshold, degrees.
        min_rotation_points: a moving step tracked on fewer points makes the flow invalid
            (``SwitchConfig.min_rotation_points``; 0: the contract's rule only).
    """
    rot = list(flow.rotation_degrees)
    max_rot = max(rot) if rot else 0.0
    switch = bool(max_rot > theta_max_deg)  # strict, as the reference rule
    weak = unverified_steps(flow, min_rotation_points)
    if not flow.valid:
        reason = f"object flow invalid: failed steps {list(flow.failed_steps)}"
    elif weak:
        counts = [flow.valid_point_counts[t] for t in weak]
        reason = (f"object flow invalid: rotation unverified at steps {list(weak)} "
                  f"({counts} tracked points < {min_rotation_points})")
    elif switch:
        reason = f"max adjacent rotation {max_rot:.1f} deg > {theta_max_deg:.1f} deg"
    else:
        reason = f"max adjacent rotation {max_rot:.1f} deg <= {theta_max_deg:.1f} deg"
    return {
        "valid": bool(flow.valid and not weak),
        "should_switch_to_hand": switch,
        "flow_switch_theta_deg": float(theta_max_deg),
        "max_rotation_deg": float(max_rot),
        "rotation_degrees": [float(r) for r in rot],
        "valid_point_counts": list(flow.valid_point_counts),
        "inlier_ratios": [float(x) for x in flow.inlier_ratios],
        "rmse_by_step": [float(x) for x in flow.rmse_by_step],
        "failed_steps": list(flow.failed_steps),
        "reason": reason,
    }


def flow_switch_record(flow: ObjectFlow, theta_max_deg: float, hand_flow: dict | None, forced: str | None = None,
                       min_rotation_points: int = SwitchConfig.min_rotation_points) -> dict:
    """Decide object / hand / none by the reference rule and return the full decision record.

    Args:
        flow: the rollout's object flow.
        theta_max_deg: switching threshold, degrees.
        hand_flow: the ``hand_flow`` record (with a boolean ``valid``) or None when there is none.
        forced: "object" or "hand" to override the rule (recorded as forced).
        min_rotation_points: see ``object_flow_evaluation``.
    """
    obj = object_flow_evaluation(flow, theta_max_deg, min_rotation_points)
    hand_valid = bool(hand_flow and hand_flow.get("valid"))
    # invalid only because a rotation went unverified: still executable when there is no hand flow
    keepable = flow.valid
    used_fallback = False
    if forced is not None:
        selected, reason = forced, f"forced by operator: {forced}"
    elif obj["should_switch_to_hand"]:
        if hand_valid:
            selected, reason = "hand", obj["reason"]
        else:
            selected = "object" if keepable else "none"
            reason, used_fallback = f"{obj['reason']}; hand flow unavailable", True
    elif not obj["valid"]:
        if hand_valid:
            selected, reason = "hand", obj["reason"]
        elif keepable:
            selected, reason = "object", f"{obj['reason']}; hand flow unavailable, object flow kept"
        else:
            selected, reason = "none", obj["reason"]
        used_fallback = True
    else:
        selected, reason = "object", obj["reason"]
    return {
        "selected_flow": selected,
        "selected_is_hand": selected == "hand",
        "selected_is_object": selected == "object",
        "switch_to_hand": obj["should_switch_to_hand"],
        "reason": reason,
        "used_fallback": used_fallback,
        "object_flow": obj,
        "hand_flow": hand_flow,
    }
