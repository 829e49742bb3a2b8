"""Box model of the simulated parallel-jaw gripper, and batched collision / support tests.

Gripper frame (GraspGen's convention): origin at the TCP, the midpoint between the two
pad centres; +Z is the approach direction (from the palm toward the object); +X is the
closing direction; +Y = Z x X. The TCP is ``TCP_OFFSET_M`` = 0.13 m along +Z from the FR3
flange (``attachment_site``). ``T_world_tcp`` maps gripper-frame points to world.

The boxes are read off ``novaplan_core/robot_model/description.py::add_gripper`` (flange frame, TCP at
flange z = 0.13) and re-expressed relative to the TCP, for a pad opening ``o`` (the
distance between the pads' inner faces, metres):

============  =====================================  ======================
box           centre (gripper frame, m)              half extents (m)
============  =====================================  ======================
pad_left      (+(o/2 + 0.004), 0, 0)                 (0.004, 0.011, 0.022)
pad_right     (-(o/2 + 0.004), 0, 0)                 (0.004, 0.011, 0.022)
finger_left   (+(o/2 + 0.012), 0, -0.040)            (0.006, 0.012, 0.020)
finger_right  (-(o/2 + 0.012), 0, -0.040)            (0.006, 0.012, 0.020)
housing       (0, 0, -0.065)                         (0.050, 0.025, 0.025)
coupling      (0, 0, -0.110)                         (0.038, 0.038, 0.020)
============  =====================================  ======================

The coupling is a cylinder (radius 0.038 m) in the scene, boxed here. The arm links above
the flange are not modelled.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from novaplan_core.errors import GraspError

TCP_OFFSET_M = 0.13
"""Flange (attachment_site) to TCP along the gripper's +Z, metres."""
MAX_OPENING_M = 0.085
"""Distance between the pads' inner faces when fully open, metres."""
PAD_HALF = np.array([0.004, 0.011, 0.022])
"""Half extents of one pad box, metres."""
BOX_NAMES = ("pad_left", "pad_right", "finger_left", "finger_right", "housing", "coupling")
"""Names of the boxes, in the order of ``box_centres`` and ``BOX_HALVES``."""
BOX_HALVES = np.array([
    PAD_HALF, PAD_HALF,
    [0.006, 0.012, 0.020], [0.006, 0.012, 0.020],
    [0.050, 0.025, 0.025],
    [0.038, 0.038, 0.020],
])
"""(B, 3) half extents of each box, gripper frame, metres."""
_SIDE = np.array([1.0, -1.0, 1.0, -1.0, 0.0, 0.0])
"""Which way each box moves with the opening: +1 left (+X), -1 right, 0 fixed."""
_BASE = np.array([
    [0.004, 0.0, 0.0], [0.004, 0.0, 0.0],
    [0.012, 0.0, -0.040], [0.012, 0.0, -0.040],
    [0.0, 0.0, -0.065],
    [0.0, 0.0, -0.110],
])
"""Box centre offsets: x is measured outward from the pad's inner face, metres."""
_CHUNK_ELEMENTS = 1 << 17
"""(grasp, point) pairs per chunk of the dense support computation: 0.5 MB float32, cache-sized,
and below OpenBLAS's threading threshold (its threads thrash on a busy 2-core machine)."""


def _check_openings(openings: np.ndarray | float, count: int | None = None) -> np.ndarray:
    o = np.atleast_1d(np.asarray(openings, dtype=float))
    if count is not None and o.shape != (count,):
        raise GraspError(f"widths have shape {o.shape}; expected ({count},), one per grasp")
    if o.size and (not np.all(np.isfinite(o)) or o.min() < 0.0 or o.max() > MAX_OPENING_M + 1e-9):
        raise GraspError(f"openings span [{o.min()}, {o.max()}] m; allowed: [0, {MAX_OPENING_M}] m")
    return o


def _check_poses(Ts: np.ndarray) -> np.ndarray:
    Ts = np.asarray(Ts, dtype=float)
    if Ts.ndim != 3 or Ts.shape[1:] != (4, 4):
        raise GraspError(f"Ts_world_tcp has shape {Ts.shape}; expected (G, 4, 4)")
    return Ts


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GraspError(f"{name} has shape {p.shape}; expected (N, 3)")
    return p


def box_centres(openings: np.ndarray | float) -> np.ndarray:
    """Centres of the gripper boxes for each opening.

    Args:
        openings: (G,) or scalar distance between the pads' inner faces, metres, in
            [0, MAX_OPENING_M].

    Returns:
        (G, B, 3) box centres, gripper frame, metres (B = len(BOX_NAMES)).
    """
    o = _check_openings(openings)
    c = np.broadcast_to(_BASE, (len(o), *_BASE.shape)).copy()
    c[:, :, 0] = _SIDE[None, :] * (o[:, None] / 2.0 + _BASE[None, :, 0])
    return c


