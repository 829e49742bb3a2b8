"""Antipodal grasp candidates from an object's (partial) point cloud.

Gripper frame (GraspGen's convention, so a GraspGen server can replace this proposer):
origin at the TCP, the midpoint between the pad centres; +Z = approach direction (palm
toward the object); +X = closing direction; +Y = Z x X. The TCP is 0.13 m
(``GraspConfig.tcp_offset_m``) along +Z from the FR3 flange. ``T_world_tcp`` maps
gripper-frame points to the world frame. Widths are the pad opening at contact, metres.

Two candidate sources fill the requested count:

1. **Antipodal pairs.** A sampled point p (outward normal n) casts a ray along -n; the
   first cloud point q within ``ray_radius_m`` of the ray whose normal lies in the
   friction cone of the closing axis x = (q - p) / |q - p| closes the pair. The TCP is
   the midpoint, the approach is sampled about x, preferring approaches from above.
2. **Footprint fallback.** A camera sees two or three faces of a block, so the opposite
   faces are missing and (1) finds nothing across them. Horizontal closing axes are then
   sampled from the footprint's flush directions (local minima of its width over yaw;
   rotating-calipers), its PCA axes, and at random. The contacts are the footprint's
   extremes along the axis within the pad's lateral slab; the TCP is their midpoint at a
   sampled height. q_antipodal is the product of three friction-cone margins: the axis'
   angle to the nearest flush direction, the chord-to-full-width ratio of the slab (a
   clipped corner is short), and the weaker contact's observed side-face normal (or
   ``unseen_contact_quality`` where the camera saw no side face).

   The chord is compared with the footprint's width near the slab (``LOCAL_SLAB_FACTOR`` pad
   widths), so a slab over the bar of a handle (bar plus posts, a non-convex footprint) is not
   mistaken for one clipping a corner. A share (``offset_fraction``) of these candidates shifts the
   TCP along the closing axis within the jaw's slack: the nearer pad meets the object first and
   pushes it (a free block slides; a drawer slides out along its rail) until the far pad clamps.
   That is how a fully open jaw fits around a handle bar whose front is closer than half the stroke.

At least ``fallback_fraction`` of the candidates come from (2); (1) fills the rest and
(2) tops up whatever (1) cannot find.

S_conf = q_antipodal * (0.25 + 0.75 * s_vertical) * (1 - w_c + w_c * s_centred), in [0, 1]
(shifted footprint candidates also times 1 - w_o + w_o * exp(-shift^2 / 2 s_o^2)):
q_antipodal is the weaker contact's friction-cone margin, (cos a - cos mu) / (1 - cos mu);
s_vertical rescales z . (0, 0, -1) from [min_approach_down, 1] to [0, 1]; s_centred =
exp(-d^2 / 2 s^2) for the closing line's horizontal distance d from the footprint centre.
The centring term is strong (w_c = 0.7, s = 6 mm) on purpose: on surface clouds the
support score rises by about half when the closing region's side sweeps over a visible
face parallel to the closing axis, which would pull the chosen grasp ~1.3 cm off-centre.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from novaplan_core.config import GraspConfig
from novaplan_core.errors import GraspError
from novaplan_core.grasping.footprint import Footprint, cone_quality
from novaplan_core.grasping.grasp_set import GraspSet, frames_from_axes
from novaplan_core.grasping.gripper_model import PAD_HALF

_DOWN = np.array([0.0, 0.0, -1.0])
_CHORD_TOLERANCE = 0.03
"""Chord-to-width shortfall put down to noise and sampling (measured <= 0.025 on noisy blocks)."""
_ROUNDS = 4
"""Batches each candidate source may draw to fill its share."""
_MIN_YIELD = 0.02
"""A source whose batch yields fewer candidates per sample than this stops drawing."""
LOCAL_SLAB_FACTOR = 2.0
"""The footprint width a slab's chord is compared with is taken in a slab this many pad widths wide."""
OFFSET_MARGIN_M = 0.003
"""A shifted candidate's farther pad stays at least this far beyond the object's face, metres."""


