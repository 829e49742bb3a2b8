"""The live simulated world: one scene, its physics state and its front camera."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.planning.roles import CellRoles
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.sim.render import ExtraGeoms, RGBDCamera
from novaplan_core.sim.scene import (
    BLOCK_SIZE,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    SceneModel,
    compile_scene,
    reset_data,
)
from novaplan_core.types import Observation

if TYPE_CHECKING:
    from novaplan_core.planning.imagination import Imaginer

WORKSPACE_XY = ((0.35, 0.62), (-0.25, 0.25))
"""Region of the table where blocks are laid out, ((x_min, x_max), (y_min, y_max)), metres."""


PROP_MARGIN = 0.05
"""Least distance from a randomly placed block's centre to a prop's footprint disc, metres
(half the block's diagonal, 36 mm, plus room for fingers)."""


def random_block_layout(
    names: tuple[str, ...], rng: np.random.Generator, min_gap: float = 0.10,
    keep_out: tuple[tuple[float, float, float], ...] = (),
) -> dict[str, np.ndarray]:
    """Non-overlapping block centres on the table (world frame, metres).

    Args:
        keep_out: (x, y, radius) discs (the props' footprints) the blocks stay PROP_MARGIN away from.
    """
    (x0, x1), (y0, y1) = WORKSPACE_XY
    placed: dict[str, np.ndarray] = {}
    for name in names:
        for _ in range(1000):
            p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), BLOCK_SIZE / 2.0])
            if all(np.linalg.norm(p[:2] - q[:2]) >= min_gap for q in placed.values()) and all(
                    np.hypot(p[0] - cx, p[1] - cy) >= r + PROP_MARGIN for cx, cy, r in keep_out):
                placed[name] = p
                break
        else:
            raise RuntimeError(f"could not place {name} with gap {min_gap} m in {WORKSPACE_XY} clear of "
                               f"{len(keep_out)} prop footprints; pass a layout for this scene")
    return placed


