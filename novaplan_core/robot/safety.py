"""Pre-execution safety check of a :class:`JointTrajectory`: every sample, and the motion between them.

Checked (``check_motion``), each violation a :class:`Violation` naming the sample, the joint (if
any), the value and the limit:

1. **Well-formed**: the arrays have their shapes; every value of ``times``, ``q``, ``qd``,
   ``gripper`` and ``Ts_world_tcp`` is finite; times strictly increase; the gripper stays in
   [0, GRIPPER_MAX]. A trajectory that fails here gets no further check (FK of NaN is meaningless).
2. **Joint limits** (1e-6 rad slack) and **speed limits** on ``qd`` at every sample.
3. **Steps**: |q_k+1 - q_k| <= v_max dt per joint (the speed the positions imply), and the velocity
   array integrates to the positions: |dq - dt (qd_k + qd_k+1) / 2| <= ``qd_consistency_rad``
   (a position jump with qd left as it was is refused here).
4. **Acceleration and jerk** by finite differences of ``qd`` against the FR3's limits
   (``SafetyConfig``, rad/s^2 and rad/s^3).
5. **TCP poses**: ``Ts_world_tcp`` equals FK(q) within ``tcp_pose_tolerance_m``, and FK(q) stays in
   the workspace box of ``MotionConfig`` (world = robot base frame, metres).
6. **Collisions**: a :class:`CollisionModel` (``robot/collision_model.py``) at every sample, with
   the motion between samples certified; held-object poses come from FK of ``q``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from novaplan_core.config import MotionConfig, SafetyConfig
from novaplan_core.errors import UnsafeTrajectory
from novaplan_core.robot.collision_model import (
    ROBOT_BODIES,
    CarriedObject,
    CollisionModel,
    MjScene,
    MjSceneCollisionModel,
)
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import GRIPPER_MAX, JointTrajectory

LIMIT_SLACK_RAD = 1e-6
"""Tolerance on joint position limits, rad."""
VELOCITY_SLACK = 1e-6
"""Relative tolerance on the joint speed, acceleration and jerk limits."""
JOINT_NAMES: tuple[str, ...] = tuple(f"fr3_joint{i}" for i in range(1, 8))
"""Joint names, base to flange (what a violation names)."""


@dataclass(frozen=True)
class Violation:
    """One reason a trajectory is refused."""

    kind: str
    """``shape``, ``non_finite``, ``time``, ``gripper``, ``position_limit``, ``velocity``, ``step``,
    ``qd_consistency``, ``acceleration``, ``jerk``, ``tcp_pose``, ``workspace``, ``collision``."""
    sample: int
    """Index of the (first) offending sample; -1 for the whole trajectory."""
    time_s: float
    """Its time, s (NaN if the time itself is not finite)."""
    joint: str | None
    """Joint name, axis (``x``/``y``/``z``), array name or colliding part; None if not applicable."""
    value: float
    """The offending value (rad, rad/s, rad/s^2, rad/s^3, m, s), NaN/inf as found."""
    limit: float
    """The limit it breaks (same unit)."""
    message: str
    """Human-readable, names the sample time, the value and the limit."""


@dataclass(frozen=True)
class SafetyReport:
    """Result of :func:`check_motion`.

    Attributes:
        ok: no violation found.
        violations: one message per violation kind (joint/axis/contact pair), with a count of
            the further samples of that kind.
        checked_samples: trajectory samples checked.
        min_clearance_m: smallest robot-to-world margin over the samples, metres (negative =
            penetration; saturates); NaN if no collision check ran.
        details: the violations as typed records (first sample of each kind).
    """

    ok: bool
    violations: tuple[str, ...]
    checked_samples: int
    min_clearance_m: float
    details: tuple[Violation, ...] = ()


class _Collector:
    """Keeps the first violation per key and counts the rest."""

    def __init__(self) -> None:
        self.first: dict[str, Violation] = {}
        self.count: dict[str, int] = {}

    def add(self, key: str, v: Violation) -> None:
        if key not in self.first:
            self.first[key] = v
            self.count[key] = 0
        self.count[key] += 1

    def messages(self) -> tuple[str, ...]:
        out = []
        for key, v in self.first.items():
            extra = self.count[key] - 1
            out.append(v.message + (f" (and {extra} more sample(s))" if extra else ""))
        return tuple(out)

    def report(self, n: int, min_clear: float) -> SafetyReport:
        msgs = self.messages()
        return SafetyReport(ok=not msgs, violations=msgs, checked_samples=n, min_clearance_m=min_clear,
                            details=tuple(self.first.values()))


def _t(times: np.ndarray, k: int) -> float:
    return float(times[k]) if 0 <= k < len(times) else float("nan")


def _well_formed(traj: JointTrajectory, out: _Collector) -> bool:
    """Shapes, finiteness, time order, gripper range; False if the rest cannot be checked."""
    arrays = {"times": np.asarray(traj.times), "q": np.asarray(traj.q), "qd": np.asarray(traj.qd),
              "gripper": np.asarray(traj.gripper), "Ts_world_tcp": np.asarray(traj.Ts_world_tcp)}
    n = arrays["times"].shape[0] if arrays["times"].ndim == 1 else -1
    expected = {"times": (n,), "q": (n, 7), "qd": (n, 7), "gripper": (n,), "Ts_world_tcp": (n, 4, 4)}
    for name, a in arrays.items():
        if n < 2 or a.shape != expected[name]:
            out.add(f"shape-{name}", Violation("shape", -1, float("nan"), name, float(a.size), float(n),
                                               f"{name} has shape {a.shape}; expected {expected[name]} with N >= 2"))
    if out.first:
        return False
    times = arrays["times"]
    for name, a in arrays.items():
        flat = a.reshape(n, -1)
        bad = np.argwhere(~np.isfinite(flat))
        if len(bad):
            k, c = (int(x) for x in bad[0])
            label = JOINT_NAMES[c] if name in ("q", "qd") else (f"element {c}" if flat.shape[1] > 1 else None)
            val = float(flat[k, c])
            out.add(f"nonfinite-{name}", Violation(
                "non_finite", k, _t(times, k) if name != "times" else float("nan"), label or name, val, float("inf"),
                f"sample {k}: {name}{'[' + label + ']' if label else ''} = {val} is not finite "
                f"({len(bad)} non-finite value(s) in {name})"))
    finite_t = np.isfinite(times)
    dt = np.diff(times)
    bad_t = np.flatnonzero(~(dt > 0.0) & finite_t[1:] & finite_t[:-1])
    if len(bad_t):
        k = int(bad_t[0]) + 1
        out.add("time", Violation("time", k, float(times[k]), "times", float(times[k]), float(times[k - 1]),
                                  f"sample {k}: t={times[k]:.6f}s does not follow t={times[k - 1]:.6f}s "
                                  f"(times must strictly increase; {len(bad_t)} such sample(s))"))
    g = arrays["gripper"]
    bad_g = np.flatnonzero(np.isfinite(g) & ((g < -1e-9) | (g > GRIPPER_MAX + 1e-9)))
    if len(bad_g):
        k = int(bad_g[0])
        out.add("gripper", Violation("gripper", k, _t(times, k), "gripper", float(g[k]), GRIPPER_MAX,
                                     f"t={times[k]:.3f}s (sample {k}): gripper {g[k]:.4f} m outside [0, {GRIPPER_MAX}] m"))
    return not out.first


def check_motion(
    kin: Fr3Kinematics, traj: JointTrajectory, motion: MotionConfig, safety: SafetyConfig,
    collision: CollisionModel | None, *, collide_when_refused: bool = True,
) -> SafetyReport:
    """Check a trajectory before it reaches the robot (see the module docstring for what).

    Args:
        kin: FR3 kinematics (TCP poses are recomputed from ``traj.q``).
        traj: the trajectory; its arrays are validated here whatever its constructor checked.
        motion: workspace_min / workspace_max (m, world frame).
        safety: acceleration / jerk limits and tolerances.
        collision: the world to collide with; None skips the collision check (say so to the user).
        collide_when_refused: run the collision check even when another check already refused the
            trajectory (a full report); False saves that time (fuzzing).

    Returns:
        The report; :func:`require_safe` turns it into an exception.
    """
    out = _Collector()
    if not _well_formed(traj, out):
        return out.report(int(np.asarray(traj.times).reshape(-1).shape[0]), float("nan"))
    times, Q, QD = traj.times, traj.q, traj.qd
    n = len(times)
    lo, hi = kin.lower - LIMIT_SLACK_RAD, kin.upper + LIMIT_SLACK_RAD
    vlim = kin.velocity_limits
    for k in range(n):
        t, q, qd = float(times[k]), Q[k], QD[k]
        for j in np.flatnonzero((q < lo) | (q > hi)):
            side, lim = ("below lower", kin.lower[j]) if q[j] < lo[j] else ("above upper", kin.upper[j])
            out.add(f"q{j}", Violation("position_limit", k, t, JOINT_NAMES[j], float(q[j]), float(lim),
                                       f"t={t:.3f}s: {JOINT_NAMES[j]} q={q[j]:.4f} rad {side} limit {lim:.4f} rad"))
        for j in np.flatnonzero(np.abs(qd) > vlim * (1.0 + VELOCITY_SLACK)):
            out.add(f"qd{j}", Violation("velocity", k, t, JOINT_NAMES[j], float(qd[j]), float(vlim[j]),
                                        f"t={t:.3f}s: {JOINT_NAMES[j]} |qd|={abs(qd[j]):.3f} rad/s exceeds "
                                        f"limit {vlim[j]:.2f} rad/s"))
    dt = np.diff(times)[:, None]
    dQ = np.diff(Q, axis=0)
    _per_interval(out, "step", np.abs(dQ), vlim * dt * (1.0 + VELOCITY_SLACK), times,
                  lambda k, j, v, lim: f"t={times[k]:.3f}s (sample {k}->{k + 1}): {JOINT_NAMES[j]} moves {v:.4f} rad "
                                       f"in {dt[k, 0] * 1e3:.1f} ms ({v / dt[k, 0]:.2f} rad/s); limit "
                                       f"{vlim[j]:.2f} rad/s ({lim:.4f} rad)")
    resid = np.abs(dQ - 0.5 * dt * (QD[1:] + QD[:-1]))
    tol = np.full_like(resid, safety.qd_consistency_rad)
    _per_interval(out, "qd_consistency", resid, tol, times,
                  lambda k, j, v, lim: f"t={times[k]:.3f}s (sample {k}->{k + 1}): {JOINT_NAMES[j]} moves "
                                       f"{dQ[k, j]:.4f} rad but its qd integrates to "
                                       f"{0.5 * dt[k, 0] * (QD[k, j] + QD[k + 1, j]):.4f} rad "
                                       f"(mismatch {v:.4f} rad; allowed {lim:.4f} rad)")
    acc = np.diff(QD, axis=0) / dt
    amax = np.asarray(safety.joint_acceleration_limits, float)
    _per_interval(out, "acceleration", np.abs(acc), np.broadcast_to(amax * (1.0 + VELOCITY_SLACK), acc.shape), times,
                  lambda k, j, v, lim: f"t={times[k]:.3f}s (sample {k}->{k + 1}): {JOINT_NAMES[j]} |qdd|={v:.2f} "
                                       f"rad/s^2 exceeds limit {amax[j]:.1f} rad/s^2")
    if n >= 3:
        jerk = np.diff(acc, axis=0) / (0.5 * (dt[1:] + dt[:-1]))
        jmax = np.asarray(safety.joint_jerk_limits, float)
        _per_interval(out, "jerk", np.abs(jerk), np.broadcast_to(jmax * (1.0 + VELOCITY_SLACK), jerk.shape), times,
                      lambda k, j, v, lim: f"t={times[k]:.3f}s (sample {k}->{k + 2}): {JOINT_NAMES[j]} "
                                           f"|qddd|={v:.0f} rad/s^3 exceeds limit {jmax[j]:.0f} rad/s^3")
    ws_lo, ws_hi = np.asarray(motion.workspace_min, float), np.asarray(motion.workspace_max, float)
    tol_T = safety.tcp_pose_tolerance_m
    for k in range(n):
        T = kin.fk(Q[k])
        t = float(times[k])
        err = float(max(np.abs(T[:3, 3] - traj.Ts_world_tcp[k, :3, 3]).max(),
                        np.abs(T[:3, :3] - traj.Ts_world_tcp[k, :3, :3]).max()))
        if not err <= tol_T:
            out.add("tcp", Violation("tcp_pose", k, t, "Ts_world_tcp", err, tol_T,
                                     f"t={t:.3f}s (sample {k}): Ts_world_tcp differs from FK(q) by {err:.4f} "
                                     f"(m or rotation-matrix entry); allowed {tol_T}"))
        p = T[:3, 3]
        for a in np.flatnonzero((p < ws_lo) | (p > ws_hi)):
            axis = "xyz"[a]
            lim = float(ws_lo[a] if p[a] < ws_lo[a] else ws_hi[a])
            out.add(f"ws{axis}", Violation(
                "workspace", k, t, axis, float(p[a]), lim,
                f"t={t:.3f}s: TCP {axis}={p[a]:.4f} m outside the workspace [{ws_lo[a]:.3f}, {ws_hi[a]:.3f}] m"))
    if collision is None or (out.first and not collide_when_refused):
        return out.report(n, float("nan"))
    rep = collision.check(kin, traj)
    for c in rep.contacts:
        out.add(f"c-{c.part}-{c.other}-{c.between_samples}", Violation(
            "collision", c.sample, c.time_s, c.part, c.depth_m, c.allowed_m, c.message()))
    return out.report(n, rep.min_clearance_m)


def _per_interval(out: _Collector, kind: str, value: np.ndarray, limit: np.ndarray, times: np.ndarray,
                  message) -> None:
    """Add one violation per joint for the first interval where ``value`` > ``limit`` ((K, 7) each)."""
    bad = ~(value <= limit)
    for j in np.flatnonzero(bad.any(axis=0)):
        ks = np.flatnonzero(bad[:, j])
        k = int(ks[0])
        v, lim = float(value[k, j]), float(limit[k, j])
        out.add(f"{kind}{j}", Violation(kind, k, float(times[k]), JOINT_NAMES[j], v, lim, message(k, j, v, lim)))
        out.count[f"{kind}{j}"] += len(ks) - 1


def check_trajectory(
    scene: MjScene,
    kin: Fr3Kinematics,
    traj: JointTrajectory,
    cfg: MotionConfig,
    *,
    ignore_bodies: Sequence[str] = (),
    base_data: mujoco.MjData | None = None,
    carried: CarriedObject | None = None,
    safety: SafetyConfig | None = None,
) -> SafetyReport:
    """:func:`check_motion` against a compiled MuJoCo scene (``MjSceneCollisionModel``): tests and evaluators.

    Args:
        scene: compiled scene.
        kin: FR3 kinematics.
        traj: trajectory to check.
        cfg: workspace box.
        ignore_bodies: body names excluded from the collision check; unknown names raise ``ConfigError``.
        base_data: object poses (default: the model's reference configuration).
        carried: the object in the jaws, posed from FK of q while they are closed.
        safety: limits (default ``SafetyConfig()``).
    """
    model = MjSceneCollisionModel(scene, ignore_bodies=ignore_bodies, base_data=base_data, carried=carried)
    return check_motion(kin, traj, cfg, safety or SafetyConfig(), model)


def require_safe(report: SafetyReport) -> None:
    """Raise ``UnsafeTrajectory`` listing the violations if ``report.ok`` is False."""
    if report.ok:
        return
    shown = list(report.violations[:10])
    more = len(report.violations) - len(shown)
    raise UnsafeTrajectory(
        f"trajectory failed {len(report.violations)} safety check(s): " + "; ".join(shown)
        + (f"; ... {more} more" if more > 0 else ""),
        violations=report.details,
    )


__all__ = [
    "JOINT_NAMES", "ROBOT_BODIES", "CarriedObject", "SafetyReport", "Violation", "check_motion",
    "check_trajectory", "require_safe",
]
