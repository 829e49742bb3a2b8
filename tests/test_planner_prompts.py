"""Planner prompts, reply post-processing, the VLM and offline planners, and the contact star."""

from __future__ import annotations

import copy
import json
import re
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from novaplan_core.backends import schemas
from novaplan_core.backends.openai_vlm import OpenAICompatibleVLM
from novaplan_core.config import NovaPlanConfig, PlannerConfig
from novaplan_core.errors import BackendPayloadError, ConfigError, NovaPlanError, PlanningError
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.planning import prompts
from novaplan_core.planning.annotate import STAR_RED, draw_contact_star
from novaplan_core.planning.planner import OfflinePlanner, Planner, RankCandidate, StepTarget, VLMPlanner
from novaplan_core.planning.postprocess import (
    UNRANKED_SCORE,
    ConstraintContext,
    Ordering,
    clean_action,
    exactly_n,
    extract_json,
    parse_reply,
    postprocess_proposals,
    postprocess_rankings,
    postprocess_recovery,
    postprocess_task_structure,
    postprocess_verification,
)
from novaplan_core.sim.scene import BLOCK_SIZE, CameraIntrinsics
from novaplan_core.sim.tasks.block_stacking import BlockStacking
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Observation, Proposal
from tests.helpers import stacking_proposal

PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

EXAMPLES: dict[str, dict] = {
    "task_structure": {
        "visual_analysis": {"relevant_objects_detected": ["peg", "bar"], "completed_subtasks": [],
                            "pending_subtasks": ["insert the peg", "lay the bar"]},
        "subtasks": [{"index": 0, "description": "insert the peg", "target_object": "base"},
                     {"index": 1, "description": "lay the bar over the peg", "target_object": "base"}],
        "ordering_dependencies": ["the peg before the bar: the bar covers the hole"], "is_coupled": True,
        "plan_in_advance_allowed": True, "horizon": 9, "coupling_reason": "the bar closes the hole",
        "reasoning": "two coupled insertions",
    },
    "action_proposals": {
        "phase": "approaching", "dependency_analysis": "ORDER: peg before bar because the bar covers the hole",
        "valid_objects": ["peg"],
        "proposals": [
            {"action": "The robot grasps the peg and inserts it into the hole.", "track_object": "the peg",
             "reasoning": "the hole is open"},
            {"action": "Lay the bar across the base.", "track_object": "bar", "reasoning": "easy"},
            {"action": "Pinch the peg from the side and insert it.", "track_object": "peg", "reasoning": "safer"},
        ],
    },
    "rollout_ranking": {"rankings": [
        {"candidate_id": 2, "success": True, "score": 0.8, "reason": "seated"},
        {"candidate_id": 0, "success": False, "score": 0.1, "reason": "the peg melts"},
    ]},
    "state_verification": {"success": False, "reason": "the peg rests on the rim, not in the hole"},
    "recovery": {
        "recovery_mode": "non_prehensile", "recovery_action": "The robot pushes the peg into the hole.",
        "mode_justification": {"discrepancy_summary": "the peg leans on the rim", "why_this_mode": "a nudge seats it"},
        "annotation": {"enabled": True, "object_name": "peg",
                       "contact_point_definition": "left face of the peg, low. PIXEL: [20, 30]",
                       "edit_spec": {"marker": "solid_red_star", "anchor": "center_of_star_is_contact_point",
                                     "placement": "left face"},
                       "annotated_image_png_base64": None},
        "prompt_P": {"enabled": True, "title": "nudge",
                     "text": "GLOBAL: one shot.\nCONTACT FINGER: middle\nACTION: one push to the right."},
    },
}
GRASP_RECOVERY = {
    "recovery_mode": "grasp", "recovery_action": "Grasp the peg and insert it again.",
    "mode_justification": {"discrepancy_summary": "the peg fell out", "why_this_mode": "it lies flat"},
    "annotation": {"enabled": False, "object_name": None, "contact_point_definition": None, "edit_spec": None,
                   "annotated_image_png_base64": None},
    "prompt_P": {"enabled": False, "title": None, "text": None},
}
IMAGE_SIZE = (64, 48)


def _postprocess(name: str, reply: Any) -> Any:
    """The post-processing function of each schema, with fixed arguments."""
    if name == "task_structure":
        return postprocess_task_structure(reply, min_horizon=1, max_horizon=6)
    if name == "action_proposals":
        return postprocess_proposals(reply, 2)
    if name == "rollout_ranking":
        return postprocess_rankings(reply, [0, 1, 2])
    if name == "state_verification":
        return postprocess_verification(reply)
    return postprocess_recovery(reply, IMAGE_SIZE)


