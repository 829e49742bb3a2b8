"""Pixel checks of a generated rollout that the geometric scorer builds on.

They read only the video's pixels, the tracked object's masks and its calibrated
path: whether skin touches the object while it moves (a floating hand shows none),
whether a strongly coloured object appears that was not there, whether the hand
leaves the image, whether the object's surface texture carries on smoothly between
frames (a fast, unrequested twist breaks it), and how much of the object stays
visible. Each returns a number; the scorer decides what it means.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.perception.segmentation import saturated_mask, skin_mask

NEW_OBJECT_MIN_AREA_M2 = 4e-4
"""A strongly coloured region new in the final frame at least this large (4 cm^2, ~30 pixels at
320x240), square metres at the tracked object's depth, that no first-frame object of its hue nor the
tracked object explains, is an object that appeared from nowhere."""

REVEAL_MARGIN_PX = 15
"""A new coloured region within this many pixels of the area the tracked object swept (the hull of its
first- and last-frame masks) was uncovered by the motion (a drawer's contents), not created."""
OCCLUDER_STEP_M = 0.01
"""A surface this much nearer than the object's median depth hides its outline there, metres."""
NEW_OBJECT_HUE_TOL = 12
"""New coloured pixels beside a first-frame region whose hue is within this (OpenCV units, 0-180) are
that object uncovered or moved, not a new one."""

HAND_BORDER_PX = 2
"""Skin within this many pixels of the image edge is cut by the border."""

CONTACT_RADIUS_M = 0.01
"""Skin pixels within this distance of the object's silhouette touch it, metres at the object's depth
(a fingertip resting on a face shows right at its edge; the floating hand stays 3 cm or more away)."""


CONTACT_MIN_AREA_M2 = 2e-4
"""A transport frame shows contact when at least this much skin (2 cm^2, ~15 pixels at 320x240) lies
within CONTACT_RADIUS_M of the object, square metres at the object's depth. Measured at 320x240: a
carrying hand shows >= 6.9 cm^2 in every transport frame."""

CONTACT_MIN_VISIBLE = 0.1
"""Transport frames where less than this share of the frame-0 object area shows are skipped by the
contact check: the hand hides the object, which says nothing about floating."""

APPEARANCE_PX_PER_M = 550.0
"""The continuity check resamples the object to at least this scale, pixels per metre (640x480 at
0.7 m): sub-pixel alignment of the surface texture needs it on small objects."""

APPEARANCE_SIGMA_M = 0.009
"""High-pass width of the continuity check, metres: detail finer than this (surface texture) is
compared, coarser shading (which changes as faces turn to the light) is not."""

APPEARANCE_SEARCH_M = 0.012
"""Search radius of the image shift around the mask centroids' shift, metres at the object's depth."""

APPEARANCE_BREAK = 0.58
"""Adjacent-frame texture correlation below this means the surface did not move by a small shift: the
object turned faster than tracking can follow. Measured at 320x240 over 40 layouts: the worst step of
a clean carry >= 0.68, the worst step of a 50-70 degree-per-frame twist <= 0.49."""

APPEARANCE_MIN_VISIBLE = 0.4
"""Continuity is judged only on frame pairs where the object shows at least this share of its frame-0
area in both frames (a hand sliding over it changes the texture without any turn)."""

APPEARANCE_MIN_OVERLAP = 0.3
"""A shift is judged only if at least this share of the object's frame-t-1 pixels are the object in
frame t under it (a hand turning with the object may cover much of it)."""

APPEARANCE_SPLIT_SHARE = 0.2
"""A mask whose second-largest connected part has at least this share of the largest one's pixels is
cut by an occluder (a finger across the object): its centroid says little about the object's shift,
so such frame pairs are not judged."""

APPEARANCE_MIN_PX = 30
"""Fewest object pixels (after a 1-pixel erosion) the continuity check compares."""


def _check_scale(px_per_m: float) -> None:
    if not (math.isfinite(px_per_m) and px_per_m > 0):
        raise ConfigError(f"px_per_m={px_per_m!r}: the image scale must be a positive, finite number of pixels per metre")


def _check_video(frames: np.ndarray, masks: np.ndarray) -> None:
    if frames.ndim != 4 or frames.shape[-1] != 3 or masks.shape != frames.shape[:3]:
        raise ConfigError(f"frames {frames.shape} and masks {masks.shape} must be (T, H, W, 3) and (T, H, W)")


def visible_share(areas: np.ndarray, path: np.ndarray, idx: np.ndarray, T_world_cam: np.ndarray) -> float:
    """Median, over the frames ``idx``, of the object's mask area over the area it would show unoccluded.

    The unoccluded area is the frame-0 area scaled by the inverse square of the object's
    distance along the optical axis: a lifted object nearer the camera looks bigger.

    Args:
        areas: (T,) object mask areas, pixels.
        path: (T, 3) object positions, world frame, metres (no NaN).
        idx: frame indices to judge.
    """
    if len(idx) == 0 or areas[0] <= 0:
        return 1.0
    T_cam_world = np.linalg.inv(T_world_cam)
    z = path @ T_cam_world[2, :3] + T_cam_world[2, 3]
    expected = areas[0] * (z[0] / np.maximum(z[idx], 1e-3)) ** 2
    return float(np.median(areas[idx] / expected))


def visible_ratios(areas: np.ndarray, path: np.ndarray, idx: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Per frame of ``idx``, the object's mask area over the area it would show unoccluded (see ``visible_share``)."""
    if len(idx) == 0 or areas[0] <= 0:
        return np.ones(len(idx))
    T_cam_world = np.linalg.inv(T_world_cam)
    z = path @ T_cam_world[2, :3] + T_cam_world[2, 3]
    return areas[idx] / (areas[0] * (z[0] / np.maximum(z[idx], 1e-3)) ** 2)


HANDLED_CONTACT_RADIUS_M = 0.05
"""Contact radius for objects held by a handle (a watering can): the hand grips a part of another
colour, up to this far from the coloured body, metres."""


def hand_contact_share(frames: np.ndarray, masks: np.ndarray, idx: np.ndarray, px_per_m: float,
                       radius_m: float = CONTACT_RADIUS_M) -> tuple[float, int]:
    """Share of the frames ``idx`` in which skin pixels touch the object's silhouette, and how many were judged.

    Args:
        frames: (T, H, W, 3) uint8 RGB video.
        masks: (T, H, W) bool object masks.
        idx: frame indices to judge (the transport).
        px_per_m: image scale at the object's depth, pixels per metre.
    """
    _check_scale(px_per_m)
    _check_video(frames, masks)
    r = max(1, int(round(radius_m * px_per_m)))
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    min_px = max(1.0, CONTACT_MIN_AREA_M2 * px_per_m**2)
    area0 = max(1, int(masks[0].sum()))
    judged = touching = 0
    for t in idx:
        if masks[t].sum() < CONTACT_MIN_VISIBLE * area0:
            continue
        band = cv2.dilate(masks[t].astype(np.uint8), kernel) > 0
        judged += 1
        touching += int((skin_mask(frames[t]) & band).sum() >= min_px)
    return (touching / judged if judged else 1.0), judged


def appeared_objects(first: np.ndarray, last: np.ndarray, tracked_last: np.ndarray, px_per_m: float,
                     tracked_first: np.ndarray | None = None) -> list[float]:
    """Areas (square metres) of the coloured regions of ``last`` that no coloured region of ``first`` explains.

    New coloured pixels next to a first-frame region of the same hue (or to the tracked
    object) are that object, moved or uncovered; so are those inside the area the tracked object
    swept (``tracked_first`` given: what an opened drawer reveals); the rest appeared from nowhere.

    Args:
        first, last: (H, W, 3) uint8 RGB frames.
        tracked_last: (H, W) bool mask of the tracked object in ``last``.
        px_per_m: image scale at the tracked object's depth, pixels per metre.
        tracked_first: (H, W) bool mask of the tracked object in ``first``, or None.
    """
    _check_scale(px_per_m)
    if first.shape != last.shape or tracked_last.shape != last.shape[:2]:
        raise ConfigError(f"frames {first.shape}, {last.shape} and mask {tracked_last.shape} do not match")
    if tracked_first is not None:
        if tracked_first.shape != tracked_last.shape:
            raise ConfigError(f"masks {tracked_first.shape} and {tracked_last.shape} do not match")
        pts = cv2.findNonZero((tracked_first | tracked_last).astype(np.uint8))
        if pts is not None:
            swept = np.zeros(last.shape[:2], np.uint8)
            cv2.fillConvexPoly(swept, cv2.convexHull(pts), 1)
            swept = cv2.dilate(swept, np.ones((2 * REVEAL_MARGIN_PX + 1,) * 2, np.uint8)) > 0
            tracked_last = tracked_last | (swept & saturated_mask(last))
    grow = np.ones((5, 5), np.uint8)
    sat0 = saturated_mask(first)
    known = sat0 | tracked_last
    fresh = saturated_mask(last) & ~skin_mask(last) & ~(cv2.dilate(known.astype(np.uint8), grow) > 0)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fresh.astype(np.uint8), connectivity=8)
    hue0 = cv2.cvtColor(first, cv2.COLOR_RGB2HSV)[..., 0].astype(int)
    hue1 = cv2.cvtColor(last, cv2.COLOR_RGB2HSV)[..., 0].astype(int)
    tracked_ring = cv2.dilate(tracked_last.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    out = []
    for i in range(1, n):
        area = float(stats[i, cv2.CC_STAT_AREA]) / px_per_m**2
        if area < NEW_OBJECT_MIN_AREA_M2:
            continue
        comp = labels == i
        near = cv2.dilate(comp.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        if (near & tracked_ring).any():
            continue
        h = np.median(hue1[comp])
        old = hue0[near & sat0]
        # OpenCV hue is an angle over [0, 180): compare on the circle.
        if len(old) and min(abs(np.median(old) - h), 180 - abs(np.median(old) - h)) <= NEW_OBJECT_HUE_TOL:
            continue
        out.append(area)
    return out


def occluded_share(mask: np.ndarray, depth: np.ndarray) -> float:
    """Share of an object's outline (a 2-px ring around ``mask``) where a nearer surface hides it.

    Args:
        mask: (H, W) bool object mask.
        depth: (H, W) metric depth of the same frame, metres (0 or non-finite where unknown).
    """
    ring = (cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0) & ~mask
    d = depth[mask]
    d = d[np.isfinite(d) & (d > 0)]
    if not ring.any() or not len(d):
        return 0.0
    near = ring & np.isfinite(depth) & (depth > 0) & (depth < float(np.median(d)) - OCCLUDER_STEP_M)
    return float(near.sum() / ring.sum())


def hand_cut_frames(frames: np.ndarray) -> int:
    """Longest run of consecutive frames in which skin lies on the image border (the hand is cut by it).

    Args:
        frames: (T, H, W, 3) uint8 RGB video.
    """
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ConfigError(f"frames {frames.shape} must be (T, H, W, 3)")
    b, strip = HAND_BORDER_PX, HAND_BORDER_PX + 4  # the skin mask's opening needs room
    run = best = 0
    for f in frames:
        cut = (skin_mask(f[:strip])[:b].any() or skin_mask(f[-strip:])[-b:].any()
               or skin_mask(f[:, :strip])[:, :b].any() or skin_mask(f[:, -strip:])[:, -b:].any())
        run = run + 1 if cut else 0
        best = max(best, run)
    return best


def _high_pass(rgb: np.ndarray, zoom: float, sigma_px: float) -> np.ndarray:
    """Log-brightness minus its blur, resampled by ``zoom``: texture, invariant to shading gain."""
    v = np.log1p(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 2].astype(np.float32))
    if zoom != 1.0:
        v = cv2.resize(v, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_LINEAR)
    return v - cv2.GaussianBlur(v, (0, 0), sigma_px * zoom)


def _split(mask: np.ndarray) -> bool:
    """Whether an occluder cuts the mask in two: its second-largest part is a sizeable share of the largest."""
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return False
    sizes = np.sort(stats[1:, cv2.CC_STAT_AREA])[::-1]
    return bool(sizes[1] >= APPEARANCE_SPLIT_SHARE * sizes[0])


def appearance_continuity(
    f0: np.ndarray, f1: np.ndarray, m0: np.ndarray, m1: np.ndarray, px_per_m: float,
) -> float | None:
    """Best normalised correlation of the object's texture in ``f0`` against ``f1`` over small image shifts.

    Near 1 when the surface moved by a small rigid motion between the frames; low when it
    turned too fast for its texture to line up (a fast twist). Each shift compares only the
    pixels that are the object in both frames, so a hand sliding over it does not count.
    None when the object is too small, too near the border or too hidden to judge.

    Args:
        f0, f1: (H, W, 3) uint8 RGB frames.
        m0, m1: (H, W) bool object masks in them.
        px_per_m: image scale at the object's depth, pixels per metre.
    """
    _check_scale(px_per_m)
    if f0.shape != f1.shape or m0.shape != f0.shape[:2] or m1.shape != m0.shape:
        raise ConfigError(f"frames {f0.shape}, {f1.shape} and masks {m0.shape}, {m1.shape} do not match")
    ring = np.ones((3, 3), np.uint8)
    core0 = cv2.erode(m0.astype(np.uint8), ring)
    core1 = cv2.erode(m1.astype(np.uint8), ring)
    if core0.sum() < APPEARANCE_MIN_PX or core1.sum() < APPEARANCE_MIN_PX or _split(core0) or _split(core1):
        return None
    v0, u0 = np.nonzero(core0)
    v1, u1 = np.nonzero(m1)
    du, dv = float(u1.mean() - u0.mean()), float(v1.mean() - v0.mean())
    zoom = float(np.clip(APPEARANCE_PX_PER_M / px_per_m, 1.0, 4.0))
    sigma = APPEARANCE_SIGMA_M * px_per_m
    search = int(math.ceil(APPEARANCE_SEARCH_M * px_per_m))
    H, W = m0.shape
    pad = search + int(math.ceil(3 * sigma)) + 1
    # One window holds the object in both frames, with room for the blur and the search.
    x0 = max(0, int(min(u0.min(), u0.min() + du)) - pad)
    x1 = min(W, int(max(u0.max(), u0.max() + du)) + pad + 1)
    y0 = max(0, int(min(v0.min(), v0.min() + dv)) - pad)
    y1 = min(H, int(max(v0.max(), v0.max() + dv)) + pad + 1)
    h0 = _high_pass(f0[y0:y1, x0:x1], zoom, sigma)
    h1 = _high_pass(f1[y0:y1, x0:x1], zoom, sigma)
    size = (h0.shape[1], h0.shape[0])
    c0 = cv2.resize(core0[y0:y1, x0:x1], size, interpolation=cv2.INTER_NEAREST).astype(np.float32)
    c1 = cv2.resize(core1[y0:y1, x0:x1], size, interpolation=cv2.INTER_NEAREST).astype(np.float32)
    ty0, tx0 = int(round((v0.min() - y0) * zoom)), int(round((u0.min() - x0) * zoom))
    ty1, tx1 = int(round((v0.max() + 1 - y0) * zoom)), int(round((u0.max() + 1 - x0) * zoom))
    x, wx = h0[ty0:ty1, tx0:tx1], c0[ty0:ty1, tx0:tx1]
    s = int(round(search * zoom))
    sy0, sx0 = ty0 + int(round(dv * zoom)) - s, tx0 + int(round(du * zoom)) - s
    sy1, sx1 = sy0 + x.shape[0] + 2 * s, sx0 + x.shape[1] + 2 * s
    if sy0 < 0 or sx0 < 0 or sy1 > h1.shape[0] or sx1 > h1.shape[1]:
        return None
    # (shifts_y, shifts_x, th, tw) views of the search area: a weighted NCC per shift.
    ys = np.lib.stride_tricks.sliding_window_view(h1[sy0:sy1, sx0:sx1], x.shape)
    ws = np.lib.stride_tricks.sliding_window_view(c1[sy0:sy1, sx0:sx1], x.shape) * wx
    n = ws.sum(axis=(2, 3))
    sx, sy = (ws * x).sum(axis=(2, 3)), (ws * ys).sum(axis=(2, 3))
    sxy = (ws * x * ys).sum(axis=(2, 3))
    sxx, syy = (ws * x * x).sum(axis=(2, 3)), (ws * ys * ys).sum(axis=(2, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = sxy - sx * sy / n
        var = (sxx - sx * sx / n) * (syy - sy * sy / n)
        ncc = cov / np.sqrt(var)
    enough = (n >= APPEARANCE_MIN_OVERLAP * wx.sum()) & (n >= APPEARANCE_MIN_PX * zoom**2) & (var > 0)
    if not enough.any():
        return None
    return float(ncc[enough].max())


def appearance_breaks(
    frames: np.ndarray, masks: np.ndarray, idx: np.ndarray, px_per_m: float,
) -> list[tuple[int, float]]:
    """(frame, continuity) for each judged step t-1 -> t, t in ``idx``, whose texture continuity breaks."""
    _check_scale(px_per_m)
    _check_video(frames, masks)
    area = masks.reshape(len(masks), -1).sum(axis=1)
    need = APPEARANCE_MIN_VISIBLE * max(1, int(area[0]))
    out = []
    for t in idx:
        if t < 1 or area[t - 1] < need or area[t] < need:
            continue
        c = appearance_continuity(frames[t - 1], frames[t], masks[t - 1], masks[t], px_per_m)
        if c is not None and c < APPEARANCE_BREAK:
            out.append((int(t), round(c, 3)))
    return out


# ------------------------------------------------------------------ subtle failures
# Thresholds are in ``config.SubtleChecksConfig``; these functions only measure.

SUBTLE_ERODE_PX = 1
"""Masks (object and skin) are shrunk by this many pixels before their depth is read: generated depth is
smeared across silhouettes (flying pixels) for about that far."""
GRIP_GAP_RANK = 10
"""The grip gap of a frame is the distance from the object to its this-many-th nearest visible skin point
(the nearest few can be flying pixels smeared between finger and object)."""
HELD_MIN_DEPTH_SHARE = 0.9
"""Frames where less than this share of the skin's (or the object's) pixels have a depth are not judged by
the hand-offset and grip-gap measures: a depth hole under part of the hand moves its median by centimetres."""
HAND_NEAR_M = 0.03
"""Skin within this distance of the object's silhouette (metres at its depth) means a hand is at it."""
HAND_NEAR_MIN_PX = 3
"""Fewer skin pixels than this near the object count as no hand at it."""
END_SKIN_BAND_M = 0.015
"""Band around the last frame's object mask in which skin counts as covering it, metres at its depth."""
FACE_NORMAL_STEP_PX = 2
"""Half baseline of the central differences that give per-pixel surface normals, pixels."""
FACE_UP_DEG = 35.0
"""Surface normals within this of the world vertical belong to an object's top face."""
FACE_MIN_PX = 8
"""Fewest upward-facing pixels for a face normal."""


def _eroded(mask: np.ndarray, px: int = SUBTLE_ERODE_PX) -> np.ndarray:
    if px <= 0:
        return mask
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def _points_grid(depth: np.ndarray, K) -> np.ndarray:
    """(H, W, 3) camera-frame point of every pixel of ``depth`` (metres; NaN where depth is not > 0)."""
    H, W = depth.shape
    v, u = np.mgrid[:H, :W]
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    return np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=-1)


def _world(P_cam: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    return P_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def _with_depth(mask: np.ndarray, G: np.ndarray) -> np.ndarray | None:
    """The eroded ``mask``'s pixels that have a depth, or None when fewer than HELD_MIN_DEPTH_SHARE of them do."""
    core = _eroded(mask)
    ok = core & np.isfinite(G[..., 2])
    n = int(core.sum())
    return ok if n and ok.sum() >= HELD_MIN_DEPTH_SHARE * n else None


def hand_near_frames(frames: np.ndarray, masks: np.ndarray, px_per_m: float) -> np.ndarray:
    """(T,) bool: skin lies within HAND_NEAR_M of the object's silhouette (a hand is at the object).

    Args:
        frames: (T, H, W, 3) uint8 RGB video; masks: (T, H, W) bool object masks.
        px_per_m: image scale at the object's depth, pixels per metre.
    """
    _check_scale(px_per_m)
    _check_video(frames, masks)
    r = max(1, int(round(HAND_NEAR_M * px_per_m)))
    kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    out = np.zeros(len(frames), dtype=bool)
    for t in range(len(frames)):
        if masks[t].any():
            band = cv2.dilate(masks[t].astype(np.uint8), kernel) > 0
            out[t] = int((skin_mask(frames[t]) & band).sum()) >= HAND_NEAR_MIN_PX
    return out


def rest_drift(centroids: list[np.ndarray | None], hand_near: np.ndarray) -> tuple[float, int]:
    """Horizontal shift of the object over the trailing frames with no hand at it, and how many there are.

    Reads the per-frame visible-surface centroid (world) of the object in the last run of frames,
    after the hand let go, in which no skin is near it (``hand_near_frames``): an object nobody
    touches rests. (0.0, n) when fewer than two such frames have a centroid.

    Args:
        centroids: per frame (3,) world centroid of the object's visible surface, or None.
        hand_near: (T,) bool from ``hand_near_frames``.
    """
    tail: list[int] = []
    for t in range(len(hand_near) - 1, 0, -1):
        if hand_near[t]:
            break
        tail.append(t)
    known = [t for t in sorted(tail) if centroids[t] is not None]
    if len(known) < 2:
        return 0.0, len(known)
    a, b = centroids[known[0]], centroids[known[-1]]
    return float(np.linalg.norm((b - a)[:2])), len(known)  # type: ignore[operator]


def hand_object_offsets(frames: np.ndarray, depth: np.ndarray, masks: np.ndarray, idx: np.ndarray, K,
                        T_world_cam: np.ndarray) -> np.ndarray:
    """(len(idx), 3) offset of the hand from the object per frame, world, metres (NaN where not seen).

    The hand is the median of its visible skin points, the object the centroid of its visible
    surface (both masks eroded by SUBTLE_ERODE_PX). A hand holding an object keeps this offset
    while carrying it; one that passes into the object moves by its half width and back.

    Args:
        depth: (T, H, W) calibrated depth, metres.
    """
    out = np.full((len(idx), 3), np.nan)
    for i, t in enumerate(idx):
        G = _points_grid(depth[t], K)
        skin, obj = _with_depth(skin_mask(frames[t]), G), _with_depth(masks[t], G)
        if skin is None or obj is None or skin.sum() < 20 or obj.sum() < 20:
            continue
        out[i] = _world(np.median(G[skin], axis=0), T_world_cam) - _world(G[obj].mean(axis=0), T_world_cam)
    return out


def grip_gaps(frames: np.ndarray, depth: np.ndarray, masks: np.ndarray, idx: np.ndarray, K) -> np.ndarray:
    """(len(idx),) gap between the object's visible surface and the hand's, per frame, metres (NaN: not seen).

    The gap is the distance (3D, from calibrated depth) from the object's points to their
    GRIP_GAP_RANK-th nearest visible skin point: fingers closed on the object show skin next to
    it; fingers closed short of it leave their gap even where the image shows them overlapping.
    """
    from scipy.spatial import cKDTree

    out = np.full(len(idx), np.nan)
    for i, t in enumerate(idx):
        G = _points_grid(depth[t], K)
        skin, obj = _with_depth(skin_mask(frames[t]), G), _with_depth(masks[t], G)
        if skin is None or obj is None or skin.sum() < GRIP_GAP_RANK or obj.sum() < 10:
            continue
        dist, _ = cKDTree(G[obj]).query(G[skin])
        out[i] = float(np.sort(dist)[GRIP_GAP_RANK - 1])
    return out


def _top_plane_normal(depth: np.ndarray, mask: np.ndarray, K, T_world_cam: np.ndarray) -> np.ndarray | None:
    """Upward world normal of the plane through the object's top face in one frame, or None.

    The top face is the eroded mask's pixels whose own normal (central differences of the depth,
    FACE_NORMAL_STEP_PX apart) is within FACE_UP_DEG of vertical; the plane is the least-squares
    fit through their points (its whole extent averages the per-pixel noise).
    """
    h = FACE_NORMAL_STEP_PX
    G = _points_grid(depth, K)
    ok = _eroded(mask) & np.isfinite(G[..., 2])
    inner = np.zeros_like(ok)
    inner[h:-h, h:-h] = ok[h:-h, h:-h] & ok[h:-h, 2 * h:] & ok[h:-h, :-2 * h] & ok[2 * h:, h:-h] & ok[:-2 * h, h:-h]
    if inner.sum() < FACE_MIN_PX:
        return None
    du = np.zeros_like(G)
    dv = np.zeros_like(G)
    du[h:-h, h:-h] = G[h:-h, 2 * h:] - G[h:-h, :-2 * h]
    dv[h:-h, h:-h] = G[2 * h:, h:-h] - G[:-2 * h, h:-h]
    n = np.cross(du[inner], dv[inner]) @ T_world_cam[:3, :3].T
    up = np.abs(n[:, 2]) > np.cos(np.radians(FACE_UP_DEG)) * np.linalg.norm(n, axis=1)
    if up.sum() < FACE_MIN_PX:
        return None
    P = _world(G[inner][up], T_world_cam)
    Q = P - P.mean(axis=0)
    _, V = np.linalg.eigh(Q.T @ Q)
    normal = V[:, 0]
    return normal if normal[2] >= 0 else -normal


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def top_face_turn_deg(depth: np.ndarray, masks: np.ndarray, K,
                      T_world_cam: np.ndarray) -> tuple[float | None, float | None]:
    """(angle of the object's top face in the last frame to its first-frame top face, first-frame top face's
    angle to the world vertical), degrees; None where the top face is not seen (``_top_plane_normal``).

    Comparing the object with itself in one video's calibrated depth cancels most of what an
    imperfect calibration tilts; the first-frame angle says whether the object started flat.
    Measured at 320x240: clean carries turn their top <= 1.1 degrees and start within 1.1 of vertical.

    Args:
        depth: (T, H, W) calibrated depth, metres; masks: (T, H, W) bool object masks.
    """
    top0 = _top_plane_normal(depth[0], masks[0], K, T_world_cam)
    top1 = _top_plane_normal(depth[-1], masks[-1], K, T_world_cam)
    turn = None if top0 is None or top1 is None else _angle_deg(top0, top1)
    start = None if top0 is None else _angle_deg(top0, np.array([0.0, 0.0, 1.0]))
    return turn, start


SHAPE_SMOOTH_PX = 5
"""The shape check averages the depth difference over this many pixels square: the depth noise is
independent per pixel, a bent surface is not."""


def first_frame_shape_error(depth0: np.ndarray, sensor_depth: np.ndarray, mask0: np.ndarray) -> float | None:
    """RMS error of shape, on the object, of the generated first-frame depth against the sensor's, metres.

    Frame 0 of a rollout is the live view: after the affine calibration its depth must match the
    sensor's. On the object (mask eroded) the difference is fitted by a plane in the image and the
    plane removed (an imperfect calibration leaves an offset and a slope over a small object; a bend
    is curved), the residual averaged over SHAPE_SMOOTH_PX square (noise), and its RMS returned.
    Measured at 320x240: clean <= 0.5 mm, a 1.5-3 cm bend >= 2 mm. None when fewer than 20 pixels compare.

    Args:
        depth0: (H, W) calibrated generated depth of frame 0; sensor_depth: (H, W) live depth, metres.
        mask0: (H, W) bool object mask of frame 0.
    """
    if depth0.shape != sensor_depth.shape or mask0.shape != depth0.shape:
        raise ConfigError(f"depths {depth0.shape}, {sensor_depth.shape} and mask {mask0.shape} do not match")
    D = depth0.astype(np.float64) - sensor_depth.astype(np.float64)
    ok = _eroded(mask0) & np.isfinite(D) & (sensor_depth > 0)
    if ok.sum() < 20:
        return None
    v, u = np.nonzero(ok)
    A = np.stack([np.ones(len(u)), u, v], axis=1).astype(np.float64)
    coef, *_ = np.linalg.lstsq(A, D[ok], rcond=None)
    R = np.zeros_like(D)
    R[ok] = D[ok] - A @ coef
    k = (SHAPE_SMOOTH_PX, SHAPE_SMOOTH_PX)
    num = cv2.boxFilter(R, -1, k, normalize=False)
    den = cv2.boxFilter(ok.astype(np.float64), -1, k, normalize=False)
    smooth = num[ok] / np.maximum(den[ok], 1.0)
    return float(np.sqrt(np.mean(smooth**2)))


def end_skin_area(frame: np.ndarray, mask: np.ndarray, px_per_m: float) -> float:
    """Skin within END_SKIN_BAND_M of the object's mask in one frame (the last), square metres at its depth."""
    _check_scale(px_per_m)
    if not mask.any():
        return 0.0
    r = max(1, int(round(END_SKIN_BAND_M * px_per_m)))
    band = cv2.dilate(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    return float((skin_mask(frame) & band).sum()) / px_per_m**2


STACK_BAND_SHARE = 0.6
"""Stack offset: the object's points up to this share of the block edge above its lowest, and the target's
down to this share below its highest, are the two bands compared."""
STACK_OUTLIER_M = 0.06
"""Points farther than this from their block's median point are strays (flying pixels), metres."""


def stack_offset_xy(depth: np.ndarray, obj_mask: np.ndarray, target_mask: np.ndarray, K, T_world_cam: np.ndarray,
                    block_m: float) -> float | None:
    """Horizontal offset of a block from the block it stands on, in one frame (the last), metres (None: unseen).

    Compares the median (x, y) of the object's lowest band of visible points with that of the
    target's highest band: the side faces either side of the joint, seen from the same view, so
    the bias of a visible-surface centroid (which faces show depends on the height and the yaw)
    is the same for both and cancels, as does what the depth calibration gets wrong there.
    Measured at 320x240: within 1.5 mm of the true offset.

    Args:
        depth: (H, W) calibrated depth, metres; obj_mask, target_mask: (H, W) bool masks of the frame.
        block_m: the block edge, metres.
    """
    G = _points_grid(depth, K)
    bands = []
    for mask, lowest in ((obj_mask, True), (target_mask, False)):
        ok = _eroded(mask) & np.isfinite(G[..., 2])
        if ok.sum() < 20:
            return None
        P = _world(G[ok], T_world_cam)
        P = P[np.linalg.norm(P - np.median(P, axis=0), axis=1) < STACK_OUTLIER_M]
        if lowest:
            band = P[P[:, 2] < np.percentile(P[:, 2], 5) + STACK_BAND_SHARE * block_m]
        else:
            band = P[P[:, 2] > np.percentile(P[:, 2], 95) - STACK_BAND_SHARE * block_m]
        if len(band) < 10:
            return None
        bands.append(np.median(band[:, :2], axis=0))
    return float(np.linalg.norm(bands[0] - bands[1]))
