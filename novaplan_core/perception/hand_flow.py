"""Hand flow: metric 6-DoF hand poses from an unknown-scale hand estimate (dual-anchor calibration).

A per-frame hand estimate (HaMeR-like) projects correctly but sits at the wrong
depth: the true points are ~ s(t) * estimated points about the camera origin, and
s(t) drifts over the video. Two anchors fix it against the object's metric depth:

1. at t_start (object has left its initial footprint) the contact fingertip is
   snapped onto the object surface under it: scale s_start (and, poking, an offset);
2. at t_end (last frame before the object reaches its final footprint) the same
   is done again; the difference d_err is ramped in from t_corr, the first frame
   the tip is within delta of its release position.

Everything is in the camera frame (OpenCV axes), metres. ``T_cam_hand`` maps hand-
frame points to the camera frame; here the hand frame has the palm-frame axes
(``novaplan_core.geometry.palm_frame``) and its origin at the calibrated contact tip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from novaplan_core.camera import CameraIntrinsics
from novaplan_core.config import HandCalibrationConfig
from novaplan_core.errors import CalibrationError
from novaplan_core.geometry.hand_model import (
    BONES,
    FINGERS,
    FINGERTIP_IDS,
    capsule_mesh,
    hand_joints_local,
    palm_capsules,
)
from novaplan_core.geometry.palm_frame import (
    MIN_Z_M,
    hand_mask,
    out_of_frame_fractions,
    palm_frames,
    poses_from_rotations,
)
from novaplan_core.perception.pointcloud import project, unproject

MODES: tuple[str, ...] = ("grasp", "non_prehensile")
LAYERS: dict[str, str] = {"raw": "raw", "red": "raw", "scaled": "scaled", "green": "scaled",
                          "calibrated": "calibrated", "cyan": "calibrated"}
"""Console mesh layers (and their colour aliases) accepted by ``scaled_vertices``."""
_NOMINAL_PALM_M = float(np.linalg.norm(hand_joints_local(0.0)[9]))
"""Wrist -> middle-MCP length of the procedural hand at scale 1, metres."""
_CAPSULE_PAIRS = np.array([*BONES, (5, 9), (9, 13), (13, 17)])
"""Joint pairs of ``sim.hand.palm_capsules`` (bones, knuckle line), before its wrist stub."""
_CAPSULE_RADII = np.array([r for _, _, r in palm_capsules(hand_joints_local(0.0))])
"""Radii of the capsules at scale 1, metres (the last one is the wrist stub)."""
_RING = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
_CAPSULE_FACES = capsule_mesh(hand_joints_local(0.0))[1]


@dataclass(frozen=True)
class HandTrack:
    """Per-frame hand estimate at an unknown, drifting scale (camera frame).

    Attributes:
        joints: (T, 21, 3) OpenPose-order joints, camera frame, metres up to scale.
        valid: (T,) bool, hand detected; other frames' joints are ignored.
        vertices: per-frame (V, 3) mesh vertices (camera frame, same scale as the
            joints; None entries allowed on undetected frames), or None: then the
            capsule mesh of the joints (``sim.hand.capsule_mesh``) stands in.
        faces: (F, 3) int triangle indices into ``vertices``; required with vertices.
    """

    joints: np.ndarray
    valid: np.ndarray
    vertices: Sequence[np.ndarray | None] | None = None
    faces: np.ndarray | None = None

    def __post_init__(self) -> None:
        J, valid = np.asarray(self.joints, dtype=np.float64), np.asarray(self.valid, dtype=bool)
        if J.ndim != 3 or J.shape[1:] != (21, 3) or valid.shape != (len(J),):
            raise CalibrationError(f"HandTrack needs (T, 21, 3) joints and (T,) valid; got {J.shape} and {valid.shape}")
        bad = np.flatnonzero(valid & ~np.all(np.isfinite(J), axis=(1, 2)))
        if bad.size:
            raise CalibrationError(f"HandTrack.joints are not finite on detected frames {bad.tolist()}")
        object.__setattr__(self, "joints", J)
        object.__setattr__(self, "valid", valid)
        if self.vertices is None:
            return
        F = np.asarray(self.faces if self.faces is not None else np.zeros((0, 3)), dtype=np.int64)
        if len(self.vertices) != len(J) or F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0:
            raise CalibrationError(f"HandTrack.vertices needs {len(J)} entries and (F, 3) faces >= 0; "
                                   f"got {len(self.vertices)} entries and faces of shape {F.shape}")
        verts = [None if v is None else np.asarray(v, dtype=np.float64) for v in self.vertices]
        for t, V in enumerate(verts):
            if (V is None and valid[t]) or (V is not None and (V.ndim != 2 or V.shape[1] != 3 or len(V) <= F.max())):
                raise CalibrationError(f"HandTrack.vertices[{t}] must be (V > {F.max()}, 3) on a detected frame; "
                                       f"got {None if V is None else V.shape}")
        object.__setattr__(self, "vertices", verts)
        object.__setattr__(self, "faces", F)

    def __len__(self) -> int:
        return len(self.joints)


@dataclass(frozen=True)
class HandFlowResult:
    """Calibrated hand flow of one rollout (camera frame, metres). Unknown values are NaN / -1."""

    valid: bool
    rejection_reason: str | None
    mode: str
    """"grasp" or "non_prehensile"."""
    contact_finger: str
    """One of ``sim.hand.FINGERS``; "" when no anchor was found."""
    t_start: int
    t_corr: int
    t_end: int
    s_start: float
    """Scale at t_start (true ~ s * estimate about the camera origin)."""
    s_end: float
    delta_t_start: np.ndarray
    """(3,) offset added after scaling, metres (zero in grasp mode: the anchor is a pure scale)."""
    d_err: np.ndarray
    """(3,) drift correction at t_end, metres."""
    tips_raw: np.ndarray
    """(T, 3) estimated contact tip (unknown scale); NaN on undetected frames ("red")."""
    tips_scaled: np.ndarray
    """(T, 3) s_start * tips_raw ("green")."""
    tips_calibrated: np.ndarray
    """(T, 3) s_start * tips_raw + delta_t_start + alpha(t) * d_err ("cyan")."""
    Ts_cam_hand: np.ndarray
    """(T, 4, 4) palm-frame rotation, calibrated tip as translation; NaN on undetected frames."""
    frame_indices: np.ndarray
    """(K,) strictly increasing detected frames in [t_start, t_end]: the execution trajectory."""
    out_of_frame: np.ndarray
    """(T,) fraction of the hand mask outside the image on checked frames, NaN elsewhere."""
    t_rest: int = -1
    """Grasp mode: last frame up to t_start with the hand seen and the object still at rest
    (``rest_frame``), the frame the grasp prior is taken at; -1 when there is none."""
    s_rest: float = float("nan")
    """Scale that snaps the contact tip onto the object at ``t_rest`` (NaN: no object under it)."""

    def rest_contact(self) -> np.ndarray | None:
        """(3,) the contact tip snapped onto the resting object at ``t_rest``, camera frame, or None.

        The estimator's scale drifts between frames (by 5-30% over the 4-5 frames from the
        hand closing to t_start on simulated pours), and the t_start anchor snaps onto an
        object already lifted and half covered by the hand. The grasp is chosen on the live,
        resting object, so its prior is the same snap (``_tip_scale``) made at the frame where
        the video's object still agrees with it: on handle grasps 1.7-2.5 cm from the bar's
        axis (the true tips sit 2 cm from it) where the t_start scale put it 2-7 cm off.
        The snap leaves out object points in front of what the camera sees at the tip
        (``HandCalibrationConfig.occlusion_margin_m``): with the handle seen just behind the
        can's body, the plain disc mean put the prior 4-6 cm from the bar, on the body, and
        the contact filter then dropped nearly all handle grasps (0-7 of 56 kept, 3 seeds in 10).
        """
        if self.t_rest < 0 or not np.isfinite(self.s_rest) or not np.all(np.isfinite(self.tips_raw[self.t_rest])):
            return None
        return self.s_rest * self.tips_raw[self.t_rest]

    def drift_weight(self, t: int) -> float:
        """alpha(t): 0 before t_corr, linear on [t_corr, t_end], 1 from t_end on (NaN if uncalibrated)."""
        if self.t_corr < 0:
            return float("nan")
        if t >= self.t_end:
            return 1.0
        return float(np.clip((t - self.t_corr) / max(1, self.t_end - self.t_corr), 0.0, 1.0))

    @property
    def trajectory(self) -> np.ndarray:
        """(K, 4, 4) T_cam_hand on ``frame_indices``."""
        return self.Ts_cam_hand[self.frame_indices]

    def record(self) -> dict:
        """The contract's ``hand_flow`` record (JSON-ready; unknown numbers are None)."""
        has_traj = bool(self.valid and len(self.frame_indices) > 0)
        num = [float(x) if np.isfinite(x) else None for x in (self.s_start, self.s_end)]
        idx = [int(t) if t >= 0 else None for t in (self.t_start, self.t_corr, self.t_end)]
        return {
            "valid": bool(self.valid), "has_trajectory": has_traj,
            "trajectory_shape": list(self.trajectory.shape) if has_traj else None,
            "has_flow_image": False, "flow_image_shape": None,
            "metadata": {
                "mode": self.mode, "contact_finger": self.contact_finger or None,
                "t_start": idx[0], "t_corr": idx[1], "t_end": idx[2], "s_start": num[0], "s_end": num[1],
                "d_err": [float(x) for x in self.d_err] if np.all(np.isfinite(self.d_err)) else None,
            },
            "rejection_reason": self.rejection_reason,
        }


