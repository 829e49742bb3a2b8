"""Inverse kinematics for the FR3 TCP: damped least squares on the SE(3) error.

The error of the current TCP pose ``T_world_tcp(q)`` against the target is the
pinocchio ``log6`` of ``T_tcp_target = T_world_tcp(q)^-1 T_world_target``, a twist
(6,) [v; w] in the current TCP frame. Each iteration takes one damped step

    dq = -J_e^T (J_e J_e^T + lambda^2 I)^-1 e,     J_e = -Jlog6(T_target_tcp) J_local

adds a small null-space pull toward ``HOME_QPOS`` (the FR3 has one redundant DoF)
and clamps q to the joint limits; joints resting on a limit that the step would push
further out are frozen and the step is re-solved without them. If the tolerance is not met, a few restarts from
seeded random in-limit configurations are tried before raising ``IKError``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from novaplan_core.config import MotionConfig
from novaplan_core.errors import ConfigError, IKError
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot_model.fr3 import HOME_QPOS

NULLSPACE_GAIN = 0.05
"""Fraction of (HOME_QPOS - q) pulled per iteration inside the task null space."""
MAX_STEP_RAD = 0.3
"""Largest joint step per iteration (max-norm), radians."""
NUM_RESTARTS = 6
"""Random restarts after the warm-started attempt fails."""
ORIENTATION_TOL_FACTOR = 10.0
"""Orientation tolerance = this x cfg.ik_tolerance_m, radians."""


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(f"target pose must be a finite (4, 4) T_world_tcp; got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0.0:
        raise ConfigError(f"target rotation is not orthonormal (|R R^T - I| max = {np.abs(R @ R.T - np.eye(3)).max():.2e})")
    # Re-orthonormalise so pinocchio's SE3 sees an exact rotation.
    U, _, Vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = U @ Vt
    return T


def pose_error(T_world_tcp: np.ndarray, T_world_target: np.ndarray) -> tuple[float, float]:
    """(position error m, orientation error rad) between two (4, 4) poses."""
    dp = float(np.linalg.norm(T_world_target[:3, 3] - T_world_tcp[:3, 3]))
    dR = T_world_tcp[:3, :3].T @ T_world_target[:3, :3]
    return dp, float(np.linalg.norm(pin.log3(dR)))


def _dls_step(J: np.ndarray, e: np.ndarray, q: np.ndarray, lam2: float) -> np.ndarray:
    """Damped least-squares step (7,) for task error e with a null-space pull toward home."""
    dq = -J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(J.shape[0]), e)
    null = np.eye(7) - np.linalg.pinv(J, rcond=1e-4) @ J
    return dq + null @ (NULLSPACE_GAIN * (HOME_QPOS - q))


def _dls_solve(
    kin: Fr3Kinematics, target: pin.SE3, q0: np.ndarray, cfg: MotionConfig, position_only: bool,
) -> tuple[np.ndarray, float, float]:
    """One DLS run from q0; returns (q, position error m, orientation error rad)."""
    q = np.clip(q0, kin.lower, kin.upper)
    tol_p = cfg.ik_tolerance_m
    tol_r = ORIENTATION_TOL_FACTOR * cfg.ik_tolerance_m
    lam2 = cfg.ik_damping
    err_p = err_r = np.inf
    for _ in range(cfg.ik_max_iterations):
        oMtcp, J_local = kin.fk_and_local_jacobian(q)
        tcpMtarget = oMtcp.actInv(target)
        err_p = float(np.linalg.norm(target.translation - oMtcp.translation))
        err_r = float(np.linalg.norm(pin.log3(tcpMtarget.rotation)))
        # Converge well past the tolerance (cheap near the solution) so callers get margin.
        if err_p < 0.05 * tol_p and (position_only or err_r < 0.05 * tol_r):
            break
        if position_only:
            # World-aligned translational rows: rotate the local linear Jacobian to the world.
            J = oMtcp.rotation @ J_local[:3]
            e = oMtcp.translation - target.translation
        else:
            # pinocchio's DLS recipe: e = log6(T_tcp_target), de/dq = -Jlog6(T_target_tcp) J_local.
            e = pin.log6(tcpMtarget).vector
            J = -pin.Jlog6(tcpMtarget.inverse()) @ J_local
        dq = _dls_step(J, e, q, lam2)
        # Joints that would leave their range are frozen and the step is re-solved without them.
        blocked = ((q + dq < kin.lower) & (q <= kin.lower + 1e-9)) | ((q + dq > kin.upper) & (q >= kin.upper - 1e-9))
        if blocked.any():
            dq = _dls_step(J * ~blocked, e, q, lam2)
        step = np.abs(dq).max()
        if step > MAX_STEP_RAD:
            dq *= MAX_STEP_RAD / step
        q = np.clip(q + dq, kin.lower, kin.upper)
    else:
        oMtcp = pin.SE3(kin.fk(q))
        err_p = float(np.linalg.norm(target.translation - oMtcp.translation))
        err_r = float(np.linalg.norm(pin.log3(oMtcp.rotation.T @ target.rotation)))
    return q, err_p, err_r


def solve_ik(
    kin: Fr3Kinematics,
    T_world_tcp_target: np.ndarray,
    q_init: np.ndarray,
    cfg: MotionConfig,
    *,
    position_only: bool = False,
    restarts: int = NUM_RESTARTS,
    seed: int = 0,
) -> np.ndarray:
    """Joint angles (7,) rad that put the TCP at ``T_world_tcp_target``.

    Args:
        kin: FR3 kinematics.
        T_world_tcp_target: (4, 4) desired TCP pose in the world (robot base) frame.
        q_init: (7,) warm start, rad (clamped into the joint limits).
        cfg: motion settings: ik_max_iterations, ik_damping (lambda^2), ik_tolerance_m
            (position, m; orientation tolerance is 10x that in rad).
        position_only: ignore the target orientation (3-DoF task, 4-D null space).
        restarts: random restarts (seeded, deterministic) after the warm start fails.
        seed: RNG seed of the restarts.

    Returns:
        (7,) float64 joint angles within ``[kin.lower, kin.upper]``.

    Raises:
        IKError: no attempt reached the tolerance; names the target and the best residual.
        ConfigError: malformed target or q_init.
    """
    T = _check_pose(T_world_tcp_target)
    q0 = np.asarray(q_init, dtype=float)
    if q0.shape != (7,) or not np.all(np.isfinite(q0)):
        raise ConfigError(f"q_init has shape {q0.shape} or non-finite values; expected finite (7,) rad")
    target = pin.SE3(T[:3, :3].copy(), T[:3, 3].copy())
    tol_p = cfg.ik_tolerance_m
    tol_r = ORIENTATION_TOL_FACTOR * cfg.ik_tolerance_m
    rng = np.random.default_rng(seed)
    best: tuple[float, np.ndarray, float, float] | None = None
    starts = [q0] + [rng.uniform(kin.lower, kin.upper) for _ in range(max(0, restarts))]
    for start in starts:
        q, err_p, err_r = _dls_solve(kin, target, start, cfg, position_only)
        ok = err_p <= tol_p and (position_only or err_r <= tol_r)
        if ok:
            return q
        score = err_p / tol_p + (0.0 if position_only else err_r / tol_r)
        if best is None or score < best[0]:
            best = (score, q, err_p, err_r)
    if best is None:  # pragma: no cover - starts is never empty
        raise IKError("IK had no start configuration")
    _, _, err_p, err_r = best
    what = "position" if position_only else "pose"
    raise IKError(
        f"IK failed for target {what} p={np.round(T[:3, 3], 4).tolist()} m "
        f"(z axis {np.round(T[:3, 2], 3).tolist()}): best residual {err_p:.2e} m / {err_r:.2e} rad "
        f"after {len(starts)} attempts; allowed {tol_p:.1e} m / {tol_r:.1e} rad"
    )


__all__ = ["pose_error", "solve_ik"]