class SimWorld:
    """Owns the MuJoCo model and data of the running episode.

    ``lock`` guards ``data``: the physics thread holds it while stepping, viewers
    take it briefly to copy poses. It is a ``planning.roles.Cell``: the episode loop observes it
    and gets its simulated roles (controller, hand estimator, ground truth, injection) from it.
    """

    mirrors_external_robot = True
    """With an external robot (``--robot handoff``) the simulated FR3 executes each step as its twin."""

    def __init__(self, seed: int = 0, scene: SceneModel | None = None, layout: dict[str, np.ndarray] | None = None,
                 drawer_openings: dict[str, float] | None = None):
        """Args:
            seed: seeds the random block layout (unless ``layout`` is given).
            scene: the compiled scene (default: the original four-block tabletop).
            layout, drawer_openings: the first reset's object poses and drawer openings (see ``reset``).
        """
        self.scene = scene or compile_scene()
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self.lock = threading.RLock()
        self.rng = np.random.default_rng(seed)
        self._camera: RGBDCamera | None = None
        self.reset(seed, layout, drawer_openings)

    @property
    def camera(self) -> RGBDCamera:
        if self._camera is None:
            self._camera = RGBDCamera(self.model, self.scene.camera_id, IMAGE_WIDTH, IMAGE_HEIGHT)
        return self._camera

    def reset(self, seed: int, layout: dict[str, np.ndarray] | None = None,
              drawer_openings: dict[str, float] | None = None) -> None:
        """Home the arm and lay the blocks out (randomly from ``seed`` unless given).

        Args:
            layout: movable object name -> (3,) position or (7,) pose (see ``scene.reset_data``).
            drawer_openings: drawer name -> opening, metres (default: as the props were built).
        """
        rng = np.random.default_rng(seed)
        keep_out = tuple(p.footprint() for p in self.scene.props.values())
        with self.lock:
            reset_data(self.scene, self.data,
                       layout or random_block_layout(self.scene.info.block_names, rng, keep_out=keep_out),
                       drawer_openings)
            # Let contacts settle so the first observation is at rest.
            for _ in range(50):
                mujoco.mj_step(self.model, self.data)

    def render(self, data: mujoco.MjData | None = None, extra: ExtraGeoms | None = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB-D from the front camera for ``data`` (default: the live state)."""
        d = data if data is not None else self.data
        with self.lock:
            return self.camera.render(d, extra)

    def observe(self) -> Observation:
        """A fresh RGB-D observation with the robot state."""
        with self.lock:
            rgb, depth = self.camera.render(self.data)
            q = self.data.qpos[self.scene.arm_qpos_adr].copy()
            grip = float(self.data.qpos[self.scene.finger_qpos_adr].mean())
            t = float(self.data.time)
        return Observation(
            rgb=rgb, depth=depth, intrinsics=self.scene.intrinsics, T_world_cam=self.scene.T_world_cam,
            q=q, gripper=grip, time_s=t,
        )

    def block_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth (position (3,), quat wxyz (4,)) of a block. Never used for decisions."""
        if name not in self.scene.block_qpos_adr:
            raise KeyError(f"unknown block {name!r}; known: {sorted(self.scene.block_qpos_adr)}")
        adr = self.scene.block_qpos_adr[name]
        with self.lock:
            return self.data.qpos[adr:adr + 3].copy(), self.data.qpos[adr + 3:adr + 7].copy()

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth (position (3,), quat wxyz (4,)) of any named object's body. Never used for decisions."""
        if name not in self.scene.object_body_ids:
            raise KeyError(f"unknown object {name!r}; known: {sorted(self.scene.object_body_ids)}")
        b = self.scene.object_body_ids[name]
        with self.lock:
            return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def drawer_opening(self, name: str) -> float:
        """Ground truth opening of a drawer, metres."""
        if name not in self.scene.slide_qpos_adr:
            raise KeyError(f"unknown drawer {name!r}; known: {sorted(self.scene.slide_qpos_adr)}")
        with self.lock:
            return float(self.data.qpos[self.scene.slide_qpos_adr[name]])

    def copy_data(self) -> mujoco.MjData:
        """A snapshot of the live state (for imagination and collision checks)."""
        d = mujoco.MjData(self.model)
        with self.lock:
            d.qpos[:] = self.data.qpos
            d.qvel[:] = 0
            d.ctrl[:] = self.data.ctrl
            d.time = self.data.time
        mujoco.mj_forward(self.model, d)
        return d

    def start_episode(self, task: Any, seed: int) -> None:
        """Lay out ``task``'s start for ``seed``: its objects' poses and drawer openings (a ``sim.tasks`` task)."""
        openings = getattr(task, "drawer_openings", None)
        self.reset(seed, layout=task.layout(), drawer_openings=openings() if openings else None)

    def roles(self, task: Any, kin: Fr3Kinematics, *, injections: Sequence[object], seed: int) -> CellRoles:
        """The simulated cell's roles for one episode: the FR3 controller on ``data``, the simulated hand
        estimator, the task's ground-truth predicates, and the injector of ``injections``."""
        from novaplan_core.robot.controller import SimArmController
        from novaplan_core.sim.hand_estimator import SimHandEstimator
        from novaplan_core.sim.injection import Injection, Injector
        from novaplan_core.sim.tasks.evaluator import TaskEvaluator

        bad = [i for i in injections if not isinstance(i, Injection)]
        if bad:
            raise ConfigError(f"injections must be sim.injection.Injection values; got {bad!r}")
        injector = Injector(self, tuple(i for i in injections if isinstance(i, Injection)), seed=seed) \
            if injections else None
        return CellRoles(controller=SimArmController(self.scene, self.data, kin), hand_estimator=SimHandEstimator(),
                         evaluator=TaskEvaluator(task, self), injector=injector)

    def default_imaginer(self) -> Imaginer:
        """The embedded simulated video model, rendering from this world's scene."""
        from novaplan_core.sim.imaginer import SimImaginer
        from novaplan_core.sim.video_model import SimVideoModel

        return SimImaginer(SimVideoModel(self))
