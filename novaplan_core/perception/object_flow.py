"""Object flow: 3D keypoint tracks of the target and its 6-DoF motion per frame.

T[t] is the frame-0 -> t object motion in the camera frame, composed from robust
Kabsch fits between adjacent frames on the points visible in both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from novaplan_core.camera import CameraIntrinsics
from novaplan_core.config import ObjectFlowConfig
from novaplan_core.geometry.kabsch import ransac_kabsch, rotation_angle_deg
from novaplan_core.perception.pointcloud import project, sample_depth_median, unproject
from novaplan_core.perception.tracking import Tracks2D, lk_step, on_mask, sample_keypoints


@dataclass(frozen=True)
class ObjectFlow:
    """3D tracks and per-frame rigid motion of one object (camera frame, metres)."""

    tracks: Tracks2D
    points: np.ndarray
    """(T, N, 3) lifted track points, camera frame, metres (NaN where unknown)."""
    visible: np.ndarray
    """(T, N) bool: 2D-visible with valid depth."""
    Ts_motion: np.ndarray
    """(T, 4, 4) object motion frame 0 -> t, camera frame; entry 0 identity."""
    methods: tuple[str, ...]
    """Per entry: "identity" (frame 0), "static" (pixels did not move), "adjacent_ransac",
    "adjacent_ransac_translation" (the rotation did not pay for itself, see
    ``_select_motion_model``), "adjacent_translation" (too few points for a rotation) or
    "failed_reused_previous"."""
    valid_point_counts: tuple[int, ...]
    inlier_ratios: tuple[float, ...]
    rmse_by_step: tuple[float, ...]
    rotation_degrees: tuple[float, ...]
    """Axis-angle of each adjacent-pair rotation (T-1 entries), degrees."""
    failed_steps: tuple[int, ...] = field(default=())

    @property
    def valid(self) -> bool:
        """Contract rule: >= 2 frames and points, no failed step, finite rotations."""
        return (
            len(self.Ts_motion) >= 2 and self.points.shape[1] >= 2 and not self.failed_steps
            and bool(np.all(np.isfinite(self.rotation_degrees)))
        )

    @property
    def max_rotation_deg(self) -> float:
        return float(max(self.rotation_degrees)) if self.rotation_degrees else 0.0

    def record(self) -> dict:
        """The contract's ``object_motion`` record."""
        return {
            "valid": self.valid,
            "num_frames": int(len(self.Ts_motion)),
            "has_relative_transforms": True,
            "methods": list(self.methods),
            "valid_point_counts": list(self.valid_point_counts),
            "inlier_ratios": [float(x) for x in self.inlier_ratios],
            "rmse_by_step": [float(x) for x in self.rmse_by_step],
            "failed_frames": list(self.failed_steps),
        }


@dataclass(frozen=True)
class _PairStep:
    """One frame pair's motion estimate."""

    step: np.ndarray
    method: str
    inlier_ratio: float
    rmse_m: float
    inliers: np.ndarray | None
    """(k,) bool over the pair's points, when a RANSAC fit ran."""
    fit_rotation_deg: float | None = None
    """Rotation of the contract's RANSAC-Kabsch fit when the step itself keeps none (translation only)."""

    @property
    def rotation_deg(self) -> float:
        """The rotation the switch sees: the step's own, or the contract fit's for a translation-only step."""
        if self.fit_rotation_deg is not None:
            return self.fit_rotation_deg
        return rotation_angle_deg(self.step[:3, :3])


