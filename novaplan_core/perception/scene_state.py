"""What the camera says about the blocks: 3D positions from colour masks and depth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from novaplan_core.perception.observation_pass import observed, observed_colour_mask, per_observation
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.segmentation import HSV_RANGES
from novaplan_core.types import Observation

MIN_OBJECT_PIXELS = 40
"""Fewer mask pixels than this and the object counts as not seen."""


@dataclass(frozen=True)
class PerceivedObject:
    """One object as the camera sees it (world frame, metres)."""

    name: str
    """E.g. "blue block"."""
    centroid: np.ndarray
    """(3,) mean of the visible surface points."""
    top_z: float
    """Top of the visible points (90th percentile: robust to depth noise), metres."""
    num_pixels: int
    points: np.ndarray
    """(N, 3) visible surface points, world frame."""
    bbox_px: tuple[int, int, int, int] = (0, 0, 0, 0)
    """Mask bounding box (u_min, v_min, u_max, v_max), pixels."""


def mask_points_world(obs: Observation, mask: np.ndarray, min_points: int) -> np.ndarray | None:
    """(N, 3) world points of the observation's depth under ``mask``, or None with fewer than ``min_points``."""
    if int(mask.sum()) < min_points:
        return None
    pts_cam, _ = depth_to_points(obs.depth, obs.intrinsics, mask=mask)
    if len(pts_cam) < min_points:
        return None
    return transform_points(obs.T_world_cam, pts_cam)


@per_observation
def perceive_object(obs: Observation, name: str, colour: str) -> PerceivedObject | None:
    """Locate the object of the given colour, or None when it is not visible (once per observation)."""
    mask = observed_colour_mask(obs, colour)
    n = int(mask.sum())
    pts = mask_points_world(obs, mask, MIN_OBJECT_PIXELS)
    if pts is None:
        return None
    # Drop the few depth pixels that straddle the object's silhouette.
    med = np.median(pts, axis=0)
    pts = pts[np.linalg.norm(pts - med, axis=1) < 0.06]
    v, u = np.nonzero(mask)
    return PerceivedObject(
        name=name, centroid=pts.mean(axis=0), top_z=float(np.percentile(pts[:, 2], 90)),
        num_pixels=n, points=pts, bbox_px=(int(u.min()), int(v.min()), int(u.max()), int(v.max())),
    )


def perceive_blocks(obs: Observation) -> dict[str, PerceivedObject]:
    """All coloured blocks that are visible, keyed by colour: perceived once per observation
    (``observation_pass``); each call returns a fresh dict of the shared perceived blocks."""
    return dict(observed(obs, "perceive_blocks", lambda: _perceive_blocks(obs)))


def _perceive_blocks(obs: Observation) -> dict[str, PerceivedObject]:
    out = {}
    for colour in HSV_RANGES:
        obj = perceive_object(obs, f"{colour} block", colour)
        if obj is not None:
            out[colour] = obj
    return out
