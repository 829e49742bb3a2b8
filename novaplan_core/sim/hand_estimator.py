"""Simulated hand-pose estimator: a HaMeR-like pipeline at an unknown, drifting hand size.

A HaMeR-like network sees a hand crop and returns a hand-centric 3D shape (21
joints and a mesh) with a weak-perspective camera for the crop; a fixed focal
length turns that camera into a full-image translation, and a PnP under the real
intrinsics refines the pose. The 2D evidence is good; the 3D size is not: a small
hand near the camera looks like a large one far away, so the hand lands at the wrong
depth along its viewing rays, by an unknown factor that drifts over a video
("projective drift"). That is what ``perception.hand_flow`` calibrates away.

This module runs that pipeline on the hand the simulated video model rendered. It
reads the rendered hand's true joints from the rollout's sidecar (the simulator's
stand-in for a network looking at those pixels; the planning pipeline itself never
reads the sidecar). Per frame:

1. 2D keypoints: the true joints projected under the real intrinsics, plus pixel
   noise. Keypoints outside the image are not detected; with fewer than
   ``min_keypoints`` left, the hand is not detected.
2. Hand-centric shape: the true wrist-relative joints, in camera-aligned axes (HaMeR's
   global orientation is relative to the camera), with per-finger articulation,
   global orientation and joint noise, at the estimator's own size
   k(t) = k0 (1 + drift t / (T - 1)), k0 and drift unknown per video. Its mesh is
   ``sim.hand.capsule_mesh`` of those joints.
3. Weak-perspective camera (s, tx, ty) of the keypoints' crop, by linear least squares
   against that shape.
4. HaMeR's crop-to-full-image convention turns it into a translation: for a pinhole
   of focal length f, t_z = 2 f / (s b) (b the crop side), and t_x, t_y add the crop
   centre's offset from the principal point. HaMeR itself uses its fixed focal length
   (5000 px for its 256 px crop, which its demo scales to F = 5000 / 256 max(W, H)
   full-image pixels); that translation is reported (``translation_hamer``), but it puts
   the hand ~F / f too far for the real lens (here ~32x), and Levenberg-Marquardt does not
   recover from there (measured: 15 px median reprojection error, depths off by 1.2-5x).
   So the PnP starts from the same convention under the real focal length.
5. ``cv2.solvePnP`` (iterative, initialised from that translation and the shape's
   camera-aligned orientation) under the real intrinsics gives the pose of the shape:
   camera-frame joints and vertices.

The shape is k(t) times the true size, so the PnP puts it k(t) times as far along the
same rays: estimate ~ k(t) * truth about the camera origin, with the projection right.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin

from novaplan_core.backends.protocols import HandFrame
from novaplan_core.errors import ConfigError
from novaplan_core.perception.hand_flow import HandTrack
from novaplan_core.perception.pointcloud import project
from novaplan_core.sim.hand import capsule_mesh, hand_joints_local
from novaplan_core.sim.scene import CAMERA_FY, IMAGE_HEIGHT, CameraIntrinsics
from novaplan_core.types import Rollout

HAMER_FOCAL_PX = 5000.0
"""HaMeR's fixed focal length for its network crop, pixels (its config's EXTRA.FOCAL_LENGTH)."""
HAMER_CROP_PX = 256
"""Side of HaMeR's square network crop, pixels (MODEL.IMAGE_SIZE); F = HAMER_FOCAL_PX / HAMER_CROP_PX * max(W, H)."""
BBOX_RESCALE = 2.0
"""The square crop is this many times the keypoints' bounding-box side (HaMeR's demo rescale factor)."""
MAX_PNP_RMS_PX = 8.0
"""A PnP whose RMS reprojection error over the keypoints exceeds this did not converge: no detection, pixels."""
MIN_DEPTH_M = 0.05
"""Joints closer to the camera than this (or behind it) are not seen, metres."""
_FINGER_BASES = (1, 5, 9, 13, 17)
"""First joint of each finger chain (thumb CMC, then the MCPs); each chain is 4 joints."""
_FACES = capsule_mesh(hand_joints_local(0.0))[1]
"""(F, 3) faces of the capsule mesh; the same for every non-degenerate skeleton."""


