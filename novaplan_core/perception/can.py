"""What the camera says about a watering can: its whole cloud, handle included.

``scene_state.perceive_object`` is tuned for 5 cm blocks: it keeps the points within
6 cm of the cloud's median to drop silhouette strays, which cuts a watering can's handle
(7-11 cm from the median of its visible points) out of the cloud, so no grasp could be
proposed on it. A can is one-coloured plastic (handle included, ``sim.props.WateringCan``);
here its cloud is the colour mask's largest connected component, eroded by one pixel
(the strays sit on the silhouette, where depth smears across it) and kept within
``CAN_EXTENT_M`` of the median.
"""

from __future__ import annotations

import re

import cv2
import numpy as np

from novaplan_core.perception.observation_pass import per_observation
from novaplan_core.perception.scene_state import MIN_OBJECT_PIXELS, PerceivedObject, mask_points_world
from novaplan_core.perception.segmentation import colour_mask, colour_of
from novaplan_core.types import Observation

CAN_EXTENT_M = 0.15
"""Points farther than this from the cloud's median are not the can (handle and spout tip reach ~0.13 m), metres."""
_CAN_RE = re.compile(r"\bwatering\s+can\b|\bcan\b", re.IGNORECASE)


def is_can(name: str) -> bool:
    """Whether an object name ("cyan watering can") names a watering can."""
    return bool(_CAN_RE.search(name))


def can_mask(rgb: np.ndarray, colour: str) -> np.ndarray:
    """(H, W) bool: the largest connected region of the can's colour (body, handle, struts)."""
    m = colour_mask(rgb, colour).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n < 2:
        return m > 0
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == k


@per_observation
def perceive_can(obs: Observation, name: str) -> PerceivedObject | None:
    """The watering can called ``name`` (e.g. "cyan watering can") with its handle, or None when unseen
    (once per observation, ``observation_pass``)."""
    mask = can_mask(obs.rgb, colour_of(name))
    n = int(mask.sum())
    core = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    pts = mask_points_world(obs, core, MIN_OBJECT_PIXELS)
    if pts is None:
        return None
    med = np.median(pts, axis=0)
    pts = pts[np.linalg.norm(pts - med, axis=1) < CAN_EXTENT_M]
    v, u = np.nonzero(mask)
    return PerceivedObject(
        name=name, centroid=pts.mean(axis=0), top_z=float(np.percentile(pts[:, 2], 90)),
        num_pixels=n, points=pts, bbox_px=(int(u.min()), int(v.min()), int(u.max()), int(v.max())),
    )


def perceive_track_object(obs: Observation, name: str, blocks: dict[str, PerceivedObject]) -> PerceivedObject | None:
    """The object a step moves: a watering can perceived whole, anything else as ``blocks`` has it."""
    if is_can(name):
        return perceive_can(obs, name)
    return blocks.get(colour_of(name))


__all__ = ["CAN_EXTENT_M", "can_mask", "is_can", "perceive_can", "perceive_track_object"]
