"""The simulated HaMeR-like hand estimator, and hand calibration of its "floating" hands.

Ground truth is the simulator's: the rendered hand's joints (rollout sidecar), the
block's pose, the camera. The estimator sees the hand at a wrong size k (0.6 or 1.6
times the true one, drifting over the video), so its hand floats 0.2-0.5 m off the
block along the viewing rays; the dual-anchor calibration must bring it back.

Reference for the contact: the same calibration run on the true hand (sidecar joints,
exact size, no noise) on the same masks and depth. The paper's anchor snaps a tip onto
the centre of the object points within 15 px of it; in these videos the fingers wrap a
side face the camera sees obliquely, so that centre lies 14-20 mm nearer the camera than
the true fingertip joint even for a perfect hand. That offset belongs to the rule, not to
the estimator. The estimate must land where the true hand lands (5 mm), on the block's
true surface (10 mm) and near the true fingertip (25 mm).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import ConfigError
from novaplan_core.perception.depth_calibration import calibrate_depth
from novaplan_core.perception.hand_flow import HandFlowResult, HandTrack, calibrate_hand_flow
from novaplan_core.perception.pointcloud import project
from novaplan_core.perception.segmentation import masks_video
from novaplan_core.sim.hand import BONES, FINGERTIP_IDS
from novaplan_core.sim.hand_estimator import (
    HandEstimatorNoise,
    SimHandEstimator,
    fit_weak_perspective,
    hamer_focal_px,
    hamer_translation,
    video_intrinsics,
)
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal, Rollout

CFG = NovaPlanConfig()
PROPOSAL = Proposal(action="Pick up the blue block, give it a quarter turn and place it on the red block.",
                    track_object="blue block", target_object="red block")
CASES = ((0, 1), (1, 0), (2, 1))
"""(world seed, rollout seed) of the clean rollouts."""
SIZES = (0.6, 1.6)
"""Estimator hand size over the true one: far from 1 both ways."""


@dataclasses.dataclass(frozen=True)
class Scene:
    rollout: Rollout
    sidecar: dict
    """The rollout's ground truth."""
    T_world_cam: np.ndarray
    truth: np.ndarray
    """(T, 21, 3) true joints, camera frame, metres; NaN where no hand was rendered."""
    masks: np.ndarray
    depth: np.ndarray
    reference: HandFlowResult
    """calibrate_hand_flow of the true hand."""


@functools.cache
def scene(case: int) -> Scene:
    world_seed, rollout_seed = CASES[case]
    world = SimWorld(world_seed)
    obs = world.observe()
    r = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), PROPOSAL, seed=rollout_seed)
    side = r.sidecar or {}
    depth = calibrate_depth(r.depth[0], obs.depth, CFG.depth).apply(r.depth)
    masks = masks_video(r.frames, PROPOSAL.track_object)
    T_cw = np.linalg.inv(obs.T_world_cam)
    truth = np.array([np.full((21, 3), np.nan) if j is None else np.asarray(j) @ T_cw[:3, :3].T + T_cw[:3, 3]
                      for j in side["hand_joints_world"]])
    seen = np.all(np.isfinite(truth), axis=(1, 2))
    reference = calibrate_hand_flow(HandTrack(np.nan_to_num(truth), seen), masks, depth, obs.intrinsics, CFG.hand)
    assert reference.valid, reference.rejection_reason
    return Scene(r, side, obs.T_world_cam, truth, masks, depth, reference)


def estimate(case: int, size: float, drift: float | None = None, seed: int = 0):
    noise = HandEstimatorNoise(size_range=(size, size))
    if drift is not None:
        noise = dataclasses.replace(noise, drift_range=(drift, drift))
    s = scene(case)
    return SimHandEstimator(noise).estimate(s.rollout, s.T_world_cam, seed=seed)