@dataclass(frozen=True)
class HandEstimatorNoise:
    """Error model of the simulated estimator (the defaults are its documented behaviour)."""

    size_range: tuple[float, float] = (0.6, 1.6)
    """k0: the estimator's hand size over the true one, drawn uniformly from this range per video."""
    drift_range: tuple[float, float] = (-0.12, 0.12)
    """The size changes linearly over the video by a fraction drawn uniformly from this range."""
    keypoint_noise_px: float = 1.0
    """Standard deviation of each 2D keypoint coordinate, pixels at the video's resolution."""
    joint_noise_m: float = 0.0015
    """Standard deviation of each 3D shape-joint coordinate, metres at the true size."""
    articulation_noise_deg: float = 2.0
    """Standard deviation of each component of a per-finger rotation about its base joint, degrees."""
    orientation_noise_deg: float = 3.0
    """Standard deviation of each component of the shape's global rotation error, degrees."""
    min_keypoints: int = 6
    """A hand with fewer keypoints inside the image is not detected (PnP needs a well-posed fit)."""

    def __post_init__(self) -> None:
        lo, hi = self.size_range
        if not 0.0 < lo <= hi:
            raise ConfigError(f"size_range={self.size_range} must satisfy 0 < low <= high")
        if not -1.0 < self.drift_range[0] <= self.drift_range[1]:
            raise ConfigError(f"drift_range={self.drift_range} must satisfy -1 < low <= high")
        for name in ("keypoint_noise_px", "joint_noise_m", "articulation_noise_deg", "orientation_noise_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name}={value} must be finite and >= 0")
        if not 6 <= self.min_keypoints <= 21:
            raise ConfigError(f"min_keypoints={self.min_keypoints} must be in [6, 21]")


@dataclass(frozen=True)
class HandEstimate:
    """Per-frame hands of one video, camera frame (OpenCV axes), at the estimator's unknown size.

    Undetected frames hold NaN in the per-frame arrays (all but ``scale_truth``) and None in
    ``vertices``.
    """

    joints: np.ndarray
    """(T, 21, 3) OpenPose-order joints, camera frame, metres up to the unknown size."""
    vertices: list[np.ndarray | None]
    """Per frame (V, 3) mesh vertices in the same frame and size, or None."""
    faces: np.ndarray
    """(F, 3) int triangle indices into each frame's vertices."""
    valid: np.ndarray
    """(T,) bool: a hand was detected in that frame."""
    is_right: bool = True
    """Handedness (the simulated hand is a right hand)."""
    scale_truth: np.ndarray | None = None
    """(T,) k(t), the estimator's size over the true one (ground truth, for tests and benchmarks only)."""
    keypoints_2d: np.ndarray | None = None
    """(T, 21, 2) detected 2D keypoints, pixels; NaN for keypoints outside the image."""
    boxes: np.ndarray | None = None
    """(T, 3) square crop (centre u, centre v, side b), pixels."""
    weak_perspective: np.ndarray | None = None
    """(T, 3) HaMeR crop camera (s, tx, ty): crop coordinates 2 (uv - centre) / b = s (X + tx, Y + ty)."""
    translation_hamer: np.ndarray | None = None
    """(T, 3) HaMeR's own full-image translation (its fixed focal length, see ``hamer_focal_px``), metres."""
    rvec: np.ndarray | None = None
    """(T, 3) PnP rotation vector (OpenCV) of the hand-centric shape into the camera frame."""
    tvec: np.ndarray | None = None
    """(T, 3) PnP translation, metres at the estimator's size: camera-frame wrist position."""

    def track(self) -> HandTrack:
        """The estimate as the ``HandTrack`` the hand-flow calibration consumes (with the mesh)."""
        return HandTrack(joints=np.nan_to_num(self.joints), valid=self.valid, vertices=self.vertices, faces=self.faces)

    def hand_frames(self) -> list[HandFrame]:
        """The detected frames as the ``HandEstimator`` protocol's per-frame output."""
        return [HandFrame(frame_idx=int(t), joints=self.joints[t], vertices=self.vertices[t], faces=self.faces,
                          is_right=self.is_right) for t in np.flatnonzero(self.valid)]


def video_intrinsics(width: int, height: int) -> CameraIntrinsics:
    """Intrinsics of the simulated front camera rendered at (width, height).

    MuJoCo keeps the camera's vertical field of view and square pixels at any size, so
    f = CAMERA_FY * height / IMAGE_HEIGHT and the principal point is the image centre.

    Raises:
        ConfigError: a non-positive size.
    """
    if width <= 0 or height <= 0:
        raise ConfigError(f"image size {width}x{height} must be positive")
    f = CAMERA_FY * height / IMAGE_HEIGHT
    return CameraIntrinsics(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)


