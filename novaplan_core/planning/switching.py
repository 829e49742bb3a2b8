"""Object-flow / hand-flow switching, with the reference implementation's record (contract section 6)."""

from __future__ import annotations

from novaplan_core.perception.object_flow import ObjectFlow


def object_flow_evaluation(flow: ObjectFlow, theta_max_deg: float) -> dict:
    """The contract's ``object_flow`` dict: validity, per-step rotations, the switch flag."""
    rot = list(flow.rotation_degrees)
    max_rot = max(rot) if rot else 0.0
    switch = bool(max_rot > theta_max_deg)  # strict, as the reference rule
    if not flow.valid:
        reason = f"object flow invalid: failed steps {list(flow.failed_steps)}"
    elif switch:
        reason = f"max adjacent rotation {max_rot:.1f} deg > {theta_max_deg:.1f} deg"
    else:
        reason = f"max adjacent rotation {max_rot:.1f} deg <= {theta_max_deg:.1f} deg"
    return {
        "valid": flow.valid,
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


def flow_switch_record(flow: ObjectFlow, theta_max_deg: float, hand_flow: dict | None, forced: str | None = None) -> dict:
    """Decide object / hand / none by the reference rule and return the full decision record.

    Args:
        flow: the rollout's object flow.
        theta_max_deg: switching threshold, degrees.
        hand_flow: the ``hand_flow`` record (with a boolean ``valid``) or None when there is none.
        forced: "object" or "hand" to override the rule (recorded as forced).
    """
    obj = object_flow_evaluation(flow, theta_max_deg)
    hand_valid = bool(hand_flow and hand_flow.get("valid"))
    used_fallback = False
    if forced is not None:
        selected, reason = forced, f"forced by operator: {forced}"
    elif obj["should_switch_to_hand"]:
        if hand_valid:
            selected, reason = "hand", obj["reason"]
        else:
            selected = "object" if obj["valid"] else "none"
            reason, used_fallback = f"{obj['reason']}; hand flow unavailable", True
    elif not obj["valid"]:
        selected = "hand" if hand_valid else "none"
        reason, used_fallback = obj["reason"], True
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