def estimate_normals(points: np.ndarray, k: int = 30) -> np.ndarray:
    """Unit surface normals by PCA over k nearest neighbours, oriented away from the centroid.

    Args:
        points: (N, 3) points, world frame, metres (N >= 3).
        k: neighbours per point, including itself.

    Returns:
        (N, 3) unit normals, world frame.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
        raise GraspError(f"points have shape {pts.shape}; expected (N, 3) with N >= 3")
    k = int(min(max(k, 3), len(pts)))
    _, nbr = cKDTree(pts).query(pts, k=k)
    local = pts[nbr] - pts[nbr].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", local, local)
    normals = np.linalg.eigh(cov)[1][:, :, 0]
    flip = np.sum(normals * (pts - pts.mean(axis=0)), axis=1) < 0.0
    normals[flip] *= -1.0
    return normals


@dataclass(frozen=True)
class AntipodalGraspProposer:
    """Antipodal sampling with a footprint fallback for partial tabletop clouds."""

    max_opening_m: float = 0.085
    """Widest pad opening a candidate may need, metres."""
    friction_cone_deg: float = 20.0
    """mu: half-angle between a contact normal and the closing axis, degrees."""
    normal_neighbours: int = 30
    """k for PCA normal estimation."""
    ray_radius_m: float = 0.003
    """Lateral distance from the ray within which a cloud point is a hit, metres."""
    ray_step_m: float = 0.003
    """Spacing of the ray samples, metres."""
    min_width_m: float = 0.005
    """Thinnest pair accepted, metres."""
    min_approach_down: float = 0.3
    """Lower bound of approach . (0, 0, -1): approaches come from above the table."""
    approach_sigma_deg: float = 30.0
    """Spread of the approach's rotation about the closing axis away from straight down, degrees."""
    fallback_fraction: float = 0.3
    """Least share of candidates from the footprint fallback (more when pairs are scarce)."""
    unseen_contact_quality: float = 0.85
    """Friction-cone quality assumed for a footprint contact on a face the camera does not see."""
    centring_scale_m: float = 0.006
    """Distance of the closing line from the footprint centre where s_centred is exp(-1/2), metres."""
    centring_weight: float = 0.7
    """w_c: weight of s_centred in S_conf."""
    footprint_points: int = 1500
    """At most this many cloud points are used for the footprint computations."""
    offset_fraction: float = 0.3
    """Share of footprint candidates whose TCP is shifted along the closing axis (see ``_closing_offsets``)."""
    offset_scale_m: float = 0.01
    """Shift along the closing axis at which s_offset is exp(-1/2), metres."""
    offset_weight: float = 0.6
    """w_o: weight of s_offset in the confidence of a shifted candidate (centred ones get 1)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.max_opening_m <= 0.2:
            raise GraspError(f"max_opening_m={self.max_opening_m}; allowed: (0, 0.2] m")
        if not 0.0 < self.friction_cone_deg < 90.0:
            raise GraspError(f"friction_cone_deg={self.friction_cone_deg}; allowed: (0, 90)")
        if not 0.0 <= self.fallback_fraction <= 1.0:
            raise GraspError(f"fallback_fraction={self.fallback_fraction}; allowed: [0, 1]")
        if not 0.0 <= self.offset_fraction <= 1.0:
            raise GraspError(f"offset_fraction={self.offset_fraction}; allowed: [0, 1]")
        if self.offset_scale_m <= 0.0 or not 0.0 <= self.offset_weight <= 1.0:
            raise GraspError(f"offset_scale_m={self.offset_scale_m} must be > 0 and offset_weight="
                             f"{self.offset_weight} in [0, 1]")
        if not -1.0 <= self.min_approach_down < 1.0:
            raise GraspError(f"min_approach_down={self.min_approach_down}; allowed: [-1, 1)")

    @classmethod
    def from_config(cls, cfg: GraspConfig) -> AntipodalGraspProposer:
        """A proposer with the gripper stroke of ``cfg``."""
        return cls(max_opening_m=cfg.max_opening_m)

    def propose(
        self, object_points: np.ndarray, object_normals: np.ndarray | None = None, *,
        num_candidates: int = 5000, rng: np.random.Generator | int | None = None,
    ) -> GraspSet:
        """Sample grasp candidates on one object.

        Args:
            object_points: (N, 3) object surface points, world frame (z up, table at the
                bottom), metres; N >= 10.
            object_normals: optional (N, 3) outward normals; estimated by PCA when None.
            num_candidates: how many candidates to return (fewer only if the object is
                wider than the stroke almost everywhere).
            rng: a Generator or seed; None means seed 0.

        Returns:
            GraspSet of at most ``num_candidates`` grasps, widths <= ``max_opening_m``.
        """
        pts = np.asarray(object_points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10:
            raise GraspError(f"object_points have shape {pts.shape}; expected (N, 3) with N >= 10")
        if num_candidates < 1:
            raise GraspError(f"num_candidates={num_candidates} must be >= 1")
        if object_normals is None:
            normals = estimate_normals(pts, self.normal_neighbours)
        else:
            normals = np.asarray(object_normals, dtype=float)
            if normals.shape != pts.shape:
                raise GraspError(f"object_normals have shape {normals.shape}; expected {pts.shape}")
            normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
        fp = Footprint.build(pts, normals, self.footprint_points, gen)
        n_fb_min = int(np.ceil(self.fallback_fraction * num_candidates))
        pairs = self._fill(lambda n: self._antipodal_batch(pts, normals, fp, n, gen), num_candidates - n_fb_min)
        fallback = self._fill(lambda n: self._fallback_batch(fp, n, gen), num_candidates - len(pairs))
        out = GraspSet.concatenate([pairs, fallback])
        if len(out) == 0:
            raise GraspError(
                f"no grasp candidate on {len(pts)} points: the object is wider than the "
                f"{self.max_opening_m} m stroke along every sampled axis"
            )
        return out

    # -- helpers ---------------------------------------------------------------------------

    def _approaches(self, x: np.ndarray, gen: np.random.Generator) -> np.ndarray:
        """(G, 3) approach directions perpendicular to the unit closing axes x, mostly downward."""
        z0 = _DOWN[None, :] - np.sum(_DOWN * x, axis=1, keepdims=True) * x
        norm = np.linalg.norm(z0, axis=1, keepdims=True)
        degenerate = norm[:, 0] < 1e-3  # vertical closing axis: any horizontal approach
        if degenerate.any():
            ref = np.where(np.abs(x[degenerate, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
            alt = np.cross(x[degenerate], ref)
            z0[degenerate], norm[degenerate] = alt, np.linalg.norm(alt, axis=1, keepdims=True)
        z0 = z0 / norm
        phi = gen.normal(0.0, np.radians(self.approach_sigma_deg), len(x))[:, None]
        return np.cos(phi) * z0 + np.sin(phi) * np.cross(x, z0)

    def _score(self, q: np.ndarray, x: np.ndarray, z: np.ndarray, tcp: np.ndarray, fp: Footprint) -> np.ndarray:
        down = z @ _DOWN
        s_vert = np.clip((down - self.min_approach_down) / (1.0 - self.min_approach_down), 0.0, 1.0)
        xh = x[:, :2]
        xh_n = np.linalg.norm(xh, axis=1)
        rel = fp.centre[None, :] - tcp[:, :2]
        lateral = np.where(
            xh_n > 0.2, np.abs(rel[:, 0] * xh[:, 1] - rel[:, 1] * xh[:, 0]) / np.maximum(xh_n, 1e-9),
            np.linalg.norm(rel, axis=1),
        )
        s_centre = np.exp(-0.5 * (lateral / self.centring_scale_m) ** 2)
        w_c = self.centring_weight
        return np.clip(q * (0.25 + 0.75 * s_vert) * (1.0 - w_c + w_c * s_centre), 0.0, 1.0)

    def _antipodal_batch(
        self, pts: np.ndarray, normals: np.ndarray, fp: Footprint, count: int, gen: np.random.Generator,
    ) -> GraspSet:
        cos_mu = float(np.cos(np.radians(self.friction_cone_deg)))
        seeds = gen.integers(0, len(pts), count)
        p, n_p = pts[seeds], normals[seeds]
        t = np.arange(self.min_width_m, self.max_opening_m + 1e-9, self.ray_step_m)
        rays = p[:, None, :] - n_p[:, None, :] * t[None, :, None]
        _, hit = fp.tree.query(rays.reshape(-1, 3), k=1, distance_upper_bound=self.ray_radius_m, workers=-1)
        hit = hit.reshape(count, len(t))
        valid = hit < len(pts)
        hit = np.where(valid, hit, 0)
        axis = pts[hit] - p[:, None, :]
        width = np.linalg.norm(axis, axis=2)
        x = axis / np.maximum(width, 1e-12)[:, :, None]
        c_p = -np.einsum("gkj,gj->gk", x, n_p)
        c_q = np.einsum("gkj,gkj->gk", x, normals[hit])
        ok = valid & (width >= self.min_width_m) & (width <= self.max_opening_m) & (c_p > cos_mu) & (c_q > cos_mu)
        found = ok.any(axis=1)
        rows = np.flatnonzero(found)
        first = np.argmax(ok[rows], axis=1)
        x, w = x[rows, first], width[rows, first]
        q = np.minimum(cone_quality(c_p[rows, first], cos_mu), cone_quality(c_q[rows, first], cos_mu))
        tcp = p[rows] + 0.5 * w[:, None] * x
        z = self._approaches(x, gen)
        keep = (z @ _DOWN) >= self.min_approach_down
        x, w, q, tcp, z = x[keep], w[keep], q[keep], tcp[keep], z[keep]
        conf = self._score(q, x, z, tcp, fp)
        return GraspSet(frames_from_axes(x, z, tcp), w, conf)

    @staticmethod
    def _fill(batch: Callable[[int], GraspSet], count: int) -> GraspSet:
        """Up to ``count`` candidates from batches of ``batch(n)``, sized by the yield so far."""
        sets: list[GraspSet] = []
        total, n = 0, count
        for _ in range(_ROUNDS):
            if total >= count or n <= 0:
                break
            got = batch(n)
            sets.append(got.subset(np.arange(min(len(got), count - total))))
            total += len(sets[-1])
            rate = len(got) / n
            if rate < _MIN_YIELD:
                break
            n = int(np.ceil(min((count - total) / rate * 1.2 + 16, 4 * count)))
        return GraspSet.concatenate(sets)

    def _fallback_batch(self, fp: Footprint, n: int, gen: np.random.Generator) -> GraspSet:
        cos_mu = float(np.cos(np.radians(self.friction_cone_deg)))
        src = gen.random(n)
        minima = fp.minima_yaw[fp.minima_width <= self.max_opening_m]
        minima = minima if len(minima) else fp.minima_yaw
        jitter = gen.normal(0.0, np.radians(2.0), n)
        yaw = np.where(
            src < 0.5, minima[gen.integers(0, len(minima), n)] + jitter,
            np.where(src < 0.75, fp.pca_yaw[gen.integers(0, 2, n)] + jitter, gen.uniform(0.0, np.pi, n)),
        )
        yaw = yaw + np.pi * gen.integers(0, 2, n)  # either jaw may take either side
        q_flush = cone_quality(np.cos(fp.flush_offset(yaw)), cos_mu)
        x = np.c_[np.cos(yaw), np.sin(yaw), np.zeros(n)]
        z = self._approaches(x, gen)
        seed_xy = fp.xy[gen.integers(0, len(fp.xy), n)]
        near_centre = fp.centre + gen.normal(0.0, self.centring_scale_m / 2.0, (n, 2))
        seed_xy = np.where(gen.random(n)[:, None] < 0.5, seed_xy, near_centre)
        z_tcp = gen.uniform(fp.z_lo, fp.z_hi, n)
        pre = np.flatnonzero((q_flush > 0.0) & ((z @ _DOWN) >= self.min_approach_down))
        x, z, q_flush, seed_xy, z_tcp = x[pre], z[pre], q_flush[pre], seed_xy[pre], z_tcp[pre]
        lat_dir = np.c_[-x[:, 1], x[:, 0]]
        lat_seed = np.sum(seed_xy * lat_dir, axis=1)
        c, near = fp.slab_contacts_and_extent(x[:, :2], lat_seed, PAD_HALF[1], LOCAL_SLAB_FACTOR * PAD_HALF[1],
                                              cos_mu, self.unseen_contact_quality)
        seen = c.count >= 5
        # A slab that clips a corner (or passes off-centre over a round footprint) touches
        # faces slanted to the axis: its chord falls short of the full width, by cos(slant).
        # The reference is the footprint's width near the slab, not over the whole object: on a
        # non-convex footprint (a bar handle with its posts) a slab over the bar alone is short
        # of the overall width without touching any slanted face.
        chord = np.where(seen, c.hi - c.lo, 0.0)
        if near is None:  # pragma: no cover - asked for above
            raise GraspError("the footprint returned no local slab extent")
        ratio = chord / np.maximum(np.where(near.count > 0, near.hi - near.lo, 0.0), 1e-9)
        q_chord = cone_quality(np.minimum(ratio + _CHORD_TOLERANCE, 1.0), cos_mu)
        q = q_flush * q_chord * c.quality
        mid = np.where(seen, 0.5 * (np.where(seen, c.lo, 0.0) + np.where(seen, c.hi, 0.0)), 0.0)
        shift = self._closing_offsets(chord, gen)
        tcp = np.c_[x[:, :2] * (mid + shift)[:, None] + lat_dir * lat_seed[:, None], z_tcp]
        width = chord + 2.0 * np.abs(shift)  # the opening at which the nearer pad first touches
        ok = seen & (chord >= self.min_width_m) & (width <= self.max_opening_m) & (q > 0.0)
        idx = np.flatnonzero(ok)
        s_off = np.exp(-0.5 * (shift[idx] / self.offset_scale_m) ** 2)
        conf = self._score(q[idx], x[idx], z[idx], tcp[idx], fp) * (1.0 - self.offset_weight + self.offset_weight * s_off)
        return GraspSet(frames_from_axes(x[idx], z[idx], tcp[idx]), width[idx], conf)

    def _closing_offsets(self, chord: np.ndarray, gen: np.random.Generator) -> np.ndarray:
        """(C,) TCP shifts along the closing axis: 0 for most, uniform within the jaw's slack for some.

        A jaw need not straddle the object centred: closing from an offset, the nearer pad meets the
        object first and pushes it (a free block slides, a drawer handle slides with its drawer)
        until the far pad clamps it. That is how a fully open gripper fits a handle whose bar sits
        closer to the drawer front than half the stroke: the pads straddle the bar off-centre,
        clear of the front. The score prefers centred grasps (``offset_weight``).
        """
        slack = np.maximum(0.5 * (self.max_opening_m - chord) - OFFSET_MARGIN_M, 0.0)
        shift = gen.uniform(-1.0, 1.0, len(chord)) * slack
        return np.where(gen.random(len(chord)) < self.offset_fraction, shift, 0.0)
