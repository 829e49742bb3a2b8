"""RANSAC affine depth calibration recovers (s, t) with outliers and pepper noise."""

import dataclasses

import numpy as np
import pytest

from novaplan_core.config import DepthCalibrationConfig
from novaplan_core.errors import CalibrationError, ConfigError
from novaplan_core.perception.depth_calibration import calibrate_depth, calibration_mask


def _scene(seed: int, s: float, t: float, outlier_frac: float = 0.3):
    rng = np.random.default_rng(seed)
    h, w = 480, 640
    v, u = np.mgrid[0:h, 0:w]
    sensor = 0.6 + 0.8 * (v / h) + 0.1 * np.sin(u / 50.0)  # a tilted, wavy table, metres
    gen = (sensor - t) / s + rng.normal(0, 0.002, sensor.shape)
    bad = rng.random(sensor.shape) < outlier_frac
    sensor_obs = sensor.copy()
    sensor_obs[bad] = rng.uniform(0.6, 3.0, bad.sum())  # wrong but in-range readings
    # pepper: isolated valid specks inside an invalid region
    sensor_obs[:60, :] = 0.0
    specks = rng.integers(0, 50, (200, 2))
    sensor_obs[specks[:, 0], specks[:, 1] * 10] = 5.0
    return gen.astype(np.float32), sensor_obs.astype(np.float32)


@pytest.mark.parametrize("s,t", [(1.3, -0.12), (0.7, 0.2), (2.0, 0.05)])
def test_recovers_scale_and_shift_within_1_percent(s, t):
    gen, sensor = _scene(0, s, t)
    cal = calibrate_depth(gen, sensor, DepthCalibrationConfig())
    assert cal.s == pytest.approx(s, rel=0.01)
    # t within 1% of the depth range it shifts (and within 1 cm)
    assert abs(cal.t - t) < 0.01
    assert 0.6 < cal.inlier_ratio < 0.8


def test_pepper_specks_are_removed():
    gen, sensor = _scene(1, 1.0, 0.0)
    mask = calibration_mask(gen, sensor, DepthCalibrationConfig())
    assert not mask[:55].any()


def test_too_few_pixels_is_a_clear_error():
    gen = np.ones((100, 100), np.float32)
    sensor = np.zeros((100, 100), np.float32)
    sensor[:10, :10] = 1.0
    with pytest.raises(CalibrationError, match=r"only 100 valid calibration pixels \(need >= 500\)"):
        calibrate_depth(gen, sensor, DepthCalibrationConfig())


def test_config_validation_names_the_bad_value():
    with pytest.raises(ConfigError, match="valid_depth_min_m=5.0 must be below"):
        dataclasses.replace(DepthCalibrationConfig(), valid_depth_min_m=5.0, valid_depth_max_m=2.0)
