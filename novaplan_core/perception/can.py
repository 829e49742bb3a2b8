"""What the camera says about a watering can: its whole cloud, handle included.

``scene_state.perceive_object`` is tuned for 5 cm blocks: it keeps the points within
6 cm of the cloud's median to drop silhouette strays, which cuts a watering can's handle
(7-11 cm from the median of its visible points) out of the cloud, so no grasp could be
proposed on it. A can is one-coloured plastic (handle included, ``sim.props.WateringCan``);
here its cloud is the colour mask's largest connected component, eroded by one pixel
(the strays sit on the silhouette, where depth smears across it) and kept within
``CAN_EXTENT_M`` of the median.

The spout and its rose are another colour (dark grey, ``SPOUT_HSV``), so the colour mask leaves them
out; where the can stood they would stand in the safety check's world as an obstacle the carried can
meets. ``can_attachment_points`` finds them: the dark grey points that join the can's cloud in 3D.
"""

from __future__ import annotations

import re

import cv2
import numpy as np
from scipy.spatial import cKDTree

from novaplan_core.perception.observation_pass import per_observation
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.scene_state import MIN_OBJECT_PIXELS, PerceivedObject, mask_points_world
from novaplan_core.perception.segmentation import HsvBox, colour_mask, colour_of, in_hsv_box
from novaplan_core.types import Observation

CAN_EXTENT_M = 0.15
"""Points farther than this from the cloud's median are not the can (handle and spout tip reach ~0.13 m), metres."""
SPOUT_HSV: HsvBox = ((0, 25, 10), (180, 75, 80))
"""OpenCV HSV box of a watering can's spout and rose: dark grey (measured over 12 layouts: S 36-55,
V 20-63; the darkest side falls in the ``black`` box too). The soil (S > 100), the grey table (V > 100)
and the coloured objects fall outside."""
ATTACHED_ROOT_GAP_M = 0.015
"""A spout-coloured point this close to the can's cloud is where an attached part leaves it: the cloud is
the eroded mask's, and the spout's root is shaded into the body (measured: its nearest points lie 4-11 mm
from the cloud), metres."""
ATTACHED_GAP_M = 0.012
"""Further spout-coloured points this close to a joined one are part of the can too: the spout's points
are ~2 mm apart, and the rose's face stands off the spout by up to 8.4 mm in depth (measured over 12
layouts), metres."""
ATTACHED_REACH_M = 0.22
"""Joined points farther than this from the can's centroid are not the can (its spout tip lies up to 0.18 m
from the visible body's centroid), metres."""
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


@per_observation
def can_attachment_points(obs: Observation, name: str, above_z_m: float) -> np.ndarray:
    """(M, 3) world points, metres, of the parts of the can ``name`` its colour mask leaves out (the spout
    and its rose), M = 0 when none (or the can is unseen); once per observation.

    They are the depth points above ``above_z_m`` (the table top and its band, world z, metres) in the
    spout's colour (``SPOUT_HSV``) that join the can's cloud (within ``ATTACHED_ROOT_GAP_M``) through
    steps of at most ``ATTACHED_GAP_M``, within ``ATTACHED_REACH_M`` of its centroid. Something dark grey
    touching the can would join too, and the safety check would take it for the can (not an obstacle).
    """
    can = perceive_can(obs, name)
    if can is None:
        return np.zeros((0, 3))
    dark = in_hsv_box(obs.rgb, SPOUT_HSV, "can_attachment_points") > 0
    pts_cam, _ = depth_to_points(obs.depth, obs.intrinsics, mask=dark)
    pts = transform_points(obs.T_world_cam, pts_cam)
    pts = pts[(pts[:, 2] > above_z_m) & (np.linalg.norm(pts - can.centroid, axis=1) < ATTACHED_REACH_M)]
    if len(pts) == 0:
        return np.zeros((0, 3))
    tree = cKDTree(pts)
    d, _ = cKDTree(can.points).query(pts, distance_upper_bound=ATTACHED_ROOT_GAP_M)
    joined = np.isfinite(d)
    front = np.flatnonzero(joined)
    while len(front):
        near = np.unique(np.concatenate([np.asarray(n, dtype=np.int64)
                                         for n in tree.query_ball_point(pts[front], ATTACHED_GAP_M)]))
        front = near[~joined[near]]
        joined[front] = True
    return pts[joined]


def perceive_track_object(obs: Observation, name: str, blocks: dict[str, PerceivedObject]) -> PerceivedObject | None:
    """The object a step moves: a watering can perceived whole, anything else as ``blocks`` has it."""
    if is_can(name):
        return perceive_can(obs, name)
    return blocks.get(colour_of(name))


__all__ = [
    "ATTACHED_GAP_M", "ATTACHED_REACH_M", "ATTACHED_ROOT_GAP_M", "CAN_EXTENT_M", "SPOUT_HSV", "can_attachment_points",
    "can_mask", "is_can", "perceive_can", "perceive_track_object",
]
