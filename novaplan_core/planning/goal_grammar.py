"""Goals in the operator's own words: a small grammar over the verbs the world can do.

The offline planner reads a goal text into a ``GoalPlan`` (steps and whether their order is
given) by this grammar, and checks that every object it names is in the camera's view; the
seven suite goals are read by the same rules. A text outside the grammar is refused with a
``GoalError`` naming the words it could not use and what it understands.

Grammar (words are case-insensitive; ``[x]`` optional, ``x*`` repeated, ``|`` alternatives)::

    goal     := clause (SEP clause)*
    SEP      := "," | ";" | ":" | "." | "and" | ORDER
    ORDER    := "then" | "next" | "finally" | "last" | "lastly" | "afterwards"      (also marks the order)
    clause   := PLACE  obj REL ref           put / place / set / move / carry / bring / drop / lay / take ...
              | STACK  obj ("on" | "onto") ref
              | STACK  [objs] [ITEM*]        a tower, bottom first: "stack the red, blue and green blocks";
                                             following verbless clauses add items ("then the blue block");
                                             "top" / "bottom" place an item; "from the top" reverses
              | INSERT obj ["into" ref]      into a slot, or a part into its socket on the board
              | OPEN ref | CLOSE ref         open / pull (out), close / shut / push in: a drawer
              | POUR ref [with obj]          water / pour: the watering can over the plant pot
              | PUSH obj DIR [by N cm|mm]    push / poke / nudge / shove / slide
              | PICK obj [out of ref]        pick (up) / grasp / grab / take / lift: names "it", adds no step
              | ASSEMBLE | SORT | MANNER ... "assemble the parts on the red board", "sort by matching
                                             colour", "turn it square", "lower it straight down": no step
              | "if" obj ("is" | "are") "not" ...  the object is searched for (drawers are looked into)
              | obj ("is" | "are" | "leaves" ...) ...  a note about an object: no step
              | obj REL ref                  the previous clause's verb, elided ("then the yellow on the green")
    REL      := "on" | "onto" | "on top of" | "over" | "above"   -> on (a can over a pot: pour)
              | "next to" | "beside" | "alongside" | "near" | "close to"                -> next_to
              | "into" | "in" | "inside" | "within"                                   -> into
              | "across"                                                              -> across
    DIR      := "left" | "right" | "away" | "forward" | "farther" | "back" | "closer" | "toward the camera"
    obj, ref := ["the" | "a" | "its" ...] COLOUR* MODIFIER* KIND [("of" | "with") obj] | COLOUR ["one"] | "it"
    COLOUR   := red | yellow | green | blue | cyan | purple | black | white, and synonyms (``COLOUR_SYNONYMS``)
    KIND     := block | cup / container | slot | board / base | socket | drawer / handle | watering can |
                plant pot / plant | U-shaped part / U | bar | arch | part (its shape from a modifier) | table

Object references: "the drawer with the black handle" is the black drawer, "the square slot of the
blue base" the blue slot, "its socket on the red board" the red board; a reference without a colour
("the U", "the plant", "the drawer") is the one object of its kind the goal names with a colour, a
colour alone ("the red one") the object of that colour the goal names (else a block). Words after
"so" / "so that" / "until" / "by its" in a clause describe how, not what (they must still be known words).

Orderings: steps are ordered as written when an ORDER word, "first" or "in this order" appears
(``GoalPlan.ordered``); whatever the words, a step that moves the object another step puts something
on goes first (``GoalPlan.orderings``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from novaplan_core.errors import GoalError
from novaplan_core.perception.fmb import perceive_board, perceive_part
from novaplan_core.perception.props import MIN_PROP_PIXELS, low_prop_mask, perceive_receptacle
from novaplan_core.perception.scene_state import perceive_blocks, perceive_object
from novaplan_core.perception.segmentation import KNOWN_COLOURS, colour_mask
from novaplan_core.types import Observation

COLOUR_SYNONYMS: dict[str, str] = {
    "crimson": "red", "scarlet": "red", "ruby": "red", "cherry": "red",
    "gold": "yellow", "golden": "yellow", "amber": "yellow", "lemon": "yellow",
    "lime": "green", "emerald": "green", "jade": "green",
    "navy": "blue", "azure": "blue", "cobalt": "blue", "sapphire": "blue",
    "teal": "cyan", "turquoise": "cyan", "aqua": "cyan", "aquamarine": "cyan",
    "violet": "purple", "magenta": "purple", "lilac": "purple", "lavender": "purple", "mauve": "purple",
    "ebony": "black", "dark": "black",
    "ivory": "white", "snow": "white",
}
"""Colour words the camera's colour names stand for (``perception.segmentation.KNOWN_COLOURS``)."""
COLOURS: dict[str, str] = {**{c: c for c in KNOWN_COLOURS}, **COLOUR_SYNONYMS}
"""Every colour word -> the perceived colour name."""