def block_distance(s: Scene, t: int, p_cam: np.ndarray) -> float:
    """Distance of a camera-frame point from the true block's surface at frame t, metres."""
    p = s.T_world_cam[:3, :3] @ p_cam + s.T_world_cam[:3, 3]
    c, yaw = np.asarray(s.sidecar["object_positions_world"][t]), s.sidecar["object_yaw_rad"][t]
    q = np.array([[np.cos(yaw), np.sin(yaw), 0.0], [-np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]) @ (p - c)
    d = np.abs(q) - BLOCK_SIZE / 2
    return float(np.linalg.norm(np.maximum(d, 0.0)) + min(d.max(), 0.0))


# ----------------------------------------------------------------------------- the estimate


@pytest.mark.parametrize("size", SIZES)
def test_joints_reproject_onto_the_true_hand(size):
    K = video_intrinsics(640, 480)
    errs = []
    for case in range(len(CASES)):
        s, est = scene(case), estimate(case, size, seed=case)
        has_hand = np.all(np.isfinite(s.truth), axis=(1, 2))
        assert not np.any(est.valid & ~has_hand) and est.valid.sum() >= 0.85 * has_hand.sum()
        for t in np.flatnonzero(est.valid):
            errs.append(np.linalg.norm(project(est.joints[t], K) - project(s.truth[t], K), axis=1))
            kp = est.keypoints_2d[t]
            assert np.nanmedian(np.linalg.norm(kp - project(s.truth[t], K), axis=1)) < 2.5  # 1 px noise per axis
    errs = np.concatenate(errs)
    assert np.median(errs) < 2.0, np.median(errs)
    assert np.percentile(errs, 95) < 5.0, np.percentile(errs, 95)


@pytest.mark.parametrize("size", SIZES)
def test_the_hand_is_off_by_the_drawn_size_along_its_rays(size):
    for case in range(len(CASES)):
        s, est = scene(case), estimate(case, size, seed=case)
        k = est.scale_truth
        assert k[0] == pytest.approx(size) and np.all(np.abs(k / size - 1.0) <= 0.12 + 1e-9)
        ts = np.flatnonzero(est.valid)
        a, b = np.array(BONES).T
        bone_ratio = np.array([np.median(np.linalg.norm(est.joints[t, b] - est.joints[t, a], axis=1)
                                         / np.linalg.norm(s.truth[t, b] - s.truth[t, a], axis=1)) for t in ts])
        depth_ratio = np.array([np.median(np.linalg.norm(est.joints[t], axis=1) / np.linalg.norm(s.truth[t], axis=1))
                                for t in ts])
        np.testing.assert_allclose(bone_ratio / k[ts], 1.0, atol=0.04)  # the hand's size is k times the truth
        np.testing.assert_allclose(depth_ratio / k[ts], 1.0, atol=0.06)  # ... and so is its distance
        np.testing.assert_allclose(est.tvec[ts, 2] / s.truth[ts, 0, 2] / k[ts], 1.0, atol=0.06)
        # the same rays: the angle between estimated and true joint directions
        cos = np.sum(est.joints[ts] * s.truth[ts], axis=-1) / (np.linalg.norm(est.joints[ts], axis=-1)
                                                               * np.linalg.norm(s.truth[ts], axis=-1))
        assert np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))) < 0.3
        # HaMeR's own translation, under its 12500 px lens, puts the hand ~32x farther
        ratio = est.translation_hamer[ts, 2] / est.tvec[ts, 2]
        np.testing.assert_allclose(np.median(ratio), hamer_focal_px(640, 480) / 386.0, rtol=0.1)
        # mesh and joints share size and pose
        for t in ts[::8]:
            V = est.vertices[t]
            assert V.shape[1] == 3 and est.faces.max() < len(V)
            assert np.linalg.norm(V.mean(axis=0) - est.joints[t].mean(axis=0)) < 0.05 * size


def test_deterministic_and_seeded():
    a, b, c = estimate(0, 1.6, seed=5), estimate(0, 1.6, seed=5), estimate(0, 1.6, seed=6)
    np.testing.assert_array_equal(a.joints, b.joints)
    np.testing.assert_array_equal(a.rvec, b.rvec)
    assert not np.allclose(np.nan_to_num(a.joints), np.nan_to_num(c.joints))
    draws = {float(SimHandEstimator().estimate(scene(0).rollout, scene(0).T_world_cam, seed=k).scale_truth[0])
             for k in range(4)}
    assert len(draws) == 4 and all(0.6 <= d <= 1.6 for d in draws)


def _shift_to_count(s: Scene, joints_world: np.ndarray, count: int) -> np.ndarray:
    """The hand moved along the camera's x axis so that exactly ``count`` joints project inside the image.

    The shift is midway between the shifts at which the count drops to ``count`` and to
    ``count - 1``, so no joint sits on the image border.
    """
    K, T_cw, right = video_intrinsics(640, 480), np.linalg.inv(s.T_world_cam), s.T_world_cam[:3, 0]

    def inside(dx: float) -> int:
        uv = project((joints_world + dx * right) @ T_cw[:3, :3].T + T_cw[:3, 3], K)
        return int(np.sum(uv[:, 0] <= K.width - 0.5))

    def first_shift_with_at_most(n: int) -> float:
        lo, hi = 0.0, 2.0  # all 21 joints inside at 0, none at 2 m; inside() does not increase with dx
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if inside(mid) > n else (lo, mid)
        return hi

    dx = 0.5 * (first_shift_with_at_most(count) + first_shift_with_at_most(count - 1))
    if inside(dx) != count:
        raise AssertionError(f"no shift leaves exactly {count} joints inside")
    return joints_world + dx * right


