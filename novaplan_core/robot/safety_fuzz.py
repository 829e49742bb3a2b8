"""Corrupted trajectories for the safety check: ``corrupt`` one, ``run_fuzz`` many and count the refusals.

A corruption is what a bug upstream (a planner, a file, a wire) could do to a valid trajectory,
each with the check kinds that must catch it (``Corruption.expected``):

===================  ===========================================================  =====================
kind                 what changes                                                  refused by
===================  ===========================================================  =====================
position_jump        one joint jumps 0.01-0.5 rad from a sample on; qd unchanged   step, qd_consistency
position_spike       one sample of one joint moved 0.01-0.5 rad; qd unchanged      step, qd_consistency
non_finite           NaN / +inf / -inf in one element of any array                 non_finite
held_pose_nan        ``Ts_world_tcp`` NaN over the closed-jaw samples              non_finite
time_order           a time stamp repeated, stepped back or swapped                time
velocity_spike       one qd element +-0.5-2 rad/s, q unchanged                     qd_consistency, ...
acceleration_bump    a 60-80 ms bump of one joint with consistent qd (>10 rad/s^2)  acceleration, jerk
time_compression     the whole motion 5x faster (times / 5, qd x 5)                velocity, step, ...
gripper_range        one gripper value outside [0, 0.0425] m                       gripper
tcp_pose             one ``Ts_world_tcp`` moved 2-5 cm off FK(q)                   tcp_pose
into_obstacle        a smooth dip (consistent q, qd) that takes the TCP into a     collision
                     perceived block (needs ``FuzzCase.obstacle_world``)
===================  ===========================================================  =====================

``run_fuzz`` also checks that the valid trajectories pass. ``synthetic_cases`` builds cases from the
robot's ``MjModel`` alone (a perceived block as sampled points, planned motions around it), so a
benchmark (``novaplan bench reliability``) or a test can run the fuzz without a simulator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from novaplan_core.config import MotionConfig, SafetyConfig
from novaplan_core.robot.collision_model import CollisionModel, PerceivedCollisionModel, RobotGeometry
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.safety import check_motion
from novaplan_core.robot.trajectory import GRIPPER_MAX, JointTrajectory, plan_joint_trajectory
from novaplan_core.robot_model.fr3 import HOME_QPOS

KINDS: tuple[str, ...] = (
    "position_jump", "position_spike", "non_finite", "held_pose_nan", "time_order", "velocity_spike",
    "acceleration_bump", "time_compression", "gripper_range", "tcp_pose", "into_obstacle",
)
"""Every corruption ``corrupt`` can make."""
ARRAYS: tuple[str, ...] = ("times", "q", "qd", "gripper", "Ts_world_tcp")


@dataclass(frozen=True)
class FuzzCase:
    """A valid trajectory, the world it is checked in, and what in that world it must not enter."""

    name: str
    traj: JointTrajectory
    collision: CollisionModel
    obstacle_world: np.ndarray | None = None
    """(3,) a point inside a perceived obstacle near the path (for ``into_obstacle``), metres."""


@dataclass(frozen=True)
class Corruption:
    """One corrupted trajectory and the check kinds expected to refuse it."""

    kind: str
    traj: JointTrajectory
    expected: frozenset[str]
    detail: str


@dataclass(frozen=True)
class FuzzResult:
    """Counts of one ``run_fuzz`` (what ``novaplan bench reliability`` reports)."""

    trajectories_corrupted: int
    trajectories_refused: int
    """Corrupted trajectories the check refused."""
    refused_as_expected: int
    """Of those, refused by (at least) one of the kinds the corruption names."""
    valid_checked: int
    valid_passed: int
    by_kind: dict[str, tuple[int, int]] = field(default_factory=dict)
    """kind -> (corrupted, refused)."""
    accepted: tuple[str, ...] = ()
    """Details of corrupted trajectories that passed (empty when the check holds)."""
    unexpected: tuple[str, ...] = ()
    """Details of refusals by another check than the expected ones (first 20)."""

    def record(self) -> dict:
        return {"trajectories_corrupted": self.trajectories_corrupted,
                "trajectories_refused": self.trajectories_refused,
                "refused_as_expected": self.refused_as_expected,
                "valid_checked": self.valid_checked, "valid_passed": self.valid_passed,
                "by_kind": {k: {"corrupted": c, "refused": r} for k, (c, r) in self.by_kind.items()},
                "accepted": list(self.accepted)}


def raw_trajectory(times: np.ndarray, q: np.ndarray, qd: np.ndarray, gripper: np.ndarray, Ts: np.ndarray) -> JointTrajectory:
    """A ``JointTrajectory`` whose constructor checks are bypassed: what arrives when a file or a wire
    delivers the arrays (the safety check must not rely on the constructor)."""
    traj = object.__new__(JointTrajectory)
    for name, a in zip(ARRAYS, (times, q, qd, gripper, Ts)):
        object.__setattr__(traj, name, np.array(a, dtype=float))
    return traj


def _arrays(traj: JointTrajectory) -> list[np.ndarray]:
    return [np.array(getattr(traj, n), dtype=float, copy=True) for n in ARRAYS]


def _bump(times: np.ndarray, t0: float, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Raised-cosine window (0 -> 1 -> 0 over [t0, t0 + width]) and its time derivative, 1/s."""
    u = np.clip((times - t0) / width, 0.0, 1.0)
    b = 0.5 * (1.0 - np.cos(2.0 * np.pi * u))
    db = np.where((u > 0.0) & (u < 1.0), np.pi / width * np.sin(2.0 * np.pi * u), 0.0)
    return b, db


