"""The operator's decision points within a step: each request with its data, and how an answer applies.

The loop asks, in order: the proposal (``review_proposal``), the rollout (``choose_rollout``, built
in the loop), the flow (``choose_flow``), the grasp (``choose_grasp``), the motion
(``approve_motion``), the critic's verdict (``confirm_verification``) and, after a failure, the
recovery (``review_recovery``). ``AutoSupervisor`` answers each with its default, which is what the
system does on its own; every override is validated here (``DecisionRequest.check``) before it is
accepted, so a bad override is refused with a message and the loop keeps waiting.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from novaplan_core.backends.schemas import CONTACT_FINGERS
from novaplan_core.errors import BackendPayloadError, ConfigError
from novaplan_core.planning.annotate import draw_contact_star
from novaplan_core.planning.grasp_choice import GraspChoice
from novaplan_core.planning.postprocess import RecoveryPlan, finger_last
from novaplan_core.planning.verification import Verdict
from novaplan_core.supervisor import Decision, DecisionRequest
from novaplan_core.types import Observation, Proposal

PLAN_MODES = ("greedy", "strategic")
"""Planning modes the operator can choose for the next step."""
MAX_PROPOSALS = 8
"""Most proposals an edit may carry."""
MAX_TEXT_CHARS = 2000
"""Longest action text or prompt P an edit may carry, characters."""
MAX_MORE_ROLLOUTS = 16
"""Most candidates one ``more`` adds to the grid."""
GRASPS_SHOWN = 50
"""Top-scoring kept grasp candidates listed in the request's payload (the console draws them all)."""
RECOVERY_MODES = ("grasp", "non_prehensile")


