"""Planner replies to typed values: JSON extraction, contract validation and proposal clean-up.

Every reply is checked against its ``corl2026-v1`` schema (``backends.schemas``)
before anything reads it, so a malformed or partial reply raises
``BackendPayloadError`` naming the JSON path of the bad field, never a
``KeyError`` or ``TypeError``.

Proposals are then cleaned the way the paper post-processes them: the
"the robot ..." subject and robot/gripper wording give way to a right-hand
imperative ("Reach to ...") the video model can draw, two-handed actions are
rewritten to one right hand or dropped when they need two, ``a/b`` alternatives
keep the first option, and the list is made exactly N long:

* more than N usable proposals: the first N are kept (the model's order is its
  preference);
* fewer: the usable ones are repeated in order until there are N (each repeat
  gets its own rollouts, so a repeated action is not wasted);
* none: ``BackendPayloadError`` saying what was dropped and why.

Ordering constraints ("A before B", learned by the planner) travel between steps
as a ``ConstraintContext``. While a prerequisite is pending, every proposal must
track it; the others are dropped here, whatever the model wrote.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from novaplan_core.backends.schemas import CONTACT_FINGERS, FINISH_ACTION, is_finish, validate
from novaplan_core.errors import BackendPayloadError, ConfigError, PlanningError
from novaplan_core.types import Proposal, Score

UNRANKED_SCORE = 0.0
"""Score of a candidate the ranking left out (Algorithm 1 initialises every id to s_min)."""
MAX_SCAN_STARTS = 200
"""JSON extraction tries at most this many '{' positions of a reply (bounds the work on long prose)."""
PHYSICS_MAX_SCORE = 0.1
"""Rubric cap of a physics failure; a failing score above it is a motion or result failure."""

# ---- JSON extraction ----------------------------------------------------------------------------------

_THINK = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_FENCED = re.compile(r"```[A-Za-z0-9_-]*[ \t]*\n?(.*?)```", re.DOTALL)


def extract_json(text: str | None) -> dict:
    """The JSON object in a model reply: bare, inside a Markdown fence, or inside prose.

    Raises:
        BackendPayloadError: empty reply, a bare JSON value that is not an object, or no
            parseable object anywhere in the text.
    """
    if text is None or not str(text).strip():
        raise BackendPayloadError("the reply is empty; expected one JSON object")
    body = _THINK.sub("", str(text)).strip()
    try:
        whole = json.loads(body)
    except (json.JSONDecodeError, RecursionError):
        pass
    else:
        if isinstance(whole, dict):
            return whole
        raise BackendPayloadError(f"the reply is a JSON {type(whole).__name__}; expected one JSON object")
    for block in _FENCED.finditer(body):
        try:
            obj = json.loads(block.group(1))
        except (json.JSONDecodeError, RecursionError):
            continue
        if isinstance(obj, dict):
            return obj
    decoder = json.JSONDecoder()
    start = body.find("{")
    for _ in range(MAX_SCAN_STARTS):
        if start < 0:
            break
        try:
            obj, _end = decoder.raw_decode(body, start)
        except (json.JSONDecodeError, RecursionError):
            obj = None
        if isinstance(obj, dict):
            return obj
        start = body.find("{", start + 1)
    raise BackendPayloadError(f"no JSON object found in the reply; it began {body[:120]!r}")


def parse_reply(text: str | None, schema_name: str, *, n: int | None = None) -> dict:
    """``extract_json`` then ``schemas.validate``: the reply's object, checked against its contract.

    Raises:
        BackendPayloadError: no JSON object, or it breaks the schema (the message names the path).
        ConfigError: unknown schema name or bad ``n``.
    """
    return validate(extract_json(text), schema_name, n=n)


# ---- object names and ordering constraints -------------------------------------------------------------

_ARTICLE = re.compile(r"^(?:the|a|an)\s+", re.IGNORECASE)


def object_key(name: str) -> str:
    """Comparable form of an object name: lower case, no leading article, single spaces."""
    text = re.sub(r"[^\w\s-]", " ", str(name).lower()).strip()
    text = re.sub(r"\s+", " ", text)
    return _ARTICLE.sub("", text)


@dataclass(frozen=True)
class Ordering:
    """A learned prerequisite: ``first`` must be handled before ``then``."""

    first: str
    then: str
    reason: str = ""

    def line(self) -> str:
        """The ``ORDER:`` line the prompts use and the parser reads."""
        return f"ORDER: {self.first} before {self.then}" + (f" because {self.reason}" if self.reason else "")


_ORDER = re.compile(
    r"ORDER:\s*(?P<first>[^.;\n]+?)\s+before\s+(?P<then>[^.;\n]+?)(?:\s+because\s+(?P<reason>[^;\n]+?))?\s*(?=[.;\n]|$)",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class ConstraintContext:
    """The constraint context carried from one planning step to the next (Algorithm 1's VLM_context)."""

    orderings: tuple[Ordering, ...] = ()
    notes: str = ""
    """The latest free-text dependency analysis."""

    @classmethod
    def from_text(cls, text: str) -> ConstraintContext:
        """Orderings from the ``ORDER: <first> before <then> [because <reason>]`` statements in ``text``."""
        found = []
        for m in _ORDER.finditer(text or ""):
            first, then = m.group("first").strip(), m.group("then").strip()
            if object_key(first) and object_key(then) and object_key(first) != object_key(then):
                found.append(Ordering(first, then, (m.group("reason") or "").strip()))
        return cls(tuple(found), (text or "").strip())

    def merged(self, newer: ConstraintContext | None) -> ConstraintContext:
        """Orderings of both (learned ones persist), the newer notes when it has any."""
        if newer is None:
            return self
        keys = {(object_key(o.first), object_key(o.then)) for o in self.orderings}
        extra = tuple(o for o in newer.orderings if (object_key(o.first), object_key(o.then)) not in keys)
        return ConstraintContext(self.orderings + extra, newer.notes or self.notes)

    def required_first(self, done: Iterable[str]) -> frozenset[str]:
        """Keys of the objects every proposal must track now (empty: no ordering applies).

        An ordering is active while neither of its objects is done; the objects that must come
        first are the prerequisites of active orderings that no active ordering puts after another.

        Raises:
            PlanningError: the active orderings form a cycle (no object can go first).
        """
        done_keys = {object_key(d) for d in done}
        active = [(object_key(o.first), object_key(o.then)) for o in self.orderings
                  if object_key(o.first) not in done_keys and object_key(o.then) not in done_keys]
        if not active:
            return frozenset()
        later = {b for _, b in active}
        ready = frozenset(a for a, _ in active if a not in later)
        if not ready:
            raise PlanningError("the ordering constraints contradict each other: "
                                + "; ".join(f"{a} before {b}" for a, b in active))
        return ready

    def to_text(self) -> str:
        """The context as the proposal prompt shows it."""
        lines = [o.line() for o in self.orderings]
        rest = re.sub(r"\s+", " ", _ORDER.sub("", self.notes)).strip(" .;")
        if rest:
            lines.append(f"Previous analysis: {rest}")
        return "\n".join(lines) if lines else "none"


def done_objects(history: Sequence[Proposal], extra: Iterable[str] = ()) -> frozenset[str]:
    """Keys of the objects already handled: tracked by a history step, or known done from perception."""
    return frozenset(object_key(p.track_object) for p in history) | {object_key(e) for e in extra}


# ---- action clean-up ----------------------------------------------------------------------------------

VERBS = frozenset("""
    adjust align approach ascend bring carry catch center centre close descend drop exit fetch flip fold go grab
    grasp grip hang hold hover insert leave let lift lower move nudge open pick pinch place plug poke position pour
    press pull push put raise reach release remove reorient retract return rotate scoop screw seat set shift slide
    spin squeeze stack straighten take tap tilt touch transport tuck turn twist unfold unplug unscrew wait wipe
    withdraw
""".split())
"""Base forms of manipulation verbs; their third-person forms ("grasps") are turned back into imperatives."""

_MODALS = r"(?:\s+(?:should|will|must|can|then|now|first|next|needs?\s+to|has\s+to|is\s+(?:going\s+|about\s+)?to))*"
_EFFECTOR = r"(?:right\s+)?(?:arm|hand|gripper|end[- ]effector)"
_ROBOT = r"(?:franka\s+)?robot(?:ic)?(?:'s)?"
_PREFIXES = (
    re.compile(r"^(?:robot|assistant|action\s*\d*|step\s*\d*)\s*:\s*", re.IGNORECASE),
    re.compile(r"^(?:i\s+will|i'll|we\s+(?:will|should)|let's|let\s+us|please)\s+", re.IGNORECASE),
    re.compile(rf"^(?:use|using)\s+(?:the\s+|its\s+|a\s+)?(?:{_ROBOT}\s+)?{_EFFECTOR}\s*(?:,\s*|to\s+)", re.IGNORECASE),
    re.compile(rf"^(?:with|by\s+using)\s+(?:the\s+|its\s+)?(?:{_ROBOT}\s+)?{_EFFECTOR}\s*,\s*", re.IGNORECASE),
)
_SUBJECTS = (
    re.compile(rf"^(?:the\s+)?{_ROBOT}(?:\s+{_EFFECTOR})?{_MODALS}\s*[,:]?(?:\s+|$)", re.IGNORECASE),
    re.compile(rf"^(?:the\s+)?(?:{_ROBOT}\s+)?(?:right\s+)?(?:arm|gripper|end[- ]effector){_MODALS}\s*[,:]?(?:\s+|$)",
               re.IGNORECASE),
    re.compile(rf"^(?:the|a|one)\s+(?:human\s+)?(?:right\s+)?hand{_MODALS}\s*[,:]?(?:\s+|$)", re.IGNORECASE),
)
_LIST_MARK = re.compile(r"^\s*(?:[-*\u2022]+|\d+[.)])\s*")
_TWO_HANDED = re.compile(
    r"\b(?:other|second|each|free|spare)\s+hand\b|\bbimanual(?:ly)?\b|\bhands\s+together\b"
    r"|\bleft\s+hand\b.*\bright\s+hand\b|\bright\s+hand\b.*\bleft\s+hand\b",
    re.IGNORECASE | re.DOTALL,
)
_REWRITES = (
    (re.compile(rf"\b(?:the\s+|its\s+|a\s+)?{_ROBOT}\s+{_EFFECTOR}\b", re.IGNORECASE), "the hand"),
    (re.compile(r"\b(?:the\s+|its\s+|a\s+)?(?:parallel[- ]jaw\s+)?(?:gripper|end[- ]effector)(?:\s+(?:fingers|jaws))?\b",
                re.IGNORECASE), "the hand"),
    (re.compile(r"\b(with|using)\s+the\s+robot\b", re.IGNORECASE), r"\1 the hand"),
    (re.compile(r"\bits\s+hand\b", re.IGNORECASE), "the hand"),
    (re.compile(r"\b(?:both|two)\s+hands\b", re.IGNORECASE), "the right hand"),
    (re.compile(r"\bleft\s+hand\b", re.IGNORECASE), "right hand"),
    (re.compile(r"\b([A-Za-z]+)(?:\s*/\s*[A-Za-z]+)+\b"), r"\1"),
    (re.compile(r"\b(the)\s+the\b", re.IGNORECASE), r"\1"),
    (re.compile(r"\s+([,.;:!?])"), r"\1"),
    (re.compile(r"([,;])\1+"), r"\1"),
    (re.compile(r"\s{2,}"), " "),
)
_CONNECTED_VERB = re.compile(r"(,\s*(?:and\s+|then\s+)?|\s(?:and|then)\s+(?:then\s+)?)([A-Za-z]+)")
_ROBOT_OBJECT = re.compile(rf"^(?:{_ROBOT}(?:\s+{_EFFECTOR})?|(?:right\s+)?(?:arm|gripper|end[- ]effector|hand))$",
                           re.IGNORECASE)


def _base_form(word: str) -> str | None:
    """The imperative of a third-person manipulation verb ("Grasps" -> "Grasp"), else None."""
    w = word.lower()
    if w in VERBS:
        return None
    for stem in (w[:-1] if w.endswith("s") else "", w[:-2] if w.endswith("es") else "",
                 w[:-3] + "y" if w.endswith("ies") else ""):
        if stem in VERBS:
            return stem.capitalize() if word[0].isupper() else stem
    return None


def clean_action(text: str) -> tuple[str | None, str]:
    """A proposal's action as a right-hand imperative; (None, why) when it cannot be made one.

    ``FINISH: Hold position`` passes through unchanged.
    """
    s = _LIST_MARK.sub("", str(text).strip().strip("\"'`").strip())
    if is_finish(s):
        return FINISH_ACTION, ""
    if _TWO_HANDED.search(s):
        return None, f"needs two hands ({s[:80]!r}); the robot has one right hand"
    third_person = False
    for _ in range(3):
        before = s
        for rx in _PREFIXES:
            s = rx.sub("", s)
        for rx in _SUBJECTS:
            s, hits = rx.subn("", s)
            third_person = third_person or hits > 0
        if s == before:
            break
    first = re.match(r"[A-Za-z]+", s)
    if first is not None and (base := _base_form(first.group(0))) is not None:
        s = base + s[first.end():]
        third_person = True
    if third_person:
        s = _CONNECTED_VERB.sub(lambda m: m.group(1) + (_base_form(m.group(2)) or m.group(2)), s)
    for rx, repl in _REWRITES:
        s = rx.sub(repl, s)
    s = s.strip(" ,;:-")
    if not re.search(r"[A-Za-z]", s):
        return None, f"no action left after clean-up of {str(text)[:80]!r}"
    s = s[0].upper() + s[1:]
    if s[-1] not in ".!?":
        s += "."
    return s, ""


def clean_track_object(name: str) -> tuple[str | None, str]:
    """The tracked object's name without article and quotes; (None, why) when it names the robot."""
    s = re.sub(r"\s+", " ", str(name).strip().strip("\"'`").strip())
    s = _ARTICLE.sub("", s).strip(" .,")
    if not s:
        return None, "track_object is empty"
    if _ROBOT_OBJECT.match(s):
        return None, f"track_object {name!r} is the robot, not a scene object the video can show moving"
    return s, ""


# ---- proposals ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ProposalSet:
    """Exactly N cleaned proposals plus what the planner said about the scene."""

    proposals: tuple[Proposal, ...]
    phase: str
    dependency_analysis: str
    valid_objects: tuple[str, ...]
    constraint: ConstraintContext
    """The context to carry to the next step (the carried one merged with this reply's)."""
    notes: tuple[str, ...] = ()
    """What post-processing changed (dropped, rewritten, repeated), for the log."""

    @property
    def finished(self) -> bool:
        """The planner says the goal is reached (every proposal is the FINISH action)."""
        return all(is_finish(p.action) for p in self.proposals)


def _check_n(n: int) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"the number of proposals must be an int >= 1, got {n!r}")


