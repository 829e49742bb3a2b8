"""What the prop tasks share: a seeded arrangement (props and movable poses) and its scene."""

from __future__ import annotations

import zlib

import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.sim.props import Prop
from novaplan_core.sim.scene import BLOCK_COLORS, SceneModel, compile_scene


def task_rng(name: str, seed: int) -> np.random.Generator:
    """The layout generator of task ``name`` for ``seed`` (tasks draw independent layouts for one seed)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"task seed={seed!r} must be an integer >= 0")
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])


class PropTask:
    """Base of the tasks with props. A subclass fills ``_blocks``, ``_props`` and ``_layout`` in ``__init__``."""

    name: str
    goal: str
    steps_total: int
    seed: int
    _blocks: tuple[str, ...]
    """Block colour names of the scene (BLOCK_COLORS keys): a scene always has at least one block."""
    _props: tuple[Prop, ...]
    _layout: dict[str, np.ndarray]
    """Movable object name -> (7,) pose (position, quat wxyz), world frame, metres."""

    def props(self) -> tuple[Prop, ...]:
        """This seed's props, placed, in build order."""
        return self._props

    def block_colors(self) -> dict[str, tuple[float, float, float]]:
        """Colour name -> RGB of this scene's blocks."""
        return {c: BLOCK_COLORS[c] for c in self._blocks}

    def build_scene(self) -> SceneModel:
        """Compile this seed's scene: its blocks, then its props."""
        return compile_scene(block_colors=self.block_colors(), props=self._props)

    def layout(self) -> dict[str, np.ndarray]:
        """Movable object name -> (7,) initial pose (position, quat wxyz), world frame, metres."""
        return {k: v.copy() for k, v in self._layout.items()}

    def drawer_openings(self) -> dict[str, float]:
        """Initial opening of each drawer, metres (all closed unless a task says otherwise)."""
        return {p.name: float(getattr(p, "opening", 0.0)) for p in self._props if p.kind == "drawer"}
