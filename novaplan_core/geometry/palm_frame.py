"""Hand geometry in the camera frame: the palm frame of a skeleton and the silhouette of a hand mesh.

Palm frame: a rotation from the wrist and the four knuckles of a 21-joint skeleton.

Joints follow the OpenPose order of ``novaplan_core.sim.hand`` (0 wrist; thumb 1-4;
index 5-8; middle 9-12; ring 13-16; pinky 17-20). The palm frame only uses the
wrist and the finger MCP joints (0, 5, 9, 13, 17), which barely move when the
fingers flex, so it is stable over a grasp.

Construction (all in the frame the joints are given in, e.g. the camera frame):

* ``n``: normal of the least-squares plane through the five palm joints (the
  singular vector of their centred coordinates with the smallest singular value);
* ``u``: wrist -> middle MCP (joint 9), projected onto that plane, normalised;
* ``v = n x u``;
* ``R = [u, v, n]`` (columns): orthonormal with det(R) = +1.

Sign rule for ``n`` (chirality). With ``a = j5 - j0`` (index MCP) and
``b = j17 - j0`` (pinky MCP):

* ``"sim"`` (default): ``n . (b x a) > 0``. For the procedural hand of
  ``novaplan_core.sim.hand`` this is its +z axis (out of the palm, the side the
  fingers flex toward), ``v`` points toward the thumb, and ``R`` equals the
  rotation of ``HandState.T_world_hand`` up to a 3.7 degree turn about ``n``
  (its middle MCP sits 6 mm off the hand-frame x axis).
* ``"mano_right"``: ``n . (a x b) > 0``: the palmar normal of an anatomical
  right hand (MANO / HaMeR); then ``v`` points toward the little finger.

The palm frame is scale invariant: scaling the joints about any point (e.g. the
camera origin, as an unknown-scale hand estimate does) leaves ``R`` unchanged.

Silhouette: ``hand_mask`` and ``out_of_frame_fractions`` project a triangle mesh
with pinhole intrinsics (u = fx X/Z + cx, v = fy Y/Z + cy) and rasterise the union
of its triangles by pixel-centre sampling (vectorised scanline spans, no per-triangle
Python loop). Scaling the mesh about the camera origin does not change them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from novaplan_core.errors import CalibrationError

if TYPE_CHECKING:
    from novaplan_core.camera import CameraIntrinsics

PALM_JOINT_IDS: tuple[int, ...] = (0, 5, 9, 13, 17)
"""Wrist and the four finger MCP joints: the points the palm plane is fitted to."""
CHIRALITIES: tuple[str, ...] = ("sim", "mano_right")
"""Allowed values of the ``chirality`` argument (see the module docstring)."""
MIN_Z_M = 1e-3
"""Mesh vertices closer than this to the camera plane cannot be projected, metres."""
_MAX_CANVAS_PX = 400_000
"""Out-of-frame canvases above this many pixels are sampled at a coarser step."""
_EPS = 1e-9


def palm_frames(joints: np.ndarray, *, chirality: str = "sim") -> np.ndarray:
    """Palm-frame rotations for a sequence of hand skeletons.

    Args:
        joints: (T, 21, 3) joint positions, any frame, any consistent unit (for
            example camera frame, metres, unknown scale).
        chirality: sign rule for the palm normal, "sim" or "mano_right".

    Returns:
        (T, 3, 3) float64 rotations ``R = [u, v, n]`` (columns) expressed in the
        frame of ``joints``: R maps palm-frame directions into that frame.

    Raises:
        CalibrationError: wrong shape, non-finite joints, an unknown chirality, or
            a degenerate palm (wrist on the middle MCP, knuckles collinear with the wrist).
    """
    J = np.asarray(joints, dtype=np.float64)
    if J.ndim != 3 or J.shape[1:] != (21, 3):
        raise CalibrationError(f"palm_frames needs (T, 21, 3) joints; got shape {J.shape}")
    if chirality not in CHIRALITIES:
        raise CalibrationError(f"chirality={chirality!r} is unknown; allowed: {list(CHIRALITIES)}")
    P = J[:, list(PALM_JOINT_IDS)]
    if not np.all(np.isfinite(P)):
        bad = np.flatnonzero(~np.all(np.isfinite(P), axis=(1, 2)))
        raise CalibrationError(f"palm joints are not finite in frames {bad.tolist()}")
    centred = P - P.mean(axis=1, keepdims=True)
    _, _, Vt = np.linalg.svd(centred)
    n = Vt[:, 2]  # (T, 3): direction of least spread = plane normal
    a = J[:, 5] - J[:, 0]
    b = J[:, 17] - J[:, 0]
    ref = np.cross(b, a) if chirality == "sim" else np.cross(a, b)
    side = np.einsum("ti,ti->t", n, ref)
    scale2 = np.einsum("ti,ti->t", a, a) * np.einsum("ti,ti->t", b, b)
    flat = np.abs(side) <= 1e-6 * np.sqrt(scale2) + _EPS
    if np.any(flat):
        raise CalibrationError(
            f"palm orientation undefined in frames {np.flatnonzero(flat).tolist()}: index and pinky "
            f"MCPs are collinear with the wrist (|n.(b x a)| = {np.abs(side[flat]).min():.3g})"
        )
    n = n * np.sign(side)[:, None]
    d = J[:, 9] - J[:, 0]
    u = d - np.einsum("ti,ti->t", d, n)[:, None] * n
    norm_u = np.linalg.norm(u, axis=1)
    short = norm_u <= 1e-6 * np.linalg.norm(d, axis=1) + _EPS
    if np.any(short):
        raise CalibrationError(
            f"palm x axis undefined in frames {np.flatnonzero(short).tolist()}: wrist -> middle MCP "
            f"is normal to the palm plane or zero (in-plane length {norm_u[short].min():.3g})"
        )
    u = u / norm_u[:, None]
    v = np.cross(n, u)
    return np.stack([u, v, n], axis=2)


def palm_frame(joints: np.ndarray, *, chirality: str = "sim") -> np.ndarray:
    """Palm-frame rotation of one hand skeleton.

    Args:
        joints: (21, 3) joint positions, any frame and unit.
        chirality: sign rule for the palm normal, "sim" or "mano_right".

    Returns:
        (3, 3) rotation ``[u, v, n]`` (columns), orthonormal, det +1.

    Raises:
        CalibrationError: as ``palm_frames``.
    """
    J = np.asarray(joints, dtype=np.float64)
    if J.shape != (21, 3):
        raise CalibrationError(f"palm_frame needs (21, 3) joints; got shape {J.shape}")
    return palm_frames(J[None], chirality=chirality)[0]


def poses_from_rotations(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations and translations into homogeneous transforms.

    Args:
        R: (T, 3, 3) rotations.
        t: (T, 3) translations (e.g. metres, camera frame).

    Returns:
        (T, 4, 4) float64 transforms ``[[R, t], [0, 1]]``; NaN entries propagate.

    Raises:
        CalibrationError: shapes do not match.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (len(R), 3):
        raise CalibrationError(f"poses_from_rotations needs (T, 3, 3) and (T, 3); got {R.shape} and {t.shape}")
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def _raster_union(tris: np.ndarray, fid: np.ndarray, origins: np.ndarray, shapes: np.ndarray,
                  steps: np.ndarray) -> list[np.ndarray]:
    """Union masks of 2D triangles, one canvas per mesh (pixel-centre sampling, scanline spans).

    Args:
        tris: (N, 3, 2) corners, image pixels (u, v); fid: (N,) canvas of each triangle;
        origins: (M, 2) image pixel at canvas pixel (0, 0); shapes: (M, 2) canvas (h, w);
        steps: (M,) image pixels per canvas pixel.
    """
    h, w = shapes[:, 0], shapes[:, 1]
    sizes = h * (w + 1)
    base = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    x = (tris[..., 0] - origins[fid, 0][:, None]) / steps[fid][:, None]
    y = (tris[..., 1] - origins[fid, 1][:, None]) / steps[fid][:, None]
    order = np.argsort(y, axis=1)  # corners top, middle, bottom
    y, x = np.take_along_axis(y, order, axis=1), np.take_along_axis(x, order, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):  # slopes dx/dy of edges 0-2, 0-1, 1-2
        k = (x[:, [2, 1, 2]] - x[:, [0, 0, 1]]) / (y[:, [2, 1, 2]] - y[:, [0, 0, 1]])
    k[~np.isfinite(k)] = 0.0
    y0 = np.maximum(np.ceil(y[:, 0]), 0.0)
    n = np.maximum(np.minimum(np.floor(y[:, 2]), h[fid] - 1.0) - y0 + 1.0, 0.0).astype(np.int64)
    P = np.empty((9, len(tris)))  # per-triangle scanline parameters, repeated once per covered row
    P[0], P[1], P[2:5], P[8] = y0 - (np.cumsum(n) - n), y[:, 1], k.T, fid
    P[5:8] = (x[:, [0, 0, 1]] - y[:, [0, 0, 1]] * k).T
    Q = np.repeat(P, n, axis=1)
    row = Q[0] + np.arange(Q.shape[1])
    xa = Q[5] + row * Q[2]
    xb = np.where(row < Q[1], Q[6] + row * Q[3], Q[7] + row * Q[4])
    f = Q[8].astype(np.int64)
    left = np.maximum(np.ceil(np.minimum(xa, xb)), 0.0)
    right = np.minimum(np.floor(np.maximum(xa, xb)), w[f] - 1.0)
    ok = left <= right
    f = f[ok]
    start = base[f] + row[ok].astype(np.int64) * (w[f] + 1)
    total = int(sizes.sum())
    diff = (np.bincount(start + left[ok].astype(np.int64), minlength=total)
            - np.bincount(start + right[ok].astype(np.int64) + 1, minlength=total + 1)[:total])
    return [np.cumsum(diff[b:b + s].reshape(hh, ww + 1)[:, :ww], axis=1) > 0
            for b, s, hh, ww in zip(base, sizes, h, w)]


def _is_closed(faces: np.ndarray) -> bool:
    """True when every directed edge appears once and its reverse once (closed, consistently wound)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    m = int(e.max()) + 1
    fwd, rev = e[:, 0] * m + e[:, 1], e[:, 1] * m + e[:, 0]
    return bool(np.unique(fwd).size == len(fwd) and np.isin(rev, fwd).all())