def new_area_ratios(masks: np.ndarray, reference: int = 0, *, uncovered: bool = False) -> np.ndarray:
    """(T,) |M_t minus M_ref| / |M_ref| (area new against the reference frame).

    With ``uncovered=True``: |M_ref minus M_t| / |M_ref|, the share of the reference
    footprint the object does not cover at frame t (always in [0, 1]).

    Raises:
        CalibrationError: the reference mask is empty (named with its frame).
    """
    M = np.asarray(masks, dtype=bool)
    ref = M[reference]
    area = int(ref.sum())
    if area == 0:
        raise CalibrationError(f"no interaction: the object mask at frame {reference % len(M)} is empty")
    diff = (ref[None] & ~M) if uncovered else (M & ~ref[None])
    return diff.sum(axis=(1, 2)) / area


REST_NEW_AREA = 0.05
"""The object has not moved yet while its new mask area stays below this share of the initial one."""


def rest_frame(masks: np.ndarray, seen: np.ndarray, t_start: int) -> int | None:
    """Last frame up to ``t_start`` at which the object has not moved yet and the hand is ``seen``, or None."""
    ratios = new_area_ratios(masks)
    still = [t for t in range(min(t_start, len(ratios) - 1) + 1) if ratios[t] < REST_NEW_AREA and seen[t]]
    return max(still) if still else None


