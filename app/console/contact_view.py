"""The recovery's contact as the operator sees it: a zoomed crop, the full view, and the point in 3D.

The red star the video model reads is 15 px across on the 640x480 observation; the console's
side panel shows that image about 345 px wide, where the star shrinks to some 8 px on the
block's edge. So the panel shows, above the full image, a crop around the contact enlarged
``CROP_ZOOM`` times with the model's star drawn at the crop's scale (the star covers the same
part of the object as in what the model reads), and, on the full image, a star sized to read at
the panel's width plus a box where the crop comes from. Both stars get a white outline: the
contact often sits on a red object. ``contact_point_world`` lifts the pixel into the world so the
3D view can mark it too.
"""

from __future__ import annotations

import cv2
import numpy as np

from novaplan_core.planning.annotate import STAR_RED, STAR_SIZE_PX, draw_contact_star, star_polygon
from novaplan_core.types import Observation

CROP_SIZE_PX = (112, 56)
"""Width and height of the region around the contact that is enlarged, observation pixels."""
CROP_ZOOM = 4
"""Enlargement of that region (the crop image is ``CROP_SIZE_PX * CROP_ZOOM``)."""
PANEL_IMAGE_WIDTH_PX = 345
"""Width the side panel shows an image at (viser's "large" control width), CSS pixels."""
STAR_ON_SCREEN_PX = 18
"""Tip-to-tip size of the star on the full image as shown in the panel, CSS pixels."""
OUTLINE_RGB = (255, 255, 255)
"""Outline of the stars and the crop box (a red star on a red block needs one)."""
DEPTH_WINDOW_PX = 3
"""Half-size of the window searched for a valid depth around the contact pixel, pixels."""


def crop_box(image_size: tuple[int, int], uv: tuple[float, float],
             size_px: tuple[int, int] = CROP_SIZE_PX) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) of the crop around ``uv``, shifted to lie inside an image of ``image_size`` (w, h).

    The box is ``size_px`` (w, h) unless the image is smaller; ``u1``/``v1`` are exclusive.
    """
    w, h = image_size
    cw, ch = min(size_px[0], w), min(size_px[1], h)
    u0 = int(np.clip(round(uv[0] - cw / 2), 0, w - cw))
    v0 = int(np.clip(round(uv[1] - ch / 2), 0, h - ch))
    return u0, v0, u0 + cw, v0 + ch


def _outlined_star(image: np.ndarray, uv: tuple[float, float], size_px: float) -> np.ndarray:
    out = draw_contact_star(image, uv, int(round(size_px)))
    pts = np.rint(star_polygon(uv, size_px)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(out, [pts], True, OUTLINE_RGB, thickness=max(1, int(round(size_px / 14))), lineType=cv2.LINE_AA)
    # The polyline overdraws the star's rim: fill it again so its inside stays exactly STAR_RED.
    inner = draw_contact_star(np.zeros_like(out), uv, max(int(round(size_px)) - 4, 5))
    mask = np.all(inner == STAR_RED, axis=2)
    out[mask] = STAR_RED
    return out


def contact_crop(rgb: np.ndarray, uv: tuple[float, float], *, size_px: tuple[int, int] = CROP_SIZE_PX,
                 zoom: int = CROP_ZOOM, star_px: float = STAR_SIZE_PX) -> np.ndarray:
    """(h*zoom, w*zoom, 3) uint8: the region around the contact enlarged, with the star at the crop's scale.

    Args:
        rgb: (H, W, 3) uint8 observation, without a star.
        uv: Contact pixel (u right, v down) in ``rgb``.
        size_px: Width and height of the region, observation pixels.
        zoom: Enlargement factor (integer, >= 1).
        star_px: The star's size on the observation, pixels (drawn ``zoom`` times larger).
    """
    arr = np.ascontiguousarray(np.asarray(rgb)[..., :3], dtype=np.uint8)
    u0, v0, u1, v1 = crop_box((arr.shape[1], arr.shape[0]), uv, size_px)
    big = cv2.resize(arr[v0:v1, u0:u1], ((u1 - u0) * zoom, (v1 - v0) * zoom), interpolation=cv2.INTER_CUBIC)
    centre = ((uv[0] - u0 + 0.5) * zoom - 0.5, (uv[1] - v0 + 0.5) * zoom - 0.5)
    return _outlined_star(big, centre, float(star_px) * zoom)


def contact_overview(rgb: np.ndarray, uv: tuple[float, float], *, shown_width_px: int = PANEL_IMAGE_WIDTH_PX,
                     star_on_screen_px: float = STAR_ON_SCREEN_PX,
                     crop_px: tuple[int, int] = CROP_SIZE_PX) -> np.ndarray:
    """(H, W, 3) uint8: the full observation with a star that reads when shown ``shown_width_px`` wide.

    The star is ``star_on_screen_px`` across on screen (larger than the model's), and a white box
    marks the region ``contact_crop`` enlarges.
    """
    arr = np.ascontiguousarray(np.asarray(rgb)[..., :3], dtype=np.uint8)
    h, w = arr.shape[:2]
    scale = w / float(shown_width_px)
    u0, v0, u1, v1 = crop_box((w, h), uv, crop_px)
    out = arr.copy()
    cv2.rectangle(out, (u0, v0), (u1 - 1, v1 - 1), OUTLINE_RGB, thickness=max(1, int(round(scale))))
    return _outlined_star(out, uv, max(float(STAR_SIZE_PX), star_on_screen_px * scale))


def contact_point_world(obs: Observation, uv: tuple[float, float],
                        window_px: int = DEPTH_WINDOW_PX) -> np.ndarray | None:
    """(3,) world point (metres) seen at pixel ``uv``, or None when no valid depth lies near it.

    Takes the nearest valid depth within ``window_px`` of the pixel (the contact sits on an
    object's edge, where a depth hole is common), back-projects it with the intrinsics and maps
    it by ``T_world_cam``.
    """
    depth = np.asarray(obs.depth, dtype=np.float64)
    h, w = depth.shape[:2]
    u, v = float(uv[0]), float(uv[1])
    if not (np.isfinite(u) and np.isfinite(v)):
        return None
    ui, vi = int(round(u)), int(round(v))
    u0, u1 = max(0, ui - window_px), min(w, ui + window_px + 1)
    v0, v1 = max(0, vi - window_px), min(h, vi + window_px + 1)
    if u0 >= u1 or v0 >= v1:
        return None
    patch = depth[v0:v1, u0:u1]
    vv, uu = np.nonzero(np.isfinite(patch) & (patch > 0))
    if vv.size == 0:
        return None
    best = int(np.argmin((uu + u0 - u) ** 2 + (vv + v0 - v) ** 2))
    z = float(patch[vv[best], uu[best]])
    k = obs.intrinsics
    p_cam = np.array([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z, 1.0])
    return (np.asarray(obs.T_world_cam, dtype=np.float64) @ p_cam)[:3]
