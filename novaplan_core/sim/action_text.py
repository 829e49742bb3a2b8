"""Reading an action text (the planner's words) into what the simulated video model scripts.

An action names a verb and objects: "Pull the green drawer handle straight outward",
"Insert the blue block into the slot", "Water the plant with the watering can",
"Poke the purple U-shaped block to the left with the index finger", "Put the red
block into the red saucer". Objects are found by their kind word (block, cup,
drawer, slot, base, u-shaped, bar, arch, can, pot and synonyms) with an optional
colour word up to two words before it, and matched against the scene's objects.

Directions of a poke are worded as the planner sees the front camera image: "left" /
"right" are image left / right (world -y / +y); "away" / "forward" / "farther" go away
from the camera (world -x, toward the robot); "toward the camera" / "closer" /
"backward" come toward it (world +x); "toward(s) the <object>" points at that object.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from novaplan_core.errors import ConfigError

VERBS: dict[str, tuple[str, ...]] = {
    "pour": ("pour", "water", "tilt", "sprinkle"),
    "insert": ("insert", "plug", "slot in", "slide into"),
    "poke": ("poke", "push", "nudge", "tap", "prod", "flick"),
    "close": ("close", "shut", "push in"),
    "open": ("open", "pull", "slide out", "draw out"),
    "pick_place": ("put", "place", "move", "stack", "carry", "pick", "grasp", "grab", "lift", "sort", "drop",
                   "set", "transfer", "bring", "reach", "stow", "hide"),
}
"""Verb families and their words. "open"/"close" apply to drawers; "pour" to the watering can."""
SUPPORTED = ("pick_place", "open", "close", "insert", "pour", "poke")
"""The actions the simulated video model can script."""

_PIECE = ("block", "piece", "part")
KIND_WORDS: dict[str, tuple[str, ...]] = {
    "can": ("watering can", "watering-can", "can", "sprinkler"),
    "block": ("block", "cube", "brick"),
    "cup": ("cup", "container", "saucer", "bowl", "bin"),
    "drawer": ("drawer", "handle"),
    "slot": ("slot", "hole"),
    "fmb_base": ("base", "board", "socket", "fixture"),
    "u": ("u-shaped", "u-shape", "u shape", *(f"{w} {p}" for w in ("u-shaped", "u") for p in _PIECE)),
    "bar": ("bar", "stick", "beam", *(f"{w} {p}" for w in ("bar", "rectangular") for p in _PIECE)),
    "arch": ("arch", "bridge", *(f"arch {p}" for p in _PIECE), *(f"arch-shaped {p}" for p in _PIECE)),
    "pot": ("plant pot", "flowerpot", "pot", "plant", "planter"),
}
"""Words that name each object kind (longest match first). A bare "can" or "handle" counts only
after a colour word ("the cyan can", "the black handle"): both are common words otherwise."""
_NEED_COLOR = ("can", "handle")

FINGERS_BY_WORD: dict[str, str] = {
    "thumb": "thumb", "index": "index", "pointer": "index", "fore": "index", "middle": "middle",
    "ring": "ring", "pinky": "pinky", "little": "pinky",
}
"""Words that designate the contact finger of a poke (default: index)."""

DIRECTION_WORDS: tuple[tuple[str, tuple[float, float]], ...] = (
    (r"toward(?:s)? the camera|closer|nearer|backward(?:s)?", (1.0, 0.0)),
    (r"away(?: from the camera)?|forward|farther|further back", (-1.0, 0.0)),
    (r"(?:to the |toward(?:s)? the )?left", (0.0, -1.0)),
    (r"(?:to the |toward(?:s)? the )?right", (0.0, 1.0)),
)
"""(regex, world xy unit) for poke directions, in the front camera's image terms."""

DEFAULT_POKE_M = 0.05
"""Push distance of a poke that states none, metres."""
POKE_RANGE_M = (0.01, 0.25)
"""Allowed push distance of a poke, metres."""