KIND_WORDS: dict[str, str] = {
    **dict.fromkeys(("block", "blocks", "cube", "cubes", "brick", "bricks"), "block"),
    **dict.fromkeys(("cup", "cups", "container", "containers", "bowl", "bowls", "bin", "bins"), "cup"),
    **dict.fromkeys(("slot", "slots", "hole"), "slot"),
    **dict.fromkeys(("board", "base", "fixture"), "board"),
    **dict.fromkeys(("socket", "sockets"), "socket"),
    **dict.fromkeys(("drawer", "drawers", "handle", "handles"), "drawer"),
    "can": "can",
    **dict.fromkeys(("pot", "plant", "planter", "flowerpot"), "pot"),
    **dict.fromkeys(("u", "u-shaped", "u-shape"), "u"),
    **dict.fromkeys(("bar", "stick", "beam"), "bar"),
    **dict.fromkeys(("arch", "arch-shaped"), "arch"),
    **dict.fromkeys(("part", "parts", "piece", "pieces"), "part"),
    **dict.fromkeys(("table", "tabletop"), "table"),
    "one": "one",
}
"""Head nouns -> object kind. "part" takes its shape from a modifier; "one" its kind from the colour."""
SHAPE_MODIFIERS = {"u": "u", "u-shaped": "u", "u-shape": "u", "arch": "arch", "arch-shaped": "arch",
                   "bar": "bar", "bar-shaped": "bar", "rectangular": "bar"}
MODIFIERS = {"square", "round", "small", "big", "large", "little", "watering", "tall", "short", "two", "both",
             "closed", "empty", "wooden", "plastic", "four-layer", "three-layer", "two-layer", "matching",
             "same", "own", "other", "fmb", "bar-shaped"}
"""Adjectives inside an object reference that do not change which object it is."""
DETERMINERS = {"the", "a", "an", "its", "their", "this", "that", "these", "those", "each", "every", "all"}

VERB_FAMILIES: dict[str, tuple[str, ...]] = {
    "place": ("put", "place", "set", "move", "carry", "bring", "drop", "lay", "transfer", "position", "leave",
              "stand", "rest"),
    "pick": ("pick", "grasp", "grab", "take", "lift", "hold", "get", "reach", "remove"),
    "insert": ("insert", "plug", "seat", "fit"),
    "open": ("open", "pull"),
    "close": ("close", "shut"),
    "pour": ("water", "pour"),
    "push": ("push", "poke", "nudge", "shove", "slide", "tap", "prod"),
    "stack": ("stack", "pile", "build", "tower"),
    "assemble": ("assemble",),
    "sort": ("sort", "match", "organise", "organize"),
    "manner": ("turn", "rotate", "lower", "tilt", "align", "look", "check", "search", "wait", "keep", "release",
               "let", "raise", "centre", "center", "line", "hover", "approach", "go", "find"),
}
"""Verb words by family; a clause's first verb word sets what it does."""
VERB_OF = {w: fam for fam, ws in VERB_FAMILIES.items() for w in ws}
COPULAS = {"is", "are", "was", "were", "be", "leaves", "has", "have", "sits", "lies", "stays", "remains", "contains"}
CONDITIONS = {"if", "unless", "when", "whether"}
ORDER_SPLIT = {"then", "next", "finally", "last", "lastly", "afterwards"}
"""Words that separate clauses and say the steps come in the order written."""
ORDER_WORDS = ORDER_SPLIT | {"first", "firstly", "order", "after", "before"}
TAIL_WORDS = {"so", "until", "while", "without", "because", "before"}
"""A clause's words after one of these say how or why, not what: they add no object."""
RELATIONS: dict[tuple[str, ...], str] = {
    ("on", "top", "of"): "on", ("on",): "on", ("onto",): "on", ("upon",): "on", ("atop",): "on",
    ("over",): "on", ("above",): "on",
    ("next", "to"): "next_to", ("beside",): "next_to", ("alongside",): "next_to", ("near",): "next_to",
    ("close", "to"): "next_to", ("by", "the", "side", "of"): "next_to",
    ("into",): "into", ("in",): "into", ("inside",): "into", ("within",): "into", ("inside", "of"): "into",
    ("across",): "across",
    ("out", "of"): "from", ("from",): "from", ("off",): "from",
}
"""Relation phrases (longest first when matching) -> relation."""
DIRECTIONS: dict[tuple[str, ...], str] = {
    ("toward", "the", "camera"): "toward the camera", ("towards", "the", "camera"): "toward the camera",
    ("away", "from", "the", "camera"): "away", ("left",): "left", ("right",): "right", ("away",): "away",
    ("forward",): "away", ("forwards",): "away", ("farther",): "away", ("further",): "away",
    ("back",): "toward the camera", ("backward",): "toward the camera", ("backwards",): "toward the camera",
    ("closer",): "toward the camera", ("nearer",): "toward the camera",
}
"""Push directions as the front camera sees them (``sim.action_text`` reads the same words)."""
PUSH_DIRECTIONS = ("left", "right", "away", "toward the camera")
UNITS_M = {"cm": 0.01, "centimetre": 0.01, "centimetres": 0.01, "centimeter": 0.01, "centimeters": 0.01,
           "mm": 0.001, "millimetre": 0.001, "millimetres": 0.001, "millimeter": 0.001, "millimeters": 0.001}