def fit_weak_perspective(keypoints: np.ndarray, shape: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """HaMeR-style crop and weak-perspective camera of 2D keypoints against a 3D shape.

    Args:
        keypoints: (N, 2) pixels; shape: (N, 3) the matching hand-centric points, metres.

    Returns:
        ((3,) crop (centre u, centre v, side b) in pixels, (3,) camera (s, tx, ty)) minimising
        sum |2 (uv - centre) / b - s (XY + t)|^2, linear in (s, s tx, s ty).

    Raises:
        ConfigError: mismatched or too few points, or a degenerate (s <= 0) fit.
    """
    uv, X = np.asarray(keypoints, dtype=np.float64), np.asarray(shape, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or X.shape != (len(uv), 3) or len(uv) < 3:
        raise ConfigError(f"need (N >= 3, 2) keypoints and (N, 3) shape points; got {uv.shape} and {X.shape}")
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    centre = 0.5 * (lo + hi)
    side = BBOX_RESCALE * max(float(np.max(hi - lo)), 1.0)
    xn = 2.0 * (uv - centre) / side  # (N, 2) crop coordinates in [-1, 1]
    A = np.zeros((2 * len(uv), 3))
    A[0::2, 0], A[0::2, 1] = X[:, 0], 1.0
    A[1::2, 0], A[1::2, 2] = X[:, 1], 1.0
    (s, a, b), *_ = np.linalg.lstsq(A, xn.reshape(-1), rcond=None)
    if not s > 0.0:
        raise ConfigError(f"weak-perspective fit is degenerate (s={s:.3g}); the keypoints do not match the shape")
    return np.array([*centre, side]), np.array([s, a / s, b / s])


def hamer_translation(box: np.ndarray, cam: np.ndarray, focal_px: float, principal: tuple[float, float]) -> np.ndarray:
    """(3,) camera translation of a crop camera under a pinhole of focal ``focal_px``, metres.

    HaMeR's convention: t_z = 2 f / (s b); t_x, t_y are the crop's (tx, ty) plus the crop
    centre's offset from the principal point, 2 (c - principal) / (s b). HaMeR's own call
    is ``focal_px = hamer_focal_px(W, H)``, ``principal = (W / 2, H / 2)``.
    """
    (cu, cv, b), (s, tx, ty) = box, cam
    bs = b * s
    return np.array([tx + 2.0 * (cu - principal[0]) / bs, ty + 2.0 * (cv - principal[1]) / bs, 2.0 * focal_px / bs])


def hamer_focal_px(width: int, height: int) -> float:
    """HaMeR's fixed focal length in full-image pixels: HAMER_FOCAL_PX / HAMER_CROP_PX * max(W, H)."""
    return HAMER_FOCAL_PX / HAMER_CROP_PX * max(width, height)


class SimHandEstimator:
    """Estimates the rendered hand of a simulated rollout, HaMeR-style (see the module docstring)."""

    name = "sim"

    def __init__(self, noise: HandEstimatorNoise | None = None):
        self.noise = noise or HandEstimatorNoise()

    def estimate(self, rollout: Rollout, T_world_cam: np.ndarray, seed: int = 0, *,
                 intrinsics: CameraIntrinsics | None = None) -> HandEstimate:
        """Hands of every frame of ``rollout``; seeded and deterministic.

        Args:
            rollout: a simulated rollout (its sidecar carries ``hand_joints_world`` and ``hand_scale``).
            T_world_cam: (4, 4) camera-to-world transform of the camera that rendered it.
            seed: draws the size factor, its drift and all noise.
            intrinsics: the camera's real intrinsics; default the simulated front camera
                at the rollout's resolution (``video_intrinsics``).

        Raises:
            ConfigError: the rollout has no simulated hand, or a malformed camera.
        """
        side = rollout.sidecar or {}
        hands = side.get("hand_joints_world")
        T = len(rollout.frames)
        if hands is None or len(hands) != T:
            raise ConfigError(f"this rollout carries no simulated hand for its {T} frames "
                              "(sidecar 'hand_joints_world' missing or of another length); "
                              "only rollouts of the simulated video model can be estimated")
        H, W = rollout.frames.shape[1:3]
        K = intrinsics or video_intrinsics(W, H)
        if (K.width, K.height) != (W, H):
            raise ConfigError(f"intrinsics are for {K.width}x{K.height} but the rollout is {W}x{H}")
        T_wc = np.asarray(T_world_cam, dtype=np.float64)
        if T_wc.shape != (4, 4) or not np.all(np.isfinite(T_wc)) or \
                not np.allclose(T_wc[:3, :3] @ T_wc[:3, :3].T, np.eye(3), atol=1e-6) or np.linalg.det(T_wc[:3, :3]) < 0:
            raise ConfigError(f"T_world_cam must be a finite (4, 4) rigid transform (rotation block in SO(3)); "
                              f"got shape {T_wc.shape}")
        n = self.noise
        rng = np.random.default_rng(seed)
        k0 = rng.uniform(*n.size_range)
        drift = rng.uniform(*n.drift_range)
        sizes = k0 * (1.0 + drift * np.arange(T) / max(1, T - 1))
        hand_scale = float(side.get("hand_scale", 1.0))
        R_cw, p_cw = T_wc[:3, :3].T, -T_wc[:3, :3].T @ T_wc[:3, 3]

        nan = np.nan
        joints = np.full((T, 21, 3), nan)
        keypoints = np.full((T, 21, 2), nan)
        boxes, cams = np.full((T, 3), nan), np.full((T, 3), nan)
        rvecs, tvecs, t_hamer = np.full((T, 3), nan), np.full((T, 3), nan), np.full((T, 3), nan)
        verts: list[np.ndarray | None] = [None] * T
        valid = np.zeros(T, dtype=bool)
        for t, jw in enumerate(hands):
            if jw is None:
                continue
            jw = np.asarray(jw, dtype=np.float64)
            if jw.shape != (21, 3) or not np.all(np.isfinite(jw)):
                raise ConfigError(f"sidecar hand_joints_world[{t}] must be finite (21, 3); got {jw.shape}")
            jc = jw @ R_cw.T + p_cw
            # Draw every frame's noise whether or not the hand is seen: frames stay independent.
            uv = project(jc, K) + rng.normal(0.0, n.keypoint_noise_px, (21, 2))
            shape_unit, mesh_unit = self._shape(jc - jc[0], hand_scale, rng)
            seen = (jc[:, 2] > MIN_DEPTH_M) & np.all((uv >= -0.5) & (uv <= [W - 0.5, H - 0.5]), axis=1)
            if int(seen.sum()) < n.min_keypoints or mesh_unit is None:
                continue
            shape, mesh = sizes[t] * shape_unit, sizes[t] * mesh_unit
            try:
                box, cam = fit_weak_perspective(uv[seen], shape[seen])
            except ConfigError:
                continue  # a degenerate crop: no detection, as a detector would drop it
            # the crop camera has one focal length; the mean of fx, fy (equal for square pixels)
            t_init = hamer_translation(box, cam, 0.5 * (K.fx + K.fy), (K.cx, K.cy))
            rvec, tvec = _solve_pnp(shape[seen], uv[seen], K, t_init)
            if rvec is None or tvec is None:
                continue
            t_hamer[t] = hamer_translation(box, cam, hamer_focal_px(W, H), (W / 2.0, H / 2.0))
            R = cv2.Rodrigues(rvec)[0]
            joints[t] = shape @ R.T + tvec
            verts[t] = mesh @ R.T + tvec
            keypoints[t, seen] = uv[seen]
            boxes[t], cams[t], rvecs[t], tvecs[t], valid[t] = box, cam, rvec, tvec, True
        return HandEstimate(joints=joints, vertices=verts, faces=_FACES.copy(), valid=valid, is_right=True,
                            scale_truth=sizes, keypoints_2d=keypoints, boxes=boxes, weak_perspective=cams,
                            translation_hamer=t_hamer, rvec=rvecs, tvec=tvecs)

    def _shape(self, rel: np.ndarray, hand_scale: float,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        """Noisy hand-centric (21, 3) joints and (V, 3) capsule-mesh vertices at the true size.

        ``rel``: true wrist-relative joints in camera-aligned axes, metres. The mesh is None
        for a degenerate skeleton (a zero-length bone changes the mesh's topology).
        """
        n = self.noise
        J = rel.copy()
        for base in _FINGER_BASES:  # articulation: each finger turns a little about its base joint
            R = pin.exp3(rng.normal(0.0, np.radians(n.articulation_noise_deg), 3))
            J[base + 1:base + 4] = (J[base + 1:base + 4] - J[base]) @ R.T + J[base]
        J = J @ pin.exp3(rng.normal(0.0, np.radians(n.orientation_noise_deg), 3)).T
        J = J + rng.normal(0.0, n.joint_noise_m, J.shape)
        V, F = capsule_mesh(J, hand_scale)
        return J, (V if F.shape == _FACES.shape else None)


def _solve_pnp(shape: np.ndarray, uv: np.ndarray, K: CameraIntrinsics,
               t_init: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Iterative (Levenberg-Marquardt) PnP from identity rotation and ``t_init``.

    Returns (rvec (3,), tvec (3,)), or (None, None) when it fails, lands behind the
    camera or leaves an RMS reprojection error above ``MAX_PNP_RMS_PX``.
    """
    rvec0 = np.zeros((3, 1))
    tvec0 = np.asarray(t_init, dtype=np.float64).reshape(3, 1)
    ok, rvec, tvec = cv2.solvePnP(shape, uv, K.K, None, rvec=rvec0, tvec=tvec0, useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))) or tvec[2, 0] <= MIN_DEPTH_M:
        return None, None
    rvec, tvec = rvec.reshape(3), tvec.reshape(3)
    pts = shape @ cv2.Rodrigues(rvec)[0].T + tvec
    if np.any(pts[:, 2] <= MIN_DEPTH_M) or np.sqrt(np.mean(np.sum((project(pts, K) - uv) ** 2, axis=1))) > MAX_PNP_RMS_PX:
        return None, None
    return rvec, tvec
