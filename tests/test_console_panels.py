"""The console's decision panels without a browser: gating, answers, and the geometry behind the clicks.

A real viser server (no client) hosts the panels; clicks are simulated by calling the
panels' handlers with event stand-ins that carry a ``client_id``, as viser's do.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import viser
from hypothesis import given, settings
from hypothesis import strategies as st

from app.console.control import ControlGate, answer_gate
from app.console.decision_panel import RolloutChoicePanel
from app.console.flow_panel import rotation_plot
from app.console.grasp_view import key_configurations, score_colors
from app.console.proposal_panel import ProposalPanel, beam_tree_markdown
from app.console.recovery_panel import pixel_from_ray
from app.console.verification_panel import side_by_side
from novaplan_core.sim.scene import camera_pose, default_intrinsics
from novaplan_core.supervisor import Decision, DecisionRequest
from novaplan_core.types import Observation

TOKEN = "console-test-token-0123456789"


@dataclass
class _Event:
    """Stand-in for a viser GuiEvent / click event."""

    client_id: int | None
    client: Any = None


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _proposal_request() -> DecisionRequest:
    return DecisionRequest(
        kind="review_proposal", step=1, summary="next action", default=Decision("approve"),
        payload={"proposals": [{"action": "Stack blue on red.", "track_object": "blue block",
                                "target_object": "red block"}], "mode": "greedy", "notes": []})


def test_control_goes_to_the_first_client_with_the_token(server) -> None:
    gate = ControlGate(server, TOKEN)
    assert not gate.allows(1) and gate.allows(None)  # None: a server-side call
    assert "Wrong token" in gate.take(1, "not-the-token")
    assert gate.controller_id is None
    assert gate.take(1, TOKEN) == "" and gate.allows(1)
    assert "Another operator" in gate.take(2, TOKEN) and not gate.allows(2)
    gate.release(2)  # not the controller: no effect
    assert gate.controller_id == 1
    gate.release(1)
    assert gate.take(2, f"  {TOKEN} ") == "" and gate.controller_id == 2


def test_viewer_clicks_are_ignored_and_a_double_click_answers_once(server) -> None:
    gate = ControlGate(server, TOKEN)
    gate.take(7, TOKEN)
    sent: list[Decision] = []
    panel = ProposalPanel(server, submit=sent.append, gate=lambda e: answer_gate(gate, e), control=gate)
    request = _proposal_request()
    panel.show_request(request)
    assert not panel.approve.disabled and panel.action.value == "Stack blue on red."
    panel.answer(_Event(client_id=8), lambda: Decision("approve"))
    assert sent == [] and not panel.approve.disabled, "a viewer's click must neither answer nor lock the panel"
    panel.answer(_Event(client_id=7), lambda: Decision("approve"))
    panel.answer(_Event(client_id=7), lambda: Decision("approve"))
    assert [d.action for d in sent] == ["approve"] and panel.approve.disabled
    panel.show_request(DecisionRequest(kind="choose_rollout", step=1, summary="", default=Decision("approve")))
    assert panel.approve.disabled and panel.request is None


def test_proposal_edit_carries_the_edited_first_proposal_and_mode(server) -> None:
    sent: list[Decision] = []
    panel = ProposalPanel(server, submit=sent.append, gate=lambda e: True)
    panel.show_request(_proposal_request())
    panel.action.value = "Stack blue on red, slowly."  # type: ignore[misc]  # viser types the setter via its props mixin
    panel.target.value = ""  # type: ignore[misc]  # viser types the setter via its props mixin
    panel.answer(_Event(None), panel._edited)
    (d,) = sent
    assert d.action == "edit" and d.data["mode"] == "greedy"
    assert d.data["proposals"] == [{"action": "Stack blue on red, slowly.", "track_object": "blue block"}]
    # Only the mode switched to strategic: no proposals, so the loop searches a plan first.
    sent.clear()
    panel.show_request(_proposal_request())
    panel.mode.value = "strategic"  # type: ignore[misc]  # viser types the setter via its props mixin
    panel.answer(_Event(None), panel._edited)
    assert sent[0].data == {"mode": "strategic"}


def test_rollout_panel_sends_rescore_and_more(server) -> None:
    sent: list[Decision] = []
    panel = RolloutChoicePanel(server, submit=sent.append, gate=lambda e: True, on_candidate=lambda rid: None)
    request = DecisionRequest(kind="choose_rollout", step=1, summary="", default=Decision("approve", rollout_id=2),
                              payload={"rollout_ids": [0, 1, 2], "max_more": 16})
    panel.show_request(request)
    assert panel.rollout.value == "2"
    panel.answer(_Event(None), lambda: panel._selected("rescore"))
    panel.show_request(request)
    panel.count.value = 3  # type: ignore[misc]  # viser types the setter via its props mixin
    panel.answer(_Event(None), panel._more)
    assert [(d.action, d.rollout_id, dict(d.data)) for d in sent] == [("rescore", 2, {}), ("more", None, {"count": 3})]


def test_beam_tree_marks_the_best_path() -> None:
    tree: list[dict] = [
        {"id": 0, "parent": None, "depth": 0, "action": None, "score": 0.0, "status": "root", "best": True},
        {"id": 1, "parent": 0, "depth": 1, "action": "blue on red", "score": 0.9, "status": "kept", "best": True},
        {"id": 2, "parent": 0, "depth": 1, "action": "green on red", "score": 0.4, "status": "pruned", "best": False},
    ]
    lines = beam_tree_markdown(tree).splitlines()
    assert len(lines) == 3 and lines[0].startswith("- **★")
    assert lines[1].startswith("  - **★ blue on red — 0.90") and "★" not in lines[2] and "pruned" in lines[2]


def test_images_have_the_expected_shapes() -> None:
    plot = rotation_plot([0.0, 2.0, 60.0, 1.0], 45.0)
    assert plot.dtype == np.uint8 and plot.ndim == 3 and plot.shape[2] == 3
    strip = side_by_side([np.zeros((480, 640, 3), np.uint8), None, np.zeros((240, 320, 3), np.uint8)],
                         ["start", "current", "target"], height_px=120)
    assert strip.shape == (120, 3 * 160 + 2 * 4, 3)


def test_score_colors_run_from_red_to_green() -> None:
    c = score_colors(np.array([0.1, 0.5, 0.9]))
    assert c[0, 0] > c[0, 1] and c[2, 1] > c[2, 0]


def test_key_configurations_are_the_grasp_and_the_release() -> None:
    q = np.arange(10, dtype=float)[:, None] * np.ones((1, 7))
    gripper = np.array([0.04, 0.04, 0.04, 0.0, 0.0, 0.0, 0.04, 0.04, 0.04, 0.04])
    assert key_configurations(q, gripper)[:, 0].tolist() == [3.0, 6.0]
    assert key_configurations(q, np.full(10, 0.04))[:, 0].tolist() == [9.0]  # never closes: the end


def _plane_observation(depth_m: float = 0.9) -> Observation:
    k = default_intrinsics()
    return Observation(rgb=np.zeros((k.height, k.width, 3), np.uint8),
                       depth=np.full((k.height, k.width), depth_m, np.float32), intrinsics=k,
                       T_world_cam=camera_pose(), q=np.zeros(7), gripper=0.04)


@settings(max_examples=20, deadline=None)
@given(u=st.integers(10, 300).map(lambda x: 2 * x), v=st.integers(10, 230).map(lambda x: 2 * x))
def test_a_click_ray_through_a_pixel_gives_that_pixel_back(u: int, v: int) -> None:
    """Ray from the camera centre through pixel (u, v) of a depth plane -> (u, v) within a pixel."""
    obs = _plane_observation()
    k, T = obs.intrinsics, np.asarray(obs.T_world_cam)
    z = 0.9
    p_cam = np.array([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z])
    p_world = T[:3, :3] @ p_cam + T[:3, 3]
    # The viewer's camera is elsewhere: start the ray 0.5 m back along it.
    d = p_world - T[:3, 3]
    uv = pixel_from_ray(obs, T[:3, 3] - 0.5 * d / np.linalg.norm(d), d)
    assert uv is not None and abs(uv[0] - u) <= 1.0 and abs(uv[1] - v) <= 1.0


def test_a_ray_that_misses_the_cloud_gives_no_pixel() -> None:
    obs = _plane_observation()
    T = np.asarray(obs.T_world_cam)
    assert pixel_from_ray(obs, T[:3, 3], -T[:3, 2]) is None  # straight away from the scene