PUSH_RANGE_M = (0.01, 0.25)
"""Allowed push distance, metres (what the simulated hand can push in one stroke)."""
FILLER = {
    "please", "now", "also", "and", "of", "with", "to", "by", "up", "down", "out", "back", "there", "here",
    "it", "them", "they", "not", "no", "only", "all", "way", "straight", "gently", "carefully", "slowly",
    "fully", "almost", "square", "flat", "upright", "seated", "tight", "fit", "few", "play", "clear",
    "centred", "centered", "layer", "bottom", "top", "arms", "arm", "spout", "pours", "water", "that", "so",
    "one", "two", "hidden", "rests", "resting", "lowering", "lifting", "turning", "at", "side", "sides", "end",
    "colour", "color", "colours", "colors", "millimetres", "millimeters", "inside", "edge", "edges", "firmly",
    "then", "first", "firstly", "order", "after", "before", "until", "while", "without", "because", "same",
    "matching", "own", "its", "their", "other", "other's", "each", "every", "which", "where", "you", "robot",
    "can", "must", "should", "will", "want", "like", "i", "me", "we", "let's", "again", "make", "sure", "time",
    "more", "a", "bit", "little", "just", "exactly", "shaped", "socket", "shape", "far", "as",
    "possible", "keeping", "keep", "onto", "is", "are", "fits", "leaving", "alone", "well",
}
"""Known words that carry no object, verb or relation of their own."""

NUMBER = re.compile(r"\d+(?:\.\d+)?$")
_TOKEN = re.compile(r"\d+(?:\.\d+)?|[a-z]+(?:[-'][a-z]+)*|[,;:.!?]")
_SEPARATORS = {",", ";", ":", ".", "!", "?"}
RECEPTACLE_NOUNS = ("cup", "container")
"""Nouns the receptacle perception reads (``perception.props.KINDS``); other cup words become "cup"."""


@dataclass(frozen=True)
class ObjectRef:
    """An object as the goal names it: a perceived colour and a kind."""

    colour: str | None
    """Perceived colour name (``KNOWN_COLOURS``); None only for a plant pot or the table."""
    kind: str
    """block, cup, slot, board, drawer, can, pot, u, bar, arch or table."""
    noun: str = field(default="", compare=False)
    """The goal's own noun for a cup ("container"), kept for the wording; not part of identity."""

    @property
    def name(self) -> str:
        """The planner's name of the object: "red block", "red container", "black drawer", "yellow bar" ..."""
        c = f"{self.colour} " if self.colour else ""
        if self.kind == "cup":
            return f"{c}{self.noun if self.noun in RECEPTACLE_NOUNS else 'cup'}"
        return c + {"can": "watering can", "pot": "plant pot", "u": "U-shaped part"}.get(self.kind, self.kind)

    @property
    def scene_name(self) -> str:
        """The simulated scene's name of it ("block_red", "cup_white", "fmb_base_red"); "" for the table."""
        sim = {"board": "fmb_base"}.get(self.kind, self.kind)
        return "" if self.kind == "table" else f"{sim}_{self.colour or 'white'}"


@dataclass(frozen=True)
class GoalStep:
    """One step of a goal."""

    verb: str
    """"place", "insert", "open", "close", "pour" or "push"."""
    obj: ObjectRef
    """What moves (the drawer for open / close, the watering can for pour)."""
    relation: str | None = None
    """place: "on", "next_to", "into" or "across"; insert: "into"; pour: "over"; else None."""
    target: ObjectRef | None = None
    """Where it goes: the block, cup, slot, board, U or pot."""
    direction: str | None = None
    """push: one of ``PUSH_DIRECTIONS``, or "toward" (the target)."""
    distance_m: float | None = None
    """push: how far, metres (None: the planner's default)."""

    @property
    def description(self) -> str:
        """The step in the grammar's own words (``render_goal`` joins them)."""
        o = self.obj.name
        if self.verb == "place":
            word = {"on": "on", "next_to": "next to", "into": "into", "across": "across"}[self.relation or "on"]
            verb = "lay" if self.relation == "across" else "put"
            return f"{verb} the {o} {word} the {self.target.name if self.target else 'table'}"
        if self.verb == "insert":
            return f"insert the {o} into the {self.target.name if self.target else 'slot'}"
        if self.verb in ("open", "close"):
            return f"{self.verb} the {o}"
        if self.verb == "pour":
            return f"water the {self.target.name if self.target else 'plant pot'} with the {o}"
        how = f"toward the {self.target.name}" if self.direction == "toward" and self.target else self.direction
        far = f" by {round(self.distance_m * 100, 1):g} cm" if self.distance_m else ""
        return f"push the {o} {how}{far}"


@dataclass(frozen=True)
class Ordering:
    """Step ``first`` (an index into ``GoalPlan.steps``) goes before step ``then``."""

    first: int
    then: int
    why: str