def _required_paths(value: Any, schema: dict, path: tuple = ()) -> list[tuple]:
    """Every path to a required key in ``value`` (walking the schema alongside)."""
    out: list[tuple] = []
    if isinstance(value, dict) and "properties" in schema:
        for key in schema.get("required", []):
            if key in value:
                out.append(path + (key,))
                out += _required_paths(value[key], schema["properties"][key], path + (key,))
    elif isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            out += _required_paths(item, schema["items"], path + (i,))
    return out


def _json_path(path: tuple) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)


def _leaf_paths(value: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(value, dict):
        return [path] + [q for k, v in value.items() for q in _leaf_paths(v, path + (k,))]
    if isinstance(value, list):
        return [path] + [q for i, v in enumerate(value) for q in _leaf_paths(v, path + (i,))]
    return [path]


def _set(obj: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    target = obj
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return obj


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 10**6) | st.floats(allow_nan=True) | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3),
    max_leaves=8,
)


# ---- JSON extraction and validation -------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_examples_are_valid_and_post_process(name):
    _postprocess(name, copy.deepcopy(EXAMPLES[name]))


WRAPPERS = [
    lambda s: s,
    lambda s: f"```json\n{s}\n```",
    lambda s: f"Here is my answer:\n```\n{s}\n```\nLet me know if you need more.",
    lambda s: f"<think>The user wants {{JSON}}; fine.</think>\n{s}",
    lambda s: f"Sure! {s} Hope this helps.",
]


@PROPERTY
@given(name=st.sampled_from(sorted(EXAMPLES)), wrap=st.sampled_from(WRAPPERS), indent=st.sampled_from([None, 2]))
def test_good_replies_survive_any_wrapping(name, wrap, indent):
    reply = EXAMPLES[name]
    text = wrap(json.dumps(reply, indent=indent))
    assert extract_json(text) == reply
    assert parse_reply(text, name) == reply


@PROPERTY
@given(name=st.sampled_from(sorted(EXAMPLES)), data=st.data())
def test_partial_replies_name_the_missing_field(name, data):
    reply = copy.deepcopy(EXAMPLES[name])
    path = data.draw(st.sampled_from(_required_paths(reply, schemas.SCHEMAS[name])))
    target = reply
    for key in path[:-1]:
        target = target[key]
    del target[path[-1]]
    with pytest.raises(BackendPayloadError) as err:
        _postprocess(name, reply)
    assert f"{_json_path(path)}: required key is missing" in str(err.value), str(err.value)


def _schema_at(schema: dict, path: tuple) -> dict:
    """The part of ``schema`` that governs the value at ``path`` ({} where the schema says nothing)."""
    for key in path:
        if isinstance(key, int):
            schema = schema.get("items", {})
        else:
            schema = schema.get("properties", {}).get(key, {})
    return schema


def _conforms(value: Any, schema: dict) -> bool:
    try:
        schemas.validate_against(value, schema)
    except BackendPayloadError:
        return False
    return True


@PROPERTY
@given(name=st.sampled_from(sorted(EXAMPLES)), data=st.data(), value=JSON_VALUES)
def test_malformed_fields_raise_typed_errors_only(name, data, value):
    reply = copy.deepcopy(EXAMPLES[name])
    path = data.draw(st.sampled_from(_leaf_paths(reply)))
    reply = _set(reply, path, value)
    if not _conforms(value, _schema_at(schemas.SCHEMAS[name], path)):
        # a value the schema forbids at that place is refused, and the refusal names the place
        with pytest.raises(BackendPayloadError) as err:
            _postprocess(name, reply)
        assert f"{_json_path(path)}" in str(err.value), (path, value, str(err.value))
        return
    try:  # a value the schema allows: a result, or a typed refusal that says what is wrong
        _postprocess(name, reply)
    except NovaPlanError as exc:
        assert str(exc).strip(), (path, value)


@PROPERTY
@given(text=st.text(max_size=200))
def test_arbitrary_text_gives_an_object_or_a_payload_error(text):
    try:
        obj = extract_json(text)
    except BackendPayloadError as exc:
        assert str(exc).strip()
        return
    assert isinstance(obj, dict)
    assert "{" in text and "}" in text  # an object can only come from braces in the text
    for name in EXAMPLES:
        if _conforms(obj, schemas.SCHEMAS[name]):
            continue  # (practically never: random text is not a whole reply)
        with pytest.raises(BackendPayloadError, match="does not match schema"):
            _postprocess(name, obj)


@pytest.mark.parametrize(("name", "path", "value"), [
    ("rollout_ranking", ("rankings", 0, "score"), "high"),
    ("state_verification", ("success",), "yes"),
    ("action_proposals", ("proposals", 1, "action"), 7),
    ("recovery", ("recovery_mode",), "teleport"),
])
def test_a_forbidden_value_is_refused_naming_its_place(name, path, value):
    reply = _set(copy.deepcopy(EXAMPLES[name]), path, value)
    with pytest.raises(BackendPayloadError, match=re.escape(_json_path(path))):
        _postprocess(name, reply)


