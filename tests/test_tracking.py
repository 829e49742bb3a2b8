"""Object flow on rendered videos of a moving block matches the simulator's truth."""

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.perception.rollout_analysis import analyze_rollout
from tests.helpers import stacking_proposal, truth_motion_cam, world_and_video


@pytest.fixture(scope="module")
def world_video():
    return world_and_video(seed=0)


@pytest.mark.parametrize("rollout_seed", [0, 1, 2])
def test_tracked_block_follows_truth_within_1cm(world_video, rollout_seed):
    world, video = world_video
    obs = world.observe()
    r = video.generate(world.copy_data(), stacking_proposal(), seed=rollout_seed)
    a = analyze_rollout(r, obs, NovaPlanConfig())
    assert a.flow.valid, a.flow.failed_steps
    truth = truth_motion_cam(r.sidecar, obs.T_world_cam)
    p0 = np.append(truth[0], 1.0)
    est = np.array([(T @ p0)[:3] for T in a.flow.Ts_motion])
    err = np.linalg.norm(est - truth, axis=1)
    moved = np.linalg.norm(truth[-1] - truth[0])
    assert moved > 0.1  # the block really travelled
    assert err[-1] < 0.01, f"final error {err[-1] * 1000:.1f} mm"
    assert np.median(err) < 0.01
    assert err.max() < 0.015, f"worst frame {err.argmax()}: {err.max() * 1000:.1f} mm"


def test_depth_calibration_recovers_the_video_affine(world_video):
    world, video = world_video
    obs = world.observe()
    r = video.generate(world.copy_data(), stacking_proposal(), seed=5)
    a = analyze_rollout(r, obs, NovaPlanConfig())
    truth = r.sidecar["depth_affine"]
    assert a.calibration.s == pytest.approx(truth["s"], rel=0.01)
    assert a.calibration.t == pytest.approx(truth["t"], abs=0.005)
    assert a.calibration.inlier_ratio > 0.95