@dataclass(frozen=True)
class GoalPlan:
    """What a goal asks for, in the order written."""

    steps: tuple[GoalStep, ...]
    ordered: bool = False
    """The words give the order of the steps (ORDER words, "first", "in this order")."""
    searched: ObjectRef | None = None
    """An object the goal says is hidden or may not be there: it is looked for, not required in view."""
    text: str = field(default="", compare=False)

    @property
    def orderings(self) -> tuple[Ordering, ...]:
        """Physical orderings (what something rests on is placed first), then the written order."""
        out: list[Ordering] = []
        for j, s in enumerate(self.steps):
            if s.target is None or s.relation not in ("on", "across", "next_to"):
                continue
            for i, p in enumerate(self.steps):
                if i != j and p.obj == s.target and p.verb in ("place", "insert"):
                    out.append(Ordering(i, j, f"the {s.obj.name} goes on the {p.obj.name} once that is in place"))
        if self.ordered:
            for i in range(len(self.steps) - 1):
                if not any(o.first == i and o.then == i + 1 for o in out):
                    out.append(Ordering(i, i + 1, "the goal names this order"))
        return tuple(out)

    def objects(self) -> list[ObjectRef]:
        """Every object the steps name, each once, in order of mention."""
        out: list[ObjectRef] = []
        for s in self.steps:
            for r in (s.obj, s.target):
                if r is not None and r.kind != "table" and r not in out:
                    out.append(r)
        return out


# ----------------------------------------------------------------------------- tokens and references


def tokenize(text: str) -> list[str]:
    """Lower-case words, numbers and clause punctuation; "U shaped" is one word, a possessive 's is dropped."""
    low = re.sub(r"\bu[\s-]+shaped\b", "u-shaped", text.lower().replace("\u2019", "'"))
    low = re.sub(r"(\d)\s*(cm|mm)\b", r"\1 \2", low)
    out = []
    for t in _TOKEN.findall(low):
        out.append(t[:-2] if t.endswith("'s") and t != "let's" else t)
    return out


VOCABULARY = (set(COLOURS) | set(KIND_WORDS) | set(SHAPE_MODIFIERS) | MODIFIERS | DETERMINERS | set(VERB_OF)
              | COPULAS | CONDITIONS | ORDER_WORDS | TAIL_WORDS | FILLER | set(UNITS_M)
              | {w for k in RELATIONS for w in k} | {w for k in DIRECTIONS for w in k} | {"in", "up"})
"""Every word the grammar knows (numbers are known too)."""


def understood() -> str:
    """What the grammar understands, for refusal messages."""
    colours = ", ".join(sorted(KNOWN_COLOURS))
    return ("it understands: put/place/move <object> on | next to | into <object>; lay <bar> across <U>; "
            "stack <objects> (bottom first); insert <object> [into <slot or board>]; open | close <colour> "
            "drawer; water <plant pot> with <watering can>; push <object> left | right | away | toward the "
            "camera [by N cm]; objects by colour and kind (block, cup/container, slot, board, drawer/handle, "
            f"watering can, plant pot, U-shaped part, bar, arch); colours: {colours} (and synonyms such as "
            "crimson, navy, lime, violet, teal); steps joined by commas or 'and', in order with 'then' or 'first'")


@dataclass
class _Ref:
    """An object reference while a clause is read: maybe without colour or kind yet."""

    colour: str | None
    kind: str | None
    noun: str
    start: int
    end: int
    pronoun: bool = False


def _ref_at(tok: Sequence[str], i: int) -> _Ref | None:
    """The object reference starting at ``tok[i]`` (after determiners), or None."""
    j = i
    while j < len(tok) and tok[j] in DETERMINERS:
        j += 1
    if j < len(tok) and tok[j] in ("it", "them"):
        return _Ref(None, None, tok[j], i, j + 1, pronoun=True)
    colour: str | None = None
    while j < len(tok) and tok[j] in COLOURS:
        colour = COLOURS[tok[j]]
        j += 1
    shape: str | None = None
    head: str | None = None
    k = j
    while k < len(tok):
        w = tok[k]
        # "can" names a watering can after a colour, "watering" or "the"; otherwise it is the modal verb
        if w == "can" and not (k > 0 and (tok[k - 1] in COLOURS or tok[k - 1] in DETERMINERS
                                          or tok[k - 1] == "watering")):
            break
        if w in KIND_WORDS:
            if head is not None and KIND_WORDS[head] in ("u", "arch", "bar") and KIND_WORDS[w] == "part":
                shape = KIND_WORDS[head]
            head = w
        elif not (w in SHAPE_MODIFIERS or w in MODIFIERS or w == "watering"):
            break
        if w in SHAPE_MODIFIERS:
            shape = SHAPE_MODIFIERS[w]
        k += 1
    if head is None:
        if colour is None:
            return None
        return _Ref(colour, None, "", i, j)
    kind: str | None = KIND_WORDS[head]
    if kind == "part":
        kind = shape
    elif kind == "one":
        kind = None
    ref = _Ref(colour, kind, head, i, k)
    # "the drawer with the black handle", "the square slot of the blue base", "its socket on the red board"
    if k + 1 < len(tok) and tok[k] in ("of", "with", "on"):
        other = _ref_at(tok, k + 1)
        if other is not None and not other.pronoun:
            merged = _merge(ref, other, tok[k])
            if merged is not None:
                return merged
    return ref


def _merge(a: _Ref, b: _Ref, word: str) -> _Ref | None:
    pair = (a.kind, b.kind)
    if pair == ("drawer", "drawer") and word in ("of", "with"):
        return _Ref(a.colour or b.colour, "drawer", "drawer", a.start, b.end)
    if pair in (("slot", "board"), ("slot", "slot")):
        return _Ref(a.colour or b.colour, "slot", "slot", a.start, b.end)
    if pair == ("socket", "board"):
        return _Ref(b.colour, "board", b.noun, a.start, b.end)
    if a.kind is None and a.colour is None and word == "of":  # "one of the two drawers"
        return _Ref(b.colour, b.kind, b.noun, a.start, b.end)
    return None