def test_no_detection_with_too_few_keypoints_in_the_image():
    s = scene(0)
    hands = [None if j is None else np.asarray(j) for j in s.sidecar["hand_joints_world"]]
    t_out, t_behind, t_few, t_enough = 20, 21, 22, 23
    hands[t_out] = hands[t_out] + 2.0 * s.T_world_cam[:3, 0]  # far out of the view
    hands[t_behind] = hands[t_behind] - 3.0 * s.T_world_cam[:3, 2]  # behind the camera
    hands[t_few] = _shift_to_count(s, hands[t_few], 5)  # one short of min_keypoints = 6
    hands[t_enough] = _shift_to_count(s, hands[t_enough], 6)
    side = dict(s.sidecar, hand_joints_world=[None if h is None else h.tolist() for h in hands])
    exact = SimHandEstimator(HandEstimatorNoise(keypoint_noise_px=0.0))  # keypoints exactly on the border rule
    est = exact.estimate(dataclasses.replace(s.rollout, sidecar=side), s.T_world_cam, seed=1)
    assert not est.valid[[0, t_out, t_behind, t_few]].any()  # frame 0 has no hand at all
    assert est.valid[t_enough] and int(np.isfinite(est.keypoints_2d[t_enough, :, 0]).sum()) == 6
    assert np.isnan(est.joints[t_few]).all() and est.vertices[t_few] is None and np.isnan(est.keypoints_2d[t_out]).all()
    # the partial hand is still placed right: the seen joints reproject onto the true ones, the rest near them
    K, T_cw = video_intrinsics(640, 480), np.linalg.inv(s.T_world_cam)
    err = np.linalg.norm(project(est.joints[t_enough], K) - project(hands[t_enough] @ T_cw[:3, :3].T + T_cw[:3, 3], K),
                         axis=1)
    seen = np.isfinite(est.keypoints_2d[t_enough, :, 0])
    assert np.median(err[seen]) < 2.0 and err.max() < 10.0, err
    assert len(est.hand_frames()) == int(est.valid.sum())


# ----------------------------------------------------------------------------- the crop camera


@settings(max_examples=40, deadline=None)
@given(s=st.floats(2.0, 40.0), tx=st.floats(-0.05, 0.05), ty=st.floats(-0.05, 0.05),
       cu=st.floats(50, 600), cv=st.floats(50, 400), seed=st.integers(0, 1000))
def test_weak_perspective_fit_round_trip(s, tx, ty, cu, cv, seed):
    X = np.random.default_rng(seed).normal(0.0, 0.03, (21, 3))
    uv = np.array([cu, cv]) + 40.0 * s * (X[:, :2] + [tx, ty])  # an exact weak-perspective image
    box, cam = fit_weak_perspective(uv, X)
    back = box[:2] + 0.5 * box[2] * cam[0] * (X[:, :2] + cam[1:])
    np.testing.assert_allclose(back, uv, atol=1e-6)
    assert box[2] == pytest.approx(2.0 * np.ptp(uv, axis=0).max())


def test_hamer_translation_places_a_far_hand():
    K = video_intrinsics(640, 480)
    X = np.random.default_rng(3).normal(0.0, 0.02, (21, 3))
    wrist = np.array([0.3, -0.2, 6.0])  # far: the weak-perspective model is nearly exact
    uv = project(X + wrist, K)
    box, cam = fit_weak_perspective(uv, X)
    t = hamer_translation(box, cam, K.fx, (K.cx, K.cy))
    np.testing.assert_allclose(t, wrist, rtol=0.01, atol=0.003)
    t_hamer = hamer_translation(box, cam, hamer_focal_px(640, 480), (320.0, 240.0))
    assert t_hamer[2] == pytest.approx(wrist[2] * hamer_focal_px(640, 480) / K.fx, rel=0.01)


# ----------------------------------------------------------------------------- calibration of floating hands


FLOATING = ((0.6, 0.12), (0.6, -0.12), (1.6, 0.12), (1.6, -0.12))
"""(size k0, drift over the video) of the floating-hand cases, each run on every scene."""