def test_extraction_errors_say_what_was_wrong():
    with pytest.raises(BackendPayloadError, match="empty"):
        extract_json("   ")
    with pytest.raises(BackendPayloadError, match="JSON list; expected one JSON object"):
        extract_json('[{"success": true, "reason": "x"}]')
    with pytest.raises(BackendPayloadError, match="no JSON object found"):
        extract_json("I think the block is on the table {not json}")
    # the first decodable object wins over prose braces before it
    assert extract_json('Scores {see below}: {"success": true, "reason": "ok"}') == {"success": True, "reason": "ok"}


# ---- proposal clean-up ----------------------------------------------------------------------------------

VERB_FORMS = {"grasp": "grasps", "push": "pushes", "carry": "carries", "reach": "reaches", "slide": "slides",
              "insert": "inserts", "open": "opens", "lift": "lifts", "place": "places"}
OBJECTS = ("blue block", "red cup", "drawer handle", "green lid")
TAILS = (("", ""), (" and {lift} it", " and lift it"), (", then {place} it on the tray", ", then place it on the tray"))
SUBJECTS = {"": False, "The robot ": True, "The robot arm ": True, "The robot should ": False, "Robot: ": False,
            "A human hand ": True, "Use the gripper to ": False, "The robot's right hand ": True}


@st.composite
def raw_actions(draw) -> tuple[str, str, str]:
    """(raw model action, the expected clean action, tracked object)."""
    verb = draw(st.sampled_from(sorted(VERB_FORMS)))
    obj = draw(st.sampled_from(OBJECTS))
    tail_tpl, tail_clean = draw(st.sampled_from(TAILS))
    subject = draw(st.sampled_from(sorted(SUBJECTS)))
    third = SUBJECTS[subject]
    v = VERB_FORMS[verb] if third else verb
    tail = tail_tpl.format(lift="lifts" if third else "lift", place="places" if third else "place")
    raw = f"{subject}{v if subject else v.capitalize()} the {obj}{tail}" + draw(st.sampled_from(["", "."]))
    return raw, f"{verb.capitalize()} the {obj}{tail_clean}.", obj


@PROPERTY
@given(actions=st.lists(raw_actions(), min_size=1, max_size=7), n=st.integers(1, 5),
       wrap=st.sampled_from(WRAPPERS))
def test_proposals_are_cleaned_and_exactly_n(actions, n, wrap):
    reply = {"phase": "approaching", "dependency_analysis": "no ordering", "valid_objects": list(OBJECTS),
             "proposals": [{"action": raw, "track_object": f"the {obj}", "reasoning": "valid now"}
                           for raw, _, obj in actions]}
    ps = postprocess_proposals(extract_json(wrap(json.dumps(reply))), n)
    expected: list[tuple[str, str]] = []
    for _, clean, obj in actions:
        if (clean.lower(), obj) not in {(a.lower(), o) for a, o in expected}:
            expected.append((clean, obj))
    assert len(ps.proposals) == n
    for i, p in enumerate(ps.proposals):
        assert (p.action, p.track_object) == expected[i % len(expected)]
        assert not re.search(r"robot|gripper", p.action, re.IGNORECASE)
        assert p.action.split()[0].lower() in VERB_FORMS
    assert ps.constraint.orderings == ()


@pytest.mark.parametrize(("raw", "clean"), [
    ("The robot reaches to the blue block and grasps it.", "Reach to the blue block and grasp it."),
    ("Use the gripper to pick up the cup", "Pick up the cup."),
    ("The robot arm should move to the drawer, grasps the handle, then pulls it open",
     "Move to the drawer, grasp the handle, then pull it open."),
    ("Grasp the block from the top/side.", "Grasp the block from the top."),
    ("Lift the tray with both hands", "Lift the tray with the right hand."),
    ("Close the gripper around the handle and lift", "Close the hand around the handle and lift."),
    ("Take the mug with the left hand.", "Take the mug with the right hand."),
    ("1. With the robotic arm, grab the lid.", "Grab the lid."),
    ("A human hand picks up the blue block and places it on the red block.",
     "Pick up the blue block and place it on the red block."),
    (schemas.FINISH_ACTION, schemas.FINISH_ACTION),
])
def test_clean_action_examples(raw, clean):
    assert clean_action(raw) == (clean, "")


@pytest.mark.parametrize(("raw", "why"), [
    ("Hold the box with the left hand and open it with the right hand.", "two hands"),
    ("Steady the base with one hand and insert the peg with the other hand.", "two hands"),
    ("Bimanually lift the tray.", "two hands"),
    ("The robot", "no action left"),
])
def test_unusable_actions_are_explained(raw, why):
    action, reason = clean_action(raw)
    assert action is None and why in reason