def _match(tok: Sequence[str], i: int, table: dict[tuple[str, ...], str]) -> tuple[str, int] | None:
    for phrase in sorted(table, key=len, reverse=True):
        if tuple(tok[i:i + len(phrase)]) == phrase:
            return table[phrase], i + len(phrase)
    return None


# ----------------------------------------------------------------------------- clauses


@dataclass
class _Clause:
    words: list[str]
    family: str | None = None
    refs: list[_Ref] = field(default_factory=list)
    relation: tuple[str, int] | None = None
    """(relation, index of the first reference after it)."""
    direction: str | None = None
    toward: bool = False
    distance_m: float | None = None
    copula: bool = False
    condition: bool = False
    reverse: bool = False
    position: str | None = None


def _split(tok: Sequence[str]) -> tuple[list[list[str]], bool]:
    """Clauses of the goal and whether ORDER words give the order."""
    clauses: list[list[str]] = [[]]
    ordered = False
    for i, t in enumerate(tok):
        nxt = tok[i + 1] if i + 1 < len(tok) else ""
        if t in ORDER_WORDS and not (t == "next" and nxt == "to") and not (t == "after" and nxt == "that"):
            if t in ("first", "firstly", "then", "finally", "lastly", "afterwards", "last") or (
                    t == "order" and i > 0 and tok[i - 1] in ("this", "that", "in")):
                ordered = True
        if t in _SEPARATORS or t == "and" or (t in ORDER_SPLIT and not (t == "next" and nxt == "to")):
            clauses.append([])
            continue
        clauses[-1].append(t)
    return [c for c in clauses if c], ordered


def _read_clause(words: list[str]) -> _Clause:
    c = _Clause(words)
    tail = len(words)
    for k, w in enumerate(words):
        if w in TAIL_WORDS or (w == "by" and k + 1 < len(words) and words[k + 1] in ("its", "their", "colour", "color")):
            tail = k
            break
    joined = " ".join(words)
    c.reverse = bool(re.search(r"\bfrom the top\b|\btop (?:to|down)\b", joined))
    if "bottom" in words:
        c.position = "bottom"
    elif "top" in words and not re.search(r"\btop of\b", joined):
        c.position = "top"
    i = 0
    if words and words[0] in CONDITIONS:
        c.condition = True
    while i < tail:
        w = words[i]
        if c.family is None and w in COPULAS and not c.condition:
            c.copula = True
        if c.family is None and not c.copula and not c.condition and w in VERB_OF and not (
                w == "water" and c.refs) and not (w == "tower" and i > 0):
            fam = VERB_OF[w]
            # "push in" / "slide in" a drawer closes it; "slide out" opens it
            if fam == "push" and i + 1 < len(words) and words[i + 1] == "in":
                fam = "close"
            c.family = fam
            i += 1
            continue
        if NUMBER.match(w) and i + 1 < len(words) and words[i + 1] in UNITS_M:
            c.distance_m = float(w) * UNITS_M[words[i + 1]]
            i += 2
            continue
        d = _match(words, i, DIRECTIONS)
        if d is not None and not (w == "back" and c.family != "push"):
            c.direction = c.direction or d[0]
            i = d[1]
            continue
        if w in ("toward", "towards"):
            c.toward = True
            i += 1
            continue
        r = _match(words, i, RELATIONS)
        if r is not None and not (w == "in" and i + 1 < len(words) and words[i + 1] in ("this", "that", "order")):
            rel, j = r
            if rel == "on" and j < len(words) and words[j] in ("top", "bottom") and not (
                    j + 1 < len(words) and words[j + 1] == "of"):
                i = j
                continue
            if c.relation is None:
                c.relation = (rel, len(c.refs))
            i = j
            continue
        ref = _ref_at(words, i)
        if ref is not None and ref.end <= tail:
            c.refs.append(ref)
            i = ref.end
            continue
        i += 1
    return c


# ----------------------------------------------------------------------------- the goal


