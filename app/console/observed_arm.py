"""What the console's 3D view mirrors: the live simulated world, or the robot as its cell reports it.

``MirroredWorld`` is all ``SceneView`` and ``GraspView`` read of a world: a compiled model,
its state and the lock guarding it, and the arm's indices (``scene``). ``SimWorld`` is one;
``ObservedArm`` is the other, for a cell behind the file handoff (``--backends services``):
the robot's own model (FR3 + gripper, no objects) posed from the joints and the gripper
opening each observation reports. The objects of such a cell exist for the console only as
the camera's point cloud; there is no simulated twin to draw their meshes from.
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.robot_model.fr3 import ARM_JOINTS

FINGER_JOINTS = ("finger_left", "finger_right")
"""Slide joints of the gripper's two fingers (``robot_model.description.add_gripper``); q is the half opening."""
TCP_SITE = "tcp"
"""Site at the gripper's tool centre point (``robot_model.description.add_gripper``)."""


class MirroredWorld(Protocol):
    """A world the console's 3D view can draw (take ``lock`` to read ``data``)."""

    @property
    def model(self) -> mujoco.MjModel: ...

    @property
    def data(self) -> mujoco.MjData: ...

    @property
    def lock(self) -> AbstractContextManager[Any]: ...

    @property
    def scene(self) -> Any:
        """The arm's indices: ``arm_qpos_adr``, ``tcp_site_id``, ``info.arm_joints`` (the ghost arm reads them)."""
        ...


@dataclass(frozen=True)
class ArmInfo:
    arm_joints: tuple[str, ...] = ARM_JOINTS
    """Joint names of the arm, base to flange."""


@dataclass(frozen=True)
class ArmIndices:
    """Where the arm and the gripper live in the robot's model."""

    info: ArmInfo
    arm_qpos_adr: np.ndarray
    """(7,) int qpos addresses of the arm joints."""
    finger_qpos_adr: np.ndarray
    """(2,) int qpos addresses of the finger slides (each the half opening, metres)."""
    tcp_site_id: int


def _joint_ids(model: mujoco.MjModel, names: tuple[str, ...]) -> np.ndarray:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names]
    missing = [n for n, j in zip(names, ids) if j < 0]
    if missing:
        raise ConfigError(f"the robot model has no joint(s) {missing}; its joints: "
                          f"{[model.joint(j).name for j in range(model.njnt)]}")
    return np.array(ids, dtype=np.int64)


class ObservedArm:
    """The robot's model posed from the cell's observations (the file handoff's observed joints).

    Args:
        model: the robot's own compiled model (``HandoffCell.model``: FR3 + gripper). The mirror
            keeps its own ``MjData``; the cell's state is never written.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self._model = model
        self._data = mujoco.MjData(model)
        self._lock = threading.RLock()
        tcp = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)
        if tcp < 0:
            raise ConfigError(f"the robot model has no site {TCP_SITE!r} at the tool centre point")
        fingers = _joint_ids(model, FINGER_JOINTS)
        self._finger_range_m = (float(model.jnt_range[fingers[0], 0]), float(model.jnt_range[fingers[0], 1]))
        self._scene = ArmIndices(ArmInfo(), model.jnt_qposadr[_joint_ids(model, ARM_JOINTS)],
                                 model.jnt_qposadr[fingers], int(tcp))
        self.observed = False
        """True once an observation has posed the arm (before that it stands at the model's zero pose)."""
        mujoco.mj_kinematics(model, self._data)

    @property
    def model(self) -> mujoco.MjModel:
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        return self._data

    @property
    def lock(self) -> threading.RLock:
        return self._lock

    @property
    def scene(self) -> ArmIndices:
        return self._scene

    def update(self, q: np.ndarray, gripper_m: float | None = None) -> None:
        """Pose the arm at ``q`` (7,) radians and, if given, the gripper at half opening ``gripper_m``, metres."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (len(ARM_JOINTS),):
            raise ConfigError(f"observed joints must be {len(ARM_JOINTS)} arm angles; got shape {q.shape}")
        with self._lock:
            self._data.qpos[self._scene.arm_qpos_adr] = q
            if gripper_m is not None and np.isfinite(gripper_m):
                self._data.qpos[self._scene.finger_qpos_adr] = float(np.clip(gripper_m, *self._finger_range_m))
            mujoco.mj_kinematics(self._model, self._data)
            self.observed = True