def test_zero_usable_proposals_raise_naming_each_drop():
    reply = copy.deepcopy(EXAMPLES["action_proposals"])
    reply["proposals"] = [
        {"action": "Hold the lid with the other hand.", "track_object": "lid", "reasoning": "x"},
        {"action": "Grasp the peg.", "track_object": "the gripper", "reasoning": "x"},
    ]
    with pytest.raises(BackendPayloadError) as err:
        postprocess_proposals(reply, 2)
    assert "proposal 0: needs two hands" in str(err.value) and "proposal 1: track_object" in str(err.value)
    with pytest.raises(ConfigError, match="int >= 1"):
        postprocess_proposals(EXAMPLES["action_proposals"], 0)
    with pytest.raises(PlanningError):
        exactly_n([], 2)


def test_finish_only_when_unanimous():
    reply = copy.deepcopy(EXAMPLES["action_proposals"])
    reply["dependency_analysis"] = "nothing pending"
    reply["proposals"] = [{"action": schemas.FINISH_ACTION, "track_object": "none", "reasoning": "done"},
                          {"action": "Nudge the peg down.", "track_object": "peg", "reasoning": "not flush"}]
    ps = postprocess_proposals(reply, 2)
    assert not ps.finished and [p.action for p in ps.proposals] == ["Nudge the peg down."] * 2
    reply["proposals"] = reply["proposals"][:1]
    ps = postprocess_proposals(reply, 3)
    assert ps.finished and len(ps.proposals) == 3


def test_ordering_rule_filters_and_persists():
    reply = copy.deepcopy(EXAMPLES["action_proposals"])
    ps = postprocess_proposals(reply, 2)
    # the reply learned "peg before bar": its own bar proposal goes, both proposals act on the peg
    assert [p.track_object for p in ps.proposals] == ["peg", "peg"]
    assert ps.constraint.orderings == (Ordering("peg", "bar", "the bar covers the hole"),)
    assert any("must come first" in note for note in ps.notes)
    # the next reply forgets the rule; the carried context still enforces it ...
    forgetful = copy.deepcopy(reply)
    forgetful["dependency_analysis"] = "anything goes"
    again = postprocess_proposals(forgetful, 2, carried=ps.constraint)
    assert {p.track_object for p in again.proposals} == {"peg"}
    # ... until the peg is done; then the bar may go
    after = postprocess_proposals(forgetful, 2, history=[again.proposals[0]], carried=again.constraint)
    assert "bar" in {p.track_object for p in after.proposals}
    # a context that only forbids every proposal is an unusable reply
    blocked = ConstraintContext((Ordering("lid", "peg"), Ordering("lid", "bar")))
    with pytest.raises(BackendPayloadError, match="lid must come first"):
        postprocess_proposals(forgetful, 2, carried=blocked)
    with pytest.raises(PlanningError, match="contradict"):
        ConstraintContext((Ordering("a", "b"), Ordering("b", "a"))).required_first(())


def test_constraint_context_text_round_trip():
    ctx = ConstraintContext((Ordering("blue block", "green block", "blue goes lower"),), "the tower grows upward")
    again = ConstraintContext.from_text(ctx.to_text())
    assert again.orderings == ctx.orderings
    assert "the tower grows upward" in ctx.to_text() and ConstraintContext().to_text() == "none"


# ---- rankings, verification, recovery -------------------------------------------------------------------

@PROPERTY
@given(ids=st.lists(st.integers(0, 30), min_size=1, max_size=10, unique=True), data=st.data())
def test_rankings_cover_every_candidate(ids, data):
    ranked = data.draw(st.lists(st.sampled_from(ids), unique=True, min_size=1, max_size=len(ids)))
    scores = {cid: data.draw(st.one_of(st.floats(0.3, 1.0), st.floats(0.0, 0.2))) for cid in ranked}
    reply = {"rankings": [{"candidate_id": cid, "success": scores[cid] >= 0.3, "score": scores[cid],
                           "reason": f"r{cid}"} for cid in ranked]}
    out = postprocess_rankings(reply, ids)
    assert [s.rollout_id for s in out] == ids
    for s in out:
        if s.rollout_id in scores:
            assert s.score == scores[s.rollout_id] and s.success == (s.score >= 0.3) and s.reason == f"r{s.rollout_id}"
        else:
            assert s.score == UNRANKED_SCORE and not s.success


def test_ranking_of_an_unknown_candidate_is_rejected():
    with pytest.raises(BackendPayloadError, match=r"\$\.rankings\[0\]\.candidate_id: 2 is not a candidate"):
        postprocess_rankings(EXAMPLES["rollout_ranking"], [0, 1])
    with pytest.raises(ConfigError, match="distinct"):
        postprocess_rankings(EXAMPLES["rollout_ranking"], [0, 0])


