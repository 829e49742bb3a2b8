"""The decision panels' one rule (what the fields show is what Approve sends), their layout, and the contact views.

A real viser server (no client) hosts the panels; clicks are the panels' handlers called
with a server-side event stand-in, as in ``test_console_panels``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import viser
from hypothesis import given, settings
from hypothesis import strategies as st

from app.console.contact_view import CROP_SIZE_PX, CROP_ZOOM, contact_crop, contact_overview, contact_point_world
from app.console.decision_panel import MotionPanel, RolloutChoicePanel
from app.console.flow_panel import FlowPanel
from app.console.proposal_panel import ProposalPanel
from app.console.recovery_panel import RecoveryPanel, pixel_from_ray
from app.console.verification_panel import VerificationPanel
from novaplan_core.planning.annotate import STAR_RED
from novaplan_core.sim.scene import camera_pose, default_intrinsics
from novaplan_core.sim.star_reader import find_star
from novaplan_core.supervisor import Decision, DecisionRequest
from novaplan_core.types import Observation

PENDING_ORDER = -5.0
"""A pending folder's order in these tests (the console uses the status line's + 0.6)."""


@dataclass
class _Event:
    """Stand-in for a viser GuiEvent (server-side: no client) or an episode event."""

    client_id: int | None = None
    kind: str = ""
    step: int = 1
    data: dict[str, Any] = field(default_factory=dict)


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _obs(depth_m: float = 0.9) -> Observation:
    k = default_intrinsics()
    rgb = np.zeros((k.height, k.width, 3), np.uint8)
    rgb[..., 2] = 180  # a blue scene: the star is the only red
    return Observation(rgb=rgb, depth=np.full((k.height, k.width), depth_m, np.float32), intrinsics=k,
                       T_world_cam=camera_pose(), q=np.zeros(7), gripper=0.04)


def _recovery_request(step: int = 2) -> DecisionRequest:
    return DecisionRequest(
        kind="review_recovery", step=step, summary="recovery", default=Decision("approve"),
        payload={"attempt": 1, "mode": "non_prehensile", "contact_px": [280.0, 221.0], "finger": "index",
                 "fingers": ["thumb", "index", "middle", "ring", "pinky"], "prompt": "Push it.\nCONTACT FINGER: index",
                 "image_size": [640, 480], "why": "small shift", "summary": "2.3 cm off", "action": "push"})


def _recovery_panel(server, sent: list[Decision]) -> RecoveryPanel:
    panel = RecoveryPanel(server, submit=sent.append, gate=lambda e: True)
    panel.pending_order = PENDING_ORDER
    panel.show_event(_Event(kind="observation", step=2, data={"obs": _obs()}))
    return panel


def test_recovery_approve_sends_the_moved_star_as_an_edit(server) -> None:
    sent: list[Decision] = []
    panel = _recovery_panel(server, sent)
    panel.show_request(_recovery_request())
    assert panel.edits() == [] and panel.approve.label == "Approve recovery"
    panel.u.value, panel.v.value = 288.0, 222.0  # type: ignore[misc]  # viser types the setter via its props mixin
    assert panel.edits() == ["contact u/v 280/221 → 288/222"]
    assert panel.approve.label == "Approve edited recovery" and "288/222" in panel.rule.content
    # The 3D marker follows the star: the world point seen at the new pixel.
    expected = contact_point_world(_obs(), (288.0, 222.0))
    assert panel._marker is not None and expected is not None
    assert np.linalg.norm(np.asarray(panel._marker.position) - expected) < 1e-6
    panel.answer(_Event(), panel._approved)
    (d,) = sent
    assert d.action == "edit" and d.data["contact_px"] == [288.0, 222.0] and d.data["finger"] == "index"
    assert "288/222" in d.note
    assert panel.phase == "answered" and "288/222" in panel.state.content and not panel.body_visible


def test_recovery_approve_unedited_is_a_plain_approve(server) -> None:
    sent: list[Decision] = []
    panel = _recovery_panel(server, sent)
    panel.show_request(_recovery_request())
    panel.answer(_Event(), panel._approved)
    assert [d.action for d in sent] == ["approve"]


def test_proposal_approve_sends_the_edited_text(server) -> None:
    sent: list[Decision] = []
    panel = ProposalPanel(server, submit=sent.append, gate=lambda e: True)
    panel.show_request(DecisionRequest(
        kind="review_proposal", step=1, summary="", default=Decision("approve"),
        payload={"proposals": [{"action": "Stack blue on red.", "track_object": "blue block",
                                "target_object": "red block"}], "mode": "greedy"}))
    panel.action.value = "Stack blue on red, slowly."  # type: ignore[misc]  # viser types the setter via its props mixin
    assert panel.edits() == ["action edited"] and panel.approve.label == "Approve proposal with edits"
    panel.answer(_Event(), panel._approved)
    (d,) = sent
    assert d.action == "edit" and d.data["proposals"][0]["action"] == "Stack blue on red, slowly."


def test_rollout_approve_picks_the_rollout_the_field_shows(server) -> None:
    sent: list[Decision] = []
    panel = RolloutChoicePanel(server, submit=sent.append, gate=lambda e: True, on_candidate=lambda rid: None)
    request = DecisionRequest(kind="choose_rollout", step=1, summary="", default=Decision("approve", rollout_id=2),
                              payload={"rollout_ids": [0, 1, 2]})
    panel.show_request(request)
    assert panel.edits() == []
    panel.rollout.value = "0"  # type: ignore[misc]  # viser types the setter via its props mixin
    assert panel.approve.label == "Approve rollout 0"
    panel.answer(_Event(), panel._approved)
    assert [(d.action, d.rollout_id) for d in sent] == [("pick", 0)]


def test_panels_without_fields_say_so(server) -> None:
    for panel in (FlowPanel(server, submit=lambda d: None, gate=lambda e: True),
                  MotionPanel(server, submit=lambda d: None, gate=lambda e: True),
                  VerificationPanel(server, submit=lambda d: None, gate=lambda e: True)):
        assert "Nothing to edit" in panel.rule.content, type(panel).__name__


def test_the_pending_folder_moves_up_and_the_others_fold(server) -> None:
    sent: list[Decision] = []
    recovery = _recovery_panel(server, sent)
    flow = FlowPanel(server, submit=sent.append, gate=lambda e: True)
    flow.pending_order = PENDING_ORDER
    home = float(recovery.folder.order)
    images = server.gui.add_folder("Images that follow")
    images_home = float(images.order)
    recovery.follow(images)
    for panel in (recovery, flow):
        panel.show_event(_Event(kind="observation", step=3, data={"obs": _obs()}))
        assert panel.state.content == "_Nothing for step 3 yet._" and not panel.body_visible
    request = _recovery_request(step=3)
    for panel in (recovery, flow):
        panel.show_request(request)
    assert recovery.body_visible and float(recovery.folder.order) == PENDING_ORDER
    assert "Pending" in recovery.state.content and float(images.order) == pytest.approx(PENDING_ORDER + 0.01)
    assert not flow.body_visible and float(flow.folder.order) != PENDING_ORDER
    for panel in (recovery, flow):  # answered from elsewhere (the API)
        panel.show_request(None)
    assert recovery.phase == "answered" and float(recovery.folder.order) == home and not recovery.body_visible
    assert float(images.order) == images_home


def test_the_crop_shows_the_star_at_its_centre_enlarged() -> None:
    rgb = _obs().rgb
    crop = contact_crop(rgb, (300.0, 200.0))
    assert crop.shape == (CROP_SIZE_PX[1] * CROP_ZOOM, CROP_SIZE_PX[0] * CROP_ZOOM, 3)
    star = find_star(crop)
    assert star is not None
    cu, cv = (CROP_SIZE_PX[0] / 2 + 0.5) * CROP_ZOOM - 0.5, (CROP_SIZE_PX[1] / 2 + 0.5) * CROP_ZOOM - 0.5
    assert abs(star[0] - cu) < 2.0 and abs(star[1] - cv) < 2.0
    # Near the image's corner the crop stays inside the image; the star moves off-centre with the contact.
    corner = contact_crop(rgb, (5.0, 5.0))
    assert corner.shape == crop.shape and find_star(corner) is not None


def test_the_overview_star_reads_at_the_panel_width() -> None:
    full = contact_overview(_obs().rgb, (320.0, 240.0), shown_width_px=320, star_on_screen_px=18)
    red = np.all(full == STAR_RED, axis=2)
    cols = np.nonzero(red.any(axis=0))[0]
    # Shown at half size, an 18 px star is about 36 px across on the image (the outline eats a little).
    assert 30 <= cols.max() - cols.min() + 1 <= 38


@settings(max_examples=20, deadline=None)
@given(u=st.integers(10, 620), v=st.integers(10, 460))
def test_the_3d_contact_projects_back_to_its_pixel(u: int, v: int) -> None:
    obs = _obs()
    p = contact_point_world(obs, (float(u), float(v)))
    assert p is not None
    T = np.asarray(obs.T_world_cam)
    d = p - T[:3, 3]
    uv = pixel_from_ray(obs, T[:3, 3], d, stride=1)
    assert uv is not None and abs(uv[0] - u) <= 1.0 and abs(uv[1] - v) <= 1.0


def test_no_depth_near_the_contact_gives_no_3d_point() -> None:
    assert contact_point_world(_obs(depth_m=0.0), (100.0, 100.0)) is None