def exactly_n(proposals: Sequence[Proposal], n: int) -> tuple[tuple[Proposal, ...], tuple[str, ...]]:
    """The first n proposals, or all of them repeated in order up to n; with notes on repeats.

    Raises:
        PlanningError: no proposals at all.
        ConfigError: n is not an int >= 1.
    """
    _check_n(n)
    if not proposals:
        raise PlanningError(f"no usable proposal to make {n} from")
    m = len(proposals)
    out = tuple(proposals[i % m] for i in range(n))
    notes = tuple(f"proposal {i} repeats proposal {i % m} ({m} usable of {n} wanted)" for i in range(m, n))
    if m > n:
        notes += (f"kept the first {n} of {m} usable proposals",)
    return out, notes


def postprocess_proposals(
    reply: Any, n: int, *, history: Sequence[Proposal] = (), carried: ConstraintContext | None = None,
    done: Iterable[str] = (), target_objects: dict[str, str] | None = None,
) -> ProposalSet:
    """Validate an ``action_proposals`` reply and turn it into exactly ``n`` clean proposals.

    Args:
        reply: the parsed reply (any JSON value; it is validated first).
        n: proposals wanted.
        history: the steps already taken (their tracked objects count as done).
        carried: the constraint context from the previous step.
        done: further object names known to be in place (from perception).
        target_objects: optional ``track_object`` key -> object it is placed on, for ``Proposal.target_object``.

    Raises:
        BackendPayloadError: the reply breaks the schema (naming the path), or no proposal survives
            clean-up and the ordering rule (naming each one dropped and why).
        PlanningError: contradictory ordering constraints.
        ConfigError: n is not an int >= 1.
    """
    _check_n(n)
    validate(reply, "action_proposals")
    context = (carried or ConstraintContext()).merged(ConstraintContext.from_text(reply["dependency_analysis"]))
    required = context.required_first(done_objects(history, done))
    kept: list[Proposal] = []
    notes: list[str] = []
    seen: set[tuple[str, str]] = set()
    for i, raw in enumerate(reply["proposals"]):
        action, why = clean_action(raw["action"])
        track, why_track = clean_track_object(raw["track_object"])
        if action is None:
            notes.append(f"dropped proposal {i}: {why}")
            continue
        finish = is_finish(action)
        if track is None and not finish:
            notes.append(f"dropped proposal {i}: {why_track}")
            continue
        track = track or "none"
        if not finish and required and object_key(track) not in required:
            notes.append(f"dropped proposal {i}: it tracks {track!r} but {' or '.join(sorted(required))} must come "
                         "first (ordering constraint)")
            continue
        if finish and required:
            notes.append(f"dropped proposal {i}: FINISH while {' or '.join(sorted(required))} is still pending")
            continue
        key = (action.lower(), object_key(track))
        if key in seen:
            notes.append(f"dropped proposal {i}: duplicate of an earlier one")
            continue
        seen.add(key)
        if action != raw["action"].strip():
            notes.append(f"proposal {i} rewritten: {raw['action'].strip()[:60]!r} -> {action[:60]!r}")
        target = (target_objects or {}).get(object_key(track))
        kept.append(Proposal(action=action, track_object=track, reasoning=raw["reasoning"].strip(),
                             target_object=target))
    finishing = [p for p in kept if is_finish(p.action)]
    if finishing and len(finishing) < len(kept):
        notes.append(f"dropped {len(finishing)} FINISH proposal(s): the others say the task goes on")
        kept = [p for p in kept if not is_finish(p.action)]
    if not kept:
        raise BackendPayloadError(f"none of the {len(reply['proposals'])} proposals is usable: " + "; ".join(notes))
    proposals, fill = exactly_n(kept, n)
    return ProposalSet(
        proposals=proposals, phase=reply["phase"].strip(), dependency_analysis=reply["dependency_analysis"].strip(),
        valid_objects=tuple(str(v) for v in reply["valid_objects"]), constraint=context,
        notes=tuple(notes) + fill,
    )