def test_recovery_reads_pixel_and_finger():
    plan = postprocess_recovery(EXAMPLES["recovery"], IMAGE_SIZE)
    assert plan.mode == "non_prehensile" and plan.contact_px == (20.0, 30.0) and plan.finger == "middle"
    assert plan.action == "Push the peg into the hole."
    assert plan.video_prompt is not None and plan.video_prompt.splitlines()[-1] == "CONTACT FINGER: middle"
    grasp = postprocess_recovery(GRASP_RECOVERY, IMAGE_SIZE)
    assert grasp.mode == "grasp" and grasp.contact_px is None and grasp.video_prompt is None
    outside = copy.deepcopy(EXAMPLES["recovery"])
    outside["annotation"]["contact_point_definition"] = "far right. PIXEL: [64, 10]"
    with pytest.raises(BackendPayloadError, match=r"PIXEL \[64, 10\] lies outside the 64x48 image"):
        postprocess_recovery(outside, IMAGE_SIZE)
    disabled = copy.deepcopy(EXAMPLES["recovery"])
    disabled["prompt_P"]["enabled"] = False
    with pytest.raises(BackendPayloadError, match="needs both enabled"):
        postprocess_recovery(disabled, IMAGE_SIZE)


def test_task_structure_horizon_and_mode():
    ts = postprocess_task_structure(EXAMPLES["task_structure"], min_horizon=1, max_horizon=6)
    assert ts.horizon == 6 and ts.mode == "strategic" and ts.planning_horizon == 6
    hidden = {**EXAMPLES["task_structure"], "plan_in_advance_allowed": False}
    assert postprocess_task_structure(hidden, min_horizon=1, max_horizon=6).planning_horizon == 1
    done = {**EXAMPLES["task_structure"], "horizon": 0}
    assert postprocess_task_structure(done, min_horizon=2, max_horizon=6).mode == "done"
    with pytest.raises(ConfigError, match="1 <= min <= max"):
        postprocess_task_structure(EXAMPLES["task_structure"], min_horizon=3, max_horizon=2)


# ---- prompts --------------------------------------------------------------------------------------------

@PROPERTY
@given(remaining=st.integers(1, 60), n=st.integers(1, 9))
def test_proposal_prompt_urgency_and_count(remaining, n):
    text = prompts.action_proposal_prompt("Stack the blocks.", n, [], None, remaining)
    urgent = remaining <= prompts.URGENT_REMAINING_STEPS
    assert (prompts.URGENT_NOTE in text) == urgent and (prompts.PRECISE_NOTE in text) == (not urgent)
    counts = re.findall(r"EXACTLY (\d+)", text)
    assert len(counts) >= 2 and set(counts) == {str(n)}
    assert f"ALL {n} proposals" in text and f"STEPS LEFT IN THE PLAN: {remaining}." in text


def test_urgency_switches_at_two():
    assert prompts.urgency_note(2) == prompts.URGENT_NOTE != prompts.urgency_note(3) == prompts.PRECISE_NOTE
    with pytest.raises(ConfigError, match="remaining_horizon must be an int >= 1"):
        prompts.urgency_note(0)


def test_proposal_prompt_carries_history_and_constraints():
    history = [Proposal("Grasp the peg and insert it.", "peg")]
    ctx = ConstraintContext((Ordering("peg", "bar", "the bar covers the hole"),), "the bar is heavy")
    text = prompts.action_proposal_prompt("Assemble the kit.", 2, history, ctx, 3)
    assert "1. Grasp the peg and insert it. [object: peg]" in text
    assert "ORDER: peg before bar because the bar covers the hole" in text and "the bar is heavy" in text
    assert schemas.FINISH_ACTION in text and "GOAL: Assemble the kit." in text
    with pytest.raises(ConfigError, match="n must be an int >= 1"):
        prompts.action_proposal_prompt("Assemble the kit.", 0, [], None, 1)
    with pytest.raises(ConfigError, match="goal must be a non-empty string"):
        prompts.action_proposal_prompt("  ", 2, [], None, 1)


def test_ranking_prompt_labels_every_candidate():
    cands = [(0, "Insert the peg."), (1, "Lay the bar."), (2, "Insert the peg from the side."), (3, "Lay the bar.")]
    text = prompts.rollout_ranking_prompt("Assemble the kit.", cands)
    assert "Score 4 imagined rollouts" in text and "a grid of 4 tiles" in text
    for cid, action in cands:
        assert f'ID {cid}: "{action}"' in text
    assert "cyan" in text and '"ID: k"' in text
    with pytest.raises(ConfigError, match="distinct"):
        prompts.rollout_ranking_prompt("g", [(0, "a"), (0, "b")])
    with pytest.raises(ConfigError, match="at least one candidate"):
        prompts.rollout_ranking_prompt("g", [])