@dataclass(frozen=True)
class ParsedAction:
    """What an action text asks for, resolved against the scene's objects."""

    verb: str
    """One of SUPPORTED."""
    obj: str
    """Scene name of the object acted on (a drawer for open/close)."""
    target: str | None = None
    """Scene name of the destination object (block, cup, drawer, slot, base, pot), if any."""
    target_part: str | None = None
    """For a drawer target: "top" (its cabinet top) or "inside"; for an FMB base: the socket shape."""
    finger: str | None = None
    """Contact finger of a poke."""
    direction_xy: tuple[float, float] | None = None
    """Unit push direction of a poke, world xy (None when the poke goes toward ``target``)."""
    distance_m: float | None = None
    """Push distance of a poke, metres (None: DEFAULT_POKE_M, or up to the target)."""


def _word_re(words) -> str:
    return "|".join(re.escape(w) for w in sorted(words, key=len, reverse=True))


def find_objects(text: str, kinds: dict[str, str], colors: dict[str, str],
                 positions: dict[str, tuple[float, float]] | None = None) -> list[str]:
    """Scene objects named in ``text``, in order of mention, each once.

    A mention is a kind word with an optional colour word up to two words before it; it names
    the unique scene object of that kind (and colour). With ``positions``, "left" / "right" just
    before the mention picks the leftmost / rightmost such object in the front camera's image
    (least / greatest world y), as in "the left drawer's black handle". Ambiguous mentions are
    skipped.

    Args:
        kinds: object name -> kind; colors: object name -> colour name.
        positions: object name -> world (x, y), metres.
    """
    low = text.lower()
    color_words = sorted(set(colors.values()), key=len, reverse=True)
    kind_of_word = {w: k for k, ws in KIND_WORDS.items() for w in ws}
    color_re = r"(?:\b(?P<color>" + _word_re(color_words) + r")\b(?:\s+[\w'-]+){0,2}?\s+)?" if color_words else ""
    pat = re.compile(r"(?:\b(?P<side>left|right)(?:most)?\s+)?" + color_re + r"\b(?P<kind>"
                     + _word_re(kind_of_word) + r")\b")
    found: list[str] = []
    for m in pat.finditer(low):
        kind = kind_of_word[m.group("kind")]
        color = m.groupdict().get("color")
        side = m.group("side")
        if color is None and side is None and m.group("kind") in _NEED_COLOR:
            continue
        cands = [n for n, k in kinds.items() if k == kind and (color is None or colors[n] == color)]
        if side is not None and positions and len(cands) > 1:
            cands = [(min if side == "left" else max)(cands, key=lambda n: positions[n][1])]
        if len(cands) == 1 and cands[0] not in found:
            found.append(cands[0])
    return found


def _verb(text: str) -> str | None:
    low = text.lower()
    for verb, words in VERBS.items():
        if re.search(r"\b(?:" + _word_re(words) + r")\b", low):
            return verb
    return None


def any_verb(text: str) -> bool:
    """Whether ``text`` uses a word of any supported verb family."""
    return _verb(text) is not None


def has_verb(text: str, verb: str) -> bool:
    """Whether ``text`` uses a word of the ``verb`` family."""
    return re.search(r"\b(?:" + _word_re(VERBS[verb]) + r")\b", text.lower()) is not None


def contact_finger(text: str) -> str:
    """The finger a poke is to be done with (index unless another is named)."""
    m = re.search(r"\b(" + _word_re(FINGERS_BY_WORD) + r")(?:\s|-)?finger|\b(thumb|pinky)\b", text.lower())
    if m is None:
        return "index"
    return FINGERS_BY_WORD[m.group(1) or m.group(2)]


def poke_distance(text: str) -> float | None:
    """Push distance stated as "by N cm" / "N mm" / "N m", metres; None if none is stated."""
    m = re.search(r"(\d+(?:\.\d+)?)\s*(cm|mm|m)\b", text.lower())
    if m is None:
        return None
    d = float(m.group(1)) * {"cm": 0.01, "mm": 0.001, "m": 1.0}[m.group(2)]
    if not POKE_RANGE_M[0] <= d <= POKE_RANGE_M[1]:
        raise ConfigError(f"poke distance {d} m in {text!r} is outside {POKE_RANGE_M} m")
    return d


def poke_direction(text: str) -> tuple[float, float] | None:
    """World xy unit direction named in ``text`` (image terms, see the module docstring), or None.

    The last direction phrase wins: "poke the block on the left to the right" goes right.
    """
    low = text.lower()
    hits = [(m.start(), xy) for pat, xy in DIRECTION_WORDS for m in re.finditer(r"\b(?:" + pat + r")\b", low)]
    return max(hits)[1] if hits else None