def corrupt(case: FuzzCase | JointTrajectory, rng: np.random.Generator, *, kind: str | None = None,
            kin: Fr3Kinematics | None = None) -> Corruption:
    """Corrupt a valid trajectory (``kind`` drawn from ``KINDS`` when None).

    Args:
        case: the trajectory (or a case, which ``into_obstacle`` needs for its obstacle).
        rng: the randomness.
        kind: one of ``KINDS``.
        kin: FR3 kinematics (``into_obstacle`` and ``tcp_pose`` use it; else those kinds are not drawn).
    """
    traj = case.traj if isinstance(case, FuzzCase) else case
    obstacle = case.obstacle_world if isinstance(case, FuzzCase) else None
    allowed = [k for k in KINDS if (k != "into_obstacle" or (obstacle is not None and kin is not None))]
    if kind is None:
        kind = str(rng.choice(allowed))
    elif kind not in KINDS:
        raise ValueError(f"unknown corruption {kind!r}; known: {list(KINDS)}")
    times, q, qd, g, Ts = _arrays(traj)
    n = len(times)
    k = int(rng.integers(1, n - 1))
    j = int(rng.integers(0, 7))
    sign = float(rng.choice([-1.0, 1.0]))
    if kind == "position_jump":
        d = sign * float(rng.uniform(0.01, 0.5))
        q[k:, j] += d
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts), frozenset({"step", "qd_consistency"}),
                          f"joint {j + 1} jumps {d:+.3f} rad at sample {k}")
    if kind == "position_spike":
        d = sign * float(rng.uniform(0.01, 0.5))
        q[k, j] += d
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts), frozenset({"step", "qd_consistency"}),
                          f"joint {j + 1} sample {k} moved {d:+.3f} rad")
    if kind == "non_finite":
        arrs = [times, q, qd, g, Ts]
        a = int(rng.integers(0, len(arrs)))
        flat = arrs[a].reshape(-1)
        i = int(rng.integers(0, flat.size))
        flat[i] = float(rng.choice([np.nan, np.inf, -np.inf]))
        return Corruption(kind, raw_trajectory(*arrs), frozenset({"non_finite"}), f"{ARRAYS[a]} element {i} = {flat[i]}")
    if kind == "held_pose_nan":
        closed = g < 0.5 * float(g.max()) if float(g.max()) > 0 else np.ones(n, bool)
        idx = np.flatnonzero(closed) if closed.any() else np.arange(n)
        Ts[idx] = np.nan
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts), frozenset({"non_finite"}),
                          f"Ts_world_tcp NaN at {len(idx)} closed-jaw sample(s)")
    if kind == "time_order":
        how = int(rng.integers(0, 3))
        if how == 0:
            times[k] = times[k - 1]
        elif how == 1:
            times[k] = times[k - 1] - float(rng.uniform(1e-4, 0.05))
        else:
            times[k], times[k + 1] = times[k + 1], times[k]
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts), frozenset({"time"}),
                          f"time stamp {k} {['repeated', 'stepped back', 'swapped'][how]}")
    if kind == "velocity_spike":
        d = sign * float(rng.uniform(0.5, 2.0))
        qd[k, j] += d
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts),
                          frozenset({"qd_consistency", "acceleration", "velocity"}),
                          f"qd[{k}, joint {j + 1}] {d:+.2f} rad/s")
    if kind == "acceleration_bump":
        width = float(rng.uniform(0.06, 0.08))
        t0 = float(times[k]) - 0.5 * width
        amp = sign * float(rng.uniform(0.01, 0.03))
        b, db = _bump(times, t0, width)
        q[:, j] += amp * b
        qd[:, j] += amp * db
        Ts_new = Ts if kin is None else np.stack([kin.fk(qi) for qi in q])
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts_new),
                          frozenset({"acceleration", "jerk", "qd_consistency"}),
                          f"joint {j + 1} bump {amp:+.3f} rad over {width * 1e3:.0f} ms at t={times[k]:.2f}s "
                          f"(peak {abs(amp) * 2 * np.pi ** 2 / width ** 2:.0f} rad/s^2)")
    if kind == "time_compression":
        f = float(rng.uniform(4.0, 6.0))
        return Corruption(kind, raw_trajectory(times / f, q, qd * f, g, Ts),
                          frozenset({"velocity", "step", "acceleration", "jerk"}), f"{f:.1f}x faster")
    if kind == "gripper_range":
        g[k] = float(rng.choice([-float(rng.uniform(0.001, 0.02)), GRIPPER_MAX + float(rng.uniform(0.001, 0.02))]))
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts), frozenset({"gripper"}), f"gripper[{k}] = {g[k]:.4f} m")
    if kind == "tcp_pose":
        off = rng.normal(size=3)
        off *= float(rng.uniform(0.02, 0.05)) / np.linalg.norm(off)
        Ts[k, :3, 3] += off
        return Corruption(kind, raw_trajectory(times, q, qd, g, Ts), frozenset({"tcp_pose"}),
                          f"Ts_world_tcp[{k}] moved {np.linalg.norm(off) * 1e3:.0f} mm off FK(q)")
    # into_obstacle: a smooth, consistent dip of the whole arm toward the obstacle
    if kin is None or obstacle is None:
        raise ValueError("into_obstacle needs kin and a FuzzCase with obstacle_world")
    P = np.array([kin.fk(qi)[:3, 3] for qi in q])
    kc = int(np.argmin(np.linalg.norm(P[:, :2] - obstacle[:2], axis=1)))
    target = obstacle + rng.uniform(-0.005, 0.005, size=3)
    J = kin.jacobian(q[kc])
    dq = np.linalg.lstsq(J[:3], target - P[kc], rcond=None)[0]
    width = float(rng.uniform(1.0, 1.6))
    b, db = _bump(times, float(times[kc]) - 0.5 * width, width)
    q = q + b[:, None] * dq
    qd = qd + db[:, None] * dq
    Ts_new = np.stack([kin.fk(qi) for qi in q])
    return Corruption("into_obstacle", raw_trajectory(times, q, qd, g, Ts_new), frozenset({"collision"}),
                      f"dip of {np.linalg.norm(target - P[kc]) * 1e3:.0f} mm toward the obstacle at t={times[kc]:.2f}s")