def test_verification_and_recovery_prompts():
    v = prompts.state_verification_prompt("Insert the peg.", "Assemble the kit.")
    assert all(f"IMAGE {i}" in v for i in (1, 2, 3)) and "STEP: Insert the peg." in v
    r = prompts.recovery_prompt("Assemble the kit.", "Insert the peg.", (640, 480))
    assert "640 x 480" in r and 'PIXEL: [x, y]' in r and "CONTACT FINGER: <thumb|index|middle|ring|pinky>" in r
    with pytest.raises(ConfigError, match="image width"):
        prompts.recovery_prompt("g", "a", (0, 480))


@pytest.mark.parametrize("finger", schemas.CONTACT_FINGERS)
def test_push_video_prompt_ends_with_the_finger(finger):
    spec = prompts.PushSpec("blue block", "the camera-left face of the blue block", "toward camera-right",
                            "the blue block sits on the red block", finger=finger, still_objects=("red block",))
    text = prompts.push_video_prompt(spec)
    assert text.splitlines()[-1] == f"CONTACT FINGER: {finger}"
    sections = re.findall(r"^([A-Z][A-Z ]+):", text, re.MULTILINE)
    assert sections == ["GLOBAL", "SCENE", "FRAMING", "CONTACT TARGET", "SPATIAL LIMITS", "HAND", "APPROACH",
                        "CONTACT RULE", "ACTION", "END", "CONTACT FINGER"]
    assert "red star" in text and "Exactly one push" in text and "the red block must stay" in text.lower()
    reply = copy.deepcopy(EXAMPLES["recovery"])
    reply["prompt_P"]["text"] = text
    schemas.validate(reply, "recovery")  # the contract's finger-line rule accepts it


def test_push_video_prompt_rejects_unknown_finger_and_side():
    spec = prompts.PushSpec("cup", "the handle", "left", "upright", finger="elbow")
    with pytest.raises(ConfigError, match=r"finger 'elbow' is not a contact finger; allowed: \['thumb'"):
        prompts.push_video_prompt(spec)
    with pytest.raises(ConfigError, match="entry_side 'above'"):
        prompts.push_video_prompt(prompts.PushSpec("cup", "the handle", "left", "upright", entry_side="above"))


# ---- the contact star -----------------------------------------------------------------------------------

@PROPERTY
@given(size=st.integers(5, 31), fu=st.floats(0, 1), fv=st.floats(0, 1))
def test_star_is_pure_red_and_centred(size, fu, fv):
    h, w = 120, 160
    image = np.full((h, w, 3), (90, 140, 60), np.uint8)
    margin = size / 2 + 1
    u, v = margin + fu * (w - 1 - 2 * margin), margin + fv * (h - 1 - 2 * margin)
    out = draw_contact_star(image, (u, v), size_px=size)
    changed = (out != image).any(axis=2)
    vs, us = np.nonzero(changed)
    assert abs(us.mean() - u) <= 1.0 and abs(vs.mean() - v) <= 1.0
    assert (out[changed] == STAR_RED).all()
    assert changed[int(round(v)), int(round(u))]
    assert us.max() - us.min() <= size and vs.max() - vs.min() <= size
    assert (image == (90, 140, 60)).all()  # the input is untouched


def test_star_rejects_bad_input():
    image = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(ConfigError, match=r"contact pixel \(64, 10\) lies outside the 64x48 image"):
        draw_contact_star(image, (64, 10))
    with pytest.raises(ConfigError, match="size_px"):
        draw_contact_star(image, (10, 10), size_px=2)
    with pytest.raises(ConfigError, match="uint8"):
        draw_contact_star(image.astype(np.float32), (10, 10))


# ---- VLMPlanner against the fake OpenAI-compatible server -----------------------------------------------

def _obs(seed: int = 0, w: int = 64, h: int = 48) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(rgb=rng.integers(0, 256, (h, w, 3), dtype=np.uint8), depth=np.zeros((h, w), np.float32),
                       intrinsics=CameraIntrinsics(50.0, 50.0, w / 2, h / 2, w, h), T_world_cam=np.eye(4),
                       q=np.zeros(7), gripper=0.0)


@pytest.fixture()
def vlm_planner(openai_fake_server):
    openai_fake_server.reset()
    vlm = OpenAICompatibleVLM(base_url=openai_fake_server.url, model="fake-vlm", api_key="test", timeout_s=5)
    return openai_fake_server, VLMPlanner(vlm, "Insert the peg, then lay the bar over it.", PlannerConfig())


def _user(req: dict) -> tuple[str, list[np.ndarray]]:
    parts = req["messages"][1]["content"]
    return parts[0]["text"], req["_images"]


