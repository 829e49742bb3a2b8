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


ORIGINAL_MODES = ("wrong_placement", "incomplete", "no_motion", "wrong_object", "wrong_direction", "teleport",
                  "vanish", "large_rotation", "floating_hand", "occlusion")


def test_new_modes_are_drawn_after_the_original_ten():
    from novaplan_core.sim.flaws import draw_flaw

    rates = FlawRates()
    names = rates.flaw_names()
    assert names == (*ORIGINAL_MODES, "new_object", "hand_out_of_frame")
    assert 0.38 <= sum(getattr(rates, n) for n in names) <= 0.45  # flawed ~40% of the time
    old = dataclasses.replace(rates, new_object=0.0, hand_out_of_frame=0.0)
    for seed in range(3000):  # every seed that drew an original mode still draws it
        a, b = draw_flaw(np.random.default_rng(seed), old), draw_flaw(np.random.default_rng(seed), rates)
        assert a is None or a == b
        assert b in (None, a, "new_object", "hand_out_of_frame")
    assert FlawRates.only("new_object").new_object == 1.0 and FlawRates.none().hand_out_of_frame == 0.0


def test_new_object_appears_as_a_new_coloured_blob_mid_video(scene):
    import cv2

    r, obs = _generate(scene, "new_object")
    new = r.sidecar["new_object"]
    assert new["color"] == "magenta"  # the scene has red, blue, green and yellow blocks
    hsv = [cv2.cvtColor(f, cv2.COLOR_RGB2HSV) for f in r.frames]
    area = [int(cv2.inRange(h, np.array([148, 120, 40], np.uint8), np.array([168, 255, 255], np.uint8)).sum() // 255)
            for h in hsv]
    t = new["frame"]
    assert len(r.frames) // 3 <= t <= 2 * len(r.frames) // 3
    assert max(area[:t]) == 0 and min(area[t:]) > 150
    # the blob sits on the table where the sidecar says (from the video's own depth)
    cal = calibrate_depth(r.depth[0], obs.depth, NovaPlanConfig().depth)
    m = cv2.inRange(hsv[-1], np.array([148, 120, 40], np.uint8), np.array([168, 255, 255], np.uint8)) > 0
    pts, _ = depth_to_points(np.nan_to_num(cal.apply(r.depth[-1])), obs.intrinsics, mask=m)
    c = transform_points(obs.T_world_cam, pts).mean(axis=0)
    assert np.linalg.norm(c[:2] - np.asarray(new["position_world"][:2])) < 0.03
    # nothing else changes: the motion is the clean rollout's of the same seed
    world, _ = scene
    clean = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), stacking_proposal(), seed=21)
    assert np.allclose(r.sidecar["object_positions_world"], clean.sidecar["object_positions_world"])


def test_hand_out_of_frame_leaves_a_third_of_the_hand_outside(scene):
    r, obs = _generate(scene, "hand_out_of_frame")
    frames = r.sidecar["hand_out_of_frame_frames"]
    assert len(frames) >= 3
    T_cw = np.linalg.inv(obs.T_world_cam)
    K = obs.intrinsics
    for k in frames:
        pc = np.asarray(r.sidecar["hand_joints_world"][k]) @ T_cw[:3, :3].T + T_cw[:3, 3]
        u, v = K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy
        assert np.mean((u < 0) | (u > K.width - 1) | (v < 0) | (v > K.height - 1)) > 0.3
    assert min(r.sidecar["hand_out_of_frame_silhouette"]) > 0.3
    # the hand's pixels in those frames shrink against the clean rollout of the same seed
    world, _ = scene
    clean = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), stacking_proposal(), seed=21)

    def hand_px(frames, k):  # before the grasp only the hand changes the picture
        return int((np.abs(frames[k].astype(int) - frames[0].astype(int)).max(axis=-1) > 30).sum())

    assert all(hand_px(r.frames, k) < 0.75 * hand_px(clean.frames, k) for k in frames)