def _text(where: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{where} must be non-empty text, got {value!r}")
    if len(value) > MAX_TEXT_CHARS:
        raise ConfigError(f"{where} has {len(value)} characters; at most {MAX_TEXT_CHARS} are allowed")
    return value.strip()


def _validated(apply: Callable[..., Any], *args: Any) -> None:
    """Run ``apply`` for its validation only (it raises ConfigError on a bad override)."""
    apply(*args)


# -- proposals ----------------------------------------------------------------------------------

def edited_proposals(decision: Decision, current: Sequence[Proposal], mode: str,
                     known_object: Callable[[str], bool]) -> tuple[list[Proposal], str]:
    """The proposals and mode an ``edit`` sets (``current`` and ``mode`` for an approval).

    Raises:
        ConfigError: a malformed list, an empty action, an object the scene does not have, an
            unknown mode.
    """
    if decision.action != "edit":
        return list(current), mode
    data = decision.data
    new_mode = data.get("mode", mode)
    if new_mode not in PLAN_MODES:
        raise ConfigError(f"mode={new_mode!r} is not a planning mode; allowed: {PLAN_MODES}")
    raw = data.get("proposals")
    if raw is None:
        return list(current), new_mode
    if not isinstance(raw, list) or not 1 <= len(raw) <= MAX_PROPOSALS:
        raise ConfigError(f"proposals must be a list of 1..{MAX_PROPOSALS} items, got {raw!r:.200}")
    out = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise ConfigError(f"proposals[{i}] must be an object with action and track_object, got {item!r:.200}")
        action = _text(f"proposals[{i}].action", item.get("action"))
        track = _text(f"proposals[{i}].track_object", item.get("track_object"))
        if not known_object(track):
            raise ConfigError(f"proposals[{i}].track_object={track!r} is not an object in this scene")
        target = item.get("target_object")
        if target is not None:
            target = _text(f"proposals[{i}].target_object", target)
            if not known_object(target):
                raise ConfigError(f"proposals[{i}].target_object={target!r} is not an object in this scene")
        base = current[i] if i < len(current) else None
        out.append(Proposal(action=action, track_object=track, target_object=target,
                            reasoning=f"operator edit{f' of: {base.action}' if base else ''}"))
    return out, new_mode


def proposal_request(step: int, proposals: Sequence[Proposal], mode: str, objects: Sequence[str],
                     known_object: Callable[[str], bool], notes: Sequence[str] = ()) -> DecisionRequest:
    """Approve or edit the planner's proposals (and greedy / strategic) before any rollout is made."""
    return DecisionRequest(
        kind="review_proposal", step=step,
        summary=f"step {step}: next action '{proposals[0].action}' ({mode})",
        default=Decision("approve", note="auto: the planner's proposal"),
        payload={"proposals": [p.record() for p in proposals], "mode": mode, "modes": list(PLAN_MODES),
                 "objects": list(objects), "notes": list(notes)},
        check=lambda d: _validated(edited_proposals, d, proposals, mode, known_object),
    )


# -- flow ---------------------------------------------------------------------------------------

def flow_request(step: int, rollout_id: int, record: dict, *, hand_possible: bool) -> DecisionRequest:
    """Keep or force the object/hand flow switch (the §6 record is the payload)."""
    obj = record.get("object_flow") or {}

    def check(d: Decision) -> None:
        if d.action == "force_object" and not obj.get("valid", False):
            raise ConfigError(f"object flow of rollout {rollout_id} is not valid ({obj.get('reason')}); "
                              "it cannot be forced")
        if d.action == "force_hand" and not hand_possible:
            raise ConfigError("no hand estimator is available for this rollout; hand flow cannot be forced")

    return DecisionRequest(
        kind="choose_flow", step=step,
        summary=f"step {step}: ground rollout {rollout_id} with {record.get('selected_flow')} flow "
                f"({record.get('reason', '')})",
        default=Decision("approve", note="auto: the switching rule"),
        payload={"rollout_id": rollout_id, "selected_flow": record.get("selected_flow"),
                 "reason": record.get("reason"), "theta_max_deg": obj.get("flow_switch_theta_deg"),
                 "max_rotation_deg": obj.get("max_rotation_deg"), "rotation_degrees": obj.get("rotation_degrees"),
                 "object_valid": obj.get("valid"), "hand_possible": hand_possible,
                 "hand_valid": (record.get("hand_flow") or {}).get("valid")},
        check=check,
    )


# -- grasp --------------------------------------------------------------------------------------

def grasp_request(step: int, choice: GraspChoice, check: Callable[[Decision], None]) -> DecisionRequest:
    """Approve the chosen grasp or pick another candidate that passed the filters."""
    sel = choice.selection
    top: list[dict] = []
    if sel is not None:
        order = np.argsort(-sel.scores)
        top = [{"index": int(i), "score": float(sel.scores[i])} for i in order[:GRASPS_SHOWN]
               if sel.removed_by[int(i)] is None]
    return DecisionRequest(
        kind="choose_grasp", step=step,
        summary=f"step {step}: grasp {choice.index if choice.index is not None else '(fallback)'} "
                f"by {choice.method}, score {choice.grasp.confidence:.2f}",
        default=Decision("approve", note=f"auto: {choice.method}"),
        payload={"chosen_index": choice.index, "method": choice.method, "score": choice.grasp.confidence,
                 "width_m": choice.grasp.width_m, "T_world_tcp": choice.grasp.T_world_tcp,
                 "num_candidates": len(choice.candidates) if choice.candidates is not None else 0,
                 "filters": sel.counts if sel is not None else None, "top": top},
        check=check,
    )


def picked_grasp_index(decision: Decision) -> int:
    """``data["grasp_index"]`` of a ``pick``; ConfigError when missing or not an int."""
    k = decision.data.get("grasp_index")
    if isinstance(k, bool) or not isinstance(k, int):
        raise ConfigError(f"pick needs data.grasp_index (an int), got {k!r}")
    return k


# -- verification -------------------------------------------------------------------------------

def verification_request(step: int, verdict: Verdict, action: str) -> DecisionRequest:
    """Confirm the critic's verdict on the executed step, or override it."""
    ok = "success" if verdict.success else "FAILURE"
    return DecisionRequest(
        kind="confirm_verification", step=step,
        summary=f"step {step}: the critic says {ok} - {verdict.reason}",
        default=Decision("confirm", note="auto: the critic's verdict"),
        payload={"success": verdict.success, "reason": verdict.reason, "error_m": verdict.error_m, "action": action},
    )


def verified(verdict: Verdict, decision: Decision) -> Verdict:
    """The verdict after the operator's answer (an override keeps the critic's reason, marked)."""
    if decision.action == "override_success":
        return dataclasses.replace(verdict, success=True, reason=f"operator override (critic: {verdict.reason})")
    if decision.action == "override_failure":
        return dataclasses.replace(verdict, success=False, reason=f"operator override (critic: {verdict.reason})")
    return verdict


# -- recovery -----------------------------------------------------------------------------------

def edited_recovery(decision: Decision, plan: RecoveryPlan, obs: Observation) -> RecoveryPlan:
    """The recovery plan an ``edit`` sets: mode, contact pixel (the star is drawn again), finger, prompt P.

    Raises:
        ConfigError: an unknown mode or finger, a pixel outside the image, a push without a contact
            pixel or prompt, a prompt without its ``CONTACT FINGER`` line.
    """
    if decision.action != "edit":
        return plan
    data = decision.data
    mode = data.get("mode", plan.mode)
    if mode not in RECOVERY_MODES:
        raise ConfigError(f"mode={mode!r} is not a recovery mode; allowed: {RECOVERY_MODES}")
    if mode == "grasp":
        return dataclasses.replace(plan, mode="grasp", annotated=None, why_this_mode="operator: re-grasp")
    contact = data.get("contact_px", plan.contact_px)
    w, h = obs.intrinsics.width, obs.intrinsics.height
    if (not isinstance(contact, list | tuple) or len(contact) != 2
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in contact)):
        raise ConfigError(f"contact_px must be [u, v] pixel numbers, got {contact!r}")
    u, v = float(contact[0]), float(contact[1])
    if not (0 <= u < w and 0 <= v < h):
        raise ConfigError(f"contact_px=[{u:g}, {v:g}] is outside the {w}x{h} image")
    finger = data.get("finger", plan.finger)
    if finger not in CONTACT_FINGERS:
        raise ConfigError(f"finger={finger!r} is not a contact finger; allowed: {CONTACT_FINGERS}")
    prompt = data.get("prompt", plan.video_prompt)
    if prompt is None:
        raise ConfigError("a push needs prompt P: give data.prompt")
    prompt = _text("prompt", prompt)
    try:
        prompt, said = finger_last(prompt)
    except BackendPayloadError:
        prompt, said = f"{prompt}\nCONTACT FINGER: {finger}", finger
    if "finger" in data and said != finger:  # the finger field wins over a stale line in the prompt
        prompt = prompt.rsplit("\n", 1)[0] + f"\nCONTACT FINGER: {finger}"
        said = finger
    location = (plan.contact_definition or "the operator's contact point").split(", PIXEL:")[0]
    return dataclasses.replace(
        plan, mode="non_prehensile", contact_px=(u, v), finger=said, video_prompt=prompt,
        contact_definition=f"{location}, PIXEL: [{int(round(u))}, {int(round(v))}]",
        annotated=draw_contact_star(obs.rgb, (u, v)),
        why_this_mode=plan.why_this_mode if plan.mode == "non_prehensile" else "operator: push instead",
    )