def test_vlm_planner_structure_and_propose(vlm_planner):
    fake, planner = vlm_planner
    assert isinstance(planner, Planner)
    obs = _obs()
    fake.chat_script = [EXAMPLES["task_structure"], EXAMPLES["action_proposals"]]
    ts = planner.structure(obs)
    assert ts.mode == "strategic" and ts.horizon == PlannerConfig().max_horizon
    ps = planner.propose(obs, 2, [], None, 2)
    assert [p.track_object for p in ps.proposals] == ["peg", "peg"]
    assert ps.proposals[0].action == "Grasp the peg and insert it into the hole."
    structure_req, propose_req = fake.chat_requests
    text, images = _user(propose_req)
    assert "EXACTLY 2" in text and prompts.URGENT_NOTE in text
    assert len(images) == 1 and np.array_equal(images[0], obs.rgb)
    assert propose_req["messages"][0]["content"] == prompts.PLANNER_SYSTEM
    assert "STEPS TAKEN SO FAR" in _user(structure_req)[0]


def test_vlm_planner_asks_again_when_every_proposal_breaks_the_order(vlm_planner):
    fake, planner = vlm_planner
    only_bar = copy.deepcopy(EXAMPLES["action_proposals"])
    only_bar["dependency_analysis"] = "fine"
    only_bar["proposals"] = [{"action": "Lay the bar across the base.", "track_object": "bar", "reasoning": "x"}]
    fake.chat_script = [only_bar, EXAMPLES["action_proposals"]]
    carried = ConstraintContext((Ordering("peg", "bar"),))
    ps = planner.propose(_obs(), 3, [], carried, 4)
    assert {p.track_object for p in ps.proposals} == {"peg"} and len(ps.proposals) == 3
    first, second = (_user(r)[0] for r in fake.chat_requests)
    assert "ORDER: peg before bar" in first and prompts.PRECISE_NOTE in first
    assert "COULD NOT BE USED" in second and "peg must come first" in second
    fake.chat_script = [only_bar, only_bar]
    with pytest.raises(BackendPayloadError, match="none of the 1 proposals is usable"):
        planner.propose(_obs(), 2, [], carried, 4)


def test_vlm_planner_rank_verify_recover(vlm_planner):
    fake, planner = vlm_planner
    grid = _obs(1, 96, 80).rgb
    cands = [RankCandidate(i, Proposal(a, "peg")) for i, a in enumerate(["Insert the peg.", "Lay the bar.",
                                                                       "Insert the peg gently."])]
    fake.chat_script = [EXAMPLES["rollout_ranking"], EXAMPLES["state_verification"], EXAMPLES["recovery"],
                        GRASP_RECOVERY]
    scores = planner.rank(grid, cands)
    assert [(s.rollout_id, s.score, s.success) for s in scores] == [(0, 0.1, False), (1, UNRANKED_SCORE, False),
                                                                    (2, 0.8, True)]
    start, current, target = _obs(2), _obs(3), StepTarget(_obs(4).rgb)
    verdict = planner.verify(start, current, target, cands[0].proposal)
    assert not verdict.success and "rim" in verdict.reason
    plan = planner.recovery_mode(current, target, cands[0].proposal)
    assert plan.mode == "non_prehensile" and plan.finger == "middle" and plan.contact_px == (20.0, 30.0)
    assert tuple(plan.annotated[30, 20]) == STAR_RED and not np.array_equal(plan.annotated, current.rgb)
    regrasp = planner.recovery_mode(current, target, cands[0].proposal)
    assert regrasp.mode == "grasp" and regrasp.annotated is None
    rank_req, verify_req, recover_req, _ = fake.chat_requests
    rank_text, rank_images = _user(rank_req)
    assert 'ID 1: "Lay the bar."' in rank_text and np.array_equal(rank_images[0], grid)
    _, verify_images = _user(verify_req)
    assert [im.tobytes() for im in verify_images] == [start.rgb.tobytes(), current.rgb.tobytes(),
                                                      target.frame.tobytes()]
    recover_text, recover_images = _user(recover_req)
    assert "64 x 48 pixels" in recover_text and len(recover_images) == 2


# ---- OfflinePlanner on the simulated scene --------------------------------------------------------------

H = BLOCK_SIZE / 2
LAYOUT = {name: np.array(xyz) for name, xyz in {
    "block_red": [0.5, 0.0, H], "block_blue": [0.45, 0.15, H], "block_green": [0.6, -0.15, H],
    "block_yellow": [0.4, -0.2, H]}.items()}
GOAL = BlockStacking(0).goal


@pytest.fixture(scope="module")
def scene():
    """A world with the four blocks apart, its observation, and a clean rollout of 'blue onto red' from it."""
    world = SimWorld(0)
    world.reset(0, layout=LAYOUT)
    obs = world.observe()
    proposal = stacking_proposal("blue", "red")
    rollout = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), proposal, seed=3)
    analysis = analyze_rollout(rollout, obs, NovaPlanConfig())
    return world, obs, proposal, rollout, analysis


