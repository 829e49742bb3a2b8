"""The console draws a hand-flow step's three hand layers (raw, scaled, calibrated) in the world frame."""

from __future__ import annotations

import numpy as np
import pytest
import viser
import viser.transforms as vtf

from app.console.hand_view import HandView
from novaplan_core.perception.hand_flow import calibrate_hand_flow, scaled_vertices
from tests.test_hand_flow import CFG, K, estimate, grasp_base, track_of


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def test_three_layers_in_the_world_frame_follow_the_slider_and_clear(server) -> None:
    base = grasp_base()
    est, _ = estimate(base["true"], 1.3, 0.15, seed=2)
    track = track_of(est)
    hand = calibrate_hand_flow(track, base["masks"], base["depth"], K, CFG)
    assert hand.valid
    T_world_cam = vtf.SE3.from_rotation_and_translation(vtf.SO3.from_x_radians(np.pi * 0.8),
                                                        np.array([0.5, -0.2, 0.9])).as_matrix()
    view = HandView(server)
    frames = view.show(hand, track, T_world_cam, step=2)
    assert frames and view.frame == frames[0] and view.folder.visible
    assert int(view.slider.value) == frames[0]  # the slider's field shows the frame drawn
    assert set(view._handles) == {"raw", "scaled", "calibrated"}
    t = frames[len(frames) // 2]
    view.slider.value = t  # type: ignore[misc]  # viser's setter
    assert view.frame == t and "step 2" in view.legend.content
    offset_cm = 100 * np.linalg.norm(hand.delta_t_start + hand.drift_weight(t) * hand.d_err)
    assert (f"scale factor {hand.s_start:.2f}" in view.calibration.content
            and f"offset {offset_cm:.1f} cm at frame {t}" in view.calibration.content), view.calibration.content
    assert abs(hand.s_start - 1 / 1.3) < 0.1, hand.s_start  # the estimate was made 1.3x too large
    for layer in ("raw", "scaled", "calibrated"):
        drawn = np.asarray(view._handles[layer].vertices, np.float64)
        v_cam = scaled_vertices(hand, track, t, layer)
        np.testing.assert_allclose(drawn, v_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3], atol=1e-5)
    # the raw estimate is 1.3x off in scale: its extent differs from the scaled one's by about that factor
    raw, scaled = (np.ptp(np.asarray(view._handles[k].vertices), axis=0).max() for k in ("raw", "scaled"))
    assert abs(raw / scaled - 1.0) > 0.1
    view.clear()
    assert view._handles == {} and not view.folder.visible and view.frame is None