# ---- task structure -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Subtask:
    """One entry of the task decomposition."""

    index: int
    description: str
    target_object: str


@dataclass(frozen=True)
class TaskStructure:
    """How the task splits up and how far ahead to plan (greedy h = 1 or strategic h = N)."""

    subtasks: tuple[Subtask, ...]
    completed: tuple[str, ...]
    pending: tuple[str, ...]
    ordering_dependencies: tuple[str, ...]
    is_coupled: bool
    plan_in_advance_allowed: bool
    horizon: int
    """Remaining steps, clamped to the configured [min, max]; 0 = the task is done."""
    reasoning: str = ""
    coupling_reason: str = ""

    @property
    def mode(self) -> str:
        """``done``, ``strategic`` (coupled, fully plannable, more than one step left) or ``greedy``."""
        if self.horizon == 0:
            return "done"
        return "strategic" if self.is_coupled and self.plan_in_advance_allowed and self.horizon > 1 else "greedy"

    @property
    def planning_horizon(self) -> int:
        """h: steps searched ahead before executing (N in strategic mode, 1 in greedy mode, 0 when done)."""
        return {"done": 0, "greedy": 1}.get(self.mode, self.horizon)


def clamp_horizon(horizon: int, min_horizon: int, max_horizon: int) -> int:
    """0 stays 0 (done); anything else is clamped to [min_horizon, max_horizon].

    Raises:
        ConfigError: the bounds are not 1 <= min_horizon <= max_horizon.
    """
    if not 1 <= min_horizon <= max_horizon:
        raise ConfigError(f"horizon bounds must satisfy 1 <= min <= max, got min={min_horizon}, max={max_horizon}")
    return 0 if horizon == 0 else max(min_horizon, min(max_horizon, horizon))


