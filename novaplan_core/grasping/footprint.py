"""An object's horizontal footprint, for grasping partial tabletop clouds.

A camera sees the top and one or two sides of a block; the top face still spans the
whole footprint. From it come the flush directions of the footprint (local minima of its
width over yaw: where a caliper lies flat against a side, rotating-calipers style; for a
non-convex footprint without such minima, e.g. a handle bar with a post, the directions most
seen side faces point along and their right angles), its
PCA axes, its centre, and, for a horizontal closing axis, the contacts a pad pair of
given lateral half-width would make (the footprint's extremes inside the pad's slab).

World frame, z up, metres; yaws are about world z, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

YAW_BINS = 180
"""Yaw samples over [0, pi) for the footprint width function (1 degree apart)."""
MINIMUM_WINDOW = 8
"""A yaw bin is a flush direction if no bin within this many (degrees) is narrower..."""
EXTREME_RANK = 2
"""The footprint extent along a direction ignores this many most extreme points on each side."""
PROMINENCE_BINS = 15
"""Degrees to either side of a flush direction where its width rise is measured."""
MIN_PROMINENCE = 0.04
"""A flush direction's width rises by at least this fraction PROMINENCE_BINS degrees to either side.
(A side lying flat against the caliper makes a V-shaped minimum; noise on a corner can
make shallow spurious ones.)"""
NORMAL_PEAK_DEG = 5
"""Half-width of the window in which side-face normals vote for a flush direction, degrees."""
NORMAL_PEAK_SHARE = 0.25
"""A normal direction is flush when at least this share of the side-face points vote for it. (A round
footprint's normals spread out: any 10-degree window holds ~6% of them.)"""
MIN_SIDE_POINTS = 30
"""Fewer side-face points than this and their normals elect no flush direction."""
SIDE_BAND_M = 0.004
"""Points within this of a contact extreme count as that contact's face, metres."""
_CHUNK_ELEMENTS = 1 << 17
"""(candidate, point) pairs per chunk: small matrices stay on OpenBLAS's single-thread path."""


def cone_quality(cos_angle: np.ndarray, cos_mu: float) -> np.ndarray:
    """Friction-cone margin (cos a - cos mu) / (1 - cos mu), clipped to [0, 1]."""
    return np.clip((np.asarray(cos_angle) - cos_mu) / (1.0 - cos_mu), 0.0, 1.0)


def _normal_peaks(normals: np.ndarray) -> np.ndarray:
    """Yaw bins (of YAW_BINS over [0, pi)) that many side-face normals point along, and their normals.

    Args:
        normals: (F, 3) unit normals of footprint points; those within 60 deg of horizontal count.
    """
    side = normals[np.abs(normals[:, 2]) < 0.5]
    if len(side) < MIN_SIDE_POINTS:
        return np.zeros(0, dtype=np.int64)
    k = np.floor((np.arctan2(side[:, 1], side[:, 0]) % np.pi) / (np.pi / YAW_BINS)).astype(np.int64) % YAW_BINS
    hist = np.bincount(k, minlength=YAW_BINS).astype(float)
    votes = sum(np.roll(hist, s) for s in range(-NORMAL_PEAK_DEG, NORMAL_PEAK_DEG + 1))
    window = np.stack([np.roll(votes, s) for s in range(-MINIMUM_WINDOW, MINIMUM_WINDOW + 1)])
    peaks = np.flatnonzero((votes >= window.max(axis=0)) & (votes >= NORMAL_PEAK_SHARE * len(side)))
    # The parts are boxes: a face seen flush has flush neighbours at right angles (the camera sees a
    # thin bar's top and ends, rarely its long faces).
    return np.unique(np.r_[peaks, (peaks + YAW_BINS // 2) % YAW_BINS])


@dataclass(frozen=True)
class SlabContacts:
    """Per candidate: the footprint's extremes along a closing axis inside a lateral slab."""

    lo: np.ndarray
    """(C,) lowest coordinate along the closing axis, metres (inf when the slab is empty)."""
    hi: np.ndarray
    """(C,) highest coordinate, metres."""
    count: np.ndarray
    """(C,) footprint points inside the slab."""
    quality: np.ndarray
    """(C,) weaker contact's friction-cone quality from observed side normals, or the unseen value."""


@dataclass(frozen=True)
class Footprint:
    """The object's horizontal footprint: flush directions, PCA axes, centre, height range."""

    tree: cKDTree
    """KD-tree over all object points."""
    xy: np.ndarray
    """(F, 2) subsampled footprint points, metres."""
    normals: np.ndarray
    """(F, 3) their unit normals."""
    widths: np.ndarray
    """(YAW_BINS,) footprint width along yaw k * pi / YAW_BINS, metres."""
    minima_yaw: np.ndarray
    """(L,) yaws of local minima of the footprint width (flush directions), radians in [0, pi)."""
    minima_width: np.ndarray
    """(L,) footprint width at those yaws, metres."""
    pca_yaw: np.ndarray
    """(2,) yaws of the footprint's principal axes, radians."""
    centre: np.ndarray
    """(2,) footprint centre (mid-extents along the narrowest flush axis and its normal), metres."""
    z_lo: float
    """1st percentile of the object's z, metres."""
    z_hi: float
    """99th percentile of the object's z, metres."""

    @staticmethod
    def build(pts: np.ndarray, normals: np.ndarray, max_points: int, gen: np.random.Generator) -> Footprint:
        """Footprint of (N, 3) points with (N, 3) normals, using at most ``max_points`` of them."""
        sel = gen.choice(len(pts), max_points, replace=False) if len(pts) > max_points else np.arange(len(pts))
        xy = pts[sel, :2]
        yaws = np.arange(YAW_BINS) * (np.pi / YAW_BINS)
        proj = xy @ np.stack([np.cos(yaws), np.sin(yaws)])
        k = min(EXTREME_RANK, len(xy) - 1)  # skip the k most extreme points: stray outliers
        part = np.partition(proj, (k, len(xy) - 1 - k), axis=0)
        lo, hi = part[k], part[len(xy) - 1 - k]
        width = hi - lo
        window = np.stack([np.roll(width, s) for s in range(-MINIMUM_WINDOW, MINIMUM_WINDOW + 1)])
        rise = np.minimum(np.roll(width, PROMINENCE_BINS), np.roll(width, -PROMINENCE_BINS)) - width
        minima = np.flatnonzero((width <= window.min(axis=0) + 1e-12) & (rise >= MIN_PROMINENCE * width))
        if len(minima) == 0:
            # No V-shaped width minimum: a round footprint, or a non-convex one (a bar handle with a
            # post, an L) whose width stays flat as it turns. The seen side faces still say which
            # way they face; failing that, every direction is flush.
            minima = _normal_peaks(normals[sel])
        if len(minima) == 0:
            minima = np.arange(YAW_BINS)
        best = minima[np.argmin(width[minima])]
        perp = (best + YAW_BINS // 2) % YAW_BINS
        d0 = np.array([np.cos(yaws[best]), np.sin(yaws[best])])
        d1 = np.array([-d0[1], d0[0]])
        sign = 1.0 if perp == best + YAW_BINS // 2 else -1.0  # yaws[perp] is d1 or -d1
        centre = d0 * 0.5 * (lo[best] + hi[best]) + d1 * sign * 0.5 * (lo[perp] + hi[perp])
        evecs = np.linalg.eigh(np.cov((xy - xy.mean(axis=0)).T))[1]
        z_lo, z_hi = np.quantile(pts[:, 2], [0.01, 0.99])
        return Footprint(
            tree=cKDTree(pts), xy=xy, normals=normals[sel], widths=width, minima_yaw=yaws[minima], minima_width=width[minima],
            pca_yaw=np.arctan2(evecs[1], evecs[0]), centre=centre, z_lo=float(z_lo), z_hi=float(z_hi),
        )

    def flush_offset(self, yaw: np.ndarray) -> np.ndarray:
        """(C,) angle from each yaw to the nearest flush direction (modulo pi), radians in [0, pi/2]."""
        diff = (np.asarray(yaw)[:, None] - self.minima_yaw[None, :] + np.pi / 2) % np.pi - np.pi / 2
        return np.abs(diff).min(axis=1)

    def width_at(self, yaw: np.ndarray) -> np.ndarray:
        """(C,) footprint width along each yaw (any real value, period pi), interpolated, metres."""
        f = (np.asarray(yaw) % np.pi) / (np.pi / YAW_BINS)
        k = np.floor(f).astype(np.int64) % YAW_BINS
        a = f - np.floor(f)
        return (1.0 - a) * self.widths[k] + a * self.widths[(k + 1) % YAW_BINS]

    def slab_contacts(
        self, d: np.ndarray, lat_seed: np.ndarray, half_width_m: float, cos_mu: float, unseen_quality: float,
    ) -> SlabContacts:
        """Where pads closing along horizontal unit axes ``d`` would touch the footprint.

        Args:
            d: (C, 2) unit closing axes in the xy plane.
            lat_seed: (C,) slab centre along the left normal (-d_y, d_x), metres.
            half_width_m: the slab's lateral half-width (the pad's), metres.
            cos_mu: cosine of the friction-cone half-angle.
            unseen_quality: quality of a contact with no observed side-face points.

        Returns:
            SlabContacts; a contact's quality uses the mean normal of the near-horizontal
            footprint points within ``SIDE_BAND_M`` of its extreme (at least 3 of them).
        """
        return self.slab_contacts_and_extent(d, lat_seed, half_width_m, None, cos_mu, unseen_quality)[0]

    def slab_contacts_and_extent(
        self, d: np.ndarray, lat_seed: np.ndarray, half_width_m: float, extent_half_width_m: float | None,
        cos_mu: float, unseen_quality: float,
    ) -> tuple[SlabContacts, SlabContacts | None]:
        """``slab_contacts`` and, on the same axes, the footprint's extremes in a second (wider) slab.

        The projections of the footprint onto the axes are computed once for both slabs; the second
        slab's ``quality`` is all ones (not evaluated). ``extent_half_width_m`` None: no second slab.
        """
        C = len(d)
        lo, hi = np.full(C, np.inf), np.full(C, -np.inf)
        count = np.zeros(C, dtype=np.int64)
        quality = np.ones(C)
        wide = extent_half_width_m is not None
        lo2, hi2 = np.full(C, np.inf), np.full(C, -np.inf)
        count2 = np.zeros(C, dtype=np.int64)
        xy_t = self.xy.T.copy()
        side = (np.abs(self.normals[:, 2]) < 0.5).astype(float)
        n_xy = self.normals[:, :2] * side[:, None]
        n_norm = np.linalg.norm(n_xy, axis=1)
        chunk = max(8, _CHUNK_ELEMENTS // max(len(self.xy), 1))
        for s in range(0, C, chunk):
            sl = slice(s, s + chunk)
            dc = d[sl]
            along = dc @ xy_t
            lateral = np.c_[-dc[:, 1], dc[:, 0]] @ xy_t
            lateral -= lat_seed[sl, None]
            np.abs(lateral, out=lateral)
            slab = lateral <= half_width_m
            lo[sl] = np.where(slab, along, np.inf).min(axis=1)
            hi[sl] = np.where(slab, along, -np.inf).max(axis=1)
            count[sl] = slab.sum(axis=1)
            if wide:
                slab2 = lateral <= extent_half_width_m
                lo2[sl] = np.where(slab2, along, np.inf).min(axis=1)
                hi2[sl] = np.where(slab2, along, -np.inf).max(axis=1)
                count2[sl] = slab2.sum(axis=1)
            q = quality[sl]
            # Normals are oriented away from the cloud's centroid, which on a non-convex footprint (a
            # bar with posts behind it) flips some faces; a contact's face counts by its slant to the
            # axis, whichever way its normal was turned.
            proj = np.abs(dc @ n_xy.T)  # (c, F) |cos| of each side normal to the axis, times |n_xy|
            for edge in (lo[sl], hi[sl]):
                face = (slab & (np.abs(along - edge[:, None]) <= SIDE_BAND_M)).astype(float)
                k = face @ side
                cos_a = np.einsum("cf,cf->c", face, proj) / np.maximum(face @ n_norm, 1e-12)
                q = np.minimum(q, np.where(k >= 3, cone_quality(cos_a, cos_mu), unseen_quality))
            quality[sl] = q
        contacts = SlabContacts(lo=lo, hi=hi, count=count, quality=quality)
        extent = SlabContacts(lo=lo2, hi=hi2, count=count2, quality=np.ones(C)) if wide else None
        return contacts, extent