def _box_excess(local: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Per-axis |p - c| - h for points in a box's own axes (negative = inside on that axis)."""
    return np.abs(local - centre) - half


def signed_distance_to_gripper(points_g: np.ndarray, opening: float) -> np.ndarray:
    """Signed distance from gripper-frame points to the union of the gripper boxes.

    Args:
        points_g: (N, 3) points in the gripper frame, metres.
        opening: distance between the pads' inner faces, metres.

    Returns:
        (N,) distance to the nearest box, metres; negative inside a box.
    """
    p = _check_points(points_g, "points_g")
    c = box_centres(opening)[0]
    q = _box_excess(p[:, None, :], c[None], BOX_HALVES[None])  # (N, B, 3)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return (outside + inside).min(axis=1)


def points_in_gripper(points_g: np.ndarray, opening: float, *, margin_m: float = 0.0) -> np.ndarray:
    """Which gripper-frame points lie inside (or within ``margin_m`` of) any gripper box.

    Args:
        points_g: (N, 3) points in the gripper frame, metres.
        opening: distance between the pads' inner faces, metres.
        margin_m: distance from a box surface that still counts as inside, metres.

    Returns:
        (N,) bool mask.
    """
    return signed_distance_to_gripper(points_g, opening) <= margin_m


def palm_lines(Ts_world_tcp: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """The segment between the two finger roots (the pads' outer top ends), world frame.

    Args:
        Ts_world_tcp: (G, 4, 4) grasp poses.
        widths: (G,) opening between the pads' inner faces, metres.

    Returns:
        (G, 2, 3) segment end points in the world, metres (left end, right end).
    """
    Ts = _check_poses(Ts_world_tcp)
    w = _check_openings(widths, len(Ts))
    x_end = w / 2.0 + 2.0 * PAD_HALF[0]
    ends_g = np.zeros((len(Ts), 2, 3))
    ends_g[:, 0, 0], ends_g[:, 1, 0] = x_end, -x_end
    ends_g[:, :, 2] = -PAD_HALF[2]
    return np.einsum("gij,gkj->gki", Ts[:, :3, :3], ends_g) + Ts[:, None, :3, 3]


_QUERY_ORDER = (0, 1, 2, 3, 4, 5)
"""Boxes in test order, most often hit first (pads near the table); later boxes skip colliders."""


def _bounding_spheres(half: np.ndarray) -> tuple[np.ndarray, float]:
    """Spheres covering a box: split along its longest axis into near-cubic pieces.

    Returns:
        ((S, 3) sphere centres relative to the box centre, their radius), metres.
    """
    axes = np.argsort(half)
    n = max(1, int(round(half[axes[2]] / half[axes[1]])))
    piece = half.copy()
    piece[axes[2]] /= n
    centres = np.zeros((n, 3))
    centres[:, axes[2]] = ((n - 1) - 2.0 * np.arange(n)) * piece[axes[2]]  # +Z (fingertip) piece first
    return centres, float(np.linalg.norm(piece))


_SPHERES = tuple(_bounding_spheres(h) for h in BOX_HALVES)
"""Per box: bounding-sphere centres (box frame) and radius; the KD-tree pre-selection volumes."""


def _pairs_hit(
    R: np.ndarray, t: np.ndarray, centres_g: np.ndarray, half: np.ndarray, pts: np.ndarray,
    gi: np.ndarray, pj: np.ndarray, threshold_m: float,
) -> np.ndarray:
    """(P,) whether point pj is within threshold of the box (centre centres_g[gi]) of grasp gi."""
    local = np.einsum("pji,pj->pi", R[gi], pts[pj] - t[gi]) - centres_g[gi]
    q = np.maximum(np.abs(local) - half, 0.0)
    return np.einsum("pi,pi->p", q, q) <= threshold_m * threshold_m


def collision_free(
    Ts_world_tcp: np.ndarray, widths: np.ndarray, scene_points: np.ndarray, threshold_m: float,
    *, tree: cKDTree | None = None,
) -> np.ndarray:
    """Which grasps keep every scene point farther than ``threshold_m`` from the gripper boxes.

    Each box is covered by one or two bounding spheres (split along its longest axis). Per
    sphere and still-free grasp, one batched KD-tree query finds the nearest scene point:
    none within the radius means that part is free, one inside the box is a collision.
    Only undecided spheres get a ball query, whose (grasp, point) pairs are tested exactly
    in the gripper frame. Boxes go pads first, so most colliders drop out early. No Python
    loop over grasps.

    Args:
        Ts_world_tcp: (G, 4, 4) grasp poses.
        widths: (G,) opening between the pads' inner faces at which to test, metres.
        scene_points: (M, 3) obstacle points in the world (without the grasped object), metres.
        threshold_m: clearance below which a point collides, metres (>= 0).
        tree: optional prebuilt ``cKDTree(scene_points)`` to reuse.

    Returns:
        (G,) bool, True where no scene point is within ``threshold_m`` of any box.
    """
    Ts = _check_poses(Ts_world_tcp)
    o = _check_openings(widths, len(Ts))
    pts = _check_points(scene_points, "scene_points")
    if threshold_m < 0.0:
        raise GraspError(f"threshold_m={threshold_m} must be >= 0")
    free = np.ones(len(Ts), dtype=bool)
    if len(Ts) == 0 or len(pts) == 0:
        return free
    tree = tree if tree is not None else cKDTree(pts)
    R, t = Ts[:, :3, :3], Ts[:, :3, 3]
    centres_g = box_centres(o)  # (G, B, 3)
    for b in _QUERY_ORDER:
        offsets, radius = _SPHERES[b]
        for offset in offsets:
            g = np.flatnonzero(free)
            if len(g) == 0:
                return free
            cb = centres_g[g, b]
            sphere_w = np.einsum("gij,gj->gi", R[g], cb + offset) + t[g]
            r = radius + threshold_m
            dist, near = tree.query(sphere_w, k=1, distance_upper_bound=r, workers=-1)
            close = np.flatnonzero(dist <= r)
            hit = _pairs_hit(R, t, centres_g[:, b], BOX_HALVES[b], pts, g[close], near[close], threshold_m)
            free[g[close[hit]]] = False
            open_ = close[~hit]
            if len(open_) == 0:
                continue
            pairs = cKDTree(sphere_w[open_]).sparse_distance_matrix(tree, r, output_type="ndarray")
            gi = g[open_[pairs["i"]]]
            hit = _pairs_hit(R, t, centres_g[:, b], BOX_HALVES[b], pts, gi, pairs["j"], threshold_m)
            free[gi[hit]] = False
    return free


def support_fraction(
    Ts_world_tcp: np.ndarray, widths: np.ndarray, object_points: np.ndarray, radius_m: float,
) -> np.ndarray:
    """Fraction of object points within ``radius_m`` of each grasp's closing region.

    The closing region is the box swept between the pads' inner faces: centred at the TCP,
    half extents (width / 2, 0.011, 0.022) m in the gripper frame.

    Args:
        Ts_world_tcp: (G, 4, 4) grasp poses.
        widths: (G,) distance between the pads' inner faces, metres.
        object_points: (N, 3) object points, world frame, metres.
        radius_m: distance from the region that still counts, metres (>= 0).

    Returns:
        (G,) float in [0, 1].
    """
    Ts = _check_poses(Ts_world_tcp)
    w = _check_openings(widths, len(Ts))
    pts = _check_points(object_points, "object_points")
    if radius_m < 0.0:
        raise GraspError(f"radius_m={radius_m} must be >= 0")
    out = np.zeros(len(Ts))
    if len(pts) == 0 or len(Ts) == 0:
        return out
    centroid = pts.mean(axis=0)
    p = (pts - centroid).T.astype(np.float32)  # (3, N)
    axes = np.transpose(Ts[:, :3, :3], (0, 2, 1)).astype(np.float32)  # (G, 3 gripper axes, 3 world)
    offsets = np.einsum("gij,gi->gj", Ts[:, :3, :3], Ts[:, :3, 3] - centroid).astype(np.float32)
    halves = np.empty((len(Ts), 3), dtype=np.float32)
    halves[:, 0], halves[:, 1], halves[:, 2] = w / 2.0, PAD_HALF[1], PAD_HALF[2]
    r2 = np.float32(radius_m * radius_m)
    chunk = max(8, _CHUNK_ELEMENTS // len(pts))
    for s in range(0, len(Ts), chunk):
        sl = slice(s, s + chunk)
        d2 = np.zeros((len(axes[sl]), p.shape[1]), dtype=np.float32)
        for i in range(3):
            x = axes[sl, i] @ p  # (C, N); small enough to stay on OpenBLAS's single-thread path
            x -= offsets[sl, i, None]
            np.abs(x, out=x)
            x -= halves[sl, i, None]
            np.maximum(x, 0.0, out=x)
            np.square(x, out=x)
            d2 += x
        out[sl] = np.count_nonzero(d2 <= r2, axis=1) / len(pts)
    return out
