"""The decision panel: E-STOP, the status line, Abort, and the rollout and motion decisions.

E-STOP is always visible and works from every browser (stopping the arm is never
withheld from someone watching it). Abort answers whatever is pending. The rollout
(``choose_rollout``) and motion (``approve_motion``) panels follow ``KindPanel``: a
control is enabled only while the pending request accepts its action, and a click
disables the panel before the answer is sent, so a double click cannot answer the
next request by accident.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import viser

from app.console.control import ControlGate, Gate
from app.console.panel_base import KindPanel
from novaplan_core.supervisor import Decision, DecisionRequest

_NO_CANDIDATES = "-"
"""Dropdown entry shown while no rollout can be picked."""
DEFAULT_MORE = 4
"""Candidates the "More rollouts" count starts at."""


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
    """E-STOP, the status line, Abort, auto-approve and "Start episode".

    Args:
        server: The viser server to build the GUI on.
        on_decision: Called (from a viser worker thread) with the operator's answer.
        on_estop: Called when E-STOP is pressed.
        on_auto_approve: Called with the new value of the auto-approve checkbox.
        on_start: Called when "Start episode" is pressed.
        gate: Says whether a GUI event's client may decide (None: everyone may).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        on_decision: Callable[[Decision], None],
        on_estop: Callable[[], None],
        on_auto_approve: Callable[[bool], None],
        on_start: Callable[[], None],
        gate: Gate | None = None,
        on_pause: Callable[[bool], None] | None = None,
    ):
        self._on_decision = on_decision
        self._on_pause = on_pause
        self._gate: Gate = gate or (lambda _event: True)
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
        self.control_order = self.status.order + 0.7
        """viser order for the per-client "Control" folder, just below the status."""
        with gui.add_folder("Decision"):
            self.abort = gui.add_button("Abort", disabled=True, color="orange",
                                        hint="Answer the pending decision with abort: the episode ends.")
            self.auto_approve = gui.add_checkbox(
                "Autonomous (auto-approve)",
                False,
                hint="Autonomous mode: answer every decision with its default (the planner's choice; execute if "
                     "safe). Untick for supervised mode (every decision waits for you).",
            )
            self.pause = gui.add_button("Pause motion", icon=viser.Icon.PLAYER_PAUSE,
                                        hint="Hold the arm where it is (the motion resumes where it stopped).")
            self.start = gui.add_button("Start episode", disabled=True, visible=False)
        self.pending_order = self.status.order + 0.6
        """viser order of a pending decision's folder: right under the status line (above Control, Goal and
        this folder), so that it is in view without scrolling."""
        self.abort.on_click(self._abort_clicked)
        self.pause.on_click(self._pause_clicked)
        self.auto_approve.on_update(lambda event: self._auto_changed(event, on_auto_approve))
        self.start.on_click(lambda event: on_start() if self._gate(event) else None)

    def set_status(self, markdown: str) -> None:
        """Replace the status line."""
        if self.status.content != markdown:
            self.status.content = markdown

    def show_request(self, request: DecisionRequest | None) -> None:
        """Enable Abort while anything is pending."""
        self._request = request
        self.abort.disabled = request is None

    def disable_all(self) -> None:
        """Disable Abort (on E-STOP or at the end)."""
        self._request = None
        self.abort.disabled = True

    def set_start_available(self, available: bool) -> None:
        """Show and enable "Start episode" when no episode is running."""
        self.start.visible = available
        self.start.disabled = not available

    def _pause_clicked(self, event: Any) -> None:
        if self._on_pause is None or not self._gate(event):
            return
        paused = self.pause.label == "Pause motion"
        self._on_pause(paused)
        self.pause.label = "Resume motion" if paused else "Pause motion"
        self.pause.icon = viser.Icon.PLAYER_PLAY if paused else viser.Icon.PLAYER_PAUSE

    def _abort_clicked(self, event: Any) -> None:
        if self._request is None or not self._gate(event):
            return
        self._request = None
        self.abort.disabled = True
        self._on_decision(Decision("abort", note="console: abort button"))

    def _auto_changed(self, event: Any, on_auto_approve: Callable[[bool], None]) -> None:
        if self._gate(event):
            on_auto_approve(bool(self.auto_approve.value))
        else:  # a viewer ticked it: put it back (this comes back here as a server-side update)
            self.auto_approve.value = not self.auto_approve.value  # type: ignore[misc]  # viser's setter


