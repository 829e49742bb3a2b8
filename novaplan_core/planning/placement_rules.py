"""Offline planning for goals that put blocks into containers or slots, pull drawers or pour.

Which pairs a goal names is the goal grammar's (``planning.goal_grammar``); here is what a
pair is and whether it is done, read from the camera: the block's visible points lie within
the receptacle's rim outline and its top is where a block standing on the opening's floor
has it; and the action texts of these steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.perception.props import PerceivedReceptacle
from novaplan_core.perception.scene_state import PerceivedObject
from novaplan_core.priors.blocks import BLOCK_SIZE

INSIDE_MARGIN_M = 0.004
"""A block counts as inside when its centre is this far within the rim's outline, metres."""
SEATED_TOP_TOLERANCE_M = 0.012
"""... and its top at most this far above a block standing on the opening's floor (a block wedged
tilted or perched on the rim stands 2-3 cm higher), metres."""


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


def drawer_action(drawer: str) -> str:
    """The action text for pulling one drawer open by its handle."""
    colour = drawer.split()[0]
    return (f"Grasp the {colour} handle of the {drawer} and pull the drawer straight out until it is almost "
            "fully open, then let go of the handle.")


def pour_action(can: str) -> str:
    """The action text for watering the plant with the can."""
    return (f"Pick up the {can} by its handle, carry it over the plant pot, tilt it so that water pours from "
            "the spout onto the plant, tilt it back, and set it down upright on the table.")
