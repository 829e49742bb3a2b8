"""The roles the episode loop acts through, as protocols: the cell (robot + camera), its controller,
the imaginer, the hand estimator, and the two roles only a simulator fills (ground truth, injection).

The loop builds none of them. The composition root (``app/``, ``backends.registry``) hands it a
``Cell``; the cell supplies the roles it owns (``Cell.roles``), and any role given to the loop
explicitly (an imaginer from the registry, a hand-flow service) replaces the cell's. The
simulated world (``sim.world.SimWorld``) is one ``Cell``.

``Evaluator`` reports ground truth into the episode's records and summary; nothing the loop
decides reads it. ``Injector`` injects failures for recovery demos; the critic has to notice
them from the camera.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import mujoco
import numpy as np

from novaplan_core.planning.imagination import Imaginer
from novaplan_core.robot.controller import ArmController
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.types import Observation, Rollout


class Task(Protocol):
    """What the loop knows of a task: its name, the goal text the planner reads, its step count."""

    name: str
    goal: str
    steps_total: int


class HandJoints(Protocol):
    """A hand estimate of a rollout: 21 joints per frame (``geometry.hand_model`` order)."""

    @property
    def joints(self) -> np.ndarray:
        """(T, 21, 3) joint positions, camera frame, metres up to the estimator's unknown size (NaN where not seen)."""
        ...

    @property
    def valid(self) -> np.ndarray:
        """(T,) bool: the hand was found in that frame."""
        ...


class RolloutHandEstimator(Protocol):
    """Estimates the hand in a rollout from its frames and what the video model reported with them."""

    def estimate(self, rollout: Rollout, T_world_cam: np.ndarray, seed: int = 0) -> HandJoints:
        """The hand in every frame of ``rollout`` (``T_world_cam``: (4, 4) camera to world)."""
        ...


class Evaluator(Protocol):
    """Ground truth of the running episode: reports, never decides."""

    def reset(self) -> None:
        """Forget what was watched (a new episode)."""
        ...

    def watch(self) -> None:
        """Called on every controller tick (>= 10 Hz) while a step executes: record what success needs."""
        ...

    def steps_succeeded(self) -> int:
        """How many of the task's steps hold now."""
        ...


class Injector(Protocol):
    """Failures injected into the cell during chosen steps (``sim.injection.Injector``)."""

    def at(self, step: int) -> object | None:
        """The injection planned for ``step``, or None."""
        ...

    def begin_step(self, step: int, body: str) -> None: ...

    def on_tick(self, controller: Any) -> dict | None:
        """Fire during the motion if due; the record of what fired, or None."""
        ...

    def end_step(self) -> None: ...

    def after_step(self, step: int, body: str, support: str | None) -> dict | None:
        """Fire after the motion if due; the record of what fired, or None."""
        ...


@dataclass(frozen=True)
class CellRoles:
    """What a cell supplies to one episode besides its observations."""

    controller: ArmController
    """Runs the validated trajectories."""
    hand_estimator: RolloutHandEstimator
    """Hand estimates when no hand-flow service is given."""
    evaluator: Evaluator | None = None
    """Ground truth (a simulator's); None: the episode's success is what verification found."""
    injector: Injector | None = None
    """Failure injection (a simulator's); None: nothing is injected."""


class Cell(Protocol):
    """The robot cell the loop observes and acts in: an FR3, its camera and the table."""

    model: mujoco.MjModel
    """The compiled model of the arm (and the cell) that the kinematics is built from."""
    scene: Any
    """The cell's object model (object kinds, bodies): names the operator may use, and the collision
    world of the safety check until that is built from perception."""
    data: Any
    """The cell's live physics state, which episode resume snapshots (a simulator's ``MjData``)."""
    lock: Any
    """Guards ``data`` (a context manager)."""
    mirrors_external_robot: bool
    """With an external robot (the file handoff): True, the cell also executes each step itself (a simulated
    twin); False, only the external robot moves and its observations are the cell's."""

    def observe(self) -> Observation:
        """The current RGB-D frame and arm state."""
        ...

    def copy_data(self) -> Any:
        """An opaque snapshot of the cell's state for the imaginer (a simulated video model renders from it)."""
        ...

    def start_episode(self, task: Task, seed: int) -> None:
        """Bring the cell to the task's start for ``seed`` (a simulator lays the task's scene out)."""
        ...

    def roles(self, task: Task, kin: Fr3Kinematics, *, injections: Sequence[object], seed: int) -> CellRoles:
        """The roles this cell owns for one episode of ``task``."""
        ...

    def default_imaginer(self) -> Imaginer:
        """The imaginer to use when the composition root gave none."""
        ...


__all__ = ["Cell", "CellRoles", "Evaluator", "HandJoints", "Injector", "RolloutHandEstimator", "Task"]
