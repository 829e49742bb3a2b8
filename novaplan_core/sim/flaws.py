"""The failure modes of real video models, drawn per simulated rollout, and depth artifacts.

Rates are per rollout and mutually exclusive (one flaw at most); the default mix is
flawed 43% of the time (the ten original modes 40%, the two the paper also names,
a new object appearing and the hand leaving the frame, 1.5% each), so among 8
rollouts a good selector finds a clean one with probability 1 - 0.43^8 > 99.8%.
The two later modes are drawn after the original ten, so a seed draws the same
original flaw it always did. Labels go to the rollout's sidecar.

Each mode is described below for a carry (pick-and-place); the other actions of the
simulated video model show the same failure in their own terms (a drawer opens only
part way, a poke pushes off its direction, a pour misses the pot). A mode that cannot
happen to an action (a drawer cannot vanish, be misplaced or spin; a pour with one can
has no wrong object) leaves that rollout clean, labelled ``flaw_not_applicable``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from novaplan_core.geometry.palm_frame import out_of_frame_fractions
from novaplan_core.sim.hand import HandState, capsule_mesh

if TYPE_CHECKING:
    from novaplan_core.sim.imagined_motion import SceneQuery
    from novaplan_core.sim.scene import CameraIntrinsics


@dataclass(frozen=True)
class FlawRates:
    """Per-rollout probabilities of each failure mode (the rest are clean)."""

    wrong_placement: float = 0.07
    """The object ends 4-8 cm away from the intended place (a poke goes 35-60 degrees off its direction;
    a pour aims 12-18 cm from the pot)."""
    incomplete: float = 0.05
    """The hand stops half way and sets the object down on the table (a drawer opens, a poke pushes,
    30-50% of the way; a pour tilts only 15-30 degrees)."""
    no_motion: float = 0.04
    """The hand reaches and leaves; the object never moves."""
    wrong_object: float = 0.04
    """Another object is carried to the destination instead."""
    wrong_direction: float = 0.03
    """The object is carried away from the destination (a poke pushes the other way; a pour tilts
    backward; an open drawer is pushed shut)."""
    teleport: float = 0.03
    """Mid-transport the object jumps ahead in one frame: by 35% of its path (the block pick-and-place,
    typically 8 cm or more); the other actions jump at least 6 cm."""
    vanish: float = 0.03
    """Mid-transport the object disappears for the rest of the video."""
    large_rotation: float = 0.03
    """Mid-transport the object turns a quarter turn in two frames (> 45 degrees per frame)."""
    floating_hand: float = 0.04
    """The hand hovers 6 cm above the object it carries (it does not touch it)."""
    occlusion: float = 0.04
    """The hand covers the object's camera-facing side during the transport."""
    new_object: float = 0.015
    """An object that is not in the scene (a cube of a colour the scene lacks) appears mid-video."""
    hand_out_of_frame: float = 0.015
    """For 4-6 frames of the approach, 45-75% of the hand's silhouette is outside the image."""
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


RENDER_ONLY_FLAWS: tuple[str, ...] = ("new_object", "hand_out_of_frame")
"""Flaws that leave the scripted motion (and its random draws) as in a clean rollout."""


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


OUT_OF_FRAME_TARGET = (0.45, 0.75)
"""Fraction of the hand's silhouette (and of its 21 joints) a hand_out_of_frame flaw pushes outside the image."""
OUT_OF_FRAME_FRAMES = (4, 7)
"""Number of consecutive frames (low inclusive, high exclusive) of a hand_out_of_frame flaw, taken
from the approach after the hand entered the view (fewer when the approach is shorter)."""
NEW_OBJECT_HALF_M = 0.022
"""Half edge of the cube a new_object flaw makes appear, metres."""
NEW_OBJECT_CLEAR_PX = 60.0
"""Least image distance (at 640x480) from a new object to the hand and the moving objects, pixels."""
NEW_OBJECT_REGION = ((0.33, -0.30), (0.68, 0.30))
"""Table region ((x_min, y_min), (x_max, y_max)) where a new object may appear, world, metres."""