def interaction_interval(masks: np.ndarray, epsilon: float, *, end_reference: str = "final_new") -> tuple[int, int]:
    """(t_start, t_end) of the hand-object interaction from (T, H, W) object masks.

    t_start: first frame whose new area against frame 0 reaches ``epsilon``
    (|M_t minus M_0| / |M_0|). t_end with ``end_reference="final"``: last
    frame at which the final footprint is still uncovered by at least ``epsilon``
    (|M_last minus M_t| / |M_last|, i.e. the object has not arrived yet; robust to the
    object's image area changing). With ``"initial"``: the last frame whose new area
    against frame 0 reaches ``epsilon`` (literal rule; it is the video's last frame
    whenever the object stays where it was put, after the hand has left). With
    ``"final_new"``: the last frame whose area new against the final frame reaches
    ``epsilon`` (|M_t minus M_last| / |M_last|): the exact mirror of t_start, and, since
    occlusion only removes pixels, not stretched by the hand covering the object as it
    lets go (``"final"`` is).

    Raises:
        CalibrationError: "no interaction ..." when the object never moves enough.
    """
    if end_reference not in ("final", "initial", "final_new"):
        raise CalibrationError(
            f"end_reference={end_reference!r} is unknown; allowed: ['final_new', 'final', 'initial']"
        )
    r0 = new_area_ratios(masks, 0)
    moved = np.flatnonzero(r0 >= epsilon)
    if moved.size == 0:
        raise CalibrationError(f"no interaction: new object-mask area peaks at {r0.max():.2f} < epsilon {epsilon}")
    if end_reference == "initial":
        r1 = r0
    else:
        r1 = new_area_ratios(masks, -1, uncovered=end_reference == "final")
    away = np.flatnonzero(r1 >= epsilon)
    t_start, t_end = int(moved[0]), (int(away[-1]) if away.size else -1)
    if t_end < t_start:
        raise CalibrationError(f"no interaction: the object never is off both footprints (t_start {t_start}, t_end {t_end})")
    return t_start, t_end


