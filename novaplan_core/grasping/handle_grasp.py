"""Parallel-jaw grasps across a bar handle, found in the object's cloud near the human's fingertips.

An antipodal sampler spreads its candidates over the whole object, so on a watering can only a
few dozen of thousands land on the 18 mm handle bar, and those few are poorly scored. The human
video says where the hand holds the object (the calibrated contact fingertip); here the bar is
fitted in the cloud near that contact and the grasps are built across it:

1. **Bar fit.** Lines through pairs of cloud points within ``SEARCH_RADIUS_M`` of a contact are
   scored by the points within ``INLIER_RADIUS_M`` of the line minus ``SHELL_WEIGHT`` times those
   in the shell [``SHELL_INNER_M``, ``SHELL_OUTER_M``] around it, both over the whole cloud and the
   shell along the middle of the span only, where no post joins the bar (RANSAC). A bar has free space
   around it (the gap a hand's fingers or a jaw's pad go through); a line on a larger surface
   (the can's body) has that surface in its shell. The best line is refined by PCA of its
   inliers; the axis position and radius come from a circle fit (trimmed of points off the circle)
   to the inliers projected on the plane across the axis (a camera sees half of a bar; the mean of
   its surface is ~r/2 off the axis). On the simulated can: < 0.5 mm from the axis, r within 0.5 mm.
2. **Grasps.** The TCP sits on the axis at heights along the bar, the approach turns in the plane
   across the axis (``APPROACH_STEPS`` directions), the jaw closes across the bar (closing axis =
   bar axis x approach); the width is the bar's diameter. Approaches more than 60 degrees from the
   direction bar -> body are dropped (the palm would come through the unseen far side of the body),
   and so are candidates whose open gripper
   (``GraspConfig.max_opening_m``) would hit the object's own cloud (the body behind the bar, the
   posts at its ends) are dropped; the scene check is the selector's.

S_conf = q_fit * (0.5 + 0.5 * s_behind) * s_mid, in [0, 1]: q_fit is the share of the search
region's points the bar explains (clipped), s_behind = max(0, approach . b) for the horizontal
direction b from the bar to the cloud's centroid (the palm behind the bar, facing the body, as a
human holds a handle), and s_mid = exp(-d^2 / 2 s^2) for the grasp's distance d from the middle of
the seen bar (s = a quarter of its length).

Gripper frame (GraspGen's, as in ``grasping.grasp_set``): +Z approach, +X closing, TCP between
the pads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.config import GraspConfig
from novaplan_core.errors import GraspError
from novaplan_core.grasping.grasp_set import GraspSet, frames_from_axes
from novaplan_core.grasping.gripper_model import PAD_HALF, collision_free

SEARCH_RADIUS_M = 0.07
"""Cloud points this close to a contact fingertip are searched for the bar (a calibrated tip lands
up to ~5 cm from the bar's axis), metres."""
INLIER_RADIUS_M = 0.013
"""Points this close to a candidate axis belong to the bar (radius up to ~1 cm plus depth noise), metres."""
SHELL_INNER_M = 0.017
"""Inner radius of the shell around a bar that must be free (a pad's room), metres."""
SHELL_OUTER_M = 0.032
"""Outer radius of that shell, metres."""
SHELL_WEIGHT = 2.0
"""A point in the shell costs this many inliers in a line's RANSAC score."""
END_MARGIN_M = 0.02
"""The shell is counted along the inliers' span less this at either end (where posts join a bar), metres."""
MIN_INLIERS = 40
"""A bar needs at least this many cloud points."""
MIN_LENGTH_M = 0.03
"""A bar must be seen over at least this length (a pad is 22 mm wide), metres."""
RADIUS_RANGE_M = (0.004, 0.02)
"""Bar radii a circle fit may return; outside it the radius comes from the points' spread, metres."""
CIRCLE_TRIM_M = 0.002
"""Points farther than this from the fitted circle are left out of the next circle fit, metres."""
RANSAC_ITERATIONS = 400
"""Line hypotheses drawn."""
PAIR_DISTANCE_M = (0.02, 0.10)
"""Distance range of the two points a line hypothesis is drawn through, metres."""
MAX_SEARCH_POINTS = 2000
"""The search region (where line hypotheses are drawn) is subsampled to this many points."""
MAX_CLOUD_POINTS = 3000
"""The cloud the hypotheses are scored on is subsampled to this many points."""
APPROACH_STEPS = 24
"""Approach directions around the bar (every 15 degrees)."""
HEIGHT_STEPS = 7
"""TCP positions along the bar."""
END_CLEARANCE_M = PAD_HALF[1] + 0.004
"""The TCP keeps this far from the seen bar's ends (a pad's half width and a margin), metres."""
SELF_CLEARANCE_M = 0.002
"""The open gripper keeps this far from the object's own points (minus the bar's), metres."""
BAR_EXCLUDE_M = 0.004
"""Points this far beyond the bar's radius from its axis are the bar's own (left out of the self check), metres."""
MIN_BEHIND_COS = 0.5
"""An approach turns at most 60 degrees from the direction bar -> body (cosine): the palm stays outside."""
WIDTH_MARGIN_M = 0.002
"""Added to the fitted diameter for the jaw width, metres."""


@dataclass(frozen=True)
class HandleBar:
    """A straight bar fitted in an object's cloud, world frame."""

    centre: np.ndarray
    """(3,) middle of the seen part of the axis, metres."""
    axis: np.ndarray
    """(3,) unit direction of the axis."""
    half_length: float
    """Half the seen length along the axis, metres."""
    radius: float
    """Bar radius, metres."""
    num_inliers: int
    """Cloud points on the bar."""
    quality: float
    """Share of the search region's points on the bar, in [0, 1]."""

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance of (N, 3) points to the axis segment, metres."""
        rel = np.atleast_2d(points) - self.centre
        s = np.clip(rel @ self.axis, -self.half_length, self.half_length)
        return np.linalg.norm(rel - s[:, None] * self.axis, axis=1)


def _line_distances(points: np.ndarray, origin: np.ndarray, u: np.ndarray) -> np.ndarray:
    rel = points - origin
    return np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1)


def _line_score(cloud: np.ndarray, a: np.ndarray, u: np.ndarray) -> float:
    """RANSAC score of the line a + t u: its inliers in the cloud minus its shell points.

    Both are counted over the whole cloud (a search ball would clip a large surface to a sliver
    that looks like a bar, and a bar to the part near the contact); the shell only along the
    middle of the inliers' span (the posts that hold a bar at its ends stand in its shell).
    """
    rel = cloud - a
    t = rel @ u
    dist = np.linalg.norm(rel - t[:, None] * u, axis=1)
    inl = dist < INLIER_RADIUS_M
    n_in = int(np.count_nonzero(inl))
    if n_in < MIN_INLIERS:
        return -np.inf
    lo, hi = np.percentile(t[inl], [2.0, 98.0])
    mid = (t > lo + END_MARGIN_M) & (t < hi - END_MARGIN_M)
    shell = mid & (dist > SHELL_INNER_M) & (dist < SHELL_OUTER_M)
    return n_in - SHELL_WEIGHT * float(np.count_nonzero(shell))


def _circle_fit(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit to (N, 2) points: centre and radius."""
    A = np.column_stack([2.0 * xy, np.ones(len(xy))])
    b = np.sum(xy * xy, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    return c, float(np.sqrt(max(sol[2] + c @ c, 0.0)))


def _refine(cloud: np.ndarray, origin: np.ndarray, u: np.ndarray) -> HandleBar | None:
    """PCA of the line's inliers, then a circle fit across the axis."""
    for _ in range(3):
        inl = cloud[_line_distances(cloud, origin, u) < INLIER_RADIUS_M]
        if len(inl) < MIN_INLIERS:
            return None
        origin = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - origin, full_matrices=False)
        u = vt[0] if vt[0] @ u >= 0 else -vt[0]
    s = (inl - origin) @ u
    lo, hi = np.percentile(s, [2.0, 98.0])
    if hi - lo < MIN_LENGTH_M:
        return None
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    rel = inl - origin
    mid = (s > lo + END_MARGIN_M) & (s < hi - END_MARGIN_M)  # away from the posts at the ends
    xy = np.column_stack([rel @ e1, rel @ e2])[mid if mid.sum() >= MIN_INLIERS else slice(None)]
    keep = np.ones(len(xy), dtype=bool)
    for _ in range(3):  # trim the points off the circle (a post's face, a stray) and refit
        c, r = _circle_fit(xy[keep])
        res = np.abs(np.linalg.norm(xy - c, axis=1) - r)
        keep = res < CIRCLE_TRIM_M
        if keep.sum() < MIN_INLIERS // 2:
            break
    spread = np.percentile(xy, 95, axis=0) - np.percentile(xy, 5, axis=0)
    if not RADIUS_RANGE_M[0] <= r <= RADIUS_RANGE_M[1] or np.linalg.norm(c) > INLIER_RADIUS_M:
        # a fit that wandered off: the points' mean, radius from their spread across the axis
        c, r = np.zeros(2), float(np.clip(0.5 * spread.max(), *RADIUS_RANGE_M))
    centre = origin + c[0] * e1 + c[1] * e2 + 0.5 * (lo + hi) * u
    return HandleBar(centre=centre, axis=u, half_length=0.5 * float(hi - lo), radius=r,
                     num_inliers=len(inl), quality=0.0)


def fit_handle_bar(
    points: np.ndarray, contact_points: np.ndarray, *, rng: np.random.Generator | int | None = 0,
) -> HandleBar | None:
    """The bar the contact fingertips hold, fitted in the object's cloud; None when none is found.

    Args:
        points: (N, 3) object cloud, world frame, metres.
        contact_points: (K, 3) human fingertip contacts, world frame, metres.
        rng: RANSAC sampling seed or generator.
    """
    pts = np.asarray(points, dtype=float)
    c = np.asarray(contact_points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise GraspError(f"points have shape {pts.shape}; expected (N, 3)")
    if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
        raise GraspError(f"contact_points have shape {c.shape}; expected (K, 3) with K >= 1")
    gen = np.random.default_rng(rng)
    near = np.min(np.linalg.norm(pts[:, None] - c[None], axis=2), axis=1) < SEARCH_RADIUS_M
    local = pts[near]
    if len(local) < MIN_INLIERS:
        return None
    if len(local) > MAX_SEARCH_POINTS:
        local = local[gen.choice(len(local), MAX_SEARCH_POINTS, replace=False)]
    cloud = pts if len(pts) <= MAX_CLOUD_POINTS else pts[gen.choice(len(pts), MAX_CLOUD_POINTS, replace=False)]
    i = gen.integers(0, len(local), RANSAC_ITERATIONS)
    j = gen.integers(0, len(local), RANSAC_ITERATIONS)
    d = local[j] - local[i]
    n = np.linalg.norm(d, axis=1)
    ok = (n >= PAIR_DISTANCE_M[0]) & (n <= PAIR_DISTANCE_M[1])
    best, best_score = None, -np.inf
    for a, u in zip(local[i[ok]], d[ok] / n[ok, None], strict=True):
        score = _line_score(cloud, a, u)
        if score > best_score:
            best, best_score = (a, u), score
    if best is None or best_score < MIN_INLIERS:
        return None
    bar = _refine(pts, *best)
    if bar is None:
        return None
    return HandleBar(bar.centre, bar.axis, bar.half_length, bar.radius, bar.num_inliers,
                     quality=float(min(1.0, bar.num_inliers / len(local))))


def handle_grasps(points: np.ndarray, bar: HandleBar, cfg: GraspConfig) -> GraspSet:
    """Grasps closing across ``bar``, free of the object's own cloud with the jaw open.

    Args:
        points: (N, 3) the object's cloud, world frame, metres (its centroid says where the body is).
        bar: the fitted bar.
        cfg: ``max_opening_m`` (the approach opening, checked against the cloud).

    Returns:
        GraspSet with up to ``APPROACH_STEPS * HEIGHT_STEPS`` candidates (possibly none).
    """
    pts = np.asarray(points, dtype=float)
    u = bar.axis
    e1 = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    ang = np.arange(APPROACH_STEPS) * (2.0 * np.pi / APPROACH_STEPS)
    z_dirs = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2  # (A, 3) approach, across the bar
    reach = max(0.0, bar.half_length - END_CLEARANCE_M)
    s = np.linspace(-reach, reach, HEIGHT_STEPS)
    tcp = bar.centre + s[:, None] * u  # (H, 3)
    Z = np.repeat(z_dirs, len(s), axis=0)
    P = np.tile(tcp, (len(z_dirs), 1))
    S = np.tile(s, len(z_dirs))
    X = np.cross(u, Z)
    Ts = frames_from_axes(X, Z, P)
    width = float(min(cfg.max_opening_m, 2.0 * bar.radius + WIDTH_MARGIN_M))
    widths = np.full(len(Ts), width)
    # the body: the cloud's centroid, seen from the bar across its axis
    to_body = pts.mean(axis=0) - bar.centre
    to_body -= (to_body @ u) * u
    b = to_body / max(float(np.linalg.norm(to_body)), 1e-9)
    s_behind = np.maximum(0.0, Z @ b)
    sigma = max(0.5 * bar.half_length, 1e-3)
    conf = bar.quality * (0.5 + 0.5 * s_behind) * np.exp(-S**2 / (2.0 * sigma**2))
    # The open jaw must not hit the object itself (body, posts); the bar sits between the pads.
    own = pts[bar.distance(pts) > bar.radius + BAR_EXCLUDE_M]
    free = collision_free(Ts, np.full(len(Ts), cfg.max_opening_m), own, SELF_CLEARANCE_M) if len(own) else \
        np.ones(len(Ts), dtype=bool)
    # The gripper comes in from outside the object: an approach from the body's side would bring the
    # palm and the pre-grasp through the body's far side, which the camera does not see.
    free &= Z @ b >= MIN_BEHIND_COS
    return GraspSet(Ts[free], widths[free], np.clip(conf[free], 0.0, 1.0))


def propose_handle_grasps(
    points: np.ndarray, contact_points: np.ndarray, cfg: GraspConfig, *, rng: np.random.Generator | int | None = 0,
) -> tuple[HandleBar | None, GraspSet]:
    """The bar near the contacts and the grasps across it (an empty set when no bar is found)."""
    bar = fit_handle_bar(points, contact_points, rng=rng)
    if bar is None:
        return None, GraspSet.concatenate([])
    return bar, handle_grasps(points, bar, cfg)


__all__ = ["HandleBar", "fit_handle_bar", "handle_grasps", "propose_handle_grasps"]
