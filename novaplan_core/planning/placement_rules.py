"""Offline planning for goals that put blocks into containers or slots (colour sorting, insertion).

The goal text names the pairs: "... the red block into the red cup ..." or "... the red
block ... into the slot of the blue base" explicitly, or
"... into the cup of its (own / matching / same) colour" for every block colour it
names. Whether a pair is done is read from the camera: the block's visible points lie
within the receptacle's rim outline and its top is where a block standing on the
opening's floor has it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from novaplan_core.perception.props import KINDS, PerceivedReceptacle
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.perception.segmentation import HSV_RANGES
from novaplan_core.priors.blocks import BLOCK_SIZE

INSIDE_MARGIN_M = 0.004
"""A block counts as inside when its centre is this far within the rim's outline, metres."""
SEATED_TOP_TOLERANCE_M = 0.012
"""... and its top at most this far above a block standing on the opening's floor (a block wedged
tilted or perched on the rim stands 2-3 cm higher), metres."""
_COLOURS = "|".join(HSV_RANGES)
_PAIR = re.compile(rf"\b({_COLOURS}) block\b[^.;]*?\b(?:in|into|inside)\b[^.;]*?\b({_COLOURS}) ({'|'.join(KINDS)})\b")
_PAIR_OF = re.compile(rf"\b({_COLOURS}) block\b[^.;]*?\b(?:in|into|inside)\b[^.;]*?\b({'|'.join(KINDS)}) of the ({_COLOURS})\b")
_MATCH = re.compile(rf"\b({'|'.join(KINDS)})s?\b[^.;]*\b(?:its|their|matching|same|own)\b[^.;]*\bcolou?r", re.I)


@dataclass(frozen=True)
class Placement:
    """One block into one receptacle."""

    block: str
    """E.g. "red block"."""
    into: str
    """E.g. "red cup" or "blue slot"."""

    @property
    def kind(self) -> str:
        return self.into.split()[-1]


def placement_goal(goal: str) -> list[Placement]:
    """The goal's block -> receptacle pairs, in the order named; [] when it names none."""
    low = goal.lower()
    pairs = [Placement(f"{b} block", f"{c} {k}") for b, c, k in _PAIR.findall(low)]
    pairs += [Placement(f"{b} block", f"{c} {k}") for b, k, c in _PAIR_OF.findall(low)
              if Placement(f"{b} block", f"{c} {k}") not in pairs]
    m = _MATCH.search(low)
    if m is not None:
        kind = m.group(1).lower()
        for colour in re.findall(rf"\b({_COLOURS})\b", low):
            p = Placement(f"{colour} block", f"{colour} {kind}")
            if p not in pairs:
                pairs.append(p)
    return pairs


def is_inside(block: PerceivedObject, receptacle: PerceivedReceptacle) -> bool:
    """The block rests in the receptacle: centre within the rim outline, not perched on the rim."""
    c, s = np.cos(receptacle.yaw_rad), np.sin(receptacle.yaw_rad)
    d = block.centroid[:2] - receptacle.centre[:2]
    local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    hx, hy = receptacle.half_extent
    within = abs(local[0]) < hx - INSIDE_MARGIN_M and abs(local[1]) < hy - INSIDE_MARGIN_M
    if receptacle.floor_seen:
        return bool(within and block.top_z <= receptacle.floor_z + BLOCK_SIZE + SEATED_TOP_TOLERANCE_M)
    # the block hides the floor (a tight fit): it must at least sink half its height below the rim
    return bool(within and block.top_z <= receptacle.rim_z + 0.5 * BLOCK_SIZE)


def placement_action(block: str, into: str) -> str:
    """The action text for one placement (a human hand; the kind of receptacle picks the verb)."""
    if into.endswith("slot"):
        return (f"Reach to the {block}, grasp it from the top, lift it, carry it above the {into}, turn it square "
                f"to the {into} and insert it straight down into the {into} until it rests on the bottom.")
    return (f"Reach to the {block}, grasp it from the top, lift it, carry it above the {into}, and lower it "
            f"straight down into the {into} until it rests on the bottom.")


_DRAWER = re.compile(rf"\b({_COLOURS}) handle\b")


def drawer_goal(goal: str) -> list[str]:
    """Drawers the goal asks to pull open, by handle colour in the order named ("green drawer"); [] if none."""
    low = goal.lower()
    if "drawer" not in low or not re.search(r"\b(pull|open)", low):
        return []
    out: list[str] = []
    for colour in _DRAWER.findall(low):
        if f"{colour} drawer" not in out:
            out.append(f"{colour} drawer")
    return out


def drawer_action(drawer: str) -> str:
    """The action text for pulling one drawer open by its handle."""
    colour = drawer.split()[0]
    return (f"Grasp the {colour} handle of the {drawer} and pull the drawer straight out until it is almost "
            "fully open, then let go of the handle.")


_CAN = re.compile(rf"\b({_COLOURS}) watering can\b")


def pour_goal(goal: str) -> str | None:
    """The watering can the goal asks to pour with ("cyan watering can"), or None."""
    low = goal.lower()
    m = _CAN.search(low)
    return f"{m.group(1)} watering can" if m is not None and re.search(r"\b(water|pour|tilt)", low) else None


def pour_action(can: str) -> str:
    """The action text for watering the plant with the can."""
    return (f"Pick up the {can} by its handle, carry it over the plant pot, tilt it so that water pours from "
            "the spout onto the plant, tilt it back, and set it down upright on the table.")
