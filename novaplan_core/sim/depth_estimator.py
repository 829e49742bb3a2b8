"""Simulated monocular video-depth estimator: relative depth up to an unknown affine map (MoGe-like).

A monocular depth network looking at generated frames gets the scene's shape
right but not its metric scale or offset: ``D_true = s * D_rel + t`` with ``s``
and ``t`` unknown and fixed over one video, plus per-pixel noise, holes where
it has no answer and flying pixels smeared across object silhouettes. This
simulation applies exactly that to the depth the simulated video model rendered,
so the sensor calibration downstream (RANSAC affine fit) has real work to do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.sim.flaws import FlawRates, add_depth_artifacts


@dataclass(frozen=True)
class DepthEstimatorNoise:
    """Error model of the simulated depth estimator."""

    scale_range: tuple[float, float] = (0.6, 1.6)
    """The unknown scale ``s`` is drawn uniformly from this range per video."""
    shift_range_m: tuple[float, float] = (-0.2, 0.2)
    """The unknown shift ``t`` is drawn uniformly from this range per video, metres."""
    noise_m: float = 0.001
    """Per-pixel Gaussian noise on the relative depth (in its own units)."""
    background_m: float = 8.0
    """Depth given to pixels that see nothing (the network still answers there), metres."""


@dataclass(frozen=True)
class DepthEstimate:
    depth: np.ndarray
    """(T, H, W) float32 relative depth; NaN in holes."""
    affine: dict
    """Ground truth {"s", "t"} with D_true = s * depth + t (sidecar only)."""
    artifacts: dict
    """What artifacts were added (sidecar only)."""


class SimDepthEstimator:
    """Relative depth for the frames of a simulated video, from the depth their renderer wrote."""

    name = "sim"

    def __init__(self, noise: DepthEstimatorNoise | None = None, rates: FlawRates | None = None):
        self.noise = noise or DepthEstimatorNoise()
        self.rates = rates or FlawRates()

    def estimate(self, depth_true: np.ndarray, rng: np.random.Generator) -> DepthEstimate:
        """Relative depth of (T, H, W) metric depth (0 where nothing was seen)."""
        n = self.noise
        s = rng.uniform(*n.scale_range)
        t = rng.uniform(*n.shift_range_m)
        far = np.where(depth_true > 0, depth_true, n.background_m)
        rel = ((far - t) / s + rng.normal(0.0, n.noise_m, far.shape)).astype(np.float32)
        artifacts = add_depth_artifacts(rel, rng, self.rates)
        return DepthEstimate(depth=rel, affine={"s": float(s), "t": float(t)}, artifacts=artifacts)
