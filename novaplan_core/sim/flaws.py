"""The failure modes of real video models, drawn per simulated rollout, and depth artifacts.

Rates are per rollout and mutually exclusive (one flaw at most); the default mix is
flawed about 40% of the time, so among 8 rollouts a good selector finds a clean one
with probability 1 - 0.4^8 > 99.9%. Labels go to the rollout's sidecar.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class FlawRates:
    """Per-rollout probabilities of each failure mode (the rest are clean)."""

    wrong_placement: float = 0.07
    """The object ends 4-8 cm away from the intended place."""
    incomplete: float = 0.05
    """The hand stops half way and sets the object down on the table."""
    no_motion: float = 0.04
    """The hand reaches and leaves; the object never moves."""
    wrong_object: float = 0.04
    """Another object is carried to the destination instead."""
    wrong_direction: float = 0.03
    """The object is carried away from the destination."""
    teleport: float = 0.03
    """Mid-transport the object jumps ahead by 8 cm or more in one frame."""
    vanish: float = 0.03
    """Mid-transport the object disappears for the rest of the video."""
    large_rotation: float = 0.03
    """Mid-transport the object turns a quarter turn in two frames (> 45 degrees per frame)."""
    floating_hand: float = 0.04
    """The hand hovers 6 cm above the object it carries (it does not touch it)."""
    occlusion: float = 0.04
    """The hand covers the object's camera-facing side during the transport."""
    depth_holes: float = 0.3
    """Chance that the generated depth has holes (NaN blobs); independent of the flaws above."""
    flying_pixels: bool = True
    """Depth at object silhouettes is smeared between foreground and background."""

    def flaw_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self) if f.name not in ("depth_holes", "flying_pixels"))

    @classmethod
    def none(cls) -> FlawRates:
        """No flaws and no depth artifacts: clean rollouts only."""
        return cls(**{n: 0.0 for n in cls().flaw_names()}, depth_holes=0.0, flying_pixels=False)

    @classmethod
    def only(cls, flaw: str) -> FlawRates:
        """Every rollout has ``flaw`` (for tests and demos)."""
        names = cls().flaw_names()
        if flaw not in names:
            raise ValueError(f"unknown flaw {flaw!r}; known: {list(names)}")
        return cls(**{n: float(n == flaw) for n in names}, depth_holes=0.0, flying_pixels=False)


def draw_flaw(rng: np.random.Generator, rates: FlawRates) -> str | None:
    """One flaw name (or None for a clean rollout) by the rates."""
    u = rng.uniform()
    acc = 0.0
    for name in rates.flaw_names():
        acc += getattr(rates, name)
        if u < acc:
            return name
    return None


def add_depth_artifacts(depth: np.ndarray, rng: np.random.Generator, rates: FlawRates) -> dict:
    """Holes and flying pixels, in place on (T, H, W) generated depth; returns what was added."""
    info: dict = {"holes": 0, "flying_pixels": bool(rates.flying_pixels)}
    T, H, W = depth.shape
    if rates.flying_pixels:
        for t in range(T):
            d = depth[t]
            edges = cv2.Canny(cv2.normalize(d, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8), 20, 60) > 0
            blurred = cv2.blur(d, (5, 5))
            d[edges] = blurred[edges]
    if rng.uniform() < rates.depth_holes:
        n = int(rng.integers(2, 6))
        info["holes"] = n
        for _ in range(n):
            cx, cy, r = rng.integers(0, W), rng.integers(0, H), int(rng.integers(6, 25))
            yy, xx = np.ogrid[:H, :W]
            hole = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
            depth[:, hole] = np.nan
    return info
