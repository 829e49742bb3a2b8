"""Each simulated failure mode produces, in the pixels, what its label says."""

import dataclasses

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.perception.depth_calibration import calibrate_depth
from novaplan_core.perception.pointcloud import depth_to_points, transform_points
from novaplan_core.perception.rollout_analysis import analyze_rollout
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.planning.scorer import score_rollout
from novaplan_core.sim.flaws import FlawRates
from novaplan_core.sim.video_model import SimVideoModel
from novaplan_core.sim.world import SimWorld
from tests.helpers import stacking_proposal


@pytest.fixture(scope="module")
def scene():
    world = SimWorld(4)
    return world, world.observe()


def _generate(scene, flaw: str, seed: int = 21):
    world, obs = scene
    video = SimVideoModel(world, FlawRates.only(flaw))
    r = video.generate(world.copy_data(), stacking_proposal(), seed=seed)
    assert r.sidecar is not None and r.sidecar["flaw"] == flaw
    return r, obs


def _centroids(r, obs, colour):
    """Per-frame 3D centroid (world) of a colour's visible pixels, from the video's own depth."""
    cal = calibrate_depth(r.depth[0], obs.depth, NovaPlanConfig().depth)
    depth = cal.apply(r.depth)
    out = []
    for t in range(len(r.frames)):
        m = colour_mask(r.frames[t], colour)
        pts, _ = depth_to_points(np.nan_to_num(depth[t]), obs.intrinsics, mask=m)
        out.append(transform_points(obs.T_world_cam, pts).mean(axis=0) if len(pts) > 30 else None)
    return out


def _area(r, colour, t):
    return int(colour_mask(r.frames[t], colour).sum())


def test_teleport_jumps_more_than_5cm_between_frames(scene):
    r, obs = _generate(scene, "teleport")
    c = _centroids(r, obs, "blue")
    steps = [np.linalg.norm(b - a) for a, b in zip(c[:-1], c[1:]) if a is not None and b is not None]
    assert max(steps) > 0.05


def test_wrong_object_moves_the_labelled_object_not_the_target(scene):
    r, obs = _generate(scene, "wrong_object")
    moved = r.sidecar["moved_object"]
    assert moved not in ("blue", "red")
    cm = _centroids(r, obs, moved)
    cb = _centroids(r, obs, "blue")
    assert np.linalg.norm(cm[-1] - cm[0]) > 0.05
    assert np.linalg.norm(cb[-1] - cb[0]) < 0.01


def test_vanish_leaves_no_object_pixels(scene):
    r, _ = _generate(scene, "vanish")
    t = r.sidecar["vanish_frame"]
    assert _area(r, "blue", 0) > 300
    assert _area(r, "blue", t + 1) == 0 and _area(r, "blue", len(r.frames) - 1) == 0


def test_no_motion_and_wrong_direction(scene):
    r, obs = _generate(scene, "no_motion")
    c = _centroids(r, obs, "blue")
    assert np.linalg.norm(c[-1] - c[0]) < 0.005
    r, obs = _generate(scene, "wrong_direction")
    c = _centroids(r, obs, "blue")
    red = perceive_blocks(obs)["red"].centroid
    assert np.linalg.norm(c[-1][:2] - red[:2]) > np.linalg.norm(c[0][:2] - red[:2]) + 0.03


def test_large_rotation_turns_more_than_45_degrees_in_a_frame(scene):
    r, obs = _generate(scene, "large_rotation")
    yaw = np.degrees(np.unwrap(np.asarray(r.sidecar["object_yaw_rad"])))
    assert np.abs(np.diff(yaw)).max() > 45.0
    a = analyze_rollout(r, obs, NovaPlanConfig())
    assert (not a.flow.valid) or a.flow.max_rotation_deg > 45.0  # object flow cannot follow it


def test_floating_hand_does_not_touch_and_occlusion_covers(scene):
    r, obs = _generate(scene, "floating_hand")
    f = r.sidecar["frames"]
    k = (f["grasp_end"] + f["place"]) // 2
    hand = np.asarray(r.sidecar["hand_joints_world"][k])
    obj = np.asarray(r.sidecar["object_positions_world"][k])
    assert hand[:, 2].min() - (obj[2] + 0.0254) > 0.02  # lowest joint 2 cm or more above the block top
    r, obs = _generate(scene, "occlusion")
    f = r.sidecar["frames"]
    k = (f["grasp_end"] + f["place"]) // 2
    assert _area(r, "blue", k) < 0.6 * _area(r, "blue", 0)


def test_depth_artifacts_holes_and_flying_pixels(scene):
    world, obs = scene
    video = SimVideoModel(world, dataclasses.replace(FlawRates.none(), depth_holes=1.0, flying_pixels=True))
    r = video.generate(world.copy_data(), stacking_proposal(), seed=3)
    assert r.sidecar["depth_artifacts"]["holes"] >= 2
    assert np.isnan(r.depth[0]).sum() > 100
    cal = calibrate_depth(r.depth[0], obs.depth, NovaPlanConfig().depth)  # still calibrates
    truth = r.sidecar["depth_affine"]
    assert cal.s == pytest.approx(truth["s"], rel=0.02)


@pytest.mark.parametrize("flaw", ["teleport", "vanish", "wrong_object", "no_motion", "wrong_direction"])
def test_scorer_rejects_visible_flaws(scene, flaw):
    r, obs = _generate(scene, flaw)
    try:
        a = analyze_rollout(r, obs, NovaPlanConfig())
    except Exception as exc:  # grounding may fail outright on a broken video
        a, err = None, str(exc)
    else:
        err = None
    s = score_rollout(r, a, obs, perceive_blocks(obs), error=err)
    assert not s.success and s.score <= 0.2, (flaw, s.reason)