def _capsule_meshes(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sim.hand.capsule_mesh`` for (T, 21, 3) skeletons at once: ((T, V, 3) vertices, (F, 3) faces).

    Capsule radii follow each skeleton's size (wrist -> middle MCP against the procedural
    hand), so the mesh scales with the joints and its projection is scale invariant.
    """
    scale = np.linalg.norm(J[:, 9] - J[:, 0], axis=1) / _NOMINAL_PALM_M  # (T,)
    stub = J[:, 0] - 0.03 * (J[:, 9] - J[:, 0]) / _NOMINAL_PALM_M  # 3 cm (scaled) behind the wrist
    p0 = np.concatenate([J[:, _CAPSULE_PAIRS[:, 0]], stub[:, None]], axis=1)  # (T, C, 3)
    p1 = np.concatenate([J[:, _CAPSULE_PAIRS[:, 1]], J[:, None, 0]], axis=1)
    r = (_CAPSULE_RADII[None] * scale[:, None])[..., None]  # (T, C, 1)
    z = (p1 - p0) / np.maximum(np.linalg.norm(p1 - p0, axis=-1, keepdims=True), 1e-12)
    x = np.cross(z, np.where(np.abs(z[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    ring = (np.cos(_RING)[:, None] * x[..., None, :] + np.sin(_RING)[:, None] * np.cross(z, x)[..., None, :])
    ring = ring * r[..., None]  # (T, C, n, 3), radius r
    zr = (z * r)[..., None, :]
    caps = [p0[..., None, :] + 0.7 * (ring - zr), p0[..., None, :] + ring, p1[..., None, :] + ring,
            p1[..., None, :] + 0.7 * (ring + zr), (p0 - z * r)[..., None, :], (p1 + z * r)[..., None, :]]
    return np.concatenate(caps, axis=2).reshape(len(J), -1, 3), _CAPSULE_FACES


def hand_meshes(track: HandTrack, frames: Sequence[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame ((V, 3) vertices at the estimate's scale, (F, 3) faces): the estimated mesh,
    or without one the capsule mesh of the joints (see ``_capsule_meshes``)."""
    verts, faces = track.vertices, track.faces
    if verts is not None and faces is not None:
        return [(np.asarray(verts[t]), faces) for t in frames]
    V, F = _capsule_meshes(track.joints[list(frames)])
    return [(v, F) for v in V]


def hand_mesh(track: HandTrack, t: int) -> tuple[np.ndarray, np.ndarray]:
    """((V, 3) vertices, (F, 3) faces) of frame ``t`` (see ``hand_meshes``)."""
    return hand_meshes(track, [t])[0]


def _centre(region: np.ndarray, depth: np.ndarray, K: CameraIntrinsics, x0: int = 0, y0: int = 0) -> np.ndarray | None:
    """Mean (3,) of the unprojected region pixels with valid depth (region offset by x0, y0), or None."""
    z = depth[y0:y0 + region.shape[0], x0:x0 + region.shape[1]]
    vs, us = np.nonzero(region & np.isfinite(z) & (z > 0))
    if len(us) == 0:
        return None
    return unproject(np.stack([us + x0, vs + y0], axis=1).astype(np.float64), z[vs, us], K).mean(axis=0)


TIP_DEPTH_WINDOW_PX = 1
"""Half side of the pixel window at the projected fingertip whose nearest depth bounds the tip's depth
(a 3 x 3 window: one stray edge pixel does not decide), pixels."""