def parse_action(action: str, track_object: str, kinds: dict[str, str], colors: dict[str, str],
                 target_object: str | None = None,
                 positions: dict[str, tuple[float, float]] | None = None) -> ParsedAction:
    """Resolve an action text and its tracked object against the scene.

    Args:
        action: the action text.
        track_object: the object whose motion grounds the action ("green drawer handle").
        kinds, colors: the scene's object kinds and colours (``SceneModel.object_kinds`` ...).
        target_object: the proposal's destination object, used when the text names none.
        positions: object name -> world (x, y), to resolve "left" / "right" (see ``find_objects``).

    Raises:
        ConfigError: the tracked object is not in the scene, or no supported verb is used, or
            the verb does not fit the object (naming the supported verbs and objects).
    """
    tracked = (find_objects(track_object, kinds, colors, positions)
               or find_objects(action, kinds, colors, positions)[:1])
    if not tracked:
        raise ConfigError(
            f"track_object {track_object!r} names no object of this scene; objects: {sorted(kinds)}")
    obj = tracked[0]
    kind = kinds[obj]
    verb = _verb(action)
    if kind == "drawer":
        verb = "close" if verb in ("close", "poke") else ("open" if verb is not None else None)
    elif kind == "can" and verb in ("pour", "pick_place", "insert"):
        verb = "pour" if has_verb(action, "pour") else "pick_place"
    elif verb == "pour":
        raise ConfigError(f"pouring needs the watering can as track_object, got {track_object!r} ({obj})")
    elif verb in ("open", "close"):
        # "pull the block toward ..." is a carry; opening applies to drawers only
        verb = "pick_place"
    if verb is None:
        raise ConfigError(
            f"action {action!r} uses no supported verb; supported: "
            + "; ".join(f"{v}: {', '.join(VERBS[v])}" for v in SUPPORTED))
    others = [n for n in find_objects(action, kinds, colors, positions) if n != obj]
    if not others and target_object:
        others = [n for n in find_objects(target_object, kinds, colors, positions) if n != obj]
    target = others[0] if others else None
    part = None
    if verb == "insert":
        slots = [n for n in ([target] if target else []) + list(kinds) if n and kinds[n] in ("slot", "fmb_base")]
        if not slots:
            raise ConfigError(f"insert needs a slot or FMB base in the scene; objects: {sorted(kinds)}")
        target = slots[0]
        if kinds[target] == "fmb_base":
            part = kind
    elif verb == "pour":
        pots = [n for n in ([target] if target else []) + list(kinds) if n and kinds[n] == "pot"]
        if not pots:
            raise ConfigError(f"pouring needs a plant pot in the scene; objects: {sorted(kinds)}")
        target = pots[0]
    elif verb == "pick_place" and target is not None and kinds[target] == "drawer":
        part = "inside" if re.search(r"\b(in|into|inside)\b", action.lower()) else "top"
    elif verb == "pick_place" and target is not None and kinds[target] in ("fmb_base", "slot"):
        verb, part = "insert", (kind if kinds[target] == "fmb_base" else None)
    if verb == "poke":
        finger = contact_finger(action)
        direction = poke_direction(action)
        toward = re.search(r"\btoward(?:s)?\b", action.lower()) is not None and target is not None
        if direction is None and not toward:
            raise ConfigError(
                f"poke {action!r} gives no direction; say left, right, away, toward the camera or "
                f"toward(s) the <object> (objects: {sorted(kinds)})")
        return ParsedAction("poke", obj, target if toward and direction is None else None, None, finger,
                            direction, poke_distance(action))
    if verb in ("open", "close"):
        return ParsedAction(verb, obj)
    return ParsedAction(verb, obj, target, part)


def unit(v) -> np.ndarray:
    """v / |v| for a nonzero vector."""
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        raise ConfigError("zero-length direction")
    return v / n


__all__ = [
    "DEFAULT_POKE_M", "KIND_WORDS", "SUPPORTED", "VERBS", "ParsedAction", "any_verb", "contact_finger", "find_objects",
    "has_verb", "parse_action", "poke_direction", "poke_distance",
]