def run_fuzz(kin: Fr3Kinematics, cases: Sequence[FuzzCase], motion: MotionConfig, safety: SafetyConfig,
             n: int = 1000, seed: int = 0) -> FuzzResult:
    """Check every valid case, then ``n`` corruptions (round-robin over the cases, kinds at random).

    Returns:
        The counts; ``trajectories_refused == trajectories_corrupted`` when the check holds.
    """
    if not cases:
        raise ValueError("run_fuzz needs at least one case")
    rng = np.random.default_rng(seed)
    valid_passed = sum(check_motion(kin, c.traj, motion, safety, c.collision).ok for c in cases)
    refused = as_expected = 0
    by_kind: dict[str, list[int]] = {}
    accepted: list[str] = []
    unexpected: list[str] = []
    for i in range(n):
        case = cases[i % len(cases)]
        c = corrupt(case, rng, kin=kin)
        rep = check_motion(kin, c.traj, motion, safety, case.collision,
                           collide_when_refused="collision" in c.expected)
        counts = by_kind.setdefault(c.kind, [0, 0])
        counts[0] += 1
        if rep.ok:
            accepted.append(f"{case.name}: {c.kind}: {c.detail}")
            continue
        refused += 1
        counts[1] += 1
        kinds = {v.kind for v in rep.details}
        if kinds & c.expected:
            as_expected += 1
        elif len(unexpected) < 20:
            unexpected.append(f"{case.name}: {c.kind}: {c.detail}: refused as {sorted(kinds)}")
    return FuzzResult(trajectories_corrupted=n, trajectories_refused=refused, refused_as_expected=as_expected,
                      valid_checked=len(cases), valid_passed=int(valid_passed),
                      by_kind={k: (v[0], v[1]) for k, v in by_kind.items()},
                      accepted=tuple(accepted), unexpected=tuple(unexpected))


