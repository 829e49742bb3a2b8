"""Pre-execution safety checks of a :class:`JointTrajectory` against the FR3 and the scene.

Checked per sample: joint limits (1e-6 rad slack), joint speed limits, TCP inside the
workspace box of ``MotionConfig`` (world = robot base frame, metres). Checked every
``COLLISION_STRIDE``-th sample (and the last): contacts between the robot (links 1-7,
gripper, fingers) and the table or any object body not in ``ignore_bodies``, plus the
smallest robot-to-environment distance. The collision pass sets the arm and finger
joints in a scratch ``MjData`` whose remaining state (object poses) is copied from
``base_data``; objects do not move with the arm there, which is why the caller ignores
the grasped object and the surface it is placed on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from novaplan_core.config import MotionConfig
from novaplan_core.errors import ConfigError, UnsafeTrajectory
from novaplan_core.robot.kinematics import LINK_NAMES, Fr3Kinematics
from novaplan_core.robot.trajectory import JointTrajectory
from novaplan_core.robot_model.fr3 import ARM_JOINTS
from novaplan_core.sim.scene import SceneModel

LIMIT_SLACK_RAD = 1e-6
"""Tolerance on joint position limits, rad."""
VELOCITY_SLACK = 1e-6
"""Relative tolerance on the joint speed limits."""
COLLISION_STRIDE = 10
"""Every this many samples get a collision check (the last sample always does)."""
CLEARANCE_MAX_M = 0.5
"""Distances above this are not resolved; min_clearance_m saturates here, metres."""
ROBOT_BODIES: tuple[str, ...] = LINK_NAMES + ("gripper", "finger_left_body", "finger_right_body")
"""Bodies whose geoms count as the robot."""
MAX_MESSAGES_PER_KIND = 1
"""Violations of one kind (joint/axis/contact pair) are reported once, with a count."""


@dataclass(frozen=True)
class SafetyReport:
    """Result of :func:`check_trajectory`.

    Attributes:
        ok: no violation found.
        violations: human-readable messages naming the sample time and the value/limit.
        checked_samples: trajectory samples checked for limits and workspace.
        min_clearance_m: smallest robot-to-environment distance over the collision-checked
            samples, metres (negative = penetration; capped at 0.5).
    """

    ok: bool
    violations: tuple[str, ...]
    checked_samples: int
    min_clearance_m: float


class _Collector:
    """Keeps the first message per violation key and counts the rest."""

    def __init__(self) -> None:
        self.first: dict[str, str] = {}
        self.count: dict[str, int] = {}

    def add(self, key: str, message: str) -> None:
        if key not in self.first:
            self.first[key] = message
            self.count[key] = 0
        self.count[key] += 1

    def messages(self) -> tuple[str, ...]:
        out = []
        for key, msg in self.first.items():
            extra = self.count[key] - 1
            out.append(msg + (f" (and {extra} more sample(s))" if extra else ""))
        return tuple(out)


def _body_ids(model: mujoco.MjModel, names: Sequence[str], *, required: bool) -> set[int]:
    ids = set()
    for n in names:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
        if b < 0:
            if required:
                raise ConfigError(f"body {n!r} not in the scene model")
            continue
        ids.add(b)
    return ids


def _environment_geoms(model: mujoco.MjModel, robot: set[int], ignored: set[int]) -> list[int]:
    """Collidable geoms of the table (world body) and of every non-robot, non-ignored body."""
    static_robot = _body_ids(model, ("base", "fr3_link0"), required=False)
    out = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b in robot or b in ignored or b in static_robot:
            continue
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue  # visual only (the floor is far below the table anyway)
        out.append(g)
    return out


@dataclass(frozen=True)
class CarriedObject:
    """An object held in the gripper while the jaws are closed; checked as part of the robot."""

    body: str
    """Body name of the object (a free body)."""
    T_tcp_obj: np.ndarray
    """(4, 4) object pose in the TCP frame while held."""
    tolerance_m: float = 0.001
    """Penetration of the carried object up to this is accepted (resting contact), metres."""
    support: str | None = None
    """Body the object is set down on: contact with it is the goal, so only deep penetration counts."""
    support_tolerance_m: float = 0.008
    """Penetration into the support accepted while setting down (perception error), metres."""


def _resting_depths(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> dict[int, float]:
    """Per other geom, the deepest penetration (m) of ``body`` in the state ``data`` as it stands (the
    object at rest before it is grasped)."""
    mujoco.mj_forward(model, data)
    out: dict[int, float] = {}
    for c in data.contact[: data.ncon]:
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if body in (b1, b2) and c.dist < 0.0:
            og = int(c.geom2 if b1 == body else c.geom1)
            out[og] = max(out.get(og, 0.0), float(-c.dist))
    return out


def check_trajectory(
    scene: SceneModel,
    kin: Fr3Kinematics,
    traj: JointTrajectory,
    cfg: MotionConfig,
    *,
    ignore_bodies: Sequence[str] = (),
    base_data: mujoco.MjData | None = None,
    carried: CarriedObject | None = None,
) -> SafetyReport:
    """Check a trajectory before it reaches the (simulated) robot.

    Args:
        scene: compiled scene.
        kin: FR3 kinematics (TCP poses are recomputed from ``traj.q``).
        traj: trajectory to check.
        cfg: workspace_min / workspace_max (m, world frame).
        ignore_bodies: body names excluded from the collision check (e.g. the grasped
            block and the block it is stacked on). Unknown names raise ``ConfigError``.
        base_data: current world state; object poses are copied from it (default: the
            model's reference configuration, i.e. blocks where the spec put them).
        carried: the object in the jaws; while they are closed it moves with the TCP and
            its contacts with anything but the robot count (beyond its tolerance).

    Returns:
        The report; see :func:`require_safe` to turn it into an exception.
    """
    lo, hi = kin.lower - LIMIT_SLACK_RAD, kin.upper + LIMIT_SLACK_RAD
    vmax = kin.velocity_limits * (1.0 + VELOCITY_SLACK)
    ws_lo, ws_hi = np.asarray(cfg.workspace_min, float), np.asarray(cfg.workspace_max, float)
    out = _Collector()
    for t, q, qd in zip(traj.times, traj.q, traj.qd):
        for j in np.flatnonzero((q < lo) | (q > hi)):
            side, lim = ("below lower", kin.lower[j]) if q[j] < lo[j] else ("above upper", kin.upper[j])
            out.add(f"q{j}", f"t={t:.3f}s: {ARM_JOINTS[j]} q={q[j]:.4f} rad {side} limit {lim:.4f} rad")
        for j in np.flatnonzero(np.abs(qd) > vmax):
            out.add(f"qd{j}", f"t={t:.3f}s: {ARM_JOINTS[j]} |qd|={abs(qd[j]):.3f} rad/s exceeds limit {kin.velocity_limits[j]:.2f} rad/s")
        p = kin.fk(q)[:3, 3]
        for a in np.flatnonzero((p < ws_lo) | (p > ws_hi)):
            axis = "xyz"[a]
            out.add(
                f"ws{axis}",
                f"t={t:.3f}s: TCP {axis}={p[a]:.4f} m outside the workspace [{ws_lo[a]:.3f}, {ws_hi[a]:.3f}] m",
            )
    n = len(traj.times)
    collision_idx = sorted(set(range(0, n, COLLISION_STRIDE)) | {n - 1})
    min_clear = _collisions(scene, traj, collision_idx, ignore_bodies, base_data, out, carried)
    violations = out.messages()
    return SafetyReport(ok=not violations, violations=violations, checked_samples=n, min_clearance_m=min_clear)


def _collisions(
    scene: SceneModel,
    traj: JointTrajectory,
    idx: Sequence[int],
    ignore_bodies: Sequence[str],
    base_data: mujoco.MjData | None,
    out: _Collector,
    carried: CarriedObject | None = None,
) -> float:
    """Contact check on the chosen samples; returns the minimum clearance (m)."""
    model = scene.model
    robot = _body_ids(model, ROBOT_BODIES, required=True)
    ignored = _body_ids(model, ignore_bodies, required=True)
    held = next(iter(_body_ids(model, [carried.body], required=True))) if carried else None
    held_adr = int(model.jnt_qposadr[model.body_jntadr[held]]) if held is not None else None
    support_id = (next(iter(_body_ids(model, [carried.support], required=True)))
                  if carried is not None and carried.support else None)
    closed = traj.gripper < 0.5 * float(np.max(traj.gripper)) if carried else np.zeros(len(traj.times), bool)
    env = _environment_geoms(model, robot, ignored)
    robot_geoms = [
        g for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in robot and (model.geom_contype[g] or model.geom_conaffinity[g])
    ]
    scratch = mujoco.MjData(model)
    if base_data is not None:
        scratch.qpos[:] = base_data.qpos
    scratch.qvel[:] = 0.0
    resting = _resting_depths(model, scratch, held) if held is not None and base_data is not None else {}
    fromto = np.zeros(6)
    min_clear = CLEARANCE_MAX_M
    for k in idx:
        scratch.qpos[scene.arm_qpos_adr] = traj.q[k]
        scratch.qpos[scene.finger_qpos_adr] = traj.gripper[k]
        holding = carried is not None and held_adr is not None and bool(closed[k])
        if holding and carried is not None and held_adr is not None:
            T_obj = traj.Ts_world_tcp[k] @ carried.T_tcp_obj
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, T_obj[:3, :3].reshape(-1))
            scratch.qpos[held_adr:held_adr + 3] = T_obj[:3, 3]
            scratch.qpos[held_adr + 3:held_adr + 7] = quat
        elif held_adr is not None and base_data is not None:
            scratch.qpos[held_adr:held_adr + 7] = base_data.qpos[held_adr:held_adr + 7]
        mujoco.mj_forward(model, scratch)
        t = float(traj.times[k])
        for c in scratch.contact[: scratch.ncon]:
            b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
            if holding and carried is not None and held in (b1, b2):
                other_b = b2 if b1 == held else b1
                tol = carried.support_tolerance_m if other_b == support_id else carried.tolerance_m
                og = c.geom2 if b1 == held else c.geom1
                # what the object already presses into where it rests is the world's doing, not the robot's
                tol += resting.get(og, 0.0)
                if other_b in robot or -c.dist <= tol:
                    continue
                other = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, og) or model.body(other_b).name
                out.add(f"held-{og}", f"t={t:.3f}s: carried {carried.body} <-> {other} "
                                      f"(penetration {-c.dist * 1e3:.1f} mm; allowed {tol * 1e3:.1f} mm)")
                continue
            if (b1 in robot) == (b2 in robot):
                continue  # environment-environment, or robot self-contact
            rb, eb = (b1, b2) if b1 in robot else (b2, b1)
            rg, eg = (c.geom1, c.geom2) if b1 in robot else (c.geom2, c.geom1)
            if eb in ignored or eg not in env:
                continue
            other = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, eg) or model.body(eb).name
            key = f"c{rb}-{eg}"
            out.add(
                key,
                f"t={t:.3f}s: collision {model.body(rb).name} <-> {other} "
                f"(penetration {max(0.0, -c.dist) * 1e3:.1f} mm; allowed 0 mm)",
            )
        for rg in robot_geoms:
            for eg in env:
                d = mujoco.mj_geomDistance(model, scratch, rg, eg, CLEARANCE_MAX_M, fromto)
                min_clear = min(min_clear, float(d))
    return min_clear


def require_safe(report: SafetyReport) -> None:
    """Raise ``UnsafeTrajectory`` listing the violations if ``report.ok`` is False."""
    if report.ok:
        return
    shown = list(report.violations[:10])
    more = len(report.violations) - len(shown)
    raise UnsafeTrajectory(
        f"trajectory failed {len(report.violations)} safety check(s): " + "; ".join(shown)
        + (f"; ... {more} more" if more > 0 else "")
    )


__all__ = ["ROBOT_BODIES", "CarriedObject", "SafetyReport", "check_trajectory", "require_safe"]