def postprocess_task_structure(reply: Any, *, min_horizon: int, max_horizon: int) -> TaskStructure:
    """Validate a ``task_structure`` reply; clamp its horizon.

    Raises:
        BackendPayloadError: the reply breaks the schema (naming the path).
        ConfigError: bad horizon bounds.
    """
    validate(reply, "task_structure")
    va = reply["visual_analysis"]
    return TaskStructure(
        subtasks=tuple(Subtask(s["index"], s["description"], s["target_object"]) for s in reply["subtasks"]),
        completed=tuple(va["completed_subtasks"]), pending=tuple(va["pending_subtasks"]),
        ordering_dependencies=tuple(reply["ordering_dependencies"]), is_coupled=reply["is_coupled"],
        plan_in_advance_allowed=reply["plan_in_advance_allowed"],
        horizon=clamp_horizon(reply["horizon"], min_horizon, max_horizon),
        reasoning=reply["reasoning"], coupling_reason=reply["coupling_reason"],
    )


# ---- ranking and verification -------------------------------------------------------------------------

def failed_check_of(score: float, success: bool) -> str | None:
    """Which rubric check a score's band points to (motion and result failures share the 0.2 cap)."""
    if success:
        return None
    if score <= 0.0:
        return "target"
    return "physics" if score <= PHYSICS_MAX_SCORE else "motion"