def _seen_depth_at(depth: np.ndarray, uv: np.ndarray) -> float:
    """Nearest valid depth in the ``TIP_DEPTH_WINDOW_PX`` window around pixel ``uv``, metres (NaN: none)."""
    h, w = depth.shape
    u, v = int(np.rint(uv[0])), int(np.rint(uv[1]))
    r = TIP_DEPTH_WINDOW_PX
    z = depth[max(0, v - r):min(h, v + r + 1), max(0, u - r):min(w, u + r + 1)]
    z = z[np.isfinite(z) & (z > 0)]
    return float(z.min()) if z.size else float("nan")


def _tip_scale(tip: np.ndarray, mask: np.ndarray, depth: np.ndarray, K: CameraIntrinsics, radius: float,
               occlusion_margin_m: float = float("inf")) -> float | None:
    """s minimising |s tip - c|, c = centre of the object points within ``radius`` px of the projected tip.

    Whatever the camera sees at the tip's own pixel (the finger, or what hides it) is at or in front of
    the tip, so the nearest depth seen there bounds the tip's depth from below. Object points nearer
    the camera than that bound by more than ``occlusion_margin_m`` (metres) are a surface in front of
    the finger, not the one it touches, and are left out of c. A disc over a depth edge (a watering
    can's handle seen just behind the body's silhouette: body 7-10 cm nearer than the handle) would
    otherwise average the two surfaces into empty space between them. With no point left behind the
    bound (or no depth seen at the tip) every disc point counts, as in the plain rule.

    The default (inf) is the plain rule, which the dual anchors keep: their scales also choose the
    contact finger by the fingers' consensus, which the bound shifts by up to 2.5% on fingers near a
    block's edges (flipping ring / pinky in 2 of 12 floating-hand cases), and the anchors' residual
    error is what ``d_err`` ramps out. The grasp prior (``HandFlowResult.rest_contact``) uses it.
    """
    if tip[2] < MIN_Z_M:
        return None
    u, v = project(tip[None], K)[0]
    x0, x1 = max(0, int(np.floor(u - radius))), min(K.width - 1, int(np.ceil(u + radius)))
    y0, y1 = max(0, int(np.floor(v - radius))), min(K.height - 1, int(np.ceil(v + radius)))
    if x1 < x0 or y1 < y0:
        return None
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    region = ((xs - u) ** 2 + (ys - v) ** 2 <= radius ** 2) & mask[y0:y1 + 1, x0:x1 + 1]
    bound = _seen_depth_at(depth, np.array([u, v]))
    if np.isfinite(bound) and np.isfinite(occlusion_margin_m):
        behind = region & (depth[y0:y1 + 1, x0:x1 + 1] >= bound - occlusion_margin_m)
        region = behind if behind.any() else region
    c = _centre(region, depth, K, x0, y0)
    return None if c is None else float(tip @ c / (tip @ tip))


def _anchors(tips: np.ndarray, track: HandTrack, M: np.ndarray, D: np.ndarray, K: CameraIntrinsics,
             cfg: HandCalibrationConfig, mode: str, finger: str | None, t0: int, t1: int
             ) -> tuple[str, float, float, np.ndarray, np.ndarray]:
    """(contact finger, s_start, s_end, delta_t_start, d_err); CalibrationError names a failed anchor."""
    for t, name in ((t0, "anchor 1"), (t1, "anchor 2")):
        if not track.valid[t]:
            raise CalibrationError(f"{name}: no hand detected at frame {t}")
    r = cfg.fingertip_radius_px
    if mode == "grasp":
        cands = [(s, f) for f in ([finger] if finger else FINGERS)
                 if (s := _tip_scale(tips[t0, FINGERTIP_IDS[f]], M[t0], D[t0], K, r)) is not None]
        if not cands:
            raise CalibrationError(f"anchor 1: no fingertip over the object at frame {t0}")
        # The paper takes the largest scale (an occluded tip under-scales). A tip hovering
        # in front of the object also overlaps its mask and over-scales; one hand has one
        # scale, so fingers far above the fingers' median are not contacts (our addition).
        med = float(np.median([c[0] for c in cands]))
        cands = [c for c in cands if c[0] <= med * (1.0 + cfg.finger_consensus_tol)] or cands
        s0, finger = max(cands)
        p1 = tips[t1, FINGERTIP_IDS[finger]]
        s1 = _tip_scale(p1, M[t1], D[t1], K, r)
        if s1 is None:
            raise CalibrationError(f"anchor 2: the {finger} tip is not over the object at frame {t1}")
        return finger, s0, s1, np.zeros(3), (s1 - s0) * p1
    finger = finger or "index"
    found = []
    for t, name in ((t0, "anchor 1"), (t1, "anchor 2")):
        c = _centre(hand_mask(*hand_mesh(track, t), K) & M[t], D[t], K)
        if c is None:
            raise CalibrationError(f"{name}: the hand mask does not overlap the object at frame {t}")
        found.append((c, tips[t, FINGERTIP_IDS[finger]]))
    (c0, p0), (c1, p1) = found
    s0, s1 = float(np.linalg.norm(c0) / np.linalg.norm(p0)), float(np.linalg.norm(c1) / np.linalg.norm(p1))
    dts = c0 - s0 * p0  # the tip lands exactly on the contact centre
    return finger, s0, s1, dts, c1 - (s0 * p1 + dts)