class _Reader:
    """Reads clauses into steps, keeping what "it" and the elided verb refer to."""

    def __init__(self, text: str, clauses: list[_Clause]):
        self.text = text
        self.clauses = clauses
        self.steps: list[GoalStep] = []
        self.stack: list[ObjectRef] = []
        self.last: ObjectRef | None = None
        self.family: str | None = None
        self.searched: ObjectRef | None = None
        self.matching = False
        self.stack_from_top = False
        named = [r for c in clauses for r in c.refs if r.colour is not None and r.kind is not None]
        self.named = named

    def fail(self, clause: _Clause, why: str) -> GoalError:
        return GoalError(f"goal {self.text!r}: cannot use the words {' '.join(clause.words)!r}: {why}; "
                         + understood())

    def resolve(self, r: _Ref, clause: _Clause, want: tuple[str, ...] = ()) -> ObjectRef:
        """The object a reference names (colour and kind filled from the goal's other mentions)."""
        if r.pronoun:
            if self.last is None:
                raise self.fail(clause, f"{r.noun!r} refers to nothing named before it")
            return self.last
        kind, colour = r.kind, r.colour
        if kind is None:  # "the red one", "the red, blue and green blocks"
            alike = [n.kind for n in self.named if n.colour == colour and n.kind is not None
                     and (not want or n.kind in want)]
            kind = alike[0] if alike else (want[0] if want else "block")
        if kind in ("socket",):
            kind = "board"
        if colour is None and kind not in ("table",):
            same = {n.colour for n in self.named if n.colour is not None
                    and (n.kind == kind or (kind == "board" and n.kind == "socket"))}
            if kind == "drawer" and self.last is not None and self.last.kind == "drawer":
                colour = self.last.colour
            elif len(same) == 1:
                colour = same.pop()
            elif kind == "pot":
                colour = None
            elif kind == "block" and self.last is not None and self.last.kind == "block":
                colour = self.last.colour
            else:
                which = f" ({', '.join(sorted(str(s) for s in same))})" if same else ""
                raise self.fail(clause, f"which {r.noun or kind}? name its colour{which}")
        return ObjectRef(colour, kind, r.noun if kind == "cup" else "")

    def add(self, step: GoalStep) -> None:
        if step not in self.steps:
            self.steps.append(step)

    def read(self) -> None:
        for c in self.clauses:
            if c.condition:
                if c.refs:
                    self.searched = self.resolve(c.refs[0], c)
                continue
            if c.copula and c.family is None:
                if "hidden" in c.words and c.refs and c.refs[0].kind in ("block", None):
                    self.searched = self.resolve(c.refs[0], c)
                continue
            fam = c.family
            if fam is None:
                if not c.refs:
                    continue  # only manner words ("all the way", "gently")
                fam = "stack" if self.family == "stack" and c.relation is None else self.family
                if fam is None and c.relation is not None:
                    fam = "place"
                if fam is None:
                    raise self.fail(c, "no verb says what to do with it")
            else:
                self.family = fam if fam not in ("pick", "manner", "assemble", "sort") else self.family
            getattr(self, f"_{fam}")(c)
        if self.stack:
            if self.stack_from_top:
                self.stack.reverse()
            for lower, upper in zip(self.stack[:-1], self.stack[1:]):
                self.add(GoalStep("place", upper, "on", lower))
        if self.matching:
            kind = next((n for n in self.named if n.kind == "cup"), None)
            for n in self.named:
                if n.kind == "block" and kind is not None and not any(s.obj == n for s in self.steps):
                    self.add(GoalStep("place", ObjectRef(n.colour, "block"), "into",
                                      ObjectRef(n.colour, "cup", kind.noun)))

    # --------------------------------------------------------------------- families
    def _obj_and_target(self, c: _Clause) -> tuple[ObjectRef | None, ObjectRef | None, str | None]:
        rel, split = c.relation if c.relation is not None else (None, len(c.refs))
        before, after = c.refs[:split], c.refs[split:]
        obj = self.resolve(before[0], c) if before else (self.last if rel is not None else None)
        # where a thing is taken from ("out of the drawer") need not say which one
        target = self.resolve(after[0], c) if after and rel != "from" else None
        return obj, target, rel

    def _place(self, c: _Clause) -> None:
        obj, target, rel = self._obj_and_target(c)
        if obj is None:
            raise self.fail(c, "it names nothing to move")
        self.last = obj
        if rel == "from" or (target is not None and target.kind == "table") or (target is None and rel is None
                                                                                 and c.direction is None):
            if c.family == "place" and target is None and rel is None and "down" not in c.words \
                    and "back" not in c.words:
                raise self.fail(c, f"it does not say where the {obj.name} goes (on / next to / into something)")
            return
        if target is None and c.direction is not None:
            self._push(c)
            return
        if target is None:
            raise self.fail(c, f"it does not say what the {obj.name} goes {rel}")
        if target == obj:
            raise self.fail(c, f"it puts the {obj.name} on itself")
        if obj.kind == "can" and target.kind == "pot":
            self.add(GoalStep("pour", obj, "over", target))
        elif obj.kind == "bar" and target.kind == "u" and rel in ("on", "across"):
            self.add(GoalStep("place", obj, "across", target))
        elif target.kind in ("board",) and obj.kind in ("u", "bar", "arch"):
            self.add(GoalStep("insert", obj, "into", target))
        elif target.kind == "slot" or (target.kind == "board" and obj.kind == "block"):
            self.add(GoalStep("insert", obj, "into", ObjectRef(target.colour, "slot")))
        elif target.kind == "cup" and rel in ("on", "into"):
            self.add(GoalStep("place", obj, "into", target))
        elif rel == "across":
            raise self.fail(c, "only a bar is laid across a U-shaped part")
        else:
            self.add(GoalStep("place", obj, rel or "on", target))

    def _pick(self, c: _Clause) -> None:
        obj, target, rel = self._obj_and_target(c)
        if rel is not None and rel != "from" and target is not None:
            self._place(c)
            return
        if obj is not None:
            self.last = obj

    def _insert(self, c: _Clause) -> None:
        obj, target, _ = self._obj_and_target(c)
        if obj is None:
            raise self.fail(c, "it names nothing to insert")
        self.last = obj
        if target is None or target.kind not in ("slot", "board"):
            want = ("board",) if obj.kind in ("u", "bar", "arch") else ("slot", "board")
            found = [n for n in self.named if n.kind in want or (n.kind == "socket" and "board" in want)]
            if not found:
                raise self.fail(c, f"it does not say which slot or board the {obj.name} goes into")
            target = ObjectRef(found[0].colour, "board" if found[0].kind in ("socket", None) else str(found[0].kind))
        if obj.kind == "block":
            target = ObjectRef(target.colour, "slot")
        elif obj.kind in ("u", "bar", "arch"):
            target = ObjectRef(target.colour, "board")
        else:
            raise self.fail(c, f"a {obj.name} is not inserted into anything")
        self.add(GoalStep("insert", obj, "into", target))

    def _open(self, c: _Clause) -> None:
        self._drawer(c, "open")

    def _close(self, c: _Clause) -> None:
        self._drawer(c, "close")

    def _drawer(self, c: _Clause, verb: str) -> None:
        refs = [r for r in c.refs if r.kind in ("drawer", None) and not r.pronoun] or c.refs
        if not refs:
            raise self.fail(c, f"it does not say which drawer to {verb}")
        obj = self.resolve(refs[0], c, ("drawer",))
        if obj.kind != "drawer":
            raise self.fail(c, f"only a drawer is {verb}ed, not the {obj.name}")
        self.last = obj
        self.add(GoalStep(verb, obj))

    def _pour(self, c: _Clause) -> None:
        cans = [self.resolve(r, c) for r in c.refs if r.kind == "can" or r.pronoun]
        pots = [self.resolve(r, c) for r in c.refs if r.kind == "pot"]
        named_cans = [n for n in self.named if n.kind == "can"]
        can = cans[0] if cans else (ObjectRef(named_cans[0].colour, "can") if named_cans else None)
        if can is None or can.kind != "can":
            raise self.fail(c, "it names no watering can to pour with")
        pot = pots[0] if pots else ObjectRef(next((n.colour for n in self.named if n.kind == "pot"), None), "pot")
        self.add(GoalStep("pour", can, "over", pot))

    def _push(self, c: _Clause) -> None:
        if not c.refs:
            raise self.fail(c, "it names nothing to push")
        obj = self.resolve(c.refs[0], c)
        self.last = obj
        if obj.kind == "drawer":
            self.add(GoalStep("close", obj))
            return
        target = self.resolve(c.refs[1], c) if len(c.refs) > 1 else None
        rel = c.relation[0] if c.relation else None
        if target is not None and rel in ("next_to", "on", "into", "across"):
            self._place(c)
            return
        if c.distance_m is not None and not PUSH_RANGE_M[0] <= c.distance_m <= PUSH_RANGE_M[1]:
            raise self.fail(c, f"a push of {c.distance_m * 100:g} cm is outside {PUSH_RANGE_M[0] * 100:g}-"
                               f"{PUSH_RANGE_M[1] * 100:g} cm")
        if c.direction is None and not (c.toward and target is not None):
            raise self.fail(c, "it does not say which way to push (left, right, away, toward the camera, "
                               "toward <object>)")
        direction = c.direction if c.direction is not None else "toward"
        self.add(GoalStep("push", obj, None, target if direction == "toward" else None, direction, c.distance_m))

    def _stack(self, c: _Clause) -> None:
        if c.relation is not None and c.relation[0] in ("on", "next_to", "into", "across") and \
                len(c.refs) > c.relation[1] and c.relation[1] > 0:
            self._place(c)
            return
        items = [self.resolve(r, c, ("block",)) for r in c.refs if r.colour is not None]
        self.stack_from_top = self.stack_from_top or c.reverse
        for it in items:
            if it in self.stack:
                continue
            if c.position == "bottom":
                self.stack.insert(0, it)
            else:
                self.stack.append(it)
        if items:
            self.last = items[-1]

    def _assemble(self, c: _Clause) -> None:
        pass  # the board it names is found by the insert steps ("its socket")

    def _sort(self, c: _Clause) -> None:
        self.matching = self.matching or any(w in c.words for w in ("matching", "same", "own", "colour", "color"))

    def _manner(self, c: _Clause) -> None:
        pass