def postprocess_rankings(reply: Any, candidate_ids: Sequence[int]) -> list[Score]:
    """Validate a ``rollout_ranking`` reply; one ``Score`` per candidate, in ``candidate_ids`` order.

    Candidates the reply leaves out get ``UNRANKED_SCORE`` (not a success).

    Raises:
        BackendPayloadError: the reply breaks the schema, or ranks an id that is not a candidate.
        ConfigError: ``candidate_ids`` is empty or repeats an id.
    """
    ids = list(candidate_ids)
    if not ids or len(set(ids)) != len(ids):
        raise ConfigError(f"candidate_ids must be non-empty and distinct, got {ids}")
    validate(reply, "rollout_ranking")
    by_id: dict[int, dict] = {}
    for i, r in enumerate(reply["rankings"]):
        if r["candidate_id"] not in ids:
            raise BackendPayloadError(f"$.rankings[{i}].candidate_id: {r['candidate_id']} is not a candidate; "
                                      f"the grid shows ids {ids}")
        by_id[r["candidate_id"]] = r
    out = []
    for cid in ids:
        r = by_id.get(cid)
        if r is None:
            out.append(Score(cid, UNRANKED_SCORE, False, "not ranked by the planner", failed_check_of(0.0, False),
                             {"source": "unranked"}))
            continue
        score = float(r["score"])
        out.append(Score(cid, score, bool(r["success"]), str(r["reason"]), failed_check_of(score, r["success"]),
                         {"source": "vlm"}))
    return out


