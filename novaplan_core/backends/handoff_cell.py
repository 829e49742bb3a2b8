"""A robot cell reached only through NovaPlan's file handoff: no simulator in the planning process.

``HandoffCell`` is the ``planning.roles.Cell`` of a services episode. What the loop knows
of the cell is what a real deployment knows: the robot's own description (the FR3 and its
gripper, ``robot_model.description``: kinematics and collision geometry), the objects the
operator declared for the task (``tasks.TaskDeclaration``: names and kinds, no poses), and
the RGB-D bundles the controller writes (camera intrinsics and pose, joint angles, gripper
opening). Motion leaves through the handoff: the loop writes each checked trajectory and
waits for the controller's observation (``FileHandoffRobot``); this cell never moves
anything itself.

A controller that is a simulator may also write its ground truth
(``episode/evaluation.json``); ``HandoffEvaluator`` reads it back into the episode's
records. It reports; nothing decides from it.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from novaplan_core.backends.file_handoff import FileHandoffRobot
from novaplan_core.errors import ConfigError
from novaplan_core.planning.roles import CellRoles
from novaplan_core.robot.controller import ExecutionResult
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import JointTrajectory
from novaplan_core.robot_model.description import build_arm_model
from novaplan_core.tasks import TaskDeclaration, declared
from novaplan_core.types import Observation, Rollout


@dataclass(frozen=True)
class CellInfo:
    robot_source: str
    """Where the robot description came from ("menagerie" or "builtin")."""


@dataclass
class DeclaredObjects:
    """The cell's object model as the operator declares it: names, kinds, colours (no poses)."""

    model: mujoco.MjModel
    """The robot's own model (FR3 + gripper): its collision geometry for the safety check."""
    info: CellInfo
    object_kinds: dict[str, str] = field(default_factory=dict)
    object_colors: dict[str, str] = field(default_factory=dict)


@dataclass
class DeclaredTask:
    """A task as the planning process knows it: the declaration's name, goal and step count."""

    name: str
    goal: str
    steps_total: int
    seed: int

    @classmethod
    def of(cls, declaration: TaskDeclaration, seed: int, goal: str | None = None) -> DeclaredTask:
        return cls(declaration.name, goal if goal is not None else declaration.goal, declaration.steps_total, seed)


class HandedOffController:
    """The arm controller of a handoff cell: the external controller runs the motion, not this process.

    The loop hands validated trajectories over with ``FileHandoffRobot.execute`` (see
    ``EpisodeRunner``); calling this controller directly is a wiring error.
    """

    def execute(self, traj: JointTrajectory, *, stop_event: threading.Event | None = None,
                on_tick: Any = None, tick_every_s: float = 0.05) -> ExecutionResult:
        raise ConfigError("this cell's arm is moved by its external controller through the file handoff; "
                          "the loop must hand the trajectory over (robot_factory), not run it here")


class NoHandModel:
    """Hand estimation of a handoff cell: only a hand-flow service can see hands in real videos."""

    def estimate(self, rollout: Rollout, T_world_cam: np.ndarray, seed: int = 0) -> Any:
        raise ConfigError("hand flow needs a hand-flow service (--hand novaplan) with real video models")


class HandoffEvaluator:
    """Reads a simulated controller's ground truth (``FileHandoffRobot.evaluation``); reports only."""

    def __init__(self, robot: FileHandoffRobot) -> None:
        self.robot = robot

    def reset(self) -> None:
        """Nothing to forget here: the controller judges each episode from its reset."""

    def watch(self) -> None:
        """The controller watches its own physics."""

    def steps_succeeded(self) -> int:
        record = self.robot.evaluation()
        return int(record.get("steps_succeeded", 0)) if record else 0


class HandoffCell:
    """The ``Cell`` of an external robot behind the file handoff (see the module docstring).

    Args:
        handoff_dir: the handoff directory the controller watches.
        task: the declared task (objects and step count).
        wait_s: longest wait for the controller's answer to a reset, seconds.
    """

    mirrors_external_robot = False
    """The loop hands motion to the external robot only; no simulated twin executes it."""

    def __init__(self, handoff_dir: str | Path, task: TaskDeclaration | str, wait_s: float = 600.0) -> None:
        declaration = declared(task) if isinstance(task, str) else task
        self.model, source = build_arm_model()
        self.scene = DeclaredObjects(self.model, CellInfo(source), declaration.object_kinds,
                                     declaration.object_colors)
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.reset_robot = FileHandoffRobot(handoff_dir, Path(handoff_dir) / "episode", wait_s)
        self._obs: Observation | None = None
        self._arm_adr = np.array([self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT,
                                                                            f"fr3_joint{i}")] for i in range(1, 8)])

    def observe(self) -> Observation:
        """The controller's latest RGB-D bundle (the reset's, or the last step's)."""
        if self._obs is None:
            raise ConfigError("no observation yet: the episode starts with the controller's initial sample "
                              "(start_episode)")
        return self._obs

    def update(self, obs: Observation) -> None:
        """A new bundle from the controller: what ``observe`` returns from now on (and the arm's state)."""
        with self.lock:
            self._obs = obs
            self.data.qpos[self._arm_adr] = obs.q
            mujoco.mj_kinematics(self.model, self.data)

    def copy_data(self) -> Observation:
        """The imaginer's state: a real video model sees only the observation."""
        return self.observe()

    def start_episode(self, task: Any, seed: int) -> None:
        """Ask the controller for the task's start (a simulator lays it out; a real cell's operator does)."""
        self.update(self.reset_robot.start_episode(task.name, seed))

    def roles(self, task: Any, kin: Fr3Kinematics, *, injections: Sequence[object], seed: int) -> CellRoles:
        if injections:
            raise ConfigError("failure injection happens in the simulator: with --backends services give --inject "
                              "to the controller's side, not to the planning process")
        return CellRoles(controller=HandedOffController(), hand_estimator=NoHandModel(),
                      evaluator=HandoffEvaluator(self.reset_robot))

    def default_imaginer(self) -> Any:
        raise ConfigError("a handoff cell has no video model of its own; give one (--video novaplan|openai)")