def _hand_mesh_cam(joints: np.ndarray, T_cam_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    V, F = capsule_mesh(joints)
    return V @ T_cam_world[:3, :3].T + T_cam_world[:3, 3], F


def hand_out_of_frame_fractions(hands: list[np.ndarray | None], T_world_cam: np.ndarray,
                                K: CameraIntrinsics) -> list[float | None]:
    """Per frame, the fraction of the hand's silhouette outside the image (None without a hand).

    Args:
        hands: per frame (21, 3) world joints (rendered at scale 1 of their own size) or None.
    """
    T_cw = np.linalg.inv(T_world_cam)
    idx = [k for k, h in enumerate(hands) if h is not None]
    meshes = [_hand_mesh_cam(hands[k], T_cw) for k in idx]  # type: ignore[arg-type]
    fr = out_of_frame_fractions(meshes, K) if meshes else np.zeros(0)
    out: list[float | None] = [None] * len(hands)
    for k, f in zip(idx, fr):
        out[k] = float(f)
    return out


def joints_out_of_frame(hands: list[np.ndarray | None], T_world_cam: np.ndarray,
                        K: CameraIntrinsics) -> list[float | None]:
    """Per frame, the fraction of the 21 hand joints outside the image (None without a hand); cheap."""
    T_cw = np.linalg.inv(T_world_cam)
    out: list[float | None] = []
    for h in hands:
        if h is None:
            out.append(None)
            continue
        pc = np.asarray(h) @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = np.where(pc[:, 2] > 1e-6, pc[:, 2], 1e-6)
        u, v = K.fx * pc[:, 0] / z + K.cx, K.fy * pc[:, 1] / z + K.cy
        out.append(float(np.mean((pc[:, 2] <= 1e-6) | (u < 0) | (u > K.width - 1) | (v < 0) | (v > K.height - 1))))
    return out


def push_hand_out_of_frame(hand_T: np.ndarray, grips: np.ndarray, finger_grips: dict | None, scale: float,
                           visible: np.ndarray, frames: dict[str, int], rng: np.random.Generator,
                           T_world_cam: np.ndarray, K: CameraIntrinsics) -> tuple[np.ndarray, list[int]]:
    """hand_out_of_frame: during the approach the hand drifts sideways across an image edge.

    In OUT_OF_FRAME_FRAMES consecutive frames between the hand's entry (frame 2) and the end
    of its reach, the hand is shifted along world y (toward the nearer side edge) until a
    fraction drawn from OUT_OF_FRAME_TARGET of its silhouette, and of its joints, is outside
    the image.

    Returns:
        The new (T, 4, 4) hand poses and the frames that were pushed out.
    """
    T_cw = np.linalg.inv(T_world_cam)
    hand_T = hand_T.copy()
    avail = max(1, frames["reach_end"] - 2)
    n = min(int(rng.integers(*OUT_OF_FRAME_FRAMES)), avail)
    k0 = 2 + int(rng.integers(0, avail - n + 1))
    goal = float(rng.uniform(*OUT_OF_FRAME_TARGET))

    def fraction(T: np.ndarray, g: float) -> float:
        # the lesser of the silhouette's and the joints' fractions outside: both must pass
        J = HandState(T, g, scale, finger_grips).joints_world()
        joints_out = joints_out_of_frame([J], T_world_cam, K)[0]
        return min(1.0 if joints_out is None else joints_out, float(out_of_frame_fractions([_hand_mesh_cam(J, T_cw)], K)[0]))

    out = []
    for k in range(k0, min(k0 + n, len(hand_T))):
        if not visible[k]:
            continue
        side = np.array([0.0, 1.0 if hand_T[k, 1, 3] >= 0 else -1.0, 0.0])
        lo, hi = 0.0, 1.2
        for _ in range(14):  # bisection on the sideways shift, metres
            mid = 0.5 * (lo + hi)
            T = hand_T[k].copy()
            T[:3, 3] += side * mid
            if fraction(T, float(grips[k])) < goal:
                lo = mid
            else:
                hi = mid
        hand_T[k, :3, 3] += side * hi
        out.append(k)
    return hand_T, out


def new_object_flaw(q: SceneQuery, rng: np.random.Generator, tracks: list[np.ndarray],
                    hands: list[np.ndarray | None], colors: dict[str, tuple[float, float, float]]) -> dict:
    """new_object: where, when and in which colour a cube that is not in the scene appears.

    The colour is the first of ``colors`` the scene lacks; the cube appears in the middle third of
    the video on free table space (rays find only the table under it), in view and, when such
    a spot exists, NEW_OBJECT_CLEAR_PX or more in the image from every moving object and from
    the hand after it appears (so it is not hidden).

    Args:
        tracks: (T, 7) world poses of the objects that move; hands: per frame (21, 3) world joints or None.
    """
    scene = q.scene
    K = scene.intrinsics
    T = len(hands)
    used = set(scene.object_colors.values())
    colour = next((c for c in colors if c not in used), next(iter(colors)))
    t_new = int(rng.integers(T // 3, 2 * T // 3 + 1))
    T_cw = np.linalg.inv(scene.T_world_cam)

    def pixels(P: np.ndarray) -> np.ndarray:
        pc = P @ T_cw[:3, :3].T + T_cw[:3, 3]
        return np.stack([K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy], axis=1)

    busy = [pixels(x[:, :3]) for x in tracks] + [pixels(h) for h in hands[t_new:] if h is not None]
    busy_px = np.concatenate(busy) if busy else np.zeros((0, 2))
    obstacles = [np.asarray(p.footprint()) for p in scene.props.values()]
    obstacles += [np.array([*q.data.xpos[b][:2], 0.04]) for n, b in scene.object_body_ids.items()
                  if n in scene.free_qpos_adr]
    h = NEW_OBJECT_HALF_M
    best, best_gap = None, -1.0
    for _ in range(400):
        xy = rng.uniform(*NEW_OBJECT_REGION)
        if not all(np.hypot(*(xy - o[:2])) >= o[2] + 0.04 for o in obstacles):
            continue
        if not all(abs(q.surface_below(xy + c, 1.5, set())) < 1e-3
                   for c in ((h, h), (h, -h), (-h, h), (-h, -h), (0.0, 0.0))):
            continue
        uv = pixels(np.array([[xy[0], xy[1], h]]))[0]
        if not (30 <= uv[0] <= K.width - 30 and 30 <= uv[1] <= K.height - 30):
            continue
        gap = float(np.min(np.linalg.norm(busy_px - uv, axis=1))) if len(busy_px) else np.inf
        if gap > best_gap:
            best, best_gap = xy, gap
        if gap >= NEW_OBJECT_CLEAR_PX:
            break
    if best is None:
        best = np.array([0.62, 0.28])
    return {"frame": t_new, "color": colour, "rgb": list(colors[colour]), "half_size_m": h,
            "position_world": [float(best[0]), float(best[1]), h]}
