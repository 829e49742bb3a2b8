"""JSON schemas of the planner's VLM outputs (contract ``corl2026-v1``) and their validator.

Each schema is a plain JSON-schema dict (draft 2020-12 keywords, subset below) that
can be shown to a model or passed to ``VLM.complete_json``. Rules a JSON schema
cannot state (exactly N entries for the N candidates, the success/score bands,
``is_coupled`` agreeing with the dependency list, the grasp-mode nulls) are
checked by ``validate`` after the structural check and are described in each
schema's ``description`` so a model reading the schema sees them too.

Supported keywords: ``type`` (one or a list), ``properties``, ``required``,
``additionalProperties: false``, ``items``, ``minItems``, ``maxItems``,
``minLength``, ``pattern``, ``minimum``, ``maximum``, ``enum``, ``const``.
Booleans are never integers or numbers here, unlike in Python.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Callable
from typing import Any

from novaplan_core.errors import BackendPayloadError, ConfigError

CONTRACT_VERSION = "corl2026-v1"
FINISH_ACTION = "FINISH: Hold position"
"""The proposal action that means the goal is already reached."""
SUCCESS_MIN_SCORE = 0.3
"""A ranking entry with ``success: true`` needs a score of at least this."""
FAILURE_MAX_SCORE = 0.2
"""A ranking entry with ``success: false`` needs a score of at most this."""
CONTACT_FINGERS = ("thumb", "index", "middle", "ring", "pinky")

_TEXT = {"type": "string", "minLength": 1, "pattern": r"\S"}
_STR = {"type": "string"}
_STR_LIST = {"type": "array", "items": _STR}
_NULL_STR = {"type": ["string", "null"]}
_PIXEL_PATTERN = r"PIXEL:\s*\[\s*-?\d+(\.\d+)?\s*,\s*-?\d+(\.\d+)?\s*\]\s*$"
_FINGER_LINE = re.compile(r"^[ \t]*CONTACT FINGER:[ \t]*(" + "|".join(CONTACT_FINGERS) + r")[ \t]*$", re.MULTILINE)


def _obj(props: dict, *, closed: bool = False, **extra: Any) -> dict:
    schema = {"type": "object", "properties": props, "required": list(props), **extra}
    if closed:
        schema["additionalProperties"] = False
    return schema


def _top(name: str, title: str, description: str, props: dict, *, closed: bool = False) -> dict:
    return _obj(props, closed=closed, **{
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"novaplan:{CONTRACT_VERSION}:{name}", "title": title, "description": description,
    })


SCHEMAS: dict[str, dict] = {
    "task_structure": _top(
        "task_structure", "Task structure and planning horizon",
        "How the task splits into subtasks and how many steps to plan ahead. is_coupled is true exactly "
        "when ordering_dependencies is non-empty. horizon 0 means the task is already done.",
        {
            "visual_analysis": _obj({
                "relevant_objects_detected": _STR_LIST, "completed_subtasks": _STR_LIST,
                "pending_subtasks": _STR_LIST,
            }),
            "subtasks": {"type": "array", "items": _obj(
                {"index": {"type": "integer"}, "description": _STR, "target_object": _STR})},
            "ordering_dependencies": _STR_LIST,
            "is_coupled": {"type": "boolean"},
            "plan_in_advance_allowed": {"type": "boolean"},
            "horizon": {"type": "integer", "minimum": 0},
            "coupling_reason": _STR,
            "reasoning": _STR,
        }),
    "action_proposals": _top(
        "action_proposals", "Candidate next actions",
        "Exactly the requested number of proposals, each a non-empty action, the object to track and a "
        f"reason. If the goal is already reached, the action is exactly {FINISH_ACTION!r}.",
        {
            "phase": _TEXT, "dependency_analysis": _TEXT, "valid_objects": _STR_LIST,
            "proposals": {"type": "array", "minItems": 1, "items": _obj(
                {"action": _TEXT, "track_object": _TEXT, "reasoning": _TEXT})},
        }),
    "rollout_ranking": _top(
        "rollout_ranking", "Ranking of imagined rollouts",
        "One entry per candidate, candidate_id being its zero-based grid id (each id once). "
        f"success=true needs score >= {SUCCESS_MIN_SCORE}; success=false needs score <= {FAILURE_MAX_SCORE}.",
        {"rankings": {"type": "array", "minItems": 1, "items": _obj({
            "candidate_id": {"type": "integer", "minimum": 0}, "success": {"type": "boolean"},
            "score": {"type": "number", "minimum": 0.0, "maximum": 1.0}, "reason": _STR})}}),
    "state_verification": _top(
        "state_verification", "Did the step succeed",
        "Whether the observed state shows the step succeeded, and why. No other keys.",
        {"success": {"type": "boolean"}, "reason": _STR}, closed=True),
    "recovery": _top(
        "recovery", "Recovery plan after a failed step",
        "grasp mode: annotation disabled with its other fields null, prompt_P disabled with title and text "
        "null. An enabled annotation names the object and a contact_point_definition ending in "
        "'PIXEL: [x, y]'. prompt_P text, when given, has a line 'CONTACT FINGER: <finger>' with finger one "
        f"of {', '.join(CONTACT_FINGERS)}. No other top-level keys.",
        {
            "recovery_mode": {"type": "string", "enum": ["grasp", "non_prehensile"]},
            "recovery_action": _TEXT,
            "mode_justification": _obj({"discrepancy_summary": _STR, "why_this_mode": _STR}),
            "annotation": _obj({
                "enabled": {"type": "boolean"}, "object_name": _NULL_STR,
                "contact_point_definition": {"type": ["string", "null"], "pattern": _PIXEL_PATTERN},
                "edit_spec": _obj({
                    "marker": {"const": "solid_red_star"},
                    "anchor": {"const": "center_of_star_is_contact_point"}, "placement": _STR,
                }) | {"type": ["object", "null"]},
                "annotated_image_png_base64": _NULL_STR,
            }),
            "prompt_P": _obj({"enabled": {"type": "boolean"}, "title": _NULL_STR, "text": _NULL_STR}),
        }, closed=True),
    "legacy_rollout_score": _top(
        "legacy_rollout_score", "Legacy single-rollout score",
        "Confidence in [0, 1] that the rollout reaches the goal and the steps still needed.",
        {"confidence": {"type": "number", "minimum": 0.0, "maximum": 1.0},
         "steps_to_goal": {"type": "integer", "minimum": 0}}),
}
_COUNTED = {"action_proposals": "proposals", "rollout_ranking": "rankings"}
_N_KEY = "x-novaplan-count"


def schema_for(name: str, *, n: int | None = None) -> dict:
    """A copy of schema ``name``; with ``n``, its list of proposals/rankings must have exactly n entries.

    Raises:
        ConfigError: unknown name, or ``n`` given for a schema without a counted list, or n < 1.
    """
    if name not in SCHEMAS:
        raise ConfigError(f"unknown VLM schema {name!r}; known: {sorted(SCHEMAS)}")
    schema = copy.deepcopy(SCHEMAS[name])
    if n is not None:
        if name not in _COUNTED:
            raise ConfigError(f"schema {name!r} has no counted list; n is only for {sorted(_COUNTED)}")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"n must be an int >= 1 for schema {name!r}, got {n!r}")
        schema["properties"][_COUNTED[name]].update(minItems=n, maxItems=n)
        schema[_N_KEY] = n
    return schema


def validate(obj: Any, schema_name: str, *, n: int | None = None) -> dict:
    """Check ``obj`` against schema ``schema_name`` and its cross-field rules; return it unchanged.

    Raises:
        BackendPayloadError: naming the JSON path (``$.rankings[1].score``) and offending value of
            every violation (the first few).
        ConfigError: unknown schema name or bad ``n``.
    """
    return validate_against(obj, schema_for(schema_name, n=n))


def validate_against(obj: Any, schema: dict) -> dict:
    """Like ``validate`` for any schema dict; the contract rules apply when its ``$id`` is one of ours."""
    errors: list[tuple[str, str]] = []
    _check(obj, schema, "$", errors)
    name = _name_of(schema)
    if not errors and name in _RULES:
        _RULES[name](obj, schema.get(_N_KEY), errors)
    if errors:
        label = f"schema {name!r} ({CONTRACT_VERSION})" if name else f"schema {schema.get('title', '(untitled)')!r}"
        shown = "; ".join(f"{p}: {m}" for p, m in errors[:5])
        more = f" (+{len(errors) - 5} more)" if len(errors) > 5 else ""
        raise BackendPayloadError(f"VLM output does not match {label}: {shown}{more}")
    return obj


def is_finish(action: str) -> bool:
    """True when a proposal's action is the contract's 'goal reached' action."""
    return action.strip() == FINISH_ACTION


def _name_of(schema: dict) -> str | None:
    sid = schema.get("$id", "")
    prefix = f"novaplan:{CONTRACT_VERSION}:"
    return sid[len(prefix):] if isinstance(sid, str) and sid.startswith(prefix) else None


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


_TYPE_CHECKS: dict[str, Callable[[Any], bool]] = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v),
}


def _check(value: Any, schema: dict, path: str, errors: list[tuple[str, str]]) -> None:
    types = schema.get("type")
    if types is not None:
        names = [types] if isinstance(types, str) else list(types)
        if not any(_TYPE_CHECKS[t](value) for t in names):
            errors.append((path, f"expected {' or '.join(names)}, got {type(value).__name__} {_show(value)}"))
            return
    if "const" in schema and (value != schema["const"] or type(value) is not type(schema["const"])):
        errors.append((path, f"expected {schema['const']!r}, got {_show(value)}"))
    if "enum" in schema and not any(value == e and type(value) is type(e) for e in schema["enum"]):
        errors.append((path, f"expected one of {schema['enum']}, got {_show(value)}"))
    if isinstance(value, str):
        if len(value) < schema.get("minLength", 0) or ("pattern" in schema and not re.search(schema["pattern"], value)):
            want = "a non-empty string" if schema.get("pattern") == r"\S" else f"a string matching /{schema.get('pattern', '')}/"
            errors.append((path, f"expected {want}, got {_show(value)}"))
    elif isinstance(value, int | float) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            errors.append((path, f"expected >= {schema['minimum']}, got {_show(value)}"))
        if "maximum" in schema and value > schema["maximum"]:
            errors.append((path, f"expected <= {schema['maximum']}, got {_show(value)}"))
    elif isinstance(value, list):
        lo, hi = schema.get("minItems", 0), schema.get("maxItems")
        if len(value) < lo or (hi is not None and len(value) > hi):
            want = f"exactly {lo}" if lo == hi else (f"{lo} to {hi}" if hi is not None else f"at least {lo}")
            errors.append((path, f"expected {want} entries, got {len(value)}"))
        if "items" in schema:
            for i, item in enumerate(value):
                _check(item, schema["items"], f"{path}[{i}]", errors)
    elif isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in value:
                errors.append((f"{path}.{key}", "required key is missing"))
        for key, item in value.items():
            if key in props:
                _check(item, props[key], f"{path}.{key}", errors)
            elif schema.get("additionalProperties") is False:
                errors.append((f"{path}.{key}", f"unexpected key (allowed: {sorted(props)})"))


def _task_rules(obj: dict, n: int | None, errors: list[tuple[str, str]]) -> None:
    deps = bool(obj["ordering_dependencies"])
    if obj["is_coupled"] != deps:
        errors.append(("$.is_coupled", f"must be {str(deps).lower()} because ordering_dependencies is "
                       f"{'non-empty' if deps else 'empty'}, got {str(obj['is_coupled']).lower()}"))


def _proposal_rules(obj: dict, n: int | None, errors: list[tuple[str, str]]) -> None:
    for i, p in enumerate(obj["proposals"]):
        action = p["action"].strip()
        if action.upper().startswith("FINISH") and action != FINISH_ACTION:
            errors.append((f"$.proposals[{i}].action", f"a finished goal is exactly {FINISH_ACTION!r}, got {_show(p['action'])}"))


def _ranking_rules(obj: dict, n: int | None, errors: list[tuple[str, str]]) -> None:
    seen: dict[int, int] = {}
    for i, r in enumerate(obj["rankings"]):
        cid, score, path = r["candidate_id"], r["score"], f"$.rankings[{i}]"
        if cid in seen:
            errors.append((f"{path}.candidate_id", f"candidate {cid} already ranked at $.rankings[{seen[cid]}]"))
        seen.setdefault(cid, i)
        if n is not None and cid >= n:
            errors.append((f"{path}.candidate_id", f"expected a grid id in [0, {n - 1}], got {cid}"))
        if r["success"] and score < SUCCESS_MIN_SCORE:
            errors.append((f"{path}.score", f"success=true needs score >= {SUCCESS_MIN_SCORE}, got {_show(score)}"))
        if not r["success"] and score > FAILURE_MAX_SCORE:
            errors.append((f"{path}.score", f"success=false needs score <= {FAILURE_MAX_SCORE}, got {_show(score)}"))


def _recovery_rules(obj: dict, n: int | None, errors: list[tuple[str, str]]) -> None:
    ann, pp = obj["annotation"], obj["prompt_P"]
    if obj["recovery_mode"] == "grasp":
        if ann["enabled"]:
            errors.append(("$.annotation.enabled", "grasp mode needs false, got true"))
        for key in ("object_name", "contact_point_definition", "edit_spec", "annotated_image_png_base64"):
            if ann[key] is not None:
                errors.append((f"$.annotation.{key}", f"grasp mode needs null, got {_show(ann[key])}"))
        if pp["enabled"]:
            errors.append(("$.prompt_P.enabled", "grasp mode needs false, got true"))
        for key in ("title", "text"):
            if pp[key] is not None:
                errors.append((f"$.prompt_P.{key}", f"grasp mode needs null, got {_show(pp[key])}"))
    elif ann["enabled"]:
        for key in ("object_name", "contact_point_definition"):
            if ann[key] is None:
                errors.append((f"$.annotation.{key}", "an enabled annotation needs a string, got None"))
    if pp["enabled"] and pp["text"] is None:
        errors.append(("$.prompt_P.text", "an enabled prompt_P needs text, got None"))
    if isinstance(pp["text"], str) and not _FINGER_LINE.search(pp["text"]):
        errors.append(("$.prompt_P.text", f"expected a line 'CONTACT FINGER: <{'|'.join(CONTACT_FINGERS)}>', "
                       f"got {_show(pp['text'])}"))


_RULES: dict[str, Callable[[dict, int | None, list[tuple[str, str]]], None]] = {
    "task_structure": _task_rules, "action_proposals": _proposal_rules,
    "rollout_ranking": _ranking_rules, "recovery": _recovery_rules,
}
