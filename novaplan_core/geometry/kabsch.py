"""Rigid-motion fitting between corresponding 3D point sets (Kabsch), plain and RANSAC."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.errors import TrackingError

_SCORE_POINTS = 96
"""Correspondences each RANSAC hypothesis is scored on (a random subset, shared by all)."""


def kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with Q ~= R P + t.

    Args:
        P: (N, 3) points at the earlier frame, metres.
        Q: (N, 3) the same points at the later frame, metres.

    Returns:
        R (3, 3) proper rotation, t (3,) metres.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] != 3 or len(P) < 3:
        raise TrackingError(f"kabsch needs two (N>=3, 3) arrays of equal shape; got {P.shape} and {Q.shape}")
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    H = (P - cp).T @ (Q - cq)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return R, cq - R @ cp


def _batched_kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch over a batch: P, Q (B, k, 3) -> R (B, 3, 3), t (B, 3)."""
    cp, cq = P.mean(axis=1), Q.mean(axis=1)
    H = np.matmul((P - cp[:, None]).transpose(0, 2, 1), Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    V = Vt.transpose(0, 2, 1)
    Ut = U.transpose(0, 2, 1)
    flip = np.linalg.det(np.matmul(V, Ut)) < 0
    V[flip, :, 2] *= -1.0  # V diag(1, 1, -1): a proper rotation, not a reflection
    R = np.matmul(V, Ut)
    t = cq - np.matmul(R, cp[:, :, None])[:, :, 0]
    return R, t


_PLANAR_MIN_SINE = 1e-3
"""A triplet whose sides meet at a sine below this (nearly collinear) is fitted by the SVD instead."""


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (B, 3) arrays (np.cross without its axis handling)."""
    return np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1], u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                     u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], axis=1)


def _plane_frame(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal in-plane axes e1, e2 and normal n (each (B, 3)) of 3-point sets x (B, 3, 3),
    and (B,) bool: nearly collinear (see ``_PLANAR_MIN_SINE``)."""
    u, v = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    nu, nv = np.sqrt((u * u).sum(axis=1)), np.sqrt((v * v).sum(axis=1))
    n = _cross(u, v)
    nn = np.sqrt((n * n).sum(axis=1))
    flat = ~(nn > _PLANAR_MIN_SINE * nu * nv)
    e1 = u / np.where(nu > 0, nu, 1.0)[:, None]
    n = n / np.where(nn > 0, nn, 1.0)[:, None]
    return e1, _cross(n, e1), n, flat


def _triplet_kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch over a batch of 3-point sets, in closed form: P, Q (B, 3, 3) -> R (B, 3, 3), t (B, 3).

    Three centred points span a plane, so the cross-covariance H has rank 2 and the SVD solution
    maps P's plane normal onto Q's (up to a sign) and rotates in the plane by the 2D Procrustes
    angle. Here both planes get orthonormal bases E = [e1, e2, n_P], F = [f1, f2, n_Q] and
    R = F M E^T, with M the in-plane rotation (n_P -> n_Q) or reflection (n_P -> -n_Q, so R
    stays proper) that attains the larger score, atan2 of the 2D cross-covariance: the same R as
    ``_batched_kabsch`` without a LAPACK call per set. Nearly collinear sets, where the plane
    is ill defined, go to ``_batched_kabsch``.
    """
    cp, cq = P.mean(axis=1), Q.mean(axis=1)
    a, b = P - cp[:, None], Q - cq[:, None]
    e1, e2, n_p, flat_p = _plane_frame(P)
    f1, f2, n_q, flat_q = _plane_frame(Q)
    ax, ay = (a * e1[:, None]).sum(axis=2), (a * e2[:, None]).sum(axis=2)  # (B, 3) in-plane coordinates
    bx, by = (b * f1[:, None]).sum(axis=2), (b * f2[:, None]).sum(axis=2)
    xx, yy, xy, yx = (ax * bx).sum(axis=1), (ay * by).sum(axis=1), (ax * by).sum(axis=1), (ay * bx).sum(axis=1)
    c_rot, s_rot, c_ref, s_ref = xx + yy, xy - yx, xx - yy, xy + yx
    reflect = np.hypot(c_ref, s_ref) > np.hypot(c_rot, s_rot)
    theta = np.where(reflect, np.arctan2(s_ref, c_ref), np.arctan2(s_rot, c_rot))
    c, s = np.cos(theta), np.sin(theta)
    sign = np.where(reflect, -1.0, 1.0)
    # R = F M E^T with M = [[c, -s sign, 0], [s, c sign, 0], [0, 0, sign]]
    g1 = c[:, None] * f1 + s[:, None] * f2  # F M's columns
    g2 = sign[:, None] * (c[:, None] * f2 - s[:, None] * f1)
    g3 = sign[:, None] * n_q
    R = g1[:, :, None] * e1[:, None, :] + g2[:, :, None] * e2[:, None, :] + g3[:, :, None] * n_p[:, None, :]
    flat = np.flatnonzero(flat_p | flat_q)
    if len(flat):
        R[flat] = _batched_kabsch(P[flat], Q[flat])[0]
    t = cq - np.matmul(R, cp[:, :, None])[:, :, 0]
    return R, t


@dataclass(frozen=True)
class RigidFit:
    """Result of a robust rigid fit Q ~= R P + t."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    """(N,) bool."""
    rmse_m: float
    """Root-mean-square residual over the inliers, metres."""

    @property
    def T(self) -> np.ndarray:
        """(4, 4) homogeneous transform."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean()) if self.inliers.size else 0.0


def ransac_kabsch(
    P: np.ndarray, Q: np.ndarray, *, iterations: int = 1000, threshold_m: float = 0.02,
    rng: np.random.Generator | None = None,
) -> RigidFit:
    """Kabsch robust to outlier correspondences: RANSAC over 3-point subsets, then refit on inliers."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    n = len(P)
    if P.shape != Q.shape or n < 3:
        raise TrackingError(f"ransac_kabsch needs >= 3 correspondences of equal shape; got {P.shape}, {Q.shape}")
    rng = rng or np.random.default_rng(0)
    idx = np.stack([rng.choice(n, 3, replace=False) for _ in range(min(iterations, 64))]) if n < 6 else \
        rng.integers(0, n, size=(iterations, 3))
    R, t = _triplet_kabsch(P[idx], Q[idx])
    # Score every hypothesis on one random subset (all hypotheses at once), then
    # re-select the winner's inliers on all points.
    sub = rng.choice(n, size=min(n, _SCORE_POINTS), replace=False)
    # R P + t - Q for all hypotheses as three broadcast multiply-adds: numpy's batched matmul loops
    # over 3x3 products, and one big BLAS product would start OpenBLAS threads (they thrash on 2 cores)
    Ps, Qs = P[sub].T, Q[sub].T  # (3, m)
    moved = R[:, :, 0, None] * Ps[0] + t[:, :, None]  # (B, 3, m)
    moved += R[:, :, 1, None] * Ps[1]
    moved += R[:, :, 2, None] * Ps[2]
    moved -= Qs[None]
    np.square(moved, out=moved)
    res = np.sqrt(moved.sum(axis=1))
    counts = (res < threshold_m).sum(axis=1)
    best = int(np.argmax(counts))
    inliers = np.linalg.norm(P @ R[best].T + t[best] - Q, axis=1) < threshold_m
    if inliers.sum() < 3:
        inliers = np.ones(n, dtype=bool)
    for _ in range(2):  # refit on the inlier set, then re-select inliers once
        Rr, tr = kabsch(P[inliers], Q[inliers])
        r = np.linalg.norm(P @ Rr.T + tr - Q, axis=1)
        new = r < threshold_m
        if new.sum() < 3:
            break
        inliers = new
    Rr, tr = kabsch(P[inliers], Q[inliers])
    r = np.linalg.norm(P[inliers] @ Rr.T + tr - Q[inliers], axis=1)
    return RigidFit(R=Rr, t=tr, inliers=inliers, rmse_m=float(np.sqrt(np.mean(r**2))))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Axis-angle magnitude of a rotation matrix, degrees: arccos((tr R - 1) / 2)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))