def _mesh_triangles(meshes: Sequence[tuple[np.ndarray, np.ndarray]], K: CameraIntrinsics
                    ) -> list[tuple[np.ndarray, bool]]:
    """Per mesh: ((N, 3, 2) projected triangles, whether a vertex is at/behind the camera plane).

    A closed, consistently wound mesh keeps only the triangles of one 2D winding: every
    ray through its silhouette crosses one of each, so the union is unchanged at half the cost.
    """
    out: list[tuple[np.ndarray, bool]] = [(np.zeros((0, 3, 2)), True)] * len(meshes)
    groups: dict[tuple[int, bytes], list[int]] = {}  # meshes sharing faces are projected together
    for i, (V, F) in enumerate(meshes):
        groups.setdefault((len(V), np.asarray(F, dtype=np.int64).tobytes()), []).append(i)
    for idx in groups.values():
        F = np.asarray(meshes[idx[0]][1], dtype=np.int64)
        if F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0 or F.max() >= len(meshes[idx[0]][0]):
            raise CalibrationError(f"mesh faces must be (F, 3) indices into the vertices; got shape {F.shape}")
        V = np.stack([np.asarray(meshes[i][0], dtype=np.float64) for i in idx])  # (G, V, 3)
        z = V[..., 2]
        zs = np.where(z < MIN_Z_M, 1.0, z)
        uv = np.stack([K.fx * V[..., 0] / zs + K.cx, K.fy * V[..., 1] / zs + K.cy], axis=-1)
        tris = uv[:, F]  # (G, F, 3, 2)
        keep = np.all(z[:, F] >= MIN_Z_M, axis=2) & np.all(np.isfinite(tris), axis=(2, 3))
        if _is_closed(F):
            d1, d2 = tris[:, :, 1] - tris[:, :, 0], tris[:, :, 2] - tris[:, :, 0]
            keep &= d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0] > 0
        for g, i in enumerate(idx):
            out[i] = (tris[g][keep[g]], bool(np.any(z[g] < MIN_Z_M)))
    return out