def parse_goal(text: str) -> GoalPlan:
    """Read a goal text into steps by the grammar of the module docstring.

    Raises:
        GoalError: a word outside the grammar, a clause it cannot use, or no step at all; the message
            names the words and what the grammar understands.
    """
    if not isinstance(text, str) or not text.strip():
        raise GoalError(f"the goal must be a non-empty text, got {text!r}; " + understood())
    tok = tokenize(text)
    unknown = sorted({t for t in tok if t not in VOCABULARY and t not in _SEPARATORS and not NUMBER.match(t)},
                     key=tok.index)
    if unknown:
        raise GoalError(f"goal {text!r}: cannot use the words {', '.join(repr(w) for w in unknown)}; "
                        + understood())
    words, ordered = _split(tok)
    reader = _Reader(text, [_read_clause(w) for w in words])
    reader.read()
    if not reader.steps:
        raise GoalError(f"goal {text!r} names no step the planner can do; " + understood())
    return GoalPlan(tuple(reader.steps), ordered and len(reader.steps) > 1, reader.searched, text=text)


def render_goal(plan: GoalPlan) -> str:
    """The plan in the grammar's words: ``parse_goal(render_goal(p)) == p`` for a plan without a search."""
    parts = [s.description for s in plan.steps]
    return (", then " if plan.ordered else ", and ").join(parts) + "."