def calibrate_hand_flow(track: HandTrack, masks: np.ndarray, depth: np.ndarray, K: CameraIntrinsics,
                        cfg: HandCalibrationConfig, *, mode: str = "grasp", contact_finger: str | None = None,
                        end_reference: str | None = None) -> HandFlowResult:
    """Dual-anchor calibration of a hand track against the object's metric depth.

    Args:
        track: T-frame hand estimate (camera frame, unknown scale).
        masks: (T, H, W) bool object masks; depth: (T, H, W) metric depth, metres (<= 0 or NaN: invalid).
        K: intrinsics (H, W must match); cfg: thresholds.
        mode: "grasp": the contact finger is the fingertip anchor of largest scale (only
            ``contact_finger`` when given); "non_prehensile": ``contact_finger`` (default "index").
        end_reference: how t_end is found, see ``interaction_interval``; None picks "final_new"
            for grasps (robust to the hand covering the object at release) and "final" for
            pokes (their small motions never leave the final footprint by epsilon).

    Returns:
        The result; ``valid=False`` with a reason when there is no interaction, an anchor
        finds no object under the hand, or the hand is too far out of frame in [t_start, t_end].

    Raises:
        CalibrationError: malformed input (shapes, unknown mode or finger).
    """
    T = len(track)
    M, D = np.asarray(masks).astype(bool), np.asarray(depth, dtype=np.float64)
    if M.shape != (T, K.height, K.width) or D.shape != M.shape:
        raise CalibrationError(f"masks {M.shape} and depth {D.shape} must both be ({T}, {K.height}, {K.width})")
    if mode not in MODES or (contact_finger is not None and contact_finger not in FINGERTIP_IDS):
        raise CalibrationError(f"mode={mode!r} / contact_finger={contact_finger!r} unknown; "
                               f"allowed: {list(MODES)} / {list(FINGERS)} or None")
    grasp = mode == "grasp"
    nan3, nanT = np.full(3, np.nan), np.full((T, 3), np.nan)
    reject: dict[str, Any] = dict(
        valid=False, mode=mode, contact_finger=contact_finger or "", t_start=-1, t_corr=-1, t_end=-1, s_start=np.nan,
        s_end=np.nan, delta_t_start=nan3, d_err=nan3, tips_raw=nanT, tips_scaled=nanT, tips_calibrated=nanT,
        Ts_cam_hand=np.full((T, 4, 4), np.nan), frame_indices=np.zeros(0, dtype=np.int64), out_of_frame=np.full(T, np.nan),
    )
    try:
        eps = cfg.epsilon_grasp
        if not grasp:  # the literal rule when the push moves the object that far, else its 1 - epsilon reading
            eps = cfg.epsilon_non_prehensile
            if M.any() and new_area_ratios(M, 0).max() < eps:
                eps = 1.0 - cfg.epsilon_non_prehensile
        t0, t1 = interaction_interval(M, eps,
                                      end_reference=end_reference or ("final_new" if mode == "grasp" else "final"))
    except CalibrationError as e:
        return HandFlowResult(rejection_reason=str(e), **reject)
    checked = [t for t in range(t0, t1 + 1) if track.valid[t]]
    oof = np.full(T, np.nan)
    oof[checked] = out_of_frame_fractions(hand_meshes(track, checked), K)
    reasons = []
    if checked and np.nanmax(oof) > cfg.max_out_of_frame:
        w = int(np.nanargmax(oof))
        reasons.append(f"hand out of frame: {oof[w]:.1%} of the hand mask is outside the image at frame {w} "
                       f"(limit {cfg.max_out_of_frame:.0%}; {int(np.sum(oof > cfg.max_out_of_frame))} frame(s) over)")
    tips = np.where(track.valid[:, None, None], track.joints, np.nan)
    reject.update(t_start=t0, t_end=t1, out_of_frame=oof)
    if contact_finger or not grasp:
        reject.update(contact_finger=contact_finger or "index", tips_raw=tips[:, FINGERTIP_IDS[contact_finger or "index"]])
    try:
        finger, s0, s1, dts, d_err = _anchors(tips, track, M, D, K, cfg, mode, contact_finger, t0, t1)
        R = np.full((T, 3, 3), np.nan)
        R[track.valid] = palm_frames(track.joints[track.valid])
    except CalibrationError as e:
        return HandFlowResult(rejection_reason="; ".join([*reasons, str(e)]), **reject)
    raw = tips[:, FINGERTIP_IDS[finger]]
    dist = np.linalg.norm(s0 * (raw[t0:t1 + 1] - raw[t1]), axis=1)
    t_corr = t0 + int(np.flatnonzero(dist <= (cfg.delta_grasp_m if grasp else cfg.delta_non_prehensile_m))[0])
    ts = np.arange(T)
    alpha = np.clip((ts - t_corr) / (t1 - t_corr), 0.0, 1.0) if t1 > t_corr else (ts >= t1).astype(np.float64)
    calibrated = s0 * raw + dts + alpha[:, None] * d_err
    t_rest, s_rest = -1, float("nan")
    if grasp:
        rest = rest_frame(M, track.valid, t0)
        if rest is not None:
            t_rest = rest
            s = _tip_scale(raw[rest], M[rest], D[rest], K, cfg.fingertip_radius_px, cfg.occlusion_margin_m)
            s_rest = float("nan") if s is None else s
    return HandFlowResult(
        t_rest=t_rest, s_rest=s_rest,
        valid=not reasons, rejection_reason="; ".join(reasons) or None, mode=mode, contact_finger=finger,
        t_start=t0, t_corr=t_corr, t_end=t1, s_start=s0, s_end=s1, delta_t_start=dts, d_err=d_err,
        tips_raw=raw, tips_scaled=s0 * raw, tips_calibrated=calibrated, Ts_cam_hand=poses_from_rotations(R, calibrated),
        frame_indices=np.asarray(checked, dtype=np.int64), out_of_frame=oof,
    )


