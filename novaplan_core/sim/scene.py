"""The simulated tabletop: FR3 + parallel-jaw gripper, table, front RGB-D camera, blocks, props.

Built with ``mujoco.MjSpec``. World frame = robot base frame; the table top is
z = 0. The front camera imitates a RealSense D455 colour stream at 640x480 with
aligned metric depth (pinhole, square pixels, principal point at the centre).
Props (containers, drawers, bases, parts, a watering can, a pot: ``sim.props``) are
added after the blocks, so the default scene and its qpos layout do not change.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from novaplan_core.camera import CameraIntrinsics
from novaplan_core.errors import ConfigError
from novaplan_core.priors.blocks import BLOCK_SIZE
from novaplan_core.robot_model.description import PAD_SOLREF, add_gripper, arm_to_torque_motors, load_fr3_spec
from novaplan_core.robot_model.gripper import GRIPPER_STROKE
from novaplan_core.sim.fr3 import ARM_JOINTS, HOME_QPOS

if TYPE_CHECKING:
    from novaplan_core.sim.props import Prop

IMAGE_WIDTH = 640
"""Camera image width, pixels."""
IMAGE_HEIGHT = 480
"""Camera image height, pixels."""
CAMERA_FY = 386.0
"""Focal length of the simulated D455 colour camera at 640x480, pixels (fx = fy)."""
CAMERA_POS = np.array([1.05, 0.0, 0.55])
"""Front camera position in the world (robot base) frame, metres."""
CAMERA_LOOKAT = np.array([0.42, 0.0, 0.0])
"""Point the front camera looks at, world frame, metres."""

BLOCK_MASS = 0.06
"""Mass of one block, kilograms."""
BLOCK_COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "blue": (0.10, 0.25, 0.85),
    "green": (0.10, 0.65, 0.20),
    "yellow": (0.95, 0.82, 0.08),
}
"""Block colours (linear RGB in [0, 1]), chosen far apart in hue and away from skin."""

CONTACT_SOLREF = PAD_SOLREF
"""solref (time constant s, damping ratio) on pads and objects: stiff enough to hold a block."""
TIMESTEP = 0.002
"""Physics timestep, seconds."""


def default_intrinsics() -> CameraIntrinsics:
    """Intrinsics of the simulated front camera."""
    return CameraIntrinsics(
        fx=CAMERA_FY, fy=CAMERA_FY, cx=(IMAGE_WIDTH - 1) / 2.0, cy=(IMAGE_HEIGHT - 1) / 2.0,
        width=IMAGE_WIDTH, height=IMAGE_HEIGHT,
    )


def camera_pose() -> np.ndarray:
    """T_world_cam (4, 4): OpenCV camera (x right, y down, z forward) to world."""
    z = CAMERA_LOOKAT - CAMERA_POS
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = CAMERA_POS
    return T


@dataclass(frozen=True)
class SceneInfo:
    """What a built scene contains."""

    robot_source: str
    """"menagerie" or "builtin"."""
    block_names: tuple[str, ...]
    """Body names of the blocks, e.g. "block_red"."""
    arm_joints: tuple[str, ...] = ARM_JOINTS
    finger_joints: tuple[str, str] = ("finger_left", "finger_right")
    prop_names: tuple[str, ...] = ()
    """Names of the props, in build order (e.g. "cup_yellow", "drawer_green")."""


def _add_environment(spec: mujoco.MjSpec, block_colors: dict[str, tuple[float, float, float]]) -> tuple[str, ...]:
    spec.option.timestep = TIMESTEP
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = IMAGE_WIDTH
    spec.visual.global_.offheight = IMAGE_HEIGHT
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.55, 0.55, 0.55]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    wb = spec.worldbody
    wb.add_light(name="top", pos=[0.5, 0.0, 2.0], dir=[0, 0, -1], diffuse=[0.5, 0.5, 0.5], castshadow=False)
    wb.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[4, 4, 0.1], pos=[0, 0, -0.75],
        rgba=[0.35, 0.37, 0.40, 1], contype=0, conaffinity=0,
    )
    wb.add_geom(
        name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.75, 0.8, 0.02], pos=[0.45, 0.0, -0.02],
        rgba=[0.62, 0.60, 0.57, 1], friction=[0.8, 0.01, 0.001],
    )
    T = camera_pose()
    # MuJoCo cameras look along -z with y up: flip the OpenCV y and z axes.
    R_mj = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R_mj.reshape(-1))
    fovy = math.degrees(2.0 * math.atan((IMAGE_HEIGHT / 2.0) / CAMERA_FY))
    wb.add_camera(name="front", pos=list(CAMERA_POS), quat=list(quat), fovy=fovy)
    names = []
    half = BLOCK_SIZE / 2.0
    for i, (color, rgb) in enumerate(block_colors.items()):
        body = wb.add_body(name=f"block_{color}", pos=[0.45, -0.2 + 0.13 * i, half])
        body.add_freejoint(name=f"block_{color}_free")
        # Speckled faces (like wood grain or print) give point trackers texture to lock on.
        spec.add_texture(
            name=f"tex_{color}", type=mujoco.mjtTexture.mjTEXTURE_CUBE, builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
            mark=mujoco.mjtMark.mjMARK_RANDOM, random=0.25, width=16, height=16,
            rgb1=list(rgb), rgb2=list(rgb), markrgb=[0.55 * c for c in rgb],
        )
        spec.add_material(name=f"mat_{color}", textures=["", f"tex_{color}"] + [""] * 8)
        body.add_geom(
            name=f"block_{color}_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half] * 3,
            material=f"mat_{color}", mass=BLOCK_MASS, friction=[1.0, 0.02, 0.002],
            solref=list(CONTACT_SOLREF), condim=4,
        )
        names.append(body.name)
    return tuple(names)


def build_scene_spec(
    block_colors: dict[str, tuple[float, float, float]] | None = None, props: Sequence[Prop] = (),
) -> tuple[mujoco.MjSpec, SceneInfo]:
    """Build the full tabletop spec (not compiled): robot, table, camera, blocks, then ``props``."""
    spec, source = load_fr3_spec()
    arm_to_torque_motors(spec)
    add_gripper(spec)
    names = _add_environment(spec, dict(BLOCK_COLORS if block_colors is None else block_colors))
    seen = set(names)
    for prop in props:
        if prop.name in seen:
            raise ConfigError(f"two scene objects are named {prop.name!r}; give props distinct colours")
        seen.add(prop.name)
        prop.build(spec)
    for key in list(spec.keys):  # menagerie's keyframe no longer matches the qpos size
        spec.delete(key)
    return spec, SceneInfo(robot_source=source, block_names=names, prop_names=tuple(p.name for p in props))


@dataclass
class SceneModel:
    """A compiled scene plus the indices the rest of the code needs."""

    model: mujoco.MjModel
    info: SceneInfo
    arm_qpos_adr: np.ndarray
    arm_dof_adr: np.ndarray
    finger_qpos_adr: np.ndarray
    arm_actuators: np.ndarray
    finger_actuators: np.ndarray
    block_body_ids: dict[str, int]
    block_qpos_adr: dict[str, int]
    camera_id: int
    tcp_site_id: int
    props: dict[str, Prop] = field(default_factory=dict)
    """Prop specs by name (their geometry: container clearance, drawer travel, sockets ...)."""
    object_kinds: dict[str, str] = field(default_factory=dict)
    """Kind of every named object: "block", "cup", "drawer", "slot", "fmb_base", "u", "bar", "arch",
    "can", "pot"."""
    object_colors: dict[str, str] = field(default_factory=dict)
    """Colour name of every named object."""
    object_body_ids: dict[str, int] = field(default_factory=dict)
    """Main body of every named object (a drawer's is the sliding drawer, not the cabinet)."""
    free_qpos_adr: dict[str, int] = field(default_factory=dict)
    """qpos address of the free joint (pos xyz, quat wxyz) of every movable object: blocks, parts, can."""
    slide_qpos_adr: dict[str, int] = field(default_factory=dict)
    """qpos address of each drawer's slide joint (its opening, metres)."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return default_intrinsics()

    @property
    def T_world_cam(self) -> np.ndarray:
        return camera_pose()


def compile_scene(
    block_colors: dict[str, tuple[float, float, float]] | None = None, props: Sequence[Prop] = (),
) -> SceneModel:
    """Build and compile the tabletop; returns the model with its index tables.

    Args:
        block_colors: colour name -> RGB of the blocks (default: the four of BLOCK_COLORS).
        props: scene props (``sim.props``), added after the blocks; default none (the original scene).
    """
    spec, info = build_scene_spec(block_colors, props)
    model = spec.compile()
    jid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in info.arm_joints]
    fid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in info.finger_joints]
    blocks = {n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in info.block_names}
    kinds = {n: "block" for n in blocks}
    colors = {n: n[len("block_"):] for n in blocks}
    body_ids = dict(blocks)
    free = {n: int(model.jnt_qposadr[model.body_jntadr[b]]) for n, b in blocks.items()}
    slide: dict[str, int] = {}
    for prop in props:
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, prop.name)
        kinds[prop.name] = getattr(prop, "shape", prop.kind)
        colors[prop.name] = prop.color
        body_ids[prop.name] = bid
        if model.body_jntnum[bid] == 1:
            j = int(model.body_jntadr[bid])
            adr = int(model.jnt_qposadr[j])
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                free[prop.name] = adr
            elif model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
                slide[prop.name] = adr
                # a drawer starts at its configured opening after mj_resetData
                model.qpos0[adr] = float(getattr(prop, "opening", 0.0))
    return SceneModel(
        model=model,
        info=info,
        arm_qpos_adr=np.array([model.jnt_qposadr[j] for j in jid]),
        arm_dof_adr=np.array([model.jnt_dofadr[j] for j in jid]),
        finger_qpos_adr=np.array([model.jnt_qposadr[j] for j in fid]),
        arm_actuators=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in info.arm_joints]),
        finger_actuators=np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in info.finger_joints]),
        block_body_ids=blocks,
        block_qpos_adr={
            n: int(model.jnt_qposadr[model.body_jntadr[b]]) for n, b in blocks.items()
        },
        camera_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "front"),
        tcp_site_id=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        props={p.name: p for p in props},
        object_kinds=kinds,
        object_colors=colors,
        object_body_ids=body_ids,
        free_qpos_adr=free,
        slide_qpos_adr=slide,
    )


def reset_data(
    scene: SceneModel, data: mujoco.MjData, block_positions: dict[str, np.ndarray] | None = None,
    drawer_openings: dict[str, float] | None = None,
) -> None:
    """Put the arm at home with the gripper open, the movable objects where given and the drawers open as given.

    Args:
        block_positions: movable object name (a block, part or can) -> (3,) position (upright, unturned)
            or (7,) pose (position, quat wxyz), world frame, metres. Others stay at their built pose.
        drawer_openings: drawer name -> opening, metres (default: each drawer's configured opening).
    """
    mujoco.mj_resetData(scene.model, data)
    data.qpos[scene.arm_qpos_adr] = HOME_QPOS
    data.qpos[scene.finger_qpos_adr] = GRIPPER_STROKE / 2.0
    data.ctrl[scene.finger_actuators] = GRIPPER_STROKE / 2.0
    for name, pos in (block_positions or {}).items():
        if name not in scene.free_qpos_adr:
            raise ConfigError(f"unknown movable object {name!r}; known: {sorted(scene.free_qpos_adr)}")
        adr = scene.free_qpos_adr[name]
        pose = np.asarray(pos, dtype=float)
        if pose.shape not in ((3,), (7,)):
            raise ConfigError(f"pose of {name!r} has shape {pose.shape}; expected (3,) position or (7,) pos+quat")
        data.qpos[adr:adr + 3] = pose[:3]
        data.qpos[adr + 3:adr + 7] = pose[3:] / np.linalg.norm(pose[3:]) if len(pose) == 7 else [1, 0, 0, 0]
    for name, opening in (drawer_openings or {}).items():
        if name not in scene.slide_qpos_adr:
            raise ConfigError(f"unknown drawer {name!r}; known: {sorted(scene.slide_qpos_adr)}")
        travel = float(getattr(scene.props[name], "travel", 0.0))
        if not 0.0 <= opening <= travel:
            raise ConfigError(f"opening {opening} m of {name!r} is outside [0, {travel}] m")
        data.qpos[scene.slide_qpos_adr[name]] = opening
    mujoco.mj_forward(scene.model, data)


__all__ = [
    "BLOCK_COLORS", "BLOCK_SIZE", "CameraIntrinsics", "SceneInfo", "SceneModel",
    "build_scene_spec", "camera_pose", "compile_scene", "default_intrinsics", "reset_data",
]
