"""Keyboard shortcuts for the controlling operator, as viser commands (its command palette's hotkeys).

Alt+A approves the pending decision (what its approve button sends, edits included),
Alt+R rejects it where a decision can be rejected (the motion, the verification as a
failure, the rollout batch by regenerating), Alt+N selects the next candidate (the next
rollout ID, or the next-best grasp), and Alt+E is E-STOP. The first three answer only
for the controlling browser (the same gate as a click); E-STOP works from every browser,
as its button does. Each shortcut is also in viser's command palette (Cmd/Ctrl+K).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import viser

from app.console.control import ControlGate, answer_gate
from app.console.panel_base import KindPanel

log = logging.getLogger(__name__)

REJECT_BUTTON = {
    "approve_motion": "Reject motion",
    "confirm_verification": "Mark failure",
    "choose_rollout": "Regenerate",
}
"""Which button Alt+R presses, per pending decision kind."""
SHORTCUTS_MARKDOWN = (
    "**Keyboard** (controller): **Alt+A** approve · **Alt+R** reject (motion, verification, rollouts: "
    "regenerate) · **Alt+N** next candidate · **Alt+E** E-STOP (everyone) · Cmd/Ctrl+K lists them"
)
"""The line listing the shortcuts, shown under the status line."""


def _discarding(answer: Callable[[Any], bool]) -> Callable[[Any], None]:
    """A command callback running ``answer`` (whose True/False only the tests read)."""
    def run(event: Any) -> None:
        answer(event)
    return run


class Shortcuts:
    """Registers the hotkeys and answers them.

    Args:
        server: the viser server (commands for every client).
        panels: the decision panels by kind (the pending one answers).
        control: who may decide.
        estop: what E-STOP does.
        next_grasp: given the current grasp index, the next-best kept one (None: none).
        order: viser order of the line listing the shortcuts.
    """

    def __init__(self, server: viser.ViserServer, panels: Callable[[], dict[str, KindPanel]], control: ControlGate,
                 estop: Callable[[], None], next_grasp: Callable[[int], int | None], *, order: float | None = None):
        self._panels = panels
        self._control = control
        self._estop = estop
        self._next_grasp = next_grasp
        self.listing = server.gui.add_markdown(SHORTCUTS_MARKDOWN, order=order)
        gui = server.gui
        self.commands = {
            "approve": gui.add_command("Approve the pending decision", hotkey="A", modifier="alt"),
            "reject": gui.add_command("Reject the pending decision", hotkey="R", modifier="alt"),
            "next": gui.add_command("Next candidate", hotkey="N", modifier="alt"),
            "estop": gui.add_command("E-STOP", hotkey="E", modifier="alt",
                                     description="Halt the arm now and abort the episode (every browser)."),
        }
        self.commands["approve"].on_trigger(_discarding(self.approve))
        self.commands["reject"].on_trigger(_discarding(self.reject))
        self.commands["next"].on_trigger(_discarding(self.next_candidate))
        self.commands["estop"].on_trigger(lambda _event: self._estop())

    def _pending(self) -> KindPanel | None:
        for panel in self._panels().values():
            if panel.request is not None:
                return panel
        return None

    def approve(self, event: Any) -> bool:
        """Alt+A: the pending panel's approve button, for the controller only; True if something was sent."""
        panel = self._pending()
        return panel is not None and answer_gate(self._control, event) and panel.press(event)

    def reject(self, event: Any) -> bool:
        """Alt+R: the pending panel's reject button (``REJECT_BUTTON``), controller only."""
        panel = self._pending()
        label = REJECT_BUTTON.get(panel.kind) if panel is not None else None
        return (panel is not None and label is not None and answer_gate(self._control, event)
                and panel.press(event, label))

    def next_candidate(self, event: Any) -> bool:
        """Alt+N: select the next rollout ID or the next-best grasp in the pending panel's field."""
        panel = self._pending()
        if panel is None or not answer_gate(self._control, event):
            return False
        if panel.kind == "choose_rollout":
            field = getattr(panel, "rollout", None)
            options = [str(o) for o in getattr(field, "options", ())]
            if field is None or str(field.value) not in options or len(options) < 2:
                return False
            field.value = options[(options.index(str(field.value)) + 1) % len(options)]
            return True
        if panel.kind == "choose_grasp":
            field = getattr(panel, "index", None)
            if field is None or field.disabled:
                return False
            nxt = self._next_grasp(int(round(float(field.value))))
            if nxt is None:
                return False
            field.value = nxt
            return True
        return False
