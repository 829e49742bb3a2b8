"""The object/hand switch fires exactly when an adjacent-pair rotation exceeds theta_max."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from novaplan_core.config import ObjectFlowConfig
from novaplan_core.perception.object_flow import ObjectFlow, rigid_motion_from_points
from novaplan_core.perception.tracking import Tracks2D
from novaplan_core.planning.switching import flow_switch_record

FIELDS = {"selected_flow", "selected_is_hand", "selected_is_object", "switch_to_hand", "reason",
          "used_fallback", "object_flow", "hand_flow"}
OBJECT_FIELDS = {"valid", "should_switch_to_hand", "flow_switch_theta_deg", "max_rotation_deg",
                 "rotation_degrees", "valid_point_counts", "inlier_ratios", "rmse_by_step", "failed_steps", "reason"}


def _flow(step_angles_deg, visible_points: int = 60, seed: int = 0) -> ObjectFlow:
    """A rigid point set rotating about z by the given angle at each frame pair."""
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
