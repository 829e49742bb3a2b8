"""What every decision panel shares: enabled only while its kind is pending, answered at most once.

A panel owns the controls of one decision kind (``DECISION_ACTIONS``). ``show_request``
enables them while a request of that kind is pending and disables them otherwise; a
click first asks the control gate (viewers cannot decide), then disables the panel and
forgets the request *before* the answer is submitted, so a double click, or a click that
was already in flight, cannot answer the next request.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from app.console.control import Gate
from novaplan_core.supervisor import Decision, DecisionRequest

PLACEHOLDER = np.full((24, 32, 3), 200, dtype=np.uint8)
"""Stand-in pixels for image widgets before their first data arrives (they start hidden)."""


class KindPanel:
    """Base of the per-kind decision panels.

    Args:
        kind: The ``DecisionRequest.kind`` this panel answers.
        submit: Sends a decision to the operator session (``ConsoleApp._submit``).
        gate: Says whether a GUI event's client may decide.
    """

    def __init__(self, kind: str, submit: Callable[[Decision], None], gate: Gate):
        self.kind = kind
        self._submit = submit
        self._gate = gate
        self._request: DecisionRequest | None = None
        self._controls: list[Any] = []
        """Handles disabled whenever this kind is not pending."""

    @property
    def request(self) -> DecisionRequest | None:
        """The pending request of this panel's kind, None otherwise (or once answered)."""
        return self._request

    def show_request(self, request: DecisionRequest | None) -> None:
        """Enable the panel for a request of its kind, disable it for anything else."""
        if request is None or request.kind != self.kind:
            self._request = None
            self.disable()
            return
        self._request = request
        self.fill(request)
        self.enable(request)

    def fill(self, request: DecisionRequest) -> None:
        """Put the request's payload into the panel's widgets (subclasses)."""

    def enable(self, request: DecisionRequest) -> None:
        """Enable the controls that can answer ``request`` (default: all of them)."""
        for handle in self._controls:
            handle.disabled = False

    def disable(self) -> None:
        """Disable every control of the panel."""
        for handle in self._controls:
            handle.disabled = True

    def show_event(self, event: Any) -> None:
        """Display an episode event (subclasses; called on the UI thread)."""

    def answer(self, event: Any, make: Callable[[], Decision | None]) -> None:
        """Answer the pending request with ``make()`` if the clicking client may decide."""
        if self._request is None or not self._gate(event):
            return
        decision = make()
        if decision is None:
            return
        self._request = None
        self.disable()
        self._submit(decision)

    def button(self, handle: Any, make: Callable[[], Decision | None]) -> Any:
        """Register ``handle`` (a viser button) as a control that answers with ``make()``."""
        self._controls.append(handle)
        handle.on_click(lambda event: self.answer(event, make))
        return handle