def block_points(centre: np.ndarray, size_m: float = 0.0508, spacing_m: float = 0.004) -> np.ndarray:
    """(K, 3) points on the five exposed faces of an axis-aligned cube resting on the table, world, m."""
    h = size_m / 2.0
    u = np.linspace(-h, h, max(2, int(np.ceil(size_m / spacing_m)) + 1))
    A, B = np.meshgrid(u, u, indexing="ij")
    a, b = A.ravel(), B.ravel()
    faces = [np.c_[a, b, np.full_like(a, h)]]
    for s in (-1.0, 1.0):
        faces.append(np.c_[np.full_like(a, s * h), a, b])
        faces.append(np.c_[a, np.full_like(a, s * h), b])
    return np.concatenate(faces) + np.asarray(centre, float)


def _down(kin: Fr3Kinematics, p: Sequence[float] | np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = kin.fk(HOME_QPOS)[:3, :3]
    T[:3, 3] = p
    return T


def synthetic_cases(model: mujoco.MjModel, kin: Fr3Kinematics, motion: MotionConfig | None = None,
                    safety: SafetyConfig | None = None) -> list[FuzzCase]:
    """Three valid motions in a perceived world of two blocks (sampled points), from the robot model alone.

    ``transit``: over the blocks, 6 cm above the obstacle block's top. ``pick``: down to the grasped
    block (excluded from the world), close, lift, carry past the obstacle block. ``place``: carry the
    grasped block onto the support block (its points apart) and release.
    """
    motion = motion or MotionConfig()
    safety = safety or SafetyConfig()
    robot = RobotGeometry(model)
    s = 0.0508
    obstacle, grasped, support = (np.array([0.50, 0.0, s / 2]), np.array([0.45, -0.20, s / 2]),
                                  np.array([0.45, 0.20, s / 2]))
    P_obs, P_grasp, P_sup = block_points(obstacle), block_points(grasped), block_points(support)
    q0 = HOME_QPOS.copy()
    open_, closed = GRIPPER_MAX, 0.0
    world = PerceivedCollisionModel.from_observation(robot, safety, np.concatenate([P_obs, P_grasp, P_sup]), q0, open_)
    top = s + 0.06
    transit = plan_joint_trajectory(kin, np.array([_down(kin, [0.5, -0.15, top + 0.05]), _down(kin, [0.5, 0.0, top + 0.05]),
                                                   _down(kin, [0.5, 0.15, top + 0.05])]), np.full(3, open_), q0, motion)
    grasp_T = _down(kin, grasped)
    pick_world = PerceivedCollisionModel.from_observation(
        robot, safety, np.concatenate([P_obs, P_grasp, P_sup]), q0, open_, grasped_points=P_grasp,
        T_world_tcp_grasp=grasp_T)
    pick = plan_joint_trajectory(kin, np.array([_down(kin, grasped + [0, 0, 0.10]), grasp_T, grasp_T,
                                                _down(kin, grasped + [0, 0, 0.14]),
                                                _down(kin, obstacle + [0, 0, 0.14])]),
                                 np.array([open_, open_, closed, closed, closed]), q0, motion)
    place_world = PerceivedCollisionModel.from_observation(
        robot, safety, np.concatenate([P_obs, P_grasp, P_sup]), q0, open_, grasped_points=P_grasp,
        support_points=P_sup, T_world_tcp_grasp=grasp_T)
    on_top = support + [0, 0, s + 0.001]
    place = plan_joint_trajectory(kin, np.array([grasp_T, grasp_T, _down(kin, grasped + [0, 0, 0.12]),
                                                 _down(kin, on_top + [0, 0, 0.06]), _down(kin, on_top),
                                                 _down(kin, on_top), _down(kin, on_top + [0, 0, 0.08])]),
                                  np.array([open_, closed, closed, closed, closed, open_, open_]), q0, motion)
    return [FuzzCase("transit", transit, world, obstacle_world=obstacle),
            FuzzCase("pick", pick, pick_world, obstacle_world=obstacle),
            FuzzCase("place", place, place_world, obstacle_world=obstacle)]


__all__ = [
    "KINDS", "Corruption", "FuzzCase", "FuzzResult", "block_points", "corrupt", "raw_trajectory", "run_fuzz",
    "synthetic_cases",
]
