"""Back-projection between pixels, depth and 3D points (OpenCV pinhole convention)."""

from __future__ import annotations

import numpy as np

from novaplan_core.camera import CameraIntrinsics


def unproject(uv: np.ndarray, z: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """(N, 2) pixels (u right, v down) with (N,) depths, metres -> (N, 3) camera-frame points."""
    x = (uv[:, 0] - K.cx) * z / K.fx
    y = (uv[:, 1] - K.cy) * z / K.fy
    return np.stack([x, y, z], axis=1)


def project(points: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """(N, 3) camera-frame points, metres -> (N, 2) pixels."""
    z = np.where(np.abs(points[:, 2]) < 1e-9, 1e-9, points[:, 2])
    return np.stack([K.fx * points[:, 0] / z + K.cx, K.fy * points[:, 1] / z + K.cy], axis=1)


def sample_depth_median(depth: np.ndarray, uv: np.ndarray, mask: np.ndarray, radius: int = 2) -> np.ndarray:
    """Median depth over the (2r+1)^2 window around each pixel, using only pixels in ``mask``.

    Monocular depth is noisy per pixel; the object's surface is locally smooth, so a
    small masked median trades a little resolution for much lower noise. 0 where
    no window pixel is valid.
    """
    h, w = depth.shape
    u = np.rint(uv[:, 0]).astype(int)
    v = np.rint(uv[:, 1]).astype(int)
    off = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(off, off)
    uu = u[:, None] + du.ravel()[None]
    vv = v[:, None] + dv.ravel()[None]
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    uu, vv = np.clip(uu, 0, w - 1), np.clip(vv, 0, h - 1)
    vals = depth[vv, uu].astype(np.float64)
    good = inside & mask[vv, uu] & (vals > 0)
    # The median of each row's valid values: sorted, the invalid ones (inf) go last; the mean of the
    # two middle valid values (the same one twice for an odd count), as np.nanmedian gives.
    vals[~good] = np.inf
    vals.sort(axis=1)
    n_good = np.count_nonzero(good, axis=1)
    rows = np.arange(len(vals))
    lo = vals[rows, np.maximum(n_good - 1, 0) // 2]
    hi = vals[rows, n_good // 2]
    return np.where(n_good > 0, (lo + hi) / 2.0, 0.0)


def depth_to_points(depth: np.ndarray, K: CameraIntrinsics, mask: np.ndarray | None = None, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of valid depth pixels: ((N, 3) metres, (N, 2) int pixel (u, v))."""
    valid = depth > 0
    if mask is not None:
        valid &= mask
    if stride > 1:
        sub = np.zeros_like(valid)
        sub[::stride, ::stride] = True
        valid &= sub
    v, u = np.nonzero(valid)
    uv = np.stack([u, v], axis=1)
    return unproject(uv.astype(np.float64), depth[v, u].astype(np.float64), K), uv


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]