def postprocess_verification(reply: Any) -> tuple[bool, str]:
    """Validate a ``state_verification`` reply; (success, reason).

    Raises:
        BackendPayloadError: the reply breaks the schema (naming the path).
    """
    validate(reply, "state_verification")
    return bool(reply["success"]), str(reply["reason"])


# ---- recovery -----------------------------------------------------------------------------------------

_PIXEL = re.compile(r"PIXEL:\s*\[\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\]\s*$")
_FINGER = re.compile(r"^[ \t]*CONTACT FINGER:[ \t]*(" + "|".join(CONTACT_FINGERS) + r")[ \t]*$", re.MULTILINE)


@dataclass(frozen=True)
class RecoveryPlan:
    """What to do after a failed step."""

    mode: str
    """``grasp`` (plan the step again normally) or ``non_prehensile`` (one push at one contact point)."""
    action: str
    discrepancy_summary: str = ""
    why_this_mode: str = ""
    object_name: str | None = None
    contact_px: tuple[float, float] | None = None
    """(u, v) contact pixel in the current observation (u right, v down), non-prehensile only."""
    contact_definition: str | None = None
    finger: str | None = None
    """Contact finger, one of ``CONTACT_FINGERS``, non-prehensile only."""
    video_prompt: str | None = None
    """Prompt P for the first-last-frame video; its last line is ``CONTACT FINGER: <finger>``."""
    title: str | None = None
    annotated: Any = field(default=None, repr=False, compare=False)
    """(H, W, 3) uint8 current observation with the red contact star, non-prehensile only."""


