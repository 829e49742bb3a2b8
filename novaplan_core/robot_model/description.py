"""The FR3 and its parallel-jaw gripper as an editable ``mujoco.MjSpec``: the robot's own description.

This is what the robot is (kinematics, geometry, actuators), not a simulation of a scene: the
planning process builds its kinematics and collision geometry from it (``build_arm_model``), and
the simulated world builds its tabletop around the same spec (``sim.scene``).

Preferred arm source: ``mujoco_menagerie``'s ``franka_fr3`` (honours ``MENAGERIE_ROOT``
for offline copies). When that model cannot be had, a built-in FR3 made from the
published kinematics (the same body frames as menagerie's ``fr3.xml``) with
capsule geometry and approximate inertials is used, announced in one log line.
The gripper is a parallel jaw at ``attachment_site`` with the Robotiq 2F-85's 85 mm
stroke: +Z approach, X closing, TCP ``GRIPPER_TCP_OFFSET`` beyond the flange.
"""

from __future__ import annotations

import logging

import mujoco

from novaplan_core.robot_model.fr3 import (
    ARM_JOINTS,
    JOINT_LOWER,
    JOINT_TORQUE_LIMITS,
    JOINT_UPPER,
)
from novaplan_core.robot_model.gripper import GRIPPER_STROKE, GRIPPER_TCP_OFFSET

PAD_SOLREF = (0.004, 1.0)
"""solref (time constant s, damping ratio) of the finger pads: stiff enough to hold a block."""

log = logging.getLogger(__name__)

# Body frames of the FR3 (pos, quat wxyz) relative to the parent body: the
# published kinematics, identical to menagerie's fr3.xml.
_FR3_FRAMES: tuple[tuple[tuple[float, float, float], tuple[float, float, float, float]], ...] = (
    ((0.0, 0.0, 0.333), (1.0, 0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (1.0, -1.0, 0.0, 0.0)),
    ((0.0, -0.316, 0.0), (1.0, 1.0, 0.0, 0.0)),
    ((0.0825, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0)),
    ((-0.0825, 0.384, 0.0), (1.0, -1.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0)),
    ((0.088, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0)),
)
_FR3_MASSES = (2.93, 2.94, 2.24, 2.62, 2.33, 1.82, 0.63)
_FLANGE_OFFSET = 0.107


def _menagerie_spec() -> mujoco.MjSpec:
    import mujoco_menagerie  # deferred: optional at import time of this module

    robot = mujoco_menagerie.get("franka_fr3")
    return robot.spec("fr3")


def _builtin_spec() -> mujoco.MjSpec:
    """FR3 from the published kinematics with primitive (capsule) geometry."""
    spec = mujoco.MjSpec()
    spec.modelname = "fr3_builtin"
    spec.compiler.degree = False
    white = spec.add_material(name="white", rgba=[0.95, 0.95, 0.95, 1.0])
    del white
    base = spec.worldbody.add_body(name="base")
    link0 = base.add_body(name="fr3_link0")
    link0.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.06, 0.07, 0], pos=[0, 0, 0.07],
        rgba=[0.95, 0.95, 0.95, 1], name="fr3_link0_collision",
    )
    parent = link0
    for i, ((pos, quat), mass) in enumerate(zip(_FR3_FRAMES, _FR3_MASSES), start=1):
        body = parent.add_body(name=f"fr3_link{i}", pos=list(pos), quat=list(quat))
        body.mass = mass
        body.ipos = [0, 0, 0]
        body.inertia = [0.02 * mass / 2.9] * 3
        body.explicitinertial = True
        body.add_joint(
            name=ARM_JOINTS[i - 1], axis=[0, 0, 1], range=[JOINT_LOWER[i - 1], JOINT_UPPER[i - 1]],
            damping=0.21, armature=0.195 if i <= 4 else 0.074, frictionloss=0.5,
            actfrcrange=[-JOINT_TORQUE_LIMITS[i - 1], JOINT_TORQUE_LIMITS[i - 1]],
        )
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.055 if i <= 4 else 0.045, 0.05, 0],
            rgba=[0.95, 0.95, 0.95, 1] if i % 2 else [0.2, 0.2, 0.2, 1],
            name=f"fr3_link{i}_collision",
        )
        parent = body
    parent.add_site(name="attachment_site", pos=[0, 0, _FLANGE_OFFSET])
    # The capsules of links whose frames coincide overlap by construction; the real
    # meshes do not touch there, so such pairs are excluded from collision.
    for a, b in ((3, 5), (4, 6), (5, 7)):
        spec.add_exclude(bodyname1=f"fr3_link{a}", bodyname2=f"fr3_link{b}")
    return spec