def _observe(world: SimWorld, **blocks: list[float]) -> Observation:
    world.reset(0, layout={**LAYOUT, **{f"block_{k}": np.array(v) for k, v in blocks.items()}})
    return world.observe()


def test_offline_recovery_re_grasps_instead_of_pushing_on_a_stack_of_two():
    """The green block rests 2.4 cm off centre on the blue block, which stands on the red one: pushed there,
    its support rocks, so the recovery re-grasps it instead."""
    world = SimWorld(0)
    stack = {"blue": [0.5, 0.0, 3 * H]}
    obs = _observe(world, **stack)
    proposal = stacking_proposal("green", "blue")
    rollout = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), proposal, seed=3)
    target = StepTarget(rollout.frames[-1], analyze_rollout(rollout, obs, NovaPlanConfig()))
    planner = OfflinePlanner(GOAL)
    off = _observe(world, **stack, green=[0.524, 0.0, 5 * H])
    plan = planner.recovery_mode(off, target, proposal)
    assert plan.mode == "grasp" and "stack of two" in plan.why_this_mode, plan.why_this_mode


def test_offline_structure_and_ordered_proposals(scene):
    world, obs, *_ = scene
    planner = OfflinePlanner(GOAL)
    assert isinstance(planner, Planner)
    ts = planner.structure(obs)
    # ordered, but one admissible placement per step: greedy (strategic search has nothing to choose)
    assert ts.mode == "greedy" and ts.horizon == 3 and len(ts.ordering_dependencies) == 2 and not ts.is_coupled
    ps = planner.propose(obs, 2, [], None, 3)
    assert [(p.track_object, p.target_object) for p in ps.proposals] == [("blue block", "red block")] * 2
    assert len({p.action for p in ps.proposals}) == 2  # two ways of doing the one allowed placement
    assert [(o.first, o.then) for o in ps.constraint.orderings] == [("blue block", "green block"),
                                                                    ("green block", "yellow block")]
    assert sum("must come first" in n for n in ps.notes) >= 2  # green and yellow proposals were filtered out
    # blue on red: the next step carries the context and moves to green
    stacked = _observe(world, blue=[0.5, 0.0, 3 * H])
    nxt = planner.propose(stacked, 2, ps.proposals[:1], ps.constraint, 2)
    assert {(p.track_object, p.target_object) for p in nxt.proposals} == {("green block", "blue block")}
    assert planner.structure(stacked).horizon == 2


def test_offline_carried_constraint_overrides_the_goal_order(scene):
    _, obs, *_ = scene
    planner = OfflinePlanner(GOAL)
    with pytest.raises(PlanningError, match="contradict"):
        planner.propose(obs, 2, [], ConstraintContext((Ordering("green block", "blue block"),)), 3)


def test_offline_finish_when_the_tower_stands(scene):
    world, *_ = scene
    tower = _observe(world, blue=[0.5, 0.0, 3 * H], green=[0.5, 0.0, 5 * H], yellow=[0.5, 0.0, 7 * H])
    planner = OfflinePlanner(GOAL)
    ps = planner.propose(tower, 2, [], None, 1)
    assert ps.finished and len(ps.proposals) == 2
    assert planner.structure(tower).mode == "done"


def test_offline_rank_verify_and_recovery(scene):
    world, obs, proposal, rollout, analysis = scene
    planner = OfflinePlanner(GOAL)
    (score,) = planner.rank(obs.rgb, [RankCandidate(5, proposal, rollout, analysis, obs)])
    assert score.rollout_id == 5 and score.success
    target = StepTarget(rollout.frames[-1], analysis)
    fell = _observe(world, blue=[0.5, 0.09, H])
    assert not planner.verify(obs, fell, target, proposal).success
    assert planner.recovery_mode(fell, target, proposal).mode == "grasp"
    near = _observe(world, blue=[0.518, 0.0, 3 * H])  # on the red block, 1.8 cm toward the camera
    plan = planner.recovery_mode(near, target, proposal)
    assert plan.mode == "non_prehensile" and plan.finger == "index" and plan.contact_px is not None
    assert "away from the camera" in plan.action
    u, v = plan.contact_px
    mask = colour_mask(near.rgb, "blue")
    assert mask[int(v), int(u)]  # the contact is on the blue block ...
    vs, us = np.nonzero(mask)
    assert v > vs.mean() + 0.3 * (vs.max() - vs.mean())  # ... on its near (lower) side, opposite the push
    assert tuple(plan.annotated[int(v), int(u)]) == STAR_RED
    assert plan.video_prompt is not None and plan.video_prompt.splitlines()[-1] == "CONTACT FINGER: index"
    with pytest.raises(ConfigError, match="target.analysis"):
        planner.verify(obs, near, StepTarget(rollout.frames[-1]), proposal)
