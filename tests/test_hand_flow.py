"""Hand-flow dual-anchor calibration against synthetic ground truth (camera frame, metres).

The scenes are built without a renderer: a 5 cm cube is ray-cast per pixel (mask and
metric depth), a procedural right hand (``sim.hand``) touches it with its index tip, and
the "HaMeR-like" estimate is the true skeleton scaled about the camera origin by a
wrong factor that drifts linearly over the video, plus 1 mm joint noise.
"""

from __future__ import annotations

import functools
import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from novaplan_core.config import HandCalibrationConfig
from novaplan_core.errors import CalibrationError, ConfigError
from novaplan_core.geometry.palm_frame import hand_mask, out_of_frame_fractions, palm_frame, palm_frames
from novaplan_core.perception import hand_flow as hf
from novaplan_core.perception.pointcloud import project
from novaplan_core.sim.hand import FINGERTIP_IDS, HandState, capsule_mesh, hand_joints_local
from novaplan_core.sim.scene import default_intrinsics

K = default_intrinsics()
CFG = HandCalibrationConfig()
EDGE = 0.05
T = 41
INDEX = FINGERTIP_IDS["index"]


# ----------------------------------------------------------------------------- scene builders


def render_cube(C: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) mask and metric depth of a cube (centre C, rotation R, camera frame) by slab ray casting."""
    a = EDGE / 2
    corners = np.array([[x, y, z] for x in (-a, a) for y in (-a, a) for z in (-a, a)]) @ R.T + C
    uv = project(corners, K)
    x0, y0 = np.maximum(np.floor(uv.min(axis=0)) - 2, 0).astype(int)
    x1, y1 = np.minimum(np.ceil(uv.max(axis=0)) + 2, [K.width - 1, K.height - 1]).astype(int)
    mask, depth = np.zeros((K.height, K.width), bool), np.zeros((K.height, K.width))
    ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    d = np.stack([(xs - K.cx) / K.fx, (ys - K.cy) / K.fy, np.ones(xs.shape)], axis=-1) @ R  # box frame
    o = -C @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-a - o) / d, (a - o) / d
    near, far = np.nanmax(np.minimum(t1, t2), axis=-1), np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (far >= near) & (near > 0)
    mask[y0:y1 + 1, x0:x1 + 1] = hit
    depth[y0:y1 + 1, x0:x1 + 1] = np.where(hit, near, 0.0)  # ray z component is 1: t is the depth
    return mask, depth


def pointing_hand() -> np.ndarray:
    """(21, 3) hand-frame joints, metres: a fist (grip 1) with the index finger extended."""
    J = hand_joints_local(1.0, 0.9)
    J[5:9] = hand_joints_local(0.1, 0.9)[5:9]
    return J


def place_hand(J: np.ndarray, tip: np.ndarray, finger_dir, palm_dir) -> np.ndarray:
    """Hand-frame joints J moved so the index tip is at ``tip`` with its last phalanx along ``finger_dir``."""
    x = np.asarray(finger_dir, float) / np.linalg.norm(finger_dir)
    z = np.asarray(palm_dir, float) - np.dot(palm_dir, x) * x
    z /= np.linalg.norm(z)
    dl = (J[8] - J[7]) / np.linalg.norm(J[8] - J[7])
    zl = np.array([0.0, 0.0, 1.0]) - dl[2] * dl
    zl /= np.linalg.norm(zl)
    R = np.stack([x, np.cross(z, x), z], 1) @ np.stack([dl, np.cross(zl, dl), zl], 1).T
    return (J - J[8]) @ R.T + tip


def estimate(true: np.ndarray, k0: float, drift: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """HaMeR-like estimate: (true + 1 mm noise) * k(t) about the camera origin; returns (est, k)."""
    k = k0 * (1.0 + drift * np.arange(len(true)) / (len(true) - 1))
    rng = np.random.default_rng(seed)
    return (true + rng.normal(0.0, 0.001, true.shape)) * k[:, None, None], k


@functools.cache
def grasp_base(yaw_deg: float = 0.0) -> dict:
    """Cube at rest until frame 10, lifted 6 cm at 11, carried 12 cm right, set down at 30.

    The index tip touches the front face 19 mm right of its centre from frame 10 to 30;
    the object masks exclude the hand's silhouette (occlusion), depth has 1 mm noise.
    """
    Rc = Rotation.from_rotvec([0.0, np.radians(yaw_deg), 0.0]).as_matrix()
    C0, C1, lift = np.array([-0.06, 0.03, 0.50]), np.array([0.06, 0.03, 0.50]), np.array([0.0, -0.06, 0.0])
    Cs = np.array([C0 if t <= 10 else C0 + lift + (C1 - C0) * (t - 11) / 18 if t < 30 else C1 for t in range(T)])
    away = np.array([0.12, -0.06, -0.04])
    true = np.stack([place_hand(pointing_hand(), Cs[t] + Rc @ [0.019, 0.0, -EDGE / 2], [-1, 0, 0.5], [0, 1, 0])
                     + away * max(10 - t, t - 30, 0) / 10 for t in range(T)])
    rng = np.random.default_rng(7)
    masks, depth = np.zeros((T, K.height, K.width), bool), np.zeros((T, K.height, K.width))
    for t in range(T):
        masks[t], depth[t] = render_cube(Cs[t], Rc)
        if t > 0:
            masks[t] &= ~hand_mask(*capsule_mesh(true[t], 0.9), K)
    depth += rng.normal(0.0, 0.001, depth.shape) * (depth > 0)
    return {"true": true, "masks": masks, "depth": depth}


@functools.cache
def push_base() -> dict:
    """Index tip pokes the cube's visible left face and pushes it 14 cm right over frames 8-32."""
    C0 = np.array([0.05, 0.03, 0.45])
    Cs = C0 + np.clip((np.arange(T) - 8) / 24, 0, 1)[:, None] * np.array([0.14, 0.0, 0.0])
    away = np.array([-0.08, -0.04, -0.03])
    true = np.stack([place_hand(pointing_hand(), Cs[t] + [-EDGE / 2, 0.0, 0.0], [1, 0, 0.3], [0, 1, 0])
                     + away * max(8 - t, t - 32, 0) / 8 for t in range(T)])
    rng = np.random.default_rng(8)
    masks, depth = np.zeros((T, K.height, K.width), bool), np.zeros((T, K.height, K.width))
    for t in range(T):
        masks[t], depth[t] = render_cube(Cs[t], np.eye(3))  # amodal: the hand does not cut the mask
    depth += rng.normal(0.0, 0.001, depth.shape) * (depth > 0)
    return {"true": true, "masks": masks, "depth": depth}