def load_fr3_spec() -> tuple[mujoco.MjSpec, str]:
    """Return the FR3 arm spec and where it came from ("menagerie" or "builtin")."""
    try:
        spec = _menagerie_spec()
        return spec, "menagerie"
    except Exception as exc:  # no cache, no network, or no package: fall back
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        log.warning(
            "mujoco_menagerie franka_fr3 unavailable (%s); using the built-in FR3 (published kinematics, "
            "primitive geometry). To use the real meshes offline, set MENAGERIE_ROOT to a local copy of "
            "mujoco_menagerie (a folder containing franka_fr3/)", first,
        )
        return _builtin_spec(), "builtin"


def add_gripper(spec: mujoco.MjSpec) -> None:
    """Parallel-jaw gripper at attachment_site: +Z approach, X closing (GraspGen convention)."""
    link7 = spec.body("fr3_link7")
    site = spec.site("attachment_site")
    grip = link7.add_body(name="gripper", pos=list(site.pos), quat=list(site.quat))
    dark = [0.15, 0.15, 0.15, 1.0]
    grip.add_geom(
        name="gripper_coupling", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.038, 0.02, 0],
        pos=[0, 0, 0.02], rgba=dark, mass=0.15,
    )
    grip.add_geom(
        name="gripper_housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.025, 0.025],
        pos=[0, 0, 0.065], rgba=dark, mass=0.6,
    )
    grip.add_site(name="tcp", pos=[0, 0, GRIPPER_TCP_OFFSET], size=[0.004, 0, 0], rgba=[1, 0, 1, 0.5])
    half_stroke = GRIPPER_STROKE / 2.0
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = grip.add_body(name=f"finger_{side}_body", pos=[0, 0, 0.09])
        finger.add_joint(
            name=f"finger_{side}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[sign, 0, 0],
            range=[0.0, half_stroke], damping=5.0, armature=0.01,
        )
        # Pad inner face sits at x = sign * q, so q is the half opening.
        finger.add_geom(
            name=f"pad_{side}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.004, 0.011, 0.022],
            pos=[sign * 0.004, 0, GRIPPER_TCP_OFFSET - 0.09], rgba=[0.3, 0.3, 0.3, 1],
            friction=[1.5, 0.02, 0.002], solref=list(PAD_SOLREF), condim=4, mass=0.05,
            priority=1,
        )
        finger.add_geom(
            name=f"finger_{side}_link", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.006, 0.012, 0.02],
            pos=[sign * 0.012, 0, 0.0], rgba=dark, mass=0.05,
        )
        spec.add_actuator(
            name=f"finger_{side}", target=f"finger_{side}", trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[2000.0] + [0] * 9,
            # kv = 300 N s/m caps the jaw speed near 0.2 m/s, like a real 2F-85 (fast jaws
            # that snap open kick a released block sideways).
            biastype=mujoco.mjtBias.mjBIAS_AFFINE, biasprm=[0, -2000.0, -300.0] + [0] * 7,
            # No forcerange: with the implicit integrator a clamped force still applies kv
            # implicitly and the jaw stalls mid-stroke. kp alone sets the grip: kp * 25.4 mm
            # is about 50 N on a 2-inch block.
            ctrlrange=[0.0, half_stroke], ctrllimited=True,
        )


def arm_to_torque_motors(spec: mujoco.MjSpec) -> None:
    """Replace the arm's position servos with torque motors for our impedance controller."""
    for act in list(spec.actuators):
        spec.delete(act)
    for name, tau in zip(ARM_JOINTS, JOINT_TORQUE_LIMITS):
        spec.add_actuator(
            name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[1.0] + [0] * 9,
            biastype=mujoco.mjtBias.mjBIAS_NONE, ctrlrange=[-tau, tau], ctrllimited=True,
        )


def build_arm_spec() -> tuple[mujoco.MjSpec, str]:
    """The FR3 with torque motors and the gripper, nothing else; and where the arm came from."""
    spec, source = load_fr3_spec()
    arm_to_torque_motors(spec)
    add_gripper(spec)
    for key in list(spec.keys):  # menagerie's keyframe does not match the gripper's extra joints
        spec.delete(key)
    return spec, source


def build_arm_model() -> tuple[mujoco.MjModel, str]:
    """The compiled FR3 + gripper (for kinematics and the robot's collision geometry) and its source."""
    spec, source = build_arm_spec()
    return spec.compile(), source


__all__ = ["PAD_SOLREF", "add_gripper", "arm_to_torque_motors", "build_arm_model", "build_arm_spec", "load_fr3_spec"]