# ----------------------------------------------------------------------------- what the camera sees

HANDLE_MIN_PIXELS = 40
"""A drawer handle or a watering can with fewer mask pixels than this is not in view."""


def in_view(obs: Observation, ref: ObjectRef) -> bool:
    """The camera sees ``ref`` (colour masks and depth, by kind); the table is always there."""
    if ref.kind == "table":
        return True
    if ref.colour is None:
        return ref.kind == "pot" and _white_prop_seen(obs)
    if ref.kind == "block":
        return perceive_object(obs, ref.name, ref.colour) is not None
    if ref.kind in ("cup", "slot"):
        return perceive_receptacle(obs, ref.name) is not None
    if ref.kind in ("drawer", "can"):
        return int(colour_mask(obs.rgb, ref.colour).sum()) >= HANDLE_MIN_PIXELS
    if ref.kind == "pot":
        return _white_prop_seen(obs) if ref.colour == "white" else int(colour_mask(obs.rgb, ref.colour).sum()) > 0
    if ref.kind in ("u", "bar", "arch"):
        return perceive_part(obs, ref.kind, ref.colour) is not None
    if ref.kind == "board":
        return perceive_board(obs, ref.colour) is not None
    return False


def _white_prop_seen(obs: Observation) -> bool:
    return int(low_prop_mask(obs, colour_mask(obs.rgb, "white")).sum()) >= MIN_PROP_PIXELS


def check_in_view(plan: GoalPlan, obs: Observation) -> None:
    """Refuse a plan naming an object the camera does not see (a searched object may be hidden).

    Raises:
        GoalError: naming the unseen objects and the coloured objects in view.
    """
    missing = [r.name for r in plan.objects() if r != plan.searched and not in_view(obs, r)]
    if missing:
        seen = sorted(perceive_blocks(obs))
        raise GoalError(f"goal {plan.text!r}: the camera does not see the {', the '.join(missing)}; coloured "
                        f"objects in view: {', '.join(seen) if seen else 'none'}; " + understood())


def understand_goal(text: str, obs: Observation) -> GoalPlan:
    """``parse_goal`` then ``check_in_view``: the plan of a goal whose objects are all in view."""
    plan = parse_goal(text)
    check_in_view(plan, obs)
    return plan


def step_families(plan: GoalPlan) -> set[str]:
    """Which offline planning branch each step needs: "stack", "receptacle", "drawer", "pour",
    "assembly", "close" or "push" (a push, or a placement next to something)."""
    out = set()
    for s in plan.steps:
        if s.verb == "open":
            out.add("drawer")
        elif s.verb == "close":
            out.add("close")
        elif s.verb == "pour":
            out.add("pour")
        elif s.obj.kind in ("u", "bar", "arch"):
            out.add("assembly")
        elif s.verb == "insert" or (s.verb == "place" and s.relation == "into"):
            out.add("receptacle")
        elif s.verb == "place" and s.relation == "on":
            out.add("stack")
        else:
            out.add("push")
    return out


OFFLINE_BRANCHES = ("stack", "receptacle", "drawer", "pour", "assembly")
"""The offline planner's branches; a goal's steps must all fall in one (a search: drawers and one placement)."""


def offline_branch(plan: GoalPlan) -> str:
    """The one offline planning branch that plans all of ``plan``'s steps.

    Raises:
        GoalError: the steps need more than one branch, or one the offline planner lacks.
    """
    fams = step_families(plan)
    if fams == {"drawer", "receptacle"} and plan.searched is not None and \
            [s.obj for s in plan.steps if s.verb != "open"] == [plan.searched]:
        return "drawer"  # open drawers to find the hidden block, then put it away
    if len(fams) == 1 and next(iter(fams)) in OFFLINE_BRANCHES:
        return next(iter(fams))
    lacking = sorted(fams - set(OFFLINE_BRANCHES))
    why = (f"it does not plan {' or '.join(lacking)} steps offline" if lacking else
           f"it plans one kind of goal at a time, and these steps mix {', '.join(sorted(fams))}")
    raise GoalError(f"goal {plan.text!r}: the offline planner understands it ({render_goal(plan)}) but {why}; "
                    "give the steps as separate goals (with --vlm openai the VLM reads any goal as is)")


def distance_between(a: np.ndarray, b: np.ndarray) -> float:
    """Horizontal distance of two (3,) points, metres."""
    return float(np.linalg.norm(np.asarray(a)[:2] - np.asarray(b)[:2]))


__all__ = [
    "COLOURS", "COLOUR_SYNONYMS", "GoalPlan", "GoalStep", "ObjectRef", "Ordering", "PUSH_DIRECTIONS",
    "check_in_view", "in_view", "offline_branch", "parse_goal", "render_goal", "step_families", "tokenize", "understand_goal",
    "understood",
]
