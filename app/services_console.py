"""``novaplan console --backends services``: the console's episode through the handoff cell and the adapters.

The composition root of a services console, built from the same flags as ``novaplan run
--backends services`` (``app.services_run``: the same role defaults, ``services_roles``, and
per-role overrides): the cell is the file handoff (``backends.handoff_cell.HandoffCell``),
the task is the core's declaration (``DeclaredTask``), and every role comes from its adapter
(``backends.registry``). ``ConsoleApp`` receives one ``ServicesEpisode`` and builds its runner
from it; the console process imports no simulator on this path.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.services_run import DEFAULT_HANDOFF_DIR, services_roles
from novaplan_core.backends.handoff_cell import DeclaredTask, HandoffCell
from novaplan_core.backends.registry import (
    make_grasp_proposer,
    make_hand_estimator,
    make_imaginer,
    make_planner,
    make_robot_factory,
)
from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.tasks import TaskDeclaration, declared


@dataclass(frozen=True)
class ServicesEpisode:
    """What a services console runs its one episode on: the handoff cell, the declared task, the roles."""

    cell: HandoffCell
    """The robot cell behind the file handoff (its ``reset_robot`` starts the episode and reads the evaluation)."""
    declaration: TaskDeclaration
    """The task as the operator declares it (objects, goal, step count)."""
    roles: Mapping[str, str]
    """Backend of each role: video, depth, hand, grasp (``services_roles``)."""
    vlm: str
    """The planner's backend (``--vlm``: offline or openai)."""
    handoff_dir: Path
    """The handoff directory the controller watches."""
    handoff_wait_s: float
    """Longest wait for the controller's observation per step, seconds."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ServicesEpisode:
        """Build it from ``novaplan console``'s flags (``--backends services`` and the per-role overrides).

        Raises:
            ConfigError: ``--inject`` given (the controller's side injects failures), ``--robot`` other than
                handoff, or an unknown ``--task``.
        """
        if getattr(args, "inject", None):
            raise ConfigError(f"--inject {' '.join(args.inject)}: failures are injected into the simulated world, "
                              "which with --backends services lives in the controller's process, not the console's")
        if args.robot not in ("sim", "handoff"):
            raise ConfigError(f"--robot {args.robot}: --backends services executes through the file handoff")
        declaration = declared(args.task)
        handoff_dir = Path(args.handoff_dir or DEFAULT_HANDOFF_DIR)
        cell = HandoffCell(handoff_dir, declaration, wait_s=args.handoff_wait)
        return cls(cell, declaration, services_roles(args), args.vlm, handoff_dir, float(args.handoff_wait))

    @property
    def goal(self) -> str:
        """The declared task's own goal."""
        return self.declaration.goal

    def task(self, seed: int, goal: str | None = None) -> DeclaredTask:
        """The task of an episode from ``seed``, with ``goal`` (the operator's words) if given."""
        return DeclaredTask.of(self.declaration, seed, goal=goal)

    def runner_roles(self, task: DeclaredTask, cfg: NovaPlanConfig) -> dict[str, Any]:
        """``EpisodeRunner`` keyword arguments: planner, grasp proposer, imaginer, hand estimator, robot factory."""
        return {
            "planner": make_planner(self.vlm, task.goal, cfg),
            "grasp_proposer": make_grasp_proposer(self.roles["grasp"], cfg.grasp),
            "imaginer": make_imaginer(self.roles["video"], self.roles["depth"], None),
            "hand_estimator": make_hand_estimator(self.roles["hand"]),
            "robot_factory": make_robot_factory("handoff", str(self.handoff_dir), self.handoff_wait_s, None),
        }

    def describe(self) -> str:
        """One markdown line: the roles and where the handoff is."""
        roles = ", ".join(f"{role} {name}" for role, name in self.roles.items())
        return f"{roles}, vlm {self.vlm}; robot: file handoff in `{self.handoff_dir}`"

    def evaluation(self) -> dict | None:
        """The controller's ground truth of the episode, if it is a simulator that writes one (reports only)."""
        return self.cell.reset_robot.evaluation()
