"""Hidden object search: a block is shut in one of two drawers; find it and put it into a cup.

The goal fixes the search order: the black drawer first, then the green one. Steps, in order:

1. open the black drawer;
2. (only when the block is in the green drawer) open the green drawer;
3. the block is in the white cup.

So ``steps_total`` is 2 when the seed hides the block in the black drawer and 3 when in the green one.
A drawer's step stays done once it was seen open (at any ``watch`` tick or ``steps_succeeded`` call):
closing an empty drawer after looking is no regression. The block in the cup completes every step.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.sim.props import Container, DrawerUnit
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.tasks.layouts import Item, footprint_local, place, pose
from novaplan_core.sim.tasks.predicates import block_in_container, drawer_open
from novaplan_core.sim.tasks.scene_task import PropTask, task_rng
from novaplan_core.sim.world import SimWorld
from novaplan_core.tasks import declared

SEARCH_ORDER = ("black", "green")
"""Drawer handle colours in the order the goal says to search them. The green handle is inside the
green block mask: the block is red."""
BLOCK = "block_red"
"""The hidden block."""
CUP = "cup_white"
"""Where the found block goes."""
DRAWER_X = (0.40, 0.46)
"""Range of the cabinets' centre x, world frame, metres."""
DRAWER_ABS_Y = (0.145, 0.19)
"""Range of |y| of the cabinets' centres, metres: one on each side, each opening outward (away from
the other), so both fronts face the camera's image edges."""
DRAWER_YAW_JITTER_DEG = 6.0
"""The opening direction is +-90 deg turned by up to +- this, degrees."""
CUP_REGION = ((0.58, 0.65), (-0.10, 0.10))
"""((x range), (y range)) of the cup's centre, metres: behind the cabinets, between them."""
IN_DRAWER_X = (0.04, 0.06)
"""Range of the block's centre along the drawer's opening axis, drawer frame, metres: in its front
part (the front panel's inner face is at 98 mm), so once the drawer is open 80% (96 mm) the centre is
26-46 mm out past the cabinet front, clear for a top-down grasp."""
IN_DRAWER_Y = 0.03
"""The block's centre is within +- this across the drawer, metres."""
IN_DRAWER_YAW_DEG = 20.0
"""The block is turned by up to +- this from the drawer, degrees."""


class HiddenObjectSearch(PropTask):
    """Open the drawers in order until the red block turns up, then put it into the white cup."""

    name = "hidden_object_search"

    def __init__(self, seed: int):
        rng = task_rng(self.name, seed)
        self.seed = seed
        self.goal = declared(self.name).goal
        black_side = float(rng.choice([-1.0, 1.0]))
        sides = {"black": black_side, "green": -black_side}
        self.hidden_in = f"drawer_{SEARCH_ORDER[int(rng.integers(2))]}"
        """Name of the drawer the block is in (ground truth; the planner is not told)."""
        items = []
        protos = {}
        for c in SEARCH_ORDER:
            s = sides[c]
            protos[c] = DrawerUnit(c, (0.0, 0.0), yaw_deg=90.0 * s)
            y = (min(s * a for a in DRAWER_ABS_Y), max(s * a for a in DRAWER_ABS_Y))
            items.append(Item(protos[c].name, footprint_local(protos[c]), DRAWER_X, y,
                              (90.0 * s - DRAWER_YAW_JITTER_DEG, 90.0 * s + DRAWER_YAW_JITTER_DEG)))
        cup = Container("white", (0.0, 0.0))
        items.append(Item(cup.name, footprint_local(cup), *CUP_REGION, (-15.0, 15.0)))
        at = place(items, rng)
        drawers = {c: replace(p, xy=at[p.name].xy, yaw_deg=at[p.name].yaw_deg) for c, p in protos.items()}
        self._blocks = ("red",)
        self._props = (*drawers.values(), replace(cup, xy=at[cup.name].xy, yaw_deg=at[cup.name].yaw_deg))
        unit = drawers[self.hidden_in[len("drawer_"):]]
        local = np.array([rng.uniform(*IN_DRAWER_X), rng.uniform(-IN_DRAWER_Y, IN_DRAWER_Y), 0.0])
        xy = np.array(unit.xy) + (unit.R_world_unit() @ local)[:2]
        yaw = unit.yaw_deg + float(rng.uniform(-IN_DRAWER_YAW_DEG, IN_DRAWER_YAW_DEG))
        self._layout = {BLOCK: pose(float(xy[0]), float(xy[1]), unit.floor_z + BLOCK_SIZE / 2, yaw)}
        self.search = tuple(f"drawer_{c}" for c in SEARCH_ORDER[:SEARCH_ORDER.index(unit.color) + 1])
        """Drawers to open, in order, up to and including the one holding the block."""
        self.steps_total = len(self.search) + 1
        self._seen_open: set[str] = set()

    def watch(self, world: SimWorld) -> None:
        """Note which drawers are open now (they stay counted as searched)."""
        for d in self.search:
            if drawer_open(world, d):
                self._seen_open.add(d)

    def reset_watch(self) -> None:
        """Forget which drawers were seen open."""
        self._seen_open.clear()

    def steps_succeeded(self, world: SimWorld) -> int:
        """All steps once the block is in the cup; else the drawers seen open, in SEARCH_ORDER."""
        if BLOCK not in world.scene.free_qpos_adr or CUP not in world.scene.props:
            raise ConfigError(f"the world is not this task's scene: it needs {BLOCK!r} and {CUP!r}; "
                              f"objects there: {sorted(world.scene.object_kinds)}")
        self.watch(world)
        if block_in_container(world, BLOCK, CUP):
            return self.steps_total
        n = 0
        for d in self.search:
            if d not in self._seen_open:
                break
            n += 1
        return n