def scaled_vertices(result: HandFlowResult, track: HandTrack, t: int, layer: str) -> np.ndarray:
    """(V, 3) hand mesh vertices of frame ``t`` for a console layer, camera frame.

    Args:
        layer: "raw" / "red" (the estimate), "scaled" / "green" (s_start * estimate) or
            "calibrated" / "cyan" (s_start * estimate + delta_t_start + alpha(t) * d_err).
            Faces are ``hand_mesh(track, t)[1]``.

    Raises:
        CalibrationError: unknown layer, frame out of range or without a hand, or a
            scaled layer asked of a result that has no calibration.
    """
    if layer not in LAYERS:
        raise CalibrationError(f"layer={layer!r} is unknown; allowed: {list(LAYERS)}")
    if not 0 <= t < len(track) or not track.valid[t]:
        raise CalibrationError(f"frame {t} has no detected hand (track of {len(track)} frames)")
    V = hand_mesh(track, t)[0]
    kind = LAYERS[layer]
    if kind == "raw":
        return V.copy()
    if not np.isfinite(result.s_start):
        raise CalibrationError(f"layer {layer!r} needs a calibration; this result has none ({result.rejection_reason})")
    if kind == "scaled":
        return result.s_start * V
    return result.s_start * V + result.delta_t_start + result.drift_weight(t) * result.d_err