def hand_mask(vertices: np.ndarray, faces: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
    """(H, W) bool mask of the projected mesh ((V, 3) camera-frame vertices, any scale; (F, 3) faces)."""
    tris, _ = _mesh_triangles([(vertices, faces)], K)[0]
    return _raster_union(tris, np.zeros(len(tris), dtype=np.int64), np.zeros((1, 2)),
                         np.array([[K.height, K.width]]), np.ones(1))[0]


def out_of_frame_fractions(meshes: Sequence[tuple[np.ndarray, np.ndarray]], K: CameraIntrinsics,
                           margin: float = 1.0) -> np.ndarray:
    """Fraction of each mesh's projected mask outside the image: (N,) in [0, 1].

    Masks are rasterised on a canvas enlarged by ``margin`` image sizes on every side
    (parts beyond it are not counted; huge canvases are sampled coarser); a mesh
    touching or crossing the camera plane counts as 1.0.

    Args:
        meshes: per frame ((V, 3) camera-frame vertices, any scale; (F, 3) faces).
    """
    W, H = K.width, K.height
    lo, hi = np.array([-margin * W, -margin * H]), np.array([(1 + margin) * W - 1, (1 + margin) * H - 1])
    out = np.ones(len(meshes))
    parts: list[np.ndarray] = []
    fids: list[np.ndarray] = []
    origins: list[np.ndarray] = []
    shapes: list[np.ndarray] = []
    steps: list[float] = []
    slots: list[int] = []
    for i, (tris, behind) in enumerate(_mesh_triangles(meshes, K)):
        if behind or len(tris) == 0:
            continue
        a = np.maximum(np.floor(tris.reshape(-1, 2).min(axis=0)), lo)
        b = np.minimum(np.ceil(tris.reshape(-1, 2).max(axis=0)), hi)
        if np.any(b < a):
            continue  # entirely beyond the enlarged canvas
        step = max(1.0, float(np.ceil(np.sqrt((b - a + 1).prod() / _MAX_CANVAS_PX))))
        parts.append(tris)
        fids.append(np.full(len(tris), len(slots)))
        origins.append(a)
        shapes.append(np.floor((b - a) / step).astype(np.int64)[::-1] + 1)
        steps.append(step)
        slots.append(i)
    if not slots:
        return out
    masks = _raster_union(np.concatenate(parts), np.concatenate(fids), np.array(origins),
                          np.array(shapes), np.array(steps))
    for i, m, o, s in zip(slots, masks, origins, steps):
        total = int(m.sum())
        j0, j1 = max(int(np.ceil(-o[0] / s)), 0), max(int(np.floor((W - 1 - o[0]) / s)) + 1, 0)
        i0, i1 = max(int(np.ceil(-o[1] / s)), 0), max(int(np.floor((H - 1 - o[1]) / s)) + 1, 0)
        out[i] = 1.0 - m[i0:i1, j0:j1].sum() / total if total else 0.0
    return out
