"""The receptacles' poses remembered over an episode: fixed props seen while nothing covers them.

Containers and slot bases are fixtures: they never move. A block resting on one, or wedged on a
slot's rim, hides part of its rim and opening, and ``perceive_receptacle`` then reads the outline
off by centimetres (measured: 4 cm for a block tilted on a slot's rim). So, as the assembly
planner keeps its board's socket map, ``ReceptacleMap`` keeps each receptacle's last view in which
no block lay over it and answers with that one while a block does; a clear view replaces it.
"""

from __future__ import annotations

import numpy as np

from novaplan_core.perception.props import PerceivedReceptacle, perceive_receptacle
from novaplan_core.perception.scene_state import PerceivedObject, perceive_blocks
from novaplan_core.perception.segmentation import colour_of
from novaplan_core.types import Observation

COVER_MARGIN_M = 0.01
"""A block point within this of a receptacle's outline (xy) counts as lying over it, metres."""
COVER_MIN_POINTS = 5
"""A block covers a receptacle when at least this many of its points lie over the outline."""


def covering_blocks(receptacle: PerceivedReceptacle, blocks: dict[str, PerceivedObject]) -> list[str]:
    """Colours of the blocks lying over (in, on or against) ``receptacle``'s outline.

    A block of the receptacle's own colour is left out: a full-saturation slot base is inside its
    colour's block mask and would cover itself.

    Args:
        receptacle: the receptacle's outline (world frame, metres).
        blocks: perceived blocks by colour.
    """
    own = colour_of(receptacle.name)
    c, s = np.cos(receptacle.yaw_rad), np.sin(receptacle.yaw_rad)
    R = np.array([[c, s], [-s, c]])
    rim = np.array(outline_half_extent(receptacle)) + COVER_MARGIN_M
    out = []
    for colour, block in blocks.items():
        if colour == own or not len(block.points):
            continue
        local = (block.points[:, :2] - receptacle.centre[:2]) @ R.T
        over = np.all(np.abs(local) <= rim, axis=1)
        if int(over.sum()) >= COVER_MIN_POINTS:
            out.append(colour)
    return out


def outline_half_extent(receptacle: PerceivedReceptacle) -> tuple[float, float]:
    """Half sizes of the receptacle's footprint (the rim's outline), metres.

    ``PerceivedReceptacle.half_extent`` is a slot's hole, not its base: the base's outline is taken
    from its points then.
    """
    c, s = np.cos(receptacle.yaw_rad), np.sin(receptacle.yaw_rad)
    R = np.array([[c, s], [-s, c]])
    local = np.abs((receptacle.points[:, :2] - receptacle.centre[:2]) @ R.T)
    if not len(local):
        return receptacle.half_extent
    hx, hy = np.percentile(local, 98, axis=0)
    return max(float(hx), receptacle.half_extent[0]), max(float(hy), receptacle.half_extent[1])


class ReceptacleMap:
    """Each receptacle's pose from its last clear view (no block over it), for one episode."""

    def __init__(self) -> None:
        self._kept: dict[str, PerceivedReceptacle] = {}
        self._from_memory: dict[str, bool] = {}

    def see(self, obs: Observation, name: str, blocks: dict[str, PerceivedObject] | None = None
            ) -> PerceivedReceptacle | None:
        """The receptacle called ``name`` in ``obs``: this view when nothing covers it, else the kept one.

        A clear view replaces the kept one; so does any view while none is kept. A covered view with
        nothing kept is returned as it is (the best there is).

        Args:
            obs: a live observation (never a generated frame).
            name: e.g. "blue slot", "yellow cup".
            blocks: the blocks perceived in ``obs`` (perceived here when None).

        Raises:
            PerceptionError: ``name`` names no colour or no receptacle kind.
        """
        live = perceive_receptacle(obs, name)
        kept = self._kept.get(name)
        blocks = perceive_blocks(obs) if blocks is None else blocks
        covered = any(covering_blocks(r, blocks) for r in (live, kept) if r is not None)
        use_live = kept is None or (live is not None and not covered)
        self._from_memory[name] = not use_live
        if not use_live:
            return kept
        if live is not None:
            self._kept[name] = live
        return live

    def remembered(self, name: str) -> bool:
        """Whether the last ``see`` of ``name`` answered with the kept view (a block covered the live one
        or it was not seen)."""
        return self._from_memory.get(name, False)

    def kept(self, name: str) -> PerceivedReceptacle | None:
        """The kept view of ``name``, if any."""
        return self._kept.get(name)