def _pair_step(P0: np.ndarray, P1: np.ndarray, pixel_motion: float | None, cfg: ObjectFlowConfig,
               rng: np.random.Generator) -> _PairStep | None:
    """Motion of one frame pair from its k corresponding 3D points; None when k < min_visible_points."""
    k = len(P0)
    if k < cfg.min_visible_points:
        return None
    if pixel_motion is not None and pixel_motion < cfg.static_px:
        # The object's pixels did not move: keep its pose rather than integrate fit noise.
        return _PairStep(np.eye(4), "static", 1.0, 0.0, None)
    if pixel_motion is not None and k < cfg.min_points_for_rotation:
        # Too few points to fix a rotation reliably: the motion translates by the median 3D
        # displacement. The switch still sees the rotation the contract's fit gives on these
        # >= min_visible_points points (contract section 6): this regime is where tracking
        # collapses (a watering can tilting 40-55 deg between frames keeps 5-10 of ~200 LK
        # points), and reporting 0 deg there would hide exactly the large rotation that
        # eq. (switch) exists to catch. Blocks almost never get here (1 step in 20 rollouts).
        step = np.eye(4)
        step[:3, 3] = np.median(P1 - P0, axis=0)
        rmse = float(np.sqrt(np.mean(np.sum((P0 + step[:3, 3] - P1) ** 2, axis=1))))
        fit = ransac_kabsch(P0, P1, iterations=cfg.kabsch_ransac_iterations,
                            threshold_m=cfg.kabsch_inlier_threshold_m, rng=rng)
        return _PairStep(step, "adjacent_translation", 1.0, rmse, None, fit_rotation_deg=rotation_angle_deg(fit.R))
    fit = ransac_kabsch(P0, P1, iterations=cfg.kabsch_ransac_iterations,
                        threshold_m=cfg.kabsch_inlier_threshold_m, rng=rng)
    if pixel_motion is None:  # plain contract behaviour: every fitted rotation is kept
        return _PairStep(fit.T, "adjacent_ransac", fit.inlier_ratio, fit.rmse_m, fit.inliers)
    step, method = _select_motion_model(P0[fit.inliers], P1[fit.inliers], fit)
    return _PairStep(step, method, fit.inlier_ratio, fit.rmse_m, fit.inliers)


def rigid_motion_from_points(points: np.ndarray, visible: np.ndarray, cfg: ObjectFlowConfig) -> dict:
    """Compose adjacent-pair RANSAC-Kabsch fits into frame-0 -> t motions."""
    T = len(points)
    rng = np.random.default_rng(cfg.seed)
    Ts = np.tile(np.eye(4), (T, 1, 1))
    methods, counts, ratios, rmses, rots, failed = ["identity"], [int(visible[0].sum())], [1.0], [0.0], [], []
    for t in range(1, T):
        both = visible[t - 1] & visible[t]
        counts.append(int(both.sum()))
        pair = _pair_step(points[t - 1, both], points[t, both], None, cfg, rng)
        if pair is None:
            Ts[t] = Ts[t - 1]
            methods.append("failed_reused_previous")
            ratios.append(0.0)
            rmses.append(float("nan"))
            rots.append(0.0)
            failed.append(t)
            continue
        Ts[t] = pair.step @ Ts[t - 1]
        methods.append(pair.method)
        ratios.append(pair.inlier_ratio)
        rmses.append(pair.rmse_m)
        rots.append(pair.rotation_deg)
    return dict(
        Ts_motion=Ts, methods=tuple(methods), valid_point_counts=tuple(counts), inlier_ratios=tuple(ratios),
        rmse_by_step=tuple(rmses), rotation_degrees=tuple(rots), failed_steps=tuple(failed),
    )


def _select_motion_model(P: np.ndarray, Q: np.ndarray, fit) -> tuple[np.ndarray, str]:
    """Rigid step or pure translation, by the Bayesian information criterion.

    A rotation fitted to a few dozen noisy points on a small object is mostly noise,
    and composed over a video it random-walks into tens of degrees of tilt. The
    rotation is kept only when it explains the inliers better than a translation
    does by more than its three extra parameters cost: n ln(RSS_t / RSS_r) > 3 ln n.
    """
    n = len(P)
    if n < 4:
        return fit.T, "adjacent_ransac"
    t_only = (Q - P).mean(axis=0)
    rss_t = float(((P + t_only - Q) ** 2).sum())
    rss_r = float(((P @ fit.R.T + fit.t - Q) ** 2).sum())
    if rss_r <= 0 or n * np.log(max(rss_t, 1e-18) / max(rss_r, 1e-18)) > 3.0 * np.log(n):
        return fit.T, "adjacent_ransac"
    step = np.eye(4)
    step[:3, 3] = t_only
    return step, "adjacent_ransac_translation"


