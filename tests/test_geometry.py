"""Kabsch and RANSAC-Kabsch recover known rigid motions (metres, degrees)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from novaplan_core.errors import TrackingError
from novaplan_core.geometry.kabsch import kabsch, ransac_kabsch, rotation_angle_deg


def _rigid(seed: int, max_angle_deg: float = 60.0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_angle_deg))).as_matrix()
    t = rng.uniform(-0.3, 0.3, 3)
    P = rng.uniform(-0.03, 0.03, (200, 3)) + np.array([0.4, 0.0, 0.7])
    return rng, R, t, P


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_kabsch_recovers_motion_under_noise(seed):
    rng, R, t, P = _rigid(seed)
    Q = P @ R.T + t + rng.normal(0, 0.0005, P.shape)
    R_est, t_est = kabsch(P, Q)
    assert rotation_angle_deg(R_est @ R.T) < 0.5
    # t is at the camera origin, ~0.8 m away; judge the motion where the object is
    assert np.abs(P @ R_est.T + t_est - (P @ R.T + t)).max() < 0.001
    assert np.isclose(np.linalg.det(R_est), 1.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_ransac_kabsch_ignores_20_percent_outliers(seed):
    rng, R, t, P = _rigid(seed)
    Q = P @ R.T + t + rng.normal(0, 0.0003, P.shape)
    bad = rng.choice(len(P), size=len(P) // 5, replace=False)
    Q[bad] += rng.uniform(0.03, 0.10, (len(bad), 3)) * rng.choice([-1, 1], (len(bad), 3))
    fit = ransac_kabsch(P, Q, iterations=1000, threshold_m=0.005, rng=rng)
    assert rotation_angle_deg(fit.R @ R.T) < 1.0
    # 2 mm at the points (the object's frame), as the grounding uses them
    assert np.abs(P @ fit.R.T + fit.t - (P @ R.T + t)).max() < 0.002
    assert not fit.inliers[bad].any()
    assert 0.75 <= fit.inlier_ratio <= 0.81


def test_kabsch_rejects_too_few_points():
    with pytest.raises(TrackingError, match="N>=3"):
        kabsch(np.zeros((2, 3)), np.zeros((2, 3)))


def test_rotation_angle_matches_scipy():
    R = Rotation.from_rotvec([0.0, 0.0, np.radians(50)]).as_matrix()
    assert rotation_angle_deg(R) == pytest.approx(50.0, abs=1e-9)