class RolloutChoicePanel(KindPanel):
    """Approve the top rollout, pick or rescore another, ask for more, or regenerate (``choose_rollout``).

    Approve sends what the "Rollout ID" field shows: another candidate selected there is picked
    (``KindPanel``). "More count" goes with "More rollouts" only.
    """

    TITLE = "rollout choice"

    def __init__(self, server: viser.ViserServer, *, submit: Callable[[Decision], None], gate: Gate,
                 on_candidate: Callable[[int], None], control: ControlGate | None = None):
        super().__init__("choose_rollout", submit, gate)
        self._top: int | None = None
        self._preselected: str | None = None
        self._filled_step: int | None = None
        gui = server.gui
        with self.panel_folder(gui, "Rollout choice"):
            self.approve = self.approve_button(gui, "Approve top rollout",
                                               lambda: Decision("approve", note="console: approve top rollout"),
                                               color="green")
            self.rollout = gui.add_dropdown("Rollout ID", (_NO_CANDIDATES,), disabled=True)
            self.pick = self.button(gui.add_button("Pick rollout", disabled=True), lambda: self._selected("pick"))
            self.rescore = self.button(gui.add_button("Rescore selected", disabled=True),
                                       lambda: self._selected("rescore"))
            self.count = gui.add_number("More count", DEFAULT_MORE, min=1, max=16, step=1, disabled=True)
            self.more = self.button(gui.add_button("More rollouts", disabled=True), self._more)
            self.regenerate = self.button(gui.add_button("Regenerate", disabled=True),
                                          lambda: Decision("regenerate", note="console"))
        self._controls += [self.rollout, self.count]
        if control is not None:
            control.guard(self.count)
        self.rollout.on_update(lambda _: self._candidate_selected(on_candidate))
        self.watch(self.rollout)

    def has_fields(self) -> bool:
        return True

    def edits(self) -> list[str]:
        value = str(self.rollout.value)
        if self._request is None or self._preselected is None or value in (self._preselected, _NO_CANDIDATES):
            return []
        return [f"rollout {self._preselected} → {value}"]

    def edited_decision(self) -> Decision | None:
        return self._selected("pick")

    def edited_label(self) -> str:
        return f"Approve rollout {self.rollout.value}"

    def set_top(self, rollout_id: int | None) -> None:
        """The candidate to preselect in the dropdown (the best-scored one)."""
        self._top = rollout_id

    def fill(self, request: DecisionRequest) -> None:
        payload = request.payload
        ids = [int(i) for i in payload.get("rollout_ids", [])]
        options = tuple(str(i) for i in ids) or (_NO_CANDIDATES,)
        # Asked again in the same step (after a rescore or more rollouts): the operator's selection stays.
        kept = str(self.rollout.value) if request.step == self._filled_step else None
        self._filled_step = request.step
        self._preselected = None  # the fills below call the watcher
        self.rollout.options = options
        default_id = request.default.rollout_id
        preselect = default_id if default_id in ids else self._top
        planner = str(preselect) if preselect in ids else options[0]
        self.rollout.value = kept if kept in options else planner  # type: ignore[misc]
        self._preselected = planner
        if payload.get("max_more"):
            self.count.max = int(payload["max_more"])

    def enable(self, request: DecisionRequest) -> None:
        has_ids = bool(request.payload.get("rollout_ids"))
        self.approve.disabled = False
        self.regenerate.disabled = False
        self.more.disabled = False
        self.count.disabled = False
        for handle in (self.rollout, self.pick, self.rescore):
            handle.disabled = not has_ids

    def _selected(self, action: str) -> Decision | None:
        value = self.rollout.value
        if value == _NO_CANDIDATES:
            return None
        return Decision(action, rollout_id=int(value), note=f"console: {action} rollout")

    def _more(self) -> Decision:
        n = max(1, int(round(float(self.count.value))))
        return Decision("more", data={"count": n}, note=f"console: {n} more rollouts")

    def _candidate_selected(self, on_candidate: Callable[[int], None]) -> None:
        value = self.rollout.value
        if value != _NO_CANDIDATES:
            on_candidate(int(value))


class MotionPanel(KindPanel):
    """Execute or reject the planned motion (``approve_motion``), with its safety report."""

    TITLE = "motion"
    CONTENT_EVENTS = frozenset({"trajectory_planned"})

    def __init__(self, server: viser.ViserServer, *, submit: Callable[[Decision], None], gate: Gate):
        super().__init__("approve_motion", submit, gate)
        gui = server.gui
        with self.panel_folder(gui, "Motion"):
            self.safety = gui.add_markdown("", visible=False)
            self.ghost = gui.add_checkbox("Show ghost arm", True,
                                          hint="Translucent stick figures of the arm where the planned motion "
                                               "grasps and releases (display only).")
            self.execute = self.approve_button(gui, "Execute motion", lambda: Decision("execute", note="console"),
                                               color="green")
            self.reject = self.button(gui.add_button("Reject motion", disabled=True),
                                      lambda: Decision("reject", note="console: motion rejected"))

    def fill(self, request: DecisionRequest) -> None:
        safety = request.payload.get("safety")
        self.safety.content = _safety_markdown(safety) or "**Safety check:** no report"
        self.safety.visible = True

    def new_step(self, step: int) -> None:
        self.safety.visible = False

    def enable(self, request: DecisionRequest) -> None:
        safety = request.payload.get("safety")
        safe = (bool(safety.get("ok") if isinstance(safety, dict) else getattr(safety, "ok", True))
                if safety is not None else True)
        self.execute.disabled = not safe
        self.reject.disabled = False

    def show_safety(self, safety: Any) -> None:
        """Show a planned motion's safety report (before the approval request arrives)."""
        text = _safety_markdown(safety)
        self.safety.content = text
        self.safety.visible = bool(text)