def _lk_in_roi(g0: np.ndarray, g1: np.ndarray, p0: np.ndarray, mask: np.ndarray, cfg: ObjectFlowConfig):
    """LK on a crop around the object (and its points) only: the pyramids dominate the cost."""
    h, w = g0.shape
    v, u = np.nonzero(mask)
    if len(u) == 0 or len(p0) == 0:
        return lk_step(g0, g1, p0, cfg)
    pad = cfg.lk_window_px * (2 ** cfg.lk_pyramid_levels)
    u0 = int(max(0, min(u.min(), p0[:, 0].min()) - pad))
    u1 = int(min(w, max(u.max(), p0[:, 0].max()) + pad + 1))
    v0 = int(max(0, min(v.min(), p0[:, 1].min()) - pad))
    v1 = int(min(h, max(v.max(), p0[:, 1].max()) + pad + 1))
    off = np.array([u0, v0], dtype=np.float32)
    p1, ok = lk_step(g0[v0:v1, u0:u1], g1[v0:v1, u0:u1], p0 - off, cfg)
    return p1 + off, ok


def object_flow(
    frames: np.ndarray, depth_metric: np.ndarray, masks: np.ndarray, K: CameraIntrinsics, cfg: ObjectFlowConfig,
) -> ObjectFlow:
    """Track keypoints sampled in the frame-0 mask, lift them to 3D and fit the object's motion.

    Tracking and fitting are interleaved: LK moves the visible points one frame
    (forward-backward and on-mask checks), the adjacent-pair RANSAC-Kabsch fit
    gives the step motion and drops its outliers, and points lost to occlusion
    are re-acquired where the composed motion reprojects them onto the object's
    mask at the depth the camera sees there.

    Args:
        frames: (T, H, W, 3) uint8 RGB video.
        depth_metric: (T, H, W) calibrated depth, metres.
        masks: (T, H, W) bool object masks.
        K: camera intrinsics.
    """
    rng = np.random.default_rng(cfg.seed)
    T = len(frames)
    kp = sample_keypoints(masks[0], cfg.num_keypoints, rng)
    n = len(kp)
    grays = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    core = [cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for m in masks]
    uv = np.zeros((T, n, 2), dtype=np.float32)
    pts = np.full((T, n, 3), np.nan)
    ok = np.zeros((T, n), dtype=bool)
    uv[0] = kp
    z0 = sample_depth_median(depth_metric[0], kp.astype(np.float64), core[0])
    ok[0] = z0 > 0
    pts[0, ok[0]] = unproject(kp[ok[0]].astype(np.float64), z0[ok[0]], K)
    X0 = pts[0].copy()
    Ts = np.tile(np.eye(4), (T, 1, 1))
    methods, counts, ratios, rmses, rots, failed = ["identity"], [int(ok[0].sum())], [1.0], [0.0], [], []
    for t in range(1, T):
        p1, good = _lk_in_roi(grays[t - 1], grays[t], uv[t - 1], masks[t - 1] | masks[t], cfg)
        good &= ok[t - 1] & on_mask(core[t], p1)
        # LK assumes one motion per window: drop points whose window sees something
        # else move: pixels off the object in both frames that changed (an occluding hand).
        # Compare against the previous frame shifted by the object's own image motion, so
        # content moving with the object (a hand holding it) does not count as foreign.
        if good.any():
            du, dv = np.median(p1[good] - uv[t - 1][good], axis=0)
        else:
            du = dv = 0.0
        shift = np.array([[1, 0, du], [0, 1, dv]], dtype=np.float32)
        prev = cv2.warpAffine(grays[t - 1], shift, grays[t].shape[::-1], borderMode=cv2.BORDER_REPLICATE)
        prev_mask = cv2.warpAffine(masks[t - 1].astype(np.uint8), shift, grays[t].shape[::-1]) > 0
        changed = cv2.absdiff(grays[t], prev) > cfg.change_threshold
        foreign = changed & ~masks[t] & ~prev_mask
        share = cv2.blur(foreign.astype(np.float32), (cfg.lk_window_px, cfg.lk_window_px))
        near = share > cfg.max_foreign_share
        clean = good & ~on_mask(near, uv[t - 1]) & ~on_mask(near, p1)
        # Prefer points clear of other motion, but keep enough to fit the step at all.
        good = clean if clean.sum() >= cfg.min_points_for_rotation else good
        z = sample_depth_median(depth_metric[t], p1.astype(np.float64), core[t])
        good &= z > 0
        P1 = np.full((n, 3), np.nan)
        P1[good] = unproject(p1[good].astype(np.float64), z[good], K)
        counts.append(int(good.sum()))
        pixel_motion = float(np.median(np.linalg.norm(p1[good] - uv[t - 1][good], axis=1))) if good.any() else 0.0
        pair = _pair_step(pts[t - 1, good], P1[good], pixel_motion, cfg, rng)
        if pair is None:
            Ts[t] = Ts[t - 1]
            methods.append("failed_reused_previous")
            ratios.append(0.0)
            rmses.append(float("nan"))
            rots.append(0.0)
            failed.append(t)
        else:
            Ts[t] = pair.step @ Ts[t - 1]
            methods.append(pair.method)
            ratios.append(pair.inlier_ratio)
            rmses.append(pair.rmse_m)
            rots.append(pair.rotation_deg)
            if pair.inliers is not None:
                idx = np.flatnonzero(good)
                good[idx[~pair.inliers]] = False
        # Drift correction: re-fit frame 0 -> t directly on every point that still has
        # its frame-0 position, so per-step fit errors do not random-walk.
        anchored = good & ~np.isnan(X0[:, 0])
        if cfg.anchor_refinement and methods[-1].startswith("adjacent") and anchored.sum() >= cfg.min_points_for_rotation:
            # mostly inliers by construction: a fifth of the hypotheses is plenty
            afit = ransac_kabsch(X0[anchored], P1[anchored], iterations=max(50, cfg.kabsch_ransac_iterations // 5),
                                 threshold_m=cfg.kabsch_inlier_threshold_m, rng=rng)
            if afit.inlier_ratio >= 0.5:
                step, _ = _select_motion_model(X0[anchored][afit.inliers], P1[anchored][afit.inliers], afit)
                Ts[t] = step if step is not afit.T else afit.T
                rots[-1] = rotation_angle_deg(Ts[t][:3, :3] @ Ts[t - 1][:3, :3].T)
        # Re-acquire lost points where the rigid motion puts them on the visible surface.
        lost = ~good & ~np.isnan(X0[:, 0])
        if lost.any():
            Xp = X0[lost] @ Ts[t][:3, :3].T + Ts[t][:3, 3]
            uvp = project(Xp, K)
            zp = sample_depth_median(depth_metric[t], uvp, core[t])
            back = on_mask(core[t], uvp) & (np.abs(zp - Xp[:, 2]) < cfg.reacquire_depth_tol_m)
            li = np.flatnonzero(lost)[back]
            p1[li] = uvp[back]
            P1[li] = unproject(uvp[back], zp[back], K)
            good[li] = True
        uv[t] = np.where(good[:, None], p1, uv[t - 1])
        pts[t] = P1
        ok[t] = good
    tracks = Tracks2D(uv=uv, visible=ok)
    return ObjectFlow(
        tracks=tracks, points=pts, visible=ok, Ts_motion=Ts, methods=tuple(methods),
        valid_point_counts=tuple(counts), inlier_ratios=tuple(ratios), rmse_by_step=tuple(rmses),
        rotation_degrees=tuple(rots), failed_steps=tuple(failed),
    )