def recovery_request(step: int, attempt: int, plan: RecoveryPlan, obs: Observation,
                     max_attempts: int | None = None) -> DecisionRequest:
    """Approve the recovery the planner chose, or edit it (move the star, change the prompt or mode).

    Past ``max_attempts`` the default is to abort: headless, the episode ends; in the console it
    pauses here until the operator grants another attempt (approve / edit) or stops it.
    """
    exhausted = max_attempts is not None and attempt > max_attempts
    return DecisionRequest(
        kind="review_recovery", step=step,
        summary=(f"step {step}: {max_attempts} recovery attempts used; approve to try attempt {attempt} "
                 f"({plan.mode}), or abort" if exhausted else
                 f"step {step}: recovery attempt {attempt}: {plan.mode} ({plan.why_this_mode})"),
        default=Decision("abort", note=f"auto: {max_attempts} recovery attempts used, the episode stops")
        if exhausted else Decision("approve", note="auto: the planner's recovery"),
        payload={"attempt": attempt, "exhausted": exhausted, "max_attempts": max_attempts, "mode": plan.mode, "modes": list(RECOVERY_MODES), "action": plan.action,
                 "summary": plan.discrepancy_summary, "why": plan.why_this_mode, "object": plan.object_name,
                 "contact_px": list(plan.contact_px) if plan.contact_px is not None else None,
                 "finger": plan.finger, "fingers": list(CONTACT_FINGERS), "prompt": plan.video_prompt,
                 "image_size": [obs.intrinsics.width, obs.intrinsics.height]},
        check=lambda d: _validated(edited_recovery, d, plan, obs),
    )


__all__ = [
    "GRASPS_SHOWN", "MAX_MORE_ROLLOUTS", "MAX_PROPOSALS", "MAX_TEXT_CHARS", "PLAN_MODES", "RECOVERY_MODES",
    "edited_proposals", "edited_recovery", "flow_request", "grasp_request", "picked_grasp_index",
    "proposal_request", "recovery_request", "verification_request", "verified",
]
