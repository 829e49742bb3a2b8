"""The Franka FR3 arm as an editable ``mujoco.MjSpec``.

Preferred source: ``mujoco_menagerie``'s ``franka_fr3`` (honours ``MENAGERIE_ROOT``
for offline copies). When that model cannot be had, a built-in FR3 made from the
published kinematics (the same body frames as menagerie's ``fr3.xml``) with
capsule geometry and approximate inertials is used, announced in one log line.
"""

from __future__ import annotations

import logging

import mujoco

from novaplan_core.robot_model.fr3 import (
    ARM_JOINTS,
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_TORQUE_LIMITS,
    JOINT_UPPER,
    JOINT_VEL_LIMITS,
)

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
        log.warning(
            "mujoco_menagerie franka_fr3 unavailable (%s); using the built-in FR3 "
            "(published kinematics, primitive geometry)", str(exc).splitlines()[0][:160],
        )
        return _builtin_spec(), "builtin"


__all__ = [
    "ARM_JOINTS",
    "HOME_QPOS",
    "JOINT_LOWER",
    "JOINT_TORQUE_LIMITS",
    "JOINT_UPPER",
    "JOINT_VEL_LIMITS",
    "load_fr3_spec",
]