def test_calibration_recovers_the_contact_of_floating_hands():
    """12 cases: 3 scenes x 4 (size, drift), each with its own estimator seed.

    The contact error is what is left of the estimator's 2D error once the depth is
    fixed: its fingertip lands ~1-2 px off the true one (articulation noise a rigid PnP
    cannot absorb), 2-4 mm at 0.7 m. Over 60 seeds it is 2 mm median and 7 mm at most,
    so: median < 3 mm, at least 10 of 12 within 5 mm, none beyond 8 mm, at both anchors.
    """
    K = video_intrinsics(640, 480)
    start, release, uncorrected = [], [], []
    for j, (size, drift) in enumerate(FLOATING):
        for case in range(len(CASES)):
            s = scene(case)
            ref = s.reference
            est = estimate(case, size, drift, seed=3 * j + case)
            res = calibrate_hand_flow(est.track(), s.masks, s.depth, K, CFG.hand)
            assert res.valid, res.rejection_reason
            assert (res.contact_finger, res.t_start, res.t_end) == (ref.contact_finger, ref.t_start, ref.t_end)
            t0, t1, tip = res.t_start, res.t_end, FINGERTIP_IDS[res.contact_finger]
            assert np.linalg.norm(res.tips_raw[t0] - s.truth[t0, tip]) > 0.2  # floating before calibration
            # anchor 1: scale 1 / k (up to the estimate's per-frame depth jitter), on the block, at the fingertip
            assert res.s_start * est.scale_truth[t0] == pytest.approx(ref.s_start, rel=0.06)
            assert abs(block_distance(s, t0, ref.tips_calibrated[t0])) < 0.010  # the true hand's: 1-8.3 mm
            assert abs(block_distance(s, t0, res.tips_calibrated[t0])) < 0.018  # ... plus the 8 mm bound below
            assert np.linalg.norm(res.tips_calibrated[t0] - s.truth[t0, tip]) < 0.025  # truth: 14-20 mm (the rule)
            start.append(np.linalg.norm(res.tips_calibrated[t0] - ref.tips_calibrated[t0]))
            # anchor 2: the size drifted by ~1.5-2.5% between the anchors; the drift term removes it
            assert res.s_end * est.scale_truth[t1] == pytest.approx(ref.s_end, rel=0.06)
            assert abs(block_distance(s, t1, ref.tips_calibrated[t1])) < 0.010
            assert abs(block_distance(s, t1, res.tips_calibrated[t1])) < 0.018
            release.append(np.linalg.norm(res.tips_calibrated[t1] - ref.tips_calibrated[t1]))
            uncorrected.append(np.linalg.norm(res.tips_scaled[t1] - ref.tips_calibrated[t1]))
    for name, err in (("t_start", np.array(start)), ("release", np.array(release))):
        summary = f"{name} contact errors, mm: {np.round(1e3 * err, 1).tolist()}"
        assert np.median(err) < 0.003 and np.sum(err < 0.005) >= 10 and err.max() < 0.008, summary
    assert np.median(uncorrected) > 0.010 > 0.003 > np.median(release), (np.median(uncorrected), np.median(release))


# ----------------------------------------------------------------------------- bad input


def test_bad_input_raises_a_clear_error():
    s = scene(0)
    with pytest.raises(ConfigError, match="hand_joints_world"):
        SimHandEstimator().estimate(dataclasses.replace(s.rollout, sidecar=None), s.T_world_cam)
    with pytest.raises(ConfigError, match="320x240 but the rollout is 640x480"):
        SimHandEstimator().estimate(s.rollout, s.T_world_cam, intrinsics=video_intrinsics(320, 240))
    with pytest.raises(ConfigError, match="T_world_cam"):
        SimHandEstimator().estimate(s.rollout, 2.0 * s.T_world_cam)
    bad = dict(s.sidecar, hand_joints_world=[None] + [[[0.0] * 3] * 20] * (len(s.rollout.frames) - 1))
    with pytest.raises(ConfigError, match=r"hand_joints_world\[1\].*\(20, 3\)"):
        SimHandEstimator().estimate(dataclasses.replace(s.rollout, sidecar=bad), s.T_world_cam)
    for field, value in (("size_range", (0.0, 1.0)), ("drift_range", (0.2, 0.1)), ("keypoint_noise_px", -1.0),
                         ("min_keypoints", 3)):
        with pytest.raises(ConfigError, match=field):
            HandEstimatorNoise(**{field: value})
    with pytest.raises(ConfigError, match="need"):
        fit_weak_perspective(np.zeros((5, 2)), np.zeros((4, 3)))
