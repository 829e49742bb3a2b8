"""The object/hand switch fires exactly when an adjacent-pair rotation exceeds theta_max, or when
the object flow is invalid (a failed step, or a moving step with too few points to verify its rotation)."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from novaplan_core.config import ObjectFlowConfig, SwitchConfig
from novaplan_core.errors import ConfigError
from novaplan_core.perception.object_flow import ObjectFlow, rigid_motion_from_points
from novaplan_core.perception.tracking import Tracks2D
from novaplan_core.planning.switching import flow_switch_record, object_flow_evaluation, unverified_steps

FIELDS = {"selected_flow", "selected_is_hand", "selected_is_object", "switch_to_hand", "reason",
          "used_fallback", "object_flow", "hand_flow"}
OBJECT_FIELDS = {"valid", "should_switch_to_hand", "flow_switch_theta_deg", "max_rotation_deg",
                 "rotation_degrees", "valid_point_counts", "inlier_ratios", "rmse_by_step", "failed_steps", "reason"}


def _flow(step_angles_deg, visible_points: int = 60, seed: int = 0, sparse: dict[int, int] | None = None) -> ObjectFlow:
    """A rigid point set rotating about z by the given angle at each frame pair.

    ``sparse`` maps a frame t to the number of points the pair (t-1, t) keeps (the rest are hidden at t).
    """
    rng = np.random.default_rng(seed)
    P0 = rng.uniform(-0.025, 0.025, (80, 3)) + np.array([0.0, 0.0, 0.7])
    c = P0.mean(axis=0)
    frames = [P0]
    for a in step_angles_deg:
        R = Rotation.from_rotvec([0.0, 0.0, np.radians(a)]).as_matrix()
        frames.append((frames[-1] - c) @ R.T + c + [0.003, 0.0, 0.0])
    pts = np.array(frames)
    vis = np.zeros(pts.shape[:2], dtype=bool)
    vis[:, :visible_points] = True
    for t, k in (sparse or {}).items():
        vis[t, k:] = False
    motion = rigid_motion_from_points(pts, vis, ObjectFlowConfig())
    tracks = Tracks2D(uv=np.zeros((*pts.shape[:2], 2), np.float32), visible=vis)
    return ObjectFlow(tracks=tracks, points=pts, visible=vis, **motion)


@pytest.mark.parametrize("angle,switch", [(44.0, False), (44.9, False), (45.1, True), (60.0, True)])
def test_switch_fires_exactly_above_theta_max(angle, switch):
    flow = _flow([2.0, 3.0, angle, 1.0])
    assert flow.valid
    assert flow.rotation_degrees[2] == pytest.approx(angle, abs=0.05)
    hand_ok = {"valid": True}
    rec = flow_switch_record(flow, 45.0, hand_ok)
    assert set(rec) == FIELDS and set(rec["object_flow"]) == OBJECT_FIELDS
    assert rec["switch_to_hand"] is switch
    assert rec["selected_flow"] == ("hand" if switch else "object")
    assert rec["used_fallback"] is False


def test_fallbacks_follow_the_reference_rule():
    big = _flow([50.0])
    # switching but no valid hand flow: keep the (valid) object flow, flagged as a fallback
    rec = flow_switch_record(big, 45.0, {"valid": False})
    assert rec["selected_flow"] == "object" and rec["used_fallback"]
    broken = _flow([2.0, 2.0], visible_points=4)  # < 6 points: failed steps, invalid
    assert not broken.valid
    assert flow_switch_record(broken, 45.0, {"valid": True})["selected_flow"] == "hand"
    rec = flow_switch_record(broken, 45.0, None)
    assert rec["selected_flow"] == "none" and rec["used_fallback"]
    forced = flow_switch_record(_flow([1.0]), 45.0, {"valid": True}, forced="hand")
    assert forced["selected_flow"] == "hand" and forced["reason"].startswith("forced")


def test_too_few_points_to_verify_a_rotation_make_the_flow_invalid():
    """A 30 deg step fitted on 8 points: valid by the contract (>= 6 points) and under theta_max, but
    its rotation is not verified (< 12 points), so a valid hand flow is used, with the reason."""
    flow = _flow([2.0, 2.0, 30.0], sparse={3: 8})  # the last frame keeps 8 of the 60 points
    assert flow.valid and flow.valid_point_counts == (60, 60, 60, 8)
    assert flow.rotation_degrees[2] == pytest.approx(30.0, abs=0.05)
    assert unverified_steps(flow, 12) == (3,)
    rec = flow_switch_record(flow, 45.0, {"valid": True}, min_rotation_points=12)
    assert set(rec) == FIELDS and set(rec["object_flow"]) == OBJECT_FIELDS
    assert rec["selected_flow"] == "hand" and rec["used_fallback"] is True
    assert rec["switch_to_hand"] is False and rec["object_flow"]["valid"] is False
    assert rec["object_flow"]["max_rotation_deg"] == pytest.approx(30.0, abs=0.05)
    assert rec["reason"] == "object flow invalid: rotation unverified at steps [3] ([8] tracked points < 12)"
    # the config's default is that threshold
    assert SwitchConfig().min_rotation_points == 12
    assert flow_switch_record(flow, 45.0, {"valid": True})["selected_flow"] == "hand"
    # no valid hand flow: the (executable) object flow is kept, flagged as a fallback
    for hand in ({"valid": False}, None):
        rec = flow_switch_record(flow, 45.0, hand, min_rotation_points=12)
        assert rec["selected_flow"] == "object" and rec["used_fallback"] is True
        assert rec["reason"].endswith("hand flow unavailable, object flow kept")
    # 8 points are enough when the threshold says so; 0 is the contract's rule alone
    for n in (8, 0):
        rec = flow_switch_record(flow, 45.0, {"valid": True}, min_rotation_points=n)
        assert rec["selected_flow"] == "object" and rec["object_flow"]["valid"] is True
    # a step whose pixels did not move has no rotation to verify, however few its points
    static = dataclasses.replace(flow, methods=tuple("static" if t == 3 else m for t, m in enumerate(flow.methods)))
    assert object_flow_evaluation(static, 45.0, 12)["valid"] is True
    # a failed step (< 6 points) keeps the contract's reason, and nothing to fall back to
    broken = _flow([2.0, 2.0, 30.0], sparse={3: 4})
    rec = flow_switch_record(broken, 45.0, None, min_rotation_points=12)
    assert rec["selected_flow"] == "none" and rec["reason"] == "object flow invalid: failed steps [3]"


@pytest.mark.parametrize("bad", [-1, 2.5, True])
def test_min_rotation_points_is_validated(bad):
    with pytest.raises(ConfigError, match="min_rotation_points"):
        SwitchConfig(min_rotation_points=bad)
