"""What an action text asks of the object's orientation: a set turn, or an alignment with something.

The words are the planner's ("give it a quarter turn", "turn it square to the blue slot"); the
planner, the scorer and any video model read them with these same rules, so a turn the planner
asks for is the turn the scorer expects to see.
"""

from __future__ import annotations

import re

_TURN_RE = re.compile(r"\b(half|quarter)?[ -]?turn|\brotat(e|ing)\b|\btwist", re.IGNORECASE)
_ALIGN_RE = re.compile(r"\b(square|align(?:ed)?|line (?:it )?up)\b(?:\s+it)?\s+(?:to|with)\b", re.IGNORECASE)


def asks_alignment(action: str) -> bool:
    """Whether the action turns the object only to line it up with something ("turn it square to the slot",
    "align it with the socket"): a turn of whatever size the alignment needs, not a set angle."""
    return _ALIGN_RE.search(action) is not None


def requested_turn_deg(action: str) -> float:
    """Yaw the action asks for: a half turn is 180 degrees, any other turn or rotation 90; an alignment
    (``asks_alignment``) asks for no set angle, 0."""
    if asks_alignment(action):
        return 0.0
    m = _TURN_RE.search(action)
    if m is None:
        return 0.0
    return 180.0 if (m.group(1) or "").lower() == "half" else 90.0


__all__ = ["asks_alignment", "requested_turn_deg"]
