"""Metric depth from generated depth: one RANSAC affine fit against the frame-0 sensor depth.

D_metric = s * D_gen + t, fitted on frame 0 only and applied to every frame (as the
reference object-flow service does). No temporal (CVD) refinement is applied: the
simulated and the real monocular models here are per-frame, and the calibration
itself is a single global affine map.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from novaplan_core.config import DepthCalibrationConfig
from novaplan_core.errors import CalibrationError

_EVAL_SAMPLES = 4096


@dataclass(frozen=True)
class DepthCalibration:
    """Result of the affine depth fit."""

    s: float
    """Scale, metres per generated-depth unit."""
    t: float
    """Shift, metres."""
    inlier_ratio: float
    """Fraction of calibration pixels within tau of the fit."""
    num_pixels: int
    """Calibration pixels after range and pepper-noise filtering."""

    def apply(self, depth_gen: np.ndarray) -> np.ndarray:
        """Metric depth (same shape, float32 metres) for generated depth of any frame(s)."""
        d = np.asarray(depth_gen)
        if d.dtype != np.float32:
            return (self.s * d + self.t).astype(np.float32)
        # float32 in: the same float32 multiply and add as ``s * d + t``, into one buffer (no copy)
        out = np.multiply(d, self.s)
        out += self.t
        return out


def calibration_mask(depth_gen0: np.ndarray, depth_sensor0: np.ndarray, cfg: DepthCalibrationConfig) -> np.ndarray:
    """Pixels with finite, positive depth in both, sensor depth in range, minus small specks."""
    if depth_gen0.shape != depth_sensor0.shape:
        raise CalibrationError(
            f"generated depth {depth_gen0.shape} and sensor depth {depth_sensor0.shape} must have the same shape"
        )
    valid = (
        np.isfinite(depth_gen0) & np.isfinite(depth_sensor0) & (depth_gen0 > 0)
        & (depth_sensor0 >= cfg.valid_depth_min_m) & (depth_sensor0 <= cfg.valid_depth_max_m)
    )
    n, labels, stats, _ = cv2.connectedComponentsWithStats(valid.astype(np.uint8), connectivity=8)
    small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < cfg.min_region_size_px)
    small = small[small != 0]
    if small.size:
        valid &= ~np.isin(labels, small)
    return valid


def fit_affine_ransac(
    x: np.ndarray, y: np.ndarray, *, iterations: int, threshold: float, rng: np.random.Generator,
) -> tuple[float, float, np.ndarray]:
    """RANSAC for y ~= s x + t; returns (s, t, inlier mask over all samples).

    Hypotheses come from random pixel pairs and are scored on a fixed random
    subset (all hypotheses at once); the best is re-scored on all pixels and
    refit by least squares on its inliers, twice.
    """
    n = len(x)
    i = rng.integers(0, n, size=iterations)
    j = rng.integers(0, n, size=iterations)
    dx = x[j] - x[i]
    ok = np.abs(dx) > 1e-9
    s = np.where(ok, (y[j] - y[i]) / np.where(ok, dx, 1.0), 0.0)
    t = y[i] - s * x[i]
    s, t = s[ok & (s > 0)], t[ok & (s > 0)]
    if s.size == 0:
        raise CalibrationError("RANSAC found no valid (s > 0) hypothesis: generated depth is constant or inverted")
    sub = rng.integers(0, n, size=min(n, _EVAL_SAMPLES))
    counts = (np.abs(s[:, None] * x[sub][None] + t[:, None] - y[sub][None]) < threshold).sum(axis=1)
    best = int(np.argmax(counts))
    s_b, t_b = float(s[best]), float(t[best])
    inliers = np.abs(s_b * x + t_b - y) < threshold
    for _ in range(2):
        if inliers.sum() < 2:
            break
        A = np.stack([x[inliers], np.ones(int(inliers.sum()))], axis=1)
        (s_b, t_b), *_ = np.linalg.lstsq(A, y[inliers], rcond=None)
        inliers = np.abs(s_b * x + t_b - y) < threshold
    return float(s_b), float(t_b), inliers


def calibrate_depth(depth_gen0: np.ndarray, depth_sensor0: np.ndarray, cfg: DepthCalibrationConfig) -> DepthCalibration:
    """Fit (s, t) of frame 0's generated depth to the sensor depth.

    Args:
        depth_gen0: (H, W) generated (relative) depth of frame 0.
        depth_sensor0: (H, W) sensor depth, metres, 0 or NaN where invalid.
    """
    mask = calibration_mask(depth_gen0, depth_sensor0, cfg)
    n = int(mask.sum())
    if n < cfg.min_calib_pixels:
        raise CalibrationError(
            f"only {n} valid calibration pixels (need >= {cfg.min_calib_pixels}); sensor depth range "
            f"[{cfg.valid_depth_min_m}, {cfg.valid_depth_max_m}] m, specks < {cfg.min_region_size_px} px removed"
        )
    x = depth_gen0[mask].astype(np.float64)
    y = depth_sensor0[mask].astype(np.float64)
    s, t, inl = fit_affine_ransac(
        x, y, iterations=cfg.ransac_iterations, threshold=cfg.inlier_threshold_m,
        rng=np.random.default_rng(cfg.seed),
    )
    return DepthCalibration(s=s, t=t, inlier_ratio=float(inl.mean()), num_pixels=n)
