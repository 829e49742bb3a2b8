"""Joint trajectories for the FR3: Cartesian waypoints -> IK -> time-parametrised samples.

Planning pipeline (:func:`plan_joint_trajectory`):

1. The path q_start -> waypoint 0 -> ... -> waypoint N-1 is split into straight TCP
   segments (position lerp, rotation along the geodesic via pinocchio's exp3/log3)
   and densified to at most ``MAX_STEP_M`` / ``MAX_STEP_RAD`` per sub-step.
2. Every sub-step is solved with IK warm-started from the previous solution; a joint
   jumping more than ``BRANCH_FLIP_RAD`` between consecutive samples is an IK branch
   flip and raises ``IKError``.
3. Each sub-step gets the nominal duration max(|dq_j| / (velocity_scale v_j),
   TCP distance / max_ee_speed_mps, ``MIN_SEGMENT_S``); a waypoint segment across
   which the gripper value changes lasts at least ``GRIPPER_SETTLE_S``.
4. Waypoints where the motion stops (gripper change, sharp turn in joint space) split
   the path into runs; each run gets a trapezoidal time law (ramps of ``RAMP_S``) so it
   starts and ends at rest with bounded acceleration.
5. The knots are joined by a C1 cubic Hermite spline per joint (PCHIP slopes, zero at
   run ends), resampled at ``SAMPLE_RATE_HZ``; intervals whose joint or TCP speed
   exceeds the limits are stretched until none does.

Units: seconds, radians, metres. Frames: ``T_world_tcp`` maps TCP-frame points to the
world (robot base) frame.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicHermiteSpline, PchipInterpolator

from novaplan_core.config import FR3_JOINT_ACCELERATION_LIMITS, MotionConfig
from novaplan_core.errors import ConfigError, IKError
from novaplan_core.robot.ik import solve_ik
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot_model.gripper import GRIPPER_STROKE

GRIPPER_MAX = GRIPPER_STROKE / 2.0
"""Largest gripper command (fully open half-opening per finger), metres."""
SAMPLE_RATE_HZ = 100.0
"""Rate of the resampled trajectory, Hz."""
MAX_STEP_M = 0.01
"""Largest TCP translation between IK samples, metres."""
MAX_STEP_RAD = 0.05
"""Largest TCP rotation between IK samples, radians."""
BRANCH_FLIP_RAD = 0.5
"""A joint moving more than this between consecutive IK samples is a branch flip, radians."""
MIN_SEGMENT_S = 0.02
"""Shortest duration of any sub-step, seconds."""
GRIPPER_SETTLE_S = 0.6
"""Shortest duration of a waypoint segment across which the gripper value changes, seconds."""
RAMP_S = 0.25
"""Acceleration / deceleration time of each run's trapezoidal time law, seconds."""
STOP_COS = 0.8
"""Consecutive joint-space directions with a cosine below this make the arm stop between them."""
_TCP_SPEED_SAMPLES = (2, 4, 6)
"""Of the 9 samples per knot interval, those where the TCP speed is checked (Jacobians are costly)."""


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class JointTrajectory:
    """A time-sampled arm + gripper trajectory (arrays are read-only copies).

    Attributes:
        times: (N,) strictly increasing sample times, s, starting at 0.
        q: (N, 7) joint angles, rad.
        qd: (N, 7) joint velocities, rad/s.
        gripper: (N,) commanded half-opening per finger, metres in [0, 0.0425] (0 = closed).
        Ts_world_tcp: (N, 4, 4) planned TCP poses T_world_tcp (FK of q; NaN if unknown).
    """

    times: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    gripper: np.ndarray
    Ts_world_tcp: np.ndarray

    def __post_init__(self) -> None:
        for name in ("times", "q", "qd", "gripper", "Ts_world_tcp"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))
        n = self.times.shape[0] if self.times.ndim == 1 else -1
        expected = {"times": (n,), "q": (n, 7), "qd": (n, 7), "gripper": (n,), "Ts_world_tcp": (n, 4, 4)}
        for name, shape in expected.items():
            if n < 1 or getattr(self, name).shape != shape:
                raise ConfigError(f"JointTrajectory.{name} has shape {getattr(self, name).shape}; expected {shape} with N >= 1")
        if np.any(np.diff(self.times) <= 0.0) or not np.all(np.isfinite(self.times)):
            raise ConfigError("JointTrajectory.times must be finite and strictly increasing")
        if not (np.all(np.isfinite(self.q)) and np.all(np.isfinite(self.qd))):
            raise ConfigError("JointTrajectory.q and .qd must be finite")
        g_lo, g_hi = float(self.gripper.min()), float(self.gripper.max())
        if g_lo < -1e-9 or g_hi > GRIPPER_MAX + 1e-9:
            raise ConfigError(f"gripper values span [{g_lo}, {g_hi}] m; allowed [0, {GRIPPER_MAX}] m")

    @property
    def duration(self) -> float:
        """Time of the last sample, s."""
        return float(self.times[-1] - self.times[0])

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(q (7,) rad, qd (7,) rad/s, gripper m) at time t (s), linear between samples, held outside."""
        ts = self.times
        if t <= ts[0]:
            return self.q[0].copy(), self.qd[0].copy(), float(self.gripper[0])
        if t >= ts[-1]:
            return self.q[-1].copy(), self.qd[-1].copy(), float(self.gripper[-1])
        i = int(np.searchsorted(ts, t, side="right")) - 1
        a = (t - ts[i]) / (ts[i + 1] - ts[i])
        q = (1.0 - a) * self.q[i] + a * self.q[i + 1]
        qd = (1.0 - a) * self.qd[i] + a * self.qd[i + 1]
        g = self.gripper[i + 1] if a > 0.0 else self.gripper[i]
        return q, qd, float(g)


def hold(q: np.ndarray, gripper: float, duration: float, *, kin: Fr3Kinematics | None = None) -> JointTrajectory:
    """Constant trajectory holding q (7,) rad with the gripper at ``gripper`` m for ``duration`` s.

    Sampled at ``SAMPLE_RATE_HZ`` (at least 2 samples). ``Ts_world_tcp`` is FK(q) if ``kin``
    is given, NaN otherwise.
    """
    q = np.asarray(q, dtype=float)
    if q.shape != (7,):
        raise ConfigError(f"q has shape {q.shape}; expected (7,) rad")
    if not (duration > 0.0 and math.isfinite(duration)):
        raise ConfigError(f"duration={duration!r} s must be positive and finite")
    n = max(2, math.ceil(duration * SAMPLE_RATE_HZ) + 1)
    T = kin.fk(q) if kin is not None else np.full((4, 4), np.nan)
    return JointTrajectory(
        times=np.linspace(0.0, duration, n), q=np.tile(q, (n, 1)), qd=np.zeros((n, 7)),
        gripper=np.full(n, float(gripper)), Ts_world_tcp=np.tile(T, (n, 1, 1)),
    )


def _interpolate_segment(T_a: np.ndarray, T_b: np.ndarray) -> list[np.ndarray]:
    """Poses strictly after T_a up to and including T_b along a straight TCP line."""
    dp = T_b[:3, 3] - T_a[:3, 3]
    w = pin.log3(T_a[:3, :3].T @ T_b[:3, :3])
    n = max(1, math.ceil(np.linalg.norm(dp) / MAX_STEP_M), math.ceil(np.linalg.norm(w) / MAX_STEP_RAD))
    poses = []
    for k in range(1, n + 1):
        s = k / n
        T = np.eye(4)
        T[:3, :3] = T_a[:3, :3] @ pin.exp3(s * w)
        T[:3, 3] = T_a[:3, 3] + s * dp
        poses.append(T)
    poses[-1] = T_b.copy()
    return poses


def _warp_run(tau: np.ndarray) -> np.ndarray:
    """Map cumulative nominal times (constant-rate progress) to a trapezoidal time law.

    Args:
        tau: (K,) cumulative nominal times of the run's knots, tau[0] = 0.

    Returns:
        (K,) actual times: the same path, at rest at both ends, never faster than nominal.
    """
    T_nom = float(tau[-1])
    if T_nom <= 0.0:
        return tau.copy()
    if T_nom >= RAMP_S:
        a, T = RAMP_S, T_nom + RAMP_S
    else:
        T = 2.0 * math.sqrt(T_nom * RAMP_S)
        a = T / 2.0
    c = 1.0 / (T - a)  # cruise progress rate, 1/s
    sigma = tau / T_nom
    edge = c * a / 2.0
    t = np.where(
        sigma < edge, np.sqrt(2.0 * a * np.clip(sigma, 0.0, None) / c),
        np.where(sigma <= 1.0 - edge, sigma / c + a / 2.0, T - np.sqrt(2.0 * a * np.clip(1.0 - sigma, 0.0, None) / c)),
    )
    t[0], t[-1] = 0.0, T
    return np.maximum.accumulate(t)


def _spline(times: np.ndarray, Q: np.ndarray, stops: np.ndarray) -> CubicHermiteSpline:
    """C1 Hermite spline through (times, Q) with PCHIP slopes, zero slope at the stop knots."""
    D = PchipInterpolator(times, Q, axis=0).derivative()(times)
    D[stops] = 0.0
    return CubicHermiteSpline(times, Q, D, axis=0)


def _joint_segment(q_from: np.ndarray, q_to: np.ndarray) -> list[np.ndarray]:
    """Joint-space knots from ``q_from`` to ``q_to``, at most ``MAX_STEP_RAD`` per joint apart, ending at ``q_to``."""
    n = max(1, math.ceil(float(np.abs(q_to - q_from).max()) / MAX_STEP_RAD))
    return [q_from + (q_to - q_from) * (k / n) for k in range(1, n + 1)]


@dataclass(frozen=True)
class _Knots:
    """The IK-solved knots of a path (steps 1-3 of ``plan_joint_trajectory``), before timing."""

    Q: list[np.ndarray]
    """Per knot, (7,) joint angles, rad; knot 0 is q_start."""
    dt_nom: list[float]
    """Per knot, the nominal duration of the sub-step ending there, s (0 for knot 0)."""
    gripper: list[float]
    """Per knot, the gripper command, metres."""
    segment: list[int]
    """Per knot, the waypoint segment it ends in (-1 for knot 0)."""
    gvals: list[float]
    """Gripper value at q_start, then at each waypoint, metres."""
    vmax: np.ndarray
    """(7,) joint speed limits the durations use, rad/s."""
    amax: np.ndarray
    """(7,) joint acceleration limits, rad/s^2."""


def _ik_knots(
    kin: Fr3Kinematics, Ts_world_tcp: np.ndarray, gripper: np.ndarray, q_start: np.ndarray, cfg: MotionConfig,
    *, q_last: np.ndarray | None = None, approach_in_joint_space: bool = False,
) -> _Knots:
    """Validate the inputs, densify the path and IK every sub-step (arguments and errors as ``plan_joint_trajectory``)."""
    Ts = np.asarray(Ts_world_tcp, dtype=float)
    g = np.asarray(gripper, dtype=float).reshape(-1)
    q0 = np.asarray(q_start, dtype=float)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4) or Ts.shape[0] < 1:
        raise ConfigError(f"Ts_world_tcp has shape {Ts.shape}; expected (N, 4, 4) with N >= 1")
    if g.shape != (Ts.shape[0],):
        raise ConfigError(f"gripper has shape {g.shape}; expected ({Ts.shape[0]},) to match the waypoints")
    if np.any(g < -1e-9) or np.any(g > GRIPPER_MAX + 1e-9):
        raise ConfigError(f"gripper values {g.tolist()} m out of range; allowed [0, {GRIPPER_MAX}] m")
    if q0.shape != (7,) or not np.all(np.isfinite(q0)):
        raise ConfigError(f"q_start has shape {q0.shape} or non-finite values; expected finite (7,) rad")
    if np.any(q0 < kin.lower - 0.01) or np.any(q0 > kin.upper + 0.01):
        raise ConfigError(f"q_start={np.round(q0, 4).tolist()} rad is outside the joint limits by more than 0.01 rad")
    g = np.clip(g, 0.0, GRIPPER_MAX)
    q0 = np.clip(q0, kin.lower, kin.upper)
    vmax = cfg.velocity_scale * kin.velocity_limits
    amax = cfg.acceleration_scale * np.asarray(FR3_JOINT_ACCELERATION_LIMITS, dtype=float)

    # 1-3: densify, IK, nominal durations. Knot 0 = q_start.
    Q, P, dt_nom, knot_g, knot_seg = [q0], [kin.fk(q0)[:3, 3]], [0.0], [g[0]], [-1]
    poses = [kin.fk(q0)] + list(Ts)
    gvals = [g[0]] + list(g)
    q = q0
    if q_last is not None:
        q_last = np.asarray(q_last, dtype=float)
        if q_last.shape != (7,) or np.any(q_last < kin.lower) or np.any(q_last > kin.upper):
            raise ConfigError(f"q_last={np.round(q_last, 4).tolist()} rad must be (7,) within the joint limits")
    for i in range(len(poses) - 1):
        first = len(Q)
        steps: list[tuple[np.ndarray | None, np.ndarray]]
        if q_last is not None and i == len(poses) - 2:
            steps = [(qk, kin.fk(qk)) for qk in _joint_segment(q, q_last)]
        elif approach_in_joint_space and i == 0:
            steps = [(qk, kin.fk(qk)) for qk in _joint_segment(q, solve_ik(kin, poses[1], q, cfg))]
        else:
            steps = [(None, T) for T in _interpolate_segment(poses[i], poses[i + 1])]
        for q_fixed, T in steps:
            q_new = q_fixed if q_fixed is not None else solve_ik(kin, T, q, cfg)
            jump = np.abs(q_new - q)
            if jump.max() > BRANCH_FLIP_RAD:
                j = int(jump.argmax())
                raise IKError(
                    f"IK branch flip on the way to waypoint {i} (p={np.round(Ts[i, :3, 3], 4).tolist()} m): "
                    f"fr3_joint{j + 1} jumps {jump[j]:.3f} rad between samples; allowed {BRANCH_FLIP_RAD} rad"
                )
            dp = float(np.linalg.norm(T[:3, 3] - P[-1]))
            dt_nom.append(max(float(np.max(jump / vmax)), dp / cfg.max_ee_speed_mps, MIN_SEGMENT_S))
            Q.append(q_new)
            P.append(T[:3, 3].copy())
            knot_g.append(gvals[i + 1])
            knot_seg.append(i)
            q = q_new
        if gvals[i + 1] != gvals[i]:
            seg_t = sum(dt_nom[first:])
            if seg_t < GRIPPER_SETTLE_S:
                for k in range(first, len(dt_nom)):
                    dt_nom[k] *= GRIPPER_SETTLE_S / seg_t
    return _Knots(Q=Q, dt_nom=dt_nom, gripper=knot_g, segment=knot_seg, gvals=gvals, vmax=vmax, amax=amax)


def check_ik_path(
    kin: Fr3Kinematics, Ts_world_tcp: np.ndarray, gripper: np.ndarray, q_start: np.ndarray, cfg: MotionConfig,
    *, q_last: np.ndarray | None = None, approach_in_joint_space: bool = False,
) -> None:
    """Raise exactly the ``IKError`` that ``plan_joint_trajectory`` with these arguments would, without timing the path.

    The IK walk (every densified sub-step, with the branch-flip test) is the only part of the plan that
    can fail for a reachable set of waypoints; the time law and the spline after it cannot. A
    reachability test therefore needs only this walk, and the timed plan is made once, for the winner.

    Raises:
        IKError: as ``plan_joint_trajectory``.
        ConfigError: malformed inputs.
    """
    _ik_knots(kin, Ts_world_tcp, gripper, q_start, cfg, q_last=q_last, approach_in_joint_space=approach_in_joint_space)


def plan_joint_trajectory(
    kin: Fr3Kinematics,
    Ts_world_tcp: np.ndarray,
    gripper: np.ndarray,
    q_start: np.ndarray,
    cfg: MotionConfig,
    *,
    q_last: np.ndarray | None = None,
    approach_in_joint_space: bool = False,
) -> JointTrajectory:
    """Plan a timed joint trajectory through TCP waypoints, starting at rest at q_start.

    Args:
        kin: FR3 kinematics.
        Ts_world_tcp: (N, 4, 4) TCP waypoints T_world_tcp, N >= 1.
        gripper: (N,) half-opening per finger at each waypoint, metres in [0, 0.0425]. The
            command steps to the new value at the start of the segment leading to the
            waypoint, so give a closing/opening its own segment (same pose twice).
        q_start: (7,) current joint angles, rad; the first sample (gripper[0] there).
        cfg: velocity_scale, max_ee_speed_mps and the IK settings.
        q_last: (7,) joint angles of the last waypoint (e.g. the park pose, HOME_QPOS), reached
            in joint space from the one before: a retreat to park from a turned wrist, straight in
            Cartesian space, can pass a pose where the IK flips branch. The last TCP waypoint
            is then ignored (give its FK); the safety check still covers the swept arm.
        approach_in_joint_space: reach the first waypoint (a pre-grasp pose in free space) in joint
            space from q_start, at its IK solution nearest q_start, instead of straight in Cartesian
            space, which from a far-turned wrist can pass a singular pose where the IK flips branch.

    Returns:
        The resampled trajectory (``SAMPLE_RATE_HZ``), at rest at both ends.

    Raises:
        IKError: a waypoint (or an interpolated pose) has no IK solution, or the solution
            flips branch (a joint jumps more than 0.5 rad between consecutive samples).
        ConfigError: malformed inputs.
    """
    knots = _ik_knots(kin, Ts_world_tcp, gripper, q_start, cfg, q_last=q_last,
                      approach_in_joint_space=approach_in_joint_space)
    Q, dt_nom, knot_g, knot_seg, gvals = knots.Q, knots.dt_nom, knots.gripper, knots.segment, knots.gvals
    vmax, amax = knots.vmax, knots.amax
    Q_arr, dt_arr = np.array(Q), np.array(dt_nom)
    seg_arr, g_arr = np.array(knot_seg), np.array(knot_g)

    # 4: runs. A stop at the knot ending segment i-1 if the gripper changes on segment i-1 or i,
    # or the joint-space direction turns sharply there.
    K = len(Q_arr)
    stop = np.zeros(K, dtype=bool)
    stop[0] = stop[-1] = True
    dQ = np.diff(Q_arr, axis=0)
    for k in range(1, K - 1):
        if seg_arr[k] != seg_arr[k + 1]:
            i = seg_arr[k]  # knot k ends segment i
            a, b = dQ[k - 1], dQ[k]
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            gripper_change = gvals[i + 1] != gvals[i] or gvals[i + 2] != gvals[i + 1]
            if gripper_change or na < 1e-9 or nb < 1e-9 or float(a @ b) / (na * nb) < STOP_COS:
                stop[k] = True
    times = np.zeros(K)
    idx = np.flatnonzero(stop)
    for s0, s1 in itertools.pairwise(idx):
        tau = np.concatenate([[0.0], np.cumsum(dt_arr[s0 + 1:s1 + 1])])
        still = np.abs(Q_arr[s0:s1 + 1] - Q_arr[s0]).max() < 1e-9  # e.g. a gripper-only segment
        times[s0:s1 + 1] = times[s0] + (tau if still else _warp_run(tau))
    # 5: spline, velocity verification and local time stretching.
    for _ in range(30):
        spl = _spline(times, Q_arr, stop)
        ratio = _interval_speed_ratios(kin, spl, times, vmax, cfg.max_ee_speed_mps, amax)
        worst = float(ratio.max())
        if worst <= 1.0 + 1e-6:
            break
        dts = np.diff(times) * np.where(ratio > 1.0, ratio * 1.02, 1.0)
        times = np.concatenate([[0.0], np.cumsum(dts)])
    else:  # uniform stretching scales every velocity exactly
        spl = _spline(times, Q_arr, stop)
        worst = float(_interval_speed_ratios(kin, spl, times, vmax, cfg.max_ee_speed_mps, amax).max())
        times = times * max(1.0, worst * 1.001)
        spl = _spline(times, Q_arr, stop)

    n = math.ceil(times[-1] * SAMPLE_RATE_HZ) + 1
    t_out = np.linspace(0.0, times[-1], max(n, 2))
    q_out = np.clip(spl(t_out), kin.lower, kin.upper)
    qd_out = spl.derivative()(t_out)
    # Gripper value of the knot interval containing t (the new value holds right after a knot).
    k_of_t = np.clip(np.searchsorted(times, t_out, side="left"), 0, K - 1)
    g_out = g_arr[k_of_t]
    Ts_out = kin.fk_batch(q_out)
    return JointTrajectory(times=t_out, q=q_out, qd=qd_out, gripper=g_out, Ts_world_tcp=Ts_out)


def _interval_speed_ratios(
    kin: Fr3Kinematics, spl: CubicHermiteSpline, times: np.ndarray, vmax: np.ndarray, ee_max: float,
    amax: np.ndarray,
) -> np.ndarray:
    """Per knot interval (K-1,): max over the interval of joint speed / vmax, TCP speed / ee_max and
    sqrt(joint acceleration / amax) (the factor a time stretch must reach: acceleration scales as 1/s^2)."""
    K = len(times)
    u = np.linspace(0.0, 1.0, 9)
    t_fine = (times[:-1, None] + np.diff(times)[:, None] * u[None, :]).reshape(-1)
    qd = spl.derivative()(t_fine).reshape(K - 1, len(u), 7)
    ratio = np.abs(qd / vmax).max(axis=(1, 2))
    # the cubic pieces' acceleration is linear in t: its extremes are at the knots, both sides
    eps = 1e-9 * np.diff(times)
    qdd = np.concatenate([spl.derivative(2)(times[:-1] + eps), spl.derivative(2)(times[1:] - eps)], axis=1)
    ratio = np.maximum(ratio, np.sqrt(np.abs(qdd.reshape(K - 1, 2, 7) / amax).max(axis=(1, 2))))
    # TCP linear speed at the interval midpoints and ends (Jacobian evaluations are costly).
    q_mid = spl(t_fine).reshape(K - 1, len(u), 7)
    at = list(_TCP_SPEED_SAMPLES)
    v = kin.tcp_linear_velocities(q_mid[:, at].reshape(-1, 7), qd[:, at].reshape(-1, 7))
    return np.maximum(ratio, np.linalg.norm(v, axis=1).reshape(K - 1, len(at)).max(axis=1) / ee_max)


__all__ = ["JointTrajectory", "check_ik_path", "hold", "plan_joint_trajectory"]