def track_of(est: np.ndarray, vertices=None, faces=None) -> hf.HandTrack:
    return hf.HandTrack(joints=est, valid=np.ones(len(est), bool), vertices=vertices, faces=faces)


# ----------------------------------------------------------------------------- grasp mode


@pytest.mark.parametrize("k0, drift, yaw", [(0.6, 0.15, 0.0), (0.6, -0.15, 0.0), (1.6, 0.15, 0.0),
                                            (1.6, -0.15, 0.0), (1.0, 0.1, -10.0)])
def test_grasp_anchors_recover_the_contact(k0, drift, yaw):
    base = grasp_base(yaw)
    est, k = estimate(base["true"], k0, drift, seed=1)
    res = hf.calibrate_hand_flow(track_of(est), base["masks"], base["depth"], K, CFG)
    assert res.valid, res.rejection_reason
    assert res.contact_finger == "index" and res.mode == "grasp"
    assert abs(res.t_start - 10) <= 1 and abs(res.t_end - 30) <= 1  # truth: contact from 10 to 30
    truth = base["true"][:, INDEX]
    err = np.linalg.norm(res.tips_calibrated - truth, axis=1)
    assert err[res.t_start] < 0.005 and err[res.t_end] < 0.005, (err[res.t_start], err[res.t_end])
    assert res.s_start == pytest.approx(1.0 / k[res.t_start], rel=0.02)
    assert res.s_end == pytest.approx(1.0 / k[res.t_end], rel=0.02)
    np.testing.assert_allclose(res.delta_t_start, 0.0)
    assert np.linalg.norm(res.tips_raw - truth, axis=1)[res.t_start] > 0.01  # the estimate itself is far off
    # t_corr: first frame of the interval whose scaled tip is within delta of its release position
    d = np.linalg.norm(res.s_start * (res.tips_raw[res.t_start:res.t_end + 1] - res.tips_raw[res.t_end]), axis=1)
    assert res.t_corr == res.t_start + int(np.flatnonzero(d <= CFG.delta_grasp_m)[0])


