"""Keyboard shortcuts, the rollout choice kept across a rescore, and the viewer's video recorder.

A real viser server (no client) hosts the panels; key presses and clicks are simulated by
calling the handlers with event stand-ins that carry a ``client_id``, as viser's do.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import viser

from app.console.control import ControlGate, answer_gate
from app.console.decision_panel import MotionPanel, RolloutChoicePanel
from app.console.panel_base import KindPanel
from app.console.proposal_panel import ProposalPanel
from app.console.rollout_viewer import RecordingImaginer
from app.console.shortcuts import Shortcuts
from novaplan_core.supervisor import Decision, DecisionRequest

TOKEN = "console-shortcut-token-0123456789"
CONTROLLER, VIEWER = 3, 4


@dataclass
class _Event:
    client_id: int | None
    client: Any = None


@pytest.fixture(scope="module")
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _rollout_request(step: int = 1) -> DecisionRequest:
    return DecisionRequest(kind="choose_rollout", step=step, summary="", default=Decision("approve", rollout_id=2),
                           payload={"rollout_ids": [0, 1, 2], "max_more": 16})


def test_shortcuts_answer_for_the_controller_only_and_estop_for_everyone(server) -> None:
    gate = ControlGate(server, TOKEN)
    gate.take(CONTROLLER, TOKEN)
    sent: list[Decision] = []
    gated = lambda e: answer_gate(gate, e)  # noqa: E731
    proposal = ProposalPanel(server, submit=sent.append, gate=gated, control=gate)
    rollout = RolloutChoicePanel(server, submit=sent.append, gate=gated, on_candidate=lambda rid: None, control=gate)
    motion = MotionPanel(server, submit=sent.append, gate=gated)
    panels: dict[str, KindPanel] = {p.kind: p for p in (proposal, rollout, motion)}
    stops: list[int] = []
    keys = Shortcuts(server, lambda: panels, gate, lambda: stops.append(1), lambda k: None)
    assert "Alt+A" in keys.listing.content and "Alt+E" in keys.listing.content

    request = DecisionRequest(kind="review_proposal", step=1, summary="", default=Decision("approve"),
                              payload={"proposals": [{"action": "Stack blue on red.", "track_object": "blue block"}],
                                       "mode": "greedy"})
    for p in panels.values():
        p.show_request(request)
    assert not keys.approve(_Event(VIEWER)) and sent == []
    assert not keys.reject(_Event(CONTROLLER)), "a proposal has no reject"
    assert keys.approve(_Event(CONTROLLER)) and [d.action for d in sent] == ["approve"]
    assert not keys.approve(_Event(CONTROLLER)), "answered: a second press sends nothing"

    for p in panels.values():
        p.show_request(_rollout_request())
    assert rollout.rollout.value == "2"
    assert not keys.next_candidate(_Event(VIEWER)) and rollout.rollout.value == "2"
    assert keys.next_candidate(_Event(CONTROLLER)) and rollout.rollout.value == "0"
    assert keys.approve(_Event(CONTROLLER))
    assert (sent[-1].action, sent[-1].rollout_id) == ("pick", 0), "Alt+A sends what the field shows"

    motion_request = DecisionRequest(kind="approve_motion", step=1, summary="", default=Decision("execute"),
                                     payload={"safety": {"ok": True, "violations": []}})
    for p in panels.values():
        p.show_request(motion_request)
    assert keys.reject(_Event(CONTROLLER)) and sent[-1].action == "reject"

    estop: Any = keys.commands["estop"]._impl.trigger_cb[0]
    estop(_Event(VIEWER))  # what viser calls on the hotkey, from a viewer
    assert stops == [1]


def test_the_rollout_id_stays_on_the_operators_choice_after_a_rescore(server) -> None:
    sent: list[Decision] = []
    panel = RolloutChoicePanel(server, submit=sent.append, gate=lambda e: True, on_candidate=lambda rid: None)
    panel.show_request(_rollout_request())
    panel.rollout.value = "0"  # type: ignore[misc]  # viser's setter
    panel.answer(_Event(None), lambda: panel._selected("rescore"))
    panel.show_request(_rollout_request())  # asked again after the rescore, same step
    assert panel.rollout.value == "0", "the Rollout ID jumped back to the top rollout"
    assert panel._approve.label == "Approve rollout 0" and panel.edits() == ["rollout 2 → 0"]
    panel.show_request(_rollout_request(step=2))  # a new step starts from the planner's choice
    assert panel.rollout.value == "2"


def test_the_recorder_maps_the_last_imagined_rollouts_to_the_newest_ids() -> None:
    made: list[int] = []

    def imagine(obs, state, proposal, seed, **kw):
        made.append(seed)
        return SimpleNamespace(seed=seed, frames=np.full((3, 2, 2, 3), seed % 256, np.uint8))

    rec = RecordingImaginer(SimpleNamespace(name="sim", imagine=imagine, max_workers=lambda: 2))
    assert rec.max_workers() == 2 and rec.name == "sim"
    rec.imagine(None, None, None, 7)  # a beam-search imagination before the batch
    for seed in (12, 10, 11):  # finishing order is not seed order
        rec.imagine(None, None, None, seed)
    first = rec.take_batch([0, 1, 2])
    assert {k: int(v[0, 0, 0, 0]) for k, v in first.items()} == {0: 10, 1: 11, 2: 12}
    assert rec.take_batch([0, 1, 2]) == {}, "a rescore imagines nothing"
    rec.imagine(None, None, None, 60)
    more = rec.take_batch([0, 1, 2, 3])
    assert list(more) == [3] and int(more[3][0, 0, 0, 0]) == 60
