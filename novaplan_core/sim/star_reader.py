"""How the simulated video model reads the red contact star on its conditioning image.

A real image-to-video model sees the small solid red star that non-prehensile recovery draws on the
observation (``planning.annotate``) and puts the pushing fingertip there. The simulated model does the
same from pixels: it finds the star's pure-red pixels in the first frame it was given, casts the camera
ray through their centre into its scene and takes the first surface hit as the marked contact point.
"""

from __future__ import annotations

import mujoco
import numpy as np

from novaplan_core.planning.annotate import STAR_RED
from novaplan_core.types import CameraIntrinsics

MIN_STAR_PIXELS = 6
"""Fewer exactly-red pixels than this are not a star (JPEG-like noise, a red object's speck)."""


def find_star(image: np.ndarray) -> tuple[float, float] | None:
    """(u, v) centre of the exactly ``STAR_RED`` pixels of an (H, W, 3) uint8 image, or None if too few."""
    hits = np.all(np.asarray(image)[..., :3] == np.array(STAR_RED, dtype=np.uint8), axis=-1)
    if int(hits.sum()) < MIN_STAR_PIXELS:
        return None
    v, u = np.nonzero(hits)
    return float(u.mean()), float(v.mean())


def pixel_surface_point(model: mujoco.MjModel, data: mujoco.MjData, uv: tuple[float, float],
                        K: CameraIntrinsics, T_world_cam: np.ndarray, exclude_body: int = -1) -> np.ndarray | None:
    """World point where the camera ray through pixel ``uv`` first meets a geom, or None if it meets none.

    Args:
        uv: pixel in the image ``K`` describes (OpenCV convention).
        exclude_body: a body the ray passes through (e.g. the robot's base), -1 for none.
    """
    d_cam = np.array([(uv[0] - K.cx) / K.fx, (uv[1] - K.cy) / K.fy, 1.0])
    d = T_world_cam[:3, :3] @ d_cam
    d /= np.linalg.norm(d)
    origin = T_world_cam[:3, 3].astype(float)
    geom = np.array([-1], dtype=np.int32)
    dist = mujoco.mj_ray(model, data, origin, d, None, 1, exclude_body, geom)
    if dist < 0 or not np.isfinite(dist):
        return None
    return origin + d * dist


def scaled_intrinsics(K: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """``K`` for the same camera at another resolution (the conditioning image's)."""
    if (width, height) == (K.width, K.height):
        return K
    sx, sy = width / K.width, height / K.height
    return CameraIntrinsics(fx=K.fx * sx, fy=K.fy * sy, cx=(K.cx + 0.5) * sx - 0.5, cy=(K.cy + 0.5) * sy - 0.5,
                            width=width, height=height)