def test_calibrated_tips_follow_the_formula_and_poses_are_rigid():
    base = grasp_base()
    est, _ = estimate(base["true"], 1.3, 0.15, seed=2)
    res = hf.calibrate_hand_flow(track_of(est), base["masks"], base["depth"], K, CFG)
    ts = np.arange(T)
    alpha = np.array([res.drift_weight(t) for t in ts])
    assert np.all(alpha[ts < res.t_corr] == 0.0) and np.all(alpha[ts >= res.t_end] == 1.0)
    mid = (ts >= res.t_corr) & (ts <= res.t_end)
    np.testing.assert_allclose(alpha[mid], (ts[mid] - res.t_corr) / (res.t_end - res.t_corr))
    np.testing.assert_allclose(res.tips_scaled, res.s_start * res.tips_raw)
    np.testing.assert_allclose(res.tips_calibrated, res.s_start * res.tips_raw + res.delta_t_start
                               + alpha[:, None] * res.d_err)
    np.testing.assert_allclose(res.d_err, (res.s_end - res.s_start) * res.tips_raw[res.t_end])
    R = res.Ts_cam_hand[:, :3, :3]
    np.testing.assert_allclose(R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    np.testing.assert_allclose(res.Ts_cam_hand[:, :3, 3], res.tips_calibrated)
    # the palm rotation of the noisy estimate stays close to the true hand's (scaling keeps directions)
    true_R = palm_frames(base["true"])
    ang = Rotation.from_matrix(np.einsum("tji,tjk->tik", true_R, R)).magnitude()
    assert np.degrees(ang).max() < 6.0  # 1 mm joint noise on a ~9 cm palm
    fi = res.frame_indices
    assert fi[0] == res.t_start and fi[-1] == res.t_end and np.all(np.diff(fi) > 0)
    rec = res.record()
    json.dumps(rec)
    assert rec["valid"] and rec["has_trajectory"] and rec["trajectory_shape"] == [len(fi), 4, 4]
    assert rec["has_flow_image"] is False and rec["flow_image_shape"] is None and rec["rejection_reason"] is None
    meta = rec["metadata"]
    assert set(meta) == {"mode", "contact_finger", "t_start", "t_corr", "t_end", "s_start", "s_end", "d_err"}
    assert meta["t_corr"] == res.t_corr and len(meta["d_err"]) == 3


def test_interaction_interval_rules():
    masks = grasp_base()["masks"]
    assert hf.interaction_interval(masks, CFG.epsilon_grasp) == (11, 29)
    # the literal rule (last frame off the initial footprint) ends with the video: the cube stays put
    assert hf.interaction_interval(masks, CFG.epsilon_grasp, end_reference="initial") == (11, T - 1)
    static = np.repeat(masks[:1], T, axis=0)
    with pytest.raises(CalibrationError, match="no interaction"):
        hf.interaction_interval(static, CFG.epsilon_grasp)
    res = hf.calibrate_hand_flow(track_of(grasp_base()["true"]), static, grasp_base()["depth"], K, CFG)
    assert not res.valid and "no interaction" in res.rejection_reason
    assert res.record()["has_trajectory"] is False and res.record()["trajectory_shape"] is None


def test_anchor_rejections_name_the_anchor():
    base = grasp_base()
    est, _ = estimate(base["true"], 1.0, 0.0, seed=3)
    off = est.copy()
    off[11] += np.array([0.0, -0.15, 0.0])  # hand far above the cube at t_start
    res = hf.calibrate_hand_flow(track_of(off), base["masks"], base["depth"], K, CFG)
    assert not res.valid and "anchor 1: no fingertip over the object" in res.rejection_reason
    off = est.copy()
    off[29] += np.array([0.0, -0.15, 0.0])  # ... and at t_end
    res = hf.calibrate_hand_flow(track_of(off), base["masks"], base["depth"], K, CFG)
    assert not res.valid and "anchor 2: the index tip is not over the object at frame 29" in res.rejection_reason
    valid = np.ones(T, bool)
    valid[11] = False
    res = hf.calibrate_hand_flow(hf.HandTrack(est, valid), base["masks"], base["depth"], K, CFG)
    assert not res.valid and "no hand detected at frame 11" in res.rejection_reason


def test_malformed_input_raises():
    base = grasp_base()
    est, _ = estimate(base["true"], 1.0, 0.0, seed=3)
    with pytest.raises(CalibrationError, match=r"\(41, 480, 640\)"):
        hf.calibrate_hand_flow(track_of(est), base["masks"][:, :100], base["depth"], K, CFG)
    with pytest.raises(CalibrationError, match="mode='poke'"):
        hf.calibrate_hand_flow(track_of(est), base["masks"], base["depth"], K, CFG, mode="poke")
    with pytest.raises(CalibrationError, match=r"\(T, 21, 3\)"):
        hf.HandTrack(est[:, :20], np.ones(T, bool))
    with pytest.raises(CalibrationError, match="vertices"):
        hf.HandTrack(est, np.ones(T, bool), vertices=[np.zeros((5, 3))] * T, faces=np.array([[0, 1, 9]]))


# ----------------------------------------------------------------------------- non-prehensile mode


@pytest.mark.parametrize("k0, drift", [(0.6, -0.15), (1.6, 0.15), (1.0, 0.05)])
def test_non_prehensile_recovers_the_contact(k0, drift):
    base = push_base()
    est, _ = estimate(base["true"], k0, drift, seed=4)
    res = hf.calibrate_hand_flow(track_of(est), base["masks"], base["depth"], K, CFG,
                                 mode="non_prehensile", contact_finger="index")
    assert res.valid, res.rejection_reason
    assert res.mode == "non_prehensile" and res.contact_finger == "index"
    assert res.t_start < res.t_end and 8 < res.t_start and res.t_end < 32
    err = np.linalg.norm(res.tips_calibrated - base["true"][:, INDEX], axis=1)
    assert err[res.t_start] < 0.005 and err[res.t_end] < 0.005, (err[res.t_start], err[res.t_end])
    p0 = res.tips_raw[res.t_start]
    np.testing.assert_allclose(res.delta_t_start, res.tips_calibrated[res.t_start] - res.s_start * p0)
    d = np.linalg.norm(res.s_start * (res.tips_raw[res.t_start:res.t_end + 1] - res.tips_raw[res.t_end]), axis=1)
    assert res.t_corr == res.t_start + int(np.flatnonzero(d <= CFG.delta_non_prehensile_m)[0])


# ----------------------------------------------------------------------------- palm frame


@settings(max_examples=60, deadline=None)
@given(grip=st.floats(0.0, 1.2), scale=st.floats(0.5, 2.0), est_scale=st.floats(0.3, 3.0),
       rotvec=st.tuples(*[st.floats(-3.0, 3.0)] * 3), shift=st.tuples(*[st.floats(-0.5, 0.5)] * 3))
def test_palm_frame_is_a_right_handed_rotation(grip, scale, est_scale, rotvec, shift):
    Rw = Rotation.from_rotvec(rotvec).as_matrix()
    T_world_hand = np.eye(4)
    T_world_hand[:3, :3], T_world_hand[:3, 3] = Rw, np.array(shift) + [0.0, 0.0, 1.0]
    J = HandState(T_world_hand, grip, scale).joints_world()
    R = palm_frame(J)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(palm_frame(est_scale * J), R, atol=1e-9)  # scale about the camera origin
    # matches the procedural hand's own frame up to the middle MCP's 3.7 deg offset about z
    yaw = np.arctan2(0.006, 0.092)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(R, Rw @ Rz, atol=1e-6)
    Rm = palm_frame(J, chirality="mano_right")
    np.testing.assert_allclose(Rm[:, 0], R[:, 0], atol=1e-9)
    np.testing.assert_allclose(Rm[:, 2], -R[:, 2], atol=1e-9)
    assert np.linalg.det(Rm) == pytest.approx(1.0, abs=1e-9)


def test_palm_frame_rejects_degenerate_and_misshaped_hands():
    J = hand_joints_local(0.5)
    J[[5, 9, 13, 17]] = J[0] + np.outer([1.0, 2.0, 3.0, 4.0], [0.02, 0.0, 0.0])  # knuckles on one line
    with pytest.raises(CalibrationError, match="collinear"):
        palm_frame(J)
    with pytest.raises(CalibrationError, match=r"\(21, 3\)"):
        palm_frame(np.zeros((20, 3)))
    with pytest.raises(CalibrationError, match="chirality"):
        palm_frames(hand_joints_local(0.5)[None], chirality="left")


# ----------------------------------------------------------------------------- out of frame


def _cv2_fraction(V: np.ndarray, F: np.ndarray) -> float:
    """Reference: per-triangle cv2.fillConvexPoly on a canvas padded by one image size per side."""
    uv = project(V, K) + [K.width, K.height]
    canvas = np.zeros((3 * K.height, 3 * K.width), np.uint8)
    for f in F:
        cv2.fillConvexPoly(canvas, np.round(uv[f] * 256).astype(np.int32), 1, lineType=cv2.LINE_8, shift=8)
    inside = canvas[K.height:2 * K.height, K.width:2 * K.width].sum()
    return 1.0 - inside / canvas.sum()


def _shift_for_fraction(V: np.ndarray, F: np.ndarray, target: float) -> float:
    """x shift (metres, camera frame) that puts ``target`` of the projected hand right of the image."""
    lo, hi = 0.0, 0.6
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if out_of_frame_fractions([(V + [mid, 0, 0], F)], K)[0] < target else (lo, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("fraction, rejected", [(0.35, True), (0.25, False)])
def test_out_of_frame_rejection(fraction, rejected):
    base = grasp_base()
    est, _ = estimate(base["true"], 1.2, 0.1, seed=5)
    meshes = [capsule_mesh(j, np.linalg.norm(j[9] - j[0]) / np.linalg.norm(hand_joints_local(0)[9])) for j in est]
    faces = meshes[0][1]
    verts = [v for v, _ in meshes]
    dx = _shift_for_fraction(verts[20], faces, fraction)
    verts[20] = verts[20] + [dx, 0.0, 0.0]
    measured = out_of_frame_fractions([(verts[20], faces)], K)[0]
    assert measured == pytest.approx(fraction, abs=0.002)
    assert _cv2_fraction(verts[20], faces) == pytest.approx(measured, abs=0.01)  # independent rasteriser
    res = hf.calibrate_hand_flow(track_of(est, verts, faces), base["masks"], base["depth"], K, CFG)
    assert res.out_of_frame[20] == pytest.approx(measured)
    assert np.nanmax(np.delete(res.out_of_frame, 20)) < 0.05
    assert res.valid is (not rejected)
    if rejected:
        assert "at frame 20" in res.rejection_reason and f"{measured:.1%}" in res.rejection_reason
        assert np.isfinite(res.s_start)  # the calibration is still reported, for the console
        assert res.record()["has_trajectory"] is False


def test_hand_mask_matches_opencv_and_is_fast():
    J = hand_joints_local(0.5) + [0.0, 0.0, 0.5]
    V, F = capsule_mesh(J)
    ours = hand_mask(V, F, K)
    ref = np.zeros((K.height, K.width), np.uint8)
    for f in F:
        cv2.fillConvexPoly(ref, np.round(project(V, K)[f] * 256).astype(np.int32), 1, lineType=cv2.LINE_8, shift=8)
    ref = ref.astype(bool)
    assert (ours & ~ref).sum() == 0 and (ours & ref).sum() / (ours | ref).sum() > 0.95
    flipped = F.copy()
    flipped[::2] = flipped[::2, ::-1]  # inconsistent winding: no culling, same union
    np.testing.assert_array_equal(hand_mask(V, flipped, K), ours)
    meshes = [(V + [0.01 * i, 0.0, 0.0], F) for i in range(41)]  # 816 vertices, 1536 faces
    fractions = out_of_frame_fractions(meshes, K)
    assert len(fractions) == 41 and all(0.0 <= f <= 1.0 for f in fractions)
    # Sliding right 1 cm a frame, the hand leaves the image: the fraction outside never falls.
    assert all(b >= a - 1e-9 for a, b in zip(fractions, fractions[1:], strict=False)) and fractions[-1] > fractions[0]
    assert out_of_frame_fractions([(V - [0.0, 0.0, 0.6], F)], K)[0] == 1.0  # behind the camera


# ----------------------------------------------------------------------------- console layers


def test_scaled_vertices_layers():
    base = grasp_base()
    est, _ = estimate(base["true"], 0.7, -0.1, seed=6)
    track = track_of(est)
    res = hf.calibrate_hand_flow(track, base["masks"], base["depth"], K, CFG)
    for t in (res.t_start, (res.t_corr + res.t_end) // 2, res.t_end):
        raw = hf.scaled_vertices(res, track, t, "red")
        np.testing.assert_allclose(raw, hf.hand_mesh(track, t)[0])
        np.testing.assert_allclose(hf.scaled_vertices(res, track, t, "scaled"), res.s_start * raw)
        shift = hf.scaled_vertices(res, track, t, "cyan") - res.s_start * raw
        np.testing.assert_allclose(shift, np.broadcast_to(res.tips_calibrated[t] - res.tips_scaled[t], shift.shape))
    with pytest.raises(CalibrationError, match="layer"):
        hf.scaled_vertices(res, track, 5, "blue")
    rejected = hf.calibrate_hand_flow(track, np.repeat(base["masks"][:1], T, 0), base["depth"], K, CFG)
    with pytest.raises(CalibrationError, match="needs a calibration"):
        hf.scaled_vertices(rejected, track, 5, "green")


def test_tip_snap_skips_a_surface_in_front_of_the_finger():
    """A fingertip disc over a depth edge: a can's body 8 cm in front (left), the handle it holds
    behind (right), the finger itself seen at the tip's pixel. The plain disc mean lands between
    the two surfaces; with the visibility bound the snap is on the handle, within 2 mm."""
    u0, v0, r = int(K.cx), int(K.cy), CFG.fingertip_radius_px
    z_body, z_handle, z_finger = 0.70, 0.78, 0.772
    mask = np.zeros((K.height, K.width), bool)
    depth = np.full((K.height, K.width), 1.2)  # the table behind
    ys, xs = np.mgrid[0:K.height, 0:K.width]
    disc = (xs - u0) ** 2 + (ys - v0) ** 2 <= (r + 3) ** 2
    body, handle = disc & (xs < u0 - 2), disc & (xs > u0 + 2)
    mask[body | handle] = True
    depth[body], depth[handle] = z_body, z_handle
    depth[disc & ~mask] = z_finger  # the finger's strip, not the object
    tip_true = np.array([(u0 - K.cx) / K.fx, (v0 - K.cy) / K.fy, 1.0]) * 0.785  # on the handle's near side
    raw = 1.3 * tip_true  # the estimate: right ray, wrong depth
    plain = hf._tip_scale(raw, mask, depth, K, r)
    snapped = hf._tip_scale(raw, mask, depth, K, r, CFG.occlusion_margin_m)
    assert plain is not None and snapped is not None
    assert (plain * raw)[2] == pytest.approx(0.5 * (z_body + z_handle), abs=0.005)  # empty space: 4 cm off both
    assert (snapped * raw)[2] == pytest.approx(z_handle, abs=0.002)
    # nothing in front of the finger: the bound changes nothing
    flat = np.where(mask, z_handle, depth)
    assert hf._tip_scale(raw, mask, flat, K, r, CFG.occlusion_margin_m) == pytest.approx(hf._tip_scale(raw, mask, flat, K, r))
    with pytest.raises(ConfigError, match="occlusion_margin_m"):
        HandCalibrationConfig(occlusion_margin_m=-0.01)
