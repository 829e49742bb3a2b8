"""The decision panel: E-STOP, the status line and one button per decision action.

A button is enabled only while the pending request accepts its action; clicking
any decision button disables them all at once, so a double click cannot answer
the next request by accident.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import viser

from novaplan_core.supervisor import Decision, DecisionRequest

_NO_CANDIDATES = "-"
"""Dropdown entry shown while no rollout can be picked."""


def _safety_markdown(safety: Any) -> str:
    """Markdown for a ``{ok, violations}`` safety report (dict or SafetyReport)."""
    if safety is None:
        return ""
    ok = safety.get("ok") if isinstance(safety, dict) else getattr(safety, "ok", None)
    violations = safety.get("violations", []) if isinstance(safety, dict) else getattr(safety, "violations", [])
    if ok:
        return "**Safety check:** passed"
    items = "\n".join(f"- {v}" for v in list(violations or [])) or "- (no details)"
    return f"**Safety check: FAILED** - execution is blocked\n{items}"


class DecisionPanel:
    """Buttons that answer the operator session's pending request.

    Args:
        server: The viser server to build the GUI on.
        on_decision: Called (from a viser worker thread) with the operator's answer.
        on_estop: Called when E-STOP is pressed.
        on_auto_approve: Called with the new value of the auto-approve checkbox.
        on_start: Called when "Start episode" is pressed.
        on_candidate: Called with a rollout ID when the operator selects one to inspect.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        on_decision: Callable[[Decision], None],
        on_estop: Callable[[], None],
        on_auto_approve: Callable[[bool], None],
        on_start: Callable[[], None],
        on_candidate: Callable[[int], None],
    ):
        self._on_decision = on_decision
        self._request: DecisionRequest | None = None
        gui = server.gui
        self.estop = gui.add_button(
            "E-STOP",
            color="red",
            icon=viser.Icon.HAND_STOP,
            hint="Halt the arm now and abort the episode.",
        )
        self.estop.on_click(lambda _: on_estop())
        self.status = gui.add_markdown("**Not started**")
        with gui.add_folder("Decision"):
            self.approve = gui.add_button("Approve top rollout", disabled=True, color="green")
            self.rollout = gui.add_dropdown("Rollout ID", (_NO_CANDIDATES,), disabled=True)
            self.pick = gui.add_button("Pick rollout", disabled=True)
            self.regenerate = gui.add_button("Regenerate", disabled=True)
            self.safety = gui.add_markdown("", visible=False)
            self.execute = gui.add_button("Execute motion", disabled=True, color="green")
            self.abort = gui.add_button("Abort", disabled=True, color="orange")
            self.auto_approve = gui.add_checkbox(
                "Auto-approve",
                False,
                hint="Answer every decision with its default (the top rollout; execute if safe).",
            )
            self.start = gui.add_button("Start episode", disabled=True, visible=False)
        self.approve.on_click(lambda _: self._answer(Decision("approve", note="console: approve top rollout")))
        self.pick.on_click(lambda _: self._pick())
        self.regenerate.on_click(lambda _: self._answer(Decision("regenerate", note="console")))
        self.execute.on_click(lambda _: self._answer(Decision("execute", note="console")))
        self.abort.on_click(lambda _: self._answer(Decision("abort", note="console: abort button")))
        self.auto_approve.on_update(lambda _: on_auto_approve(bool(self.auto_approve.value)))
        self.start.on_click(lambda _: on_start())
        self.rollout.on_update(lambda _: self._candidate_selected(on_candidate))
        self._decision_buttons = (self.approve, self.pick, self.regenerate, self.execute, self.abort)

    def set_status(self, markdown: str) -> None:
        """Replace the status line."""
        if self.status.content != markdown:
            self.status.content = markdown

    def show_request(self, request: DecisionRequest | None, top_rollout: int | None = None) -> None:
        """Enable exactly the buttons that answer ``request`` (all off for ``None``).

        Args:
            request: The pending request, or None when nothing is pending.
            top_rollout: The candidate to preselect in the rollout dropdown.
        """
        self._request = request
        kind = request.kind if request is not None else None
        payload = request.payload if request is not None else {}
        choosing = kind == "choose_rollout"
        ids = [int(i) for i in payload.get("rollout_ids", [])] if choosing else []
        if choosing:
            options = tuple(str(i) for i in ids) or (_NO_CANDIDATES,)
            self.rollout.options = options
            preselect = str(top_rollout) if top_rollout in ids else options[0]
            self.rollout.value = preselect  # type: ignore[misc]  # viser types the setter via its props mixin
        safety = payload.get("safety") if kind == "approve_motion" else None
        safe = (
            bool(safety.get("ok") if isinstance(safety, dict) else getattr(safety, "ok", True))
            if safety is not None
            else True
        )
        if kind == "approve_motion":
            self.safety.content = _safety_markdown(safety) or "**Safety check:** no report"
            self.safety.visible = True
        self.approve.disabled = not choosing
        self.rollout.disabled = not (choosing and ids)
        self.pick.disabled = not (choosing and ids)
        self.regenerate.disabled = not choosing
        self.execute.disabled = not (kind == "approve_motion" and safe)
        self.abort.disabled = request is None

    def show_safety(self, safety: Any) -> None:
        """Show a planned motion's safety report (before the approval request arrives)."""
        text = _safety_markdown(safety)
        self.safety.content = text
        self.safety.visible = bool(text)

    def disable_all(self) -> None:
        """Disable every decision control (after a click, on E-STOP or at the end)."""
        for button in self._decision_buttons:
            button.disabled = True
        self.rollout.disabled = True

    def set_start_available(self, available: bool) -> None:
        """Show and enable "Start episode" when no episode is running."""
        self.start.visible = available
        self.start.disabled = not available

    def _answer(self, decision: Decision) -> None:
        self.disable_all()
        self._on_decision(decision)

    def _pick(self) -> None:
        value = self.rollout.value
        if value == _NO_CANDIDATES:
            return
        self._answer(Decision("pick", rollout_id=int(value), note="console: pick rollout"))

    def _candidate_selected(self, on_candidate: Callable[[int], None]) -> None:
        value = self.rollout.value
        if value != _NO_CANDIDATES:
            on_candidate(int(value))