def parse_contact_pixel(definition: str, image_size: tuple[int, int]) -> tuple[float, float]:
    """(u, v) from a ``contact_point_definition`` ending ``PIXEL: [x, y]``, checked against (width, height).

    Raises:
        BackendPayloadError: no trailing PIXEL, or the pixel lies outside the image.
    """
    m = _PIXEL.search(definition or "")
    if m is None:
        raise BackendPayloadError(f"$.annotation.contact_point_definition: expected it to end 'PIXEL: [x, y]', "
                                  f"got {str(definition)[:80]!r}")
    u, v = float(m.group(1)), float(m.group(2))
    w, h = image_size
    if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
        raise BackendPayloadError(f"$.annotation.contact_point_definition: PIXEL [{u:g}, {v:g}] lies outside the "
                                  f"{w}x{h} image (x in [0, {w - 1}], y in [0, {h - 1}])")
    return u, v


def finger_last(text: str) -> tuple[str, str]:
    """(prompt with its ``CONTACT FINGER`` line moved to the end, finger).

    Raises:
        BackendPayloadError: the text has no valid ``CONTACT FINGER: <finger>`` line.
    """
    m = _FINGER.search(text or "")
    if m is None:
        raise BackendPayloadError(f"$.prompt_P.text: expected a line 'CONTACT FINGER: <{'|'.join(CONTACT_FINGERS)}>'")
    finger = m.group(1)
    body = _FINGER.sub("", text).rstrip()
    return f"{body}\nCONTACT FINGER: {finger}", finger


def postprocess_recovery(reply: Any, image_size: tuple[int, int]) -> RecoveryPlan:
    """Validate a ``recovery`` reply; for a push, read its contact pixel and finger.

    Args:
        reply: the parsed reply.
        image_size: (width, height) of the current observation the pixel refers to.

    Raises:
        BackendPayloadError: the reply breaks the schema, or a non-prehensile plan lacks an enabled
            annotation with an in-image PIXEL or an enabled prompt P with a CONTACT FINGER line.
    """
    validate(reply, "recovery")
    action, why = clean_action(reply["recovery_action"])
    if action is None:
        raise BackendPayloadError(f"$.recovery_action: {why}")
    mj = reply["mode_justification"]
    summary, why_mode = str(mj["discrepancy_summary"]), str(mj["why_this_mode"])
    if reply["recovery_mode"] == "grasp":
        return RecoveryPlan(mode="grasp", action=action, discrepancy_summary=summary, why_this_mode=why_mode)
    ann, pp = reply["annotation"], reply["prompt_P"]
    if not ann["enabled"] or not pp["enabled"]:
        raise BackendPayloadError("$.annotation.enabled / $.prompt_P.enabled: non_prehensile recovery needs both "
                                  f"enabled, got {ann['enabled']} / {pp['enabled']}")
    u, v = parse_contact_pixel(ann["contact_point_definition"], image_size)
    text, finger = finger_last(pp["text"])
    return RecoveryPlan(mode="non_prehensile", action=action, discrepancy_summary=summary, why_this_mode=why_mode,
                        object_name=ann["object_name"], contact_px=(u, v),
                        contact_definition=ann["contact_point_definition"], finger=finger, video_prompt=text,
                        title=pp["title"])

