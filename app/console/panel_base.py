"""What every decision panel shares: enabled only while its kind is pending, answered at most once.

A panel owns the controls of one decision kind (``DECISION_ACTIONS``). ``show_request``
enables them while a request of that kind is pending and disables them otherwise; a
click first asks the control gate (viewers cannot decide), then disables the panel and
forgets the request *before* the answer is submitted, so a double click, or a click that
was already in flight, cannot answer the next request.

**What the fields show is what is sent.** A panel whose fields the operator can edit
(``edits`` lists what differs from the request) turns its approve button into "approve with
your edits": the click sends the edited values, and the event log records the decision as
the edit it is (``edit`` or ``pick``), with a note naming the changes. A line above the
button says which of the two a click will send. Panels without editable fields say so.

**Where the pending decision is.** Each panel's folder holds a state line and a body. While
its decision is pending the body is open and the folder moves to the top of the side panel
(``pending_order``, right under the status line), so it is in view without scrolling; the
other panels fold to their state line ("Step 2: approved ..."). A new step (an ``observation``
event) resets every panel to "Nothing for step N yet" instead of leaving the last step's
content; a panel that shows events of its own (the verification images, the grasp legend)
opens again when they arrive while nothing is pending (autonomous mode).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from app.console.control import Gate
from novaplan_core.supervisor import Decision, DecisionRequest

PLACEHOLDER = np.full((24, 32, 3), 200, dtype=np.uint8)
"""Stand-in pixels for image widgets before their first data arrives (they start hidden)."""
RULE_UNEDITED = "_{label} sends the fields as shown (the planner's values); change one and it sends your edit._"
"""Line above the approve button while the fields hold the request's values."""
RULE_EDITED = "**Edited:** {changes}.  \n_{label} sends these values (logged as `{action}`)._"
"""Line above the approve button once a field differs from the request."""
FOLLOWER_STEP = 0.01
"""viser order step between a pending folder and the folders that follow it up."""
RULE_NO_FIELDS = "_Nothing to edit here: each button sends what it says._"
"""Line of the panels without editable fields."""


def _describe(decision: Decision) -> str:
    """What the state line says a decision was: its note without the "console:" prefix, else its action."""
    note = decision.note.removeprefix("console:").strip()
    if note:
        return note
    return f"{decision.action} {decision.rollout_id}" if decision.rollout_id is not None else decision.action


class KindPanel:
    """Base of the per-kind decision panels.

    Args:
        kind: The ``DecisionRequest.kind`` this panel answers.
        submit: Sends a decision to the operator session (``ConsoleApp._submit``).
        gate: Says whether a GUI event's client may decide.
    """

    CONTENT_EVENTS: frozenset[str] = frozenset()
    """Episode event kinds that give this panel something to show for the step (subclasses)."""
    TITLE = ""
    """Name of the decision in the state line, e.g. "proposal" (subclasses)."""

    def __init__(self, kind: str, submit: Callable[[Decision], None], gate: Gate):
        self.kind = kind
        self._submit = submit
        self._gate = gate
        self._request: DecisionRequest | None = None
        self._controls: list[Any] = []
        """Handles disabled whenever this kind is not pending."""
        self._answers: list[tuple[Any, Callable[[], Decision | None]]] = []
        """Each answering button and what it sends (``press``: the keyboard shortcuts)."""
        self._folder: Any = None
        self._body: Any = None
        self.state: Any = None
        """The state line (markdown): pending, answered, or nothing for this step yet."""
        self.rule: Any = None
        """The line above the approve button saying what a click sends."""
        self._approve: Any = None
        self._approve_label = ""
        self._approve_plain: Callable[[], Decision] | None = None
        self._home_order: float | None = None
        self.pending_order: float | None = None
        """viser order the folder takes while its decision is pending (None: it stays in place)."""
        self._followers: list[tuple[Any, float]] = []
        """Folders (with their home orders) that move up right after this one while it is pending."""
        self._step: int | None = None
        self._phase = "empty"
        """empty (nothing this step), content (shown, not decided here), pending, answered."""
        self._answered = ""
        self._others_pending = False

    @property
    def request(self) -> DecisionRequest | None:
        """The pending request of this panel's kind, None otherwise (or once answered)."""
        return self._request

    @property
    def phase(self) -> str:
        """``empty``, ``content``, ``pending`` or ``answered`` for the current step."""
        return self._phase

    @property
    def controls(self) -> list[Any]:
        """The handles that answer or edit this kind (disabled while it is not pending)."""
        return list(self._controls)

    @property
    def folder(self) -> Any:
        """The panel's viser folder (after ``panel_folder``)."""
        return self._folder

    @property
    def body_visible(self) -> bool:
        """True when the panel's content (below its state line) is shown."""
        return self._body is None or bool(self._body.visible)

    @contextmanager
    def panel_folder(self, gui: Any, label: str) -> Iterator[None]:
        """Build the panel inside a folder ``label``: a state line, then (in the ``with``) the body."""
        with gui.add_folder(label) as folder:
            self.state = gui.add_markdown(f"_No {self.TITLE or label.lower()} yet._")
            with gui.add_folder(None) as body:
                yield
        self._folder, self._body = folder, body
        self._home_order = float(folder.order)
        self._relayout()

    def approve_button(self, gui: Any, label: str, plain: Callable[[], Decision], **kwargs: Any) -> Any:
        """Add the approve button (after a line saying what it sends): ``plain()`` unedited, else the edit."""
        self.rule = gui.add_markdown(RULE_UNEDITED.format(label=label) if self.has_fields() else RULE_NO_FIELDS)
        self._approve_label, self._approve_plain = label, plain
        self._approve = self.button(gui.add_button(label, disabled=True, **kwargs), self._approved)
        return self._approve

    def follow(self, folder: Any) -> None:
        """Let ``folder`` (e.g. the rollout images) move up with this panel while its decision is pending."""
        self._followers.append((folder, float(folder.order)))
        self._relayout()

    def watch(self, *handles: Any) -> None:
        """Refresh the approve button's line whenever one of these fields changes."""
        for handle in handles:
            handle.on_update(lambda _event: self.refresh_rule())

    # -- the rule: what the fields show is what is sent ----------------------------------------

    def has_fields(self) -> bool:
        """True if the operator can edit what the approve button sends (subclasses)."""
        return False

    def edits(self) -> list[str]:
        """What the fields change from the pending request, one phrase each (subclasses)."""
        return []

    def edited_decision(self) -> Decision | None:
        """The decision the fields say, when they differ from the request (subclasses)."""
        return None

    def refresh_rule(self) -> None:
        """Say what the approve button sends now, and label it accordingly."""
        if self.rule is None or self._approve is None or not self.has_fields():
            return
        changes = self.edits() if self._request is not None else []
        if changes:
            edited = self.edited_decision()
            label = self.edited_label()
            text = RULE_EDITED.format(changes="; ".join(changes), label=label,
                                      action=edited.action if edited is not None else "edit")
        else:
            label = self._approve_label
            text = RULE_UNEDITED.format(label=label)
        if self.rule.content != text:
            self.rule.content = text
        if self._approve.label != label:
            self._approve.label = label

    def edited_label(self) -> str:
        """The approve button's label once a field is edited."""
        return f"{self._approve_label} with edits"

    def _approved(self) -> Decision | None:
        changes = self.edits()
        if changes:
            edited = self.edited_decision()
            if edited is None:
                return None
            note = f"console: approved with the operator's edits ({'; '.join(changes)})"
            return Decision(edited.action, rollout_id=edited.rollout_id, data=edited.data, note=note)
        return self._approve_plain() if self._approve_plain is not None else None

    # -- requests and events -----------------------------------------------------------------

    def show_request(self, request: DecisionRequest | None) -> None:
        """Enable the panel for a request of its kind, disable it for anything else."""
        if request is not None and request.step != self._step:
            self._new_step(request.step)
        self._others_pending = request is not None and request.kind != self.kind
        if request is None or request.kind != self.kind:
            if self._request is not None or self._phase == "pending":  # resolved elsewhere (API, auto, abort)
                self._phase, self._answered = "answered", self._answered or "answered outside this panel"
            self._request = None
            self.disable()
            self._relayout()
            return
        self._request = request
        self._phase, self._answered = "pending", ""
        self.fill(request)
        self.enable(request)
        self.refresh_rule()
        self._relayout()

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
        """Display an episode event (called on the UI thread); a new step resets the panel first."""
        if event.kind == "observation" and event.step != self._step:
            self._new_step(event.step)
        self.on_event(event)
        if event.kind in self.CONTENT_EVENTS and self._phase == "empty":
            self._phase = "content"
        self._relayout()

    def on_event(self, event: Any) -> None:
        """Display an episode event (subclasses)."""

    def new_step(self, step: int) -> None:
        """Forget the last step's content (subclasses put their "nothing yet" placeholders back)."""

    def _new_step(self, step: int) -> None:
        self._step = step
        self._phase, self._answered = "empty", ""
        self.new_step(step)

    def answer(self, event: Any, make: Callable[[], Decision | None]) -> None:
        """Answer the pending request with ``make()`` if the clicking client may decide."""
        if self._request is None or not self._gate(event):
            return
        decision = make()
        if decision is None:
            return
        self._request = None
        self.disable()
        self._phase = "answered"
        self._answered = _describe(decision)
        self._relayout()
        self._submit(decision)

    def button(self, handle: Any, make: Callable[[], Decision | None]) -> Any:
        """Register ``handle`` (a viser button) as a control that answers with ``make()``."""
        self._controls.append(handle)
        self._answers.append((handle, make))
        handle.on_click(lambda event: self.answer(event, make))
        return handle

    def press(self, event: Any, label: str | None = None) -> bool:
        """Press the enabled button ``label`` (None: the approve button) for ``event``'s client, as a click would.

        Returns:
            False when the panel has no such button enabled (nothing is sent).
        """
        for handle, make in self._answers:
            is_it = handle is self._approve if label is None else str(handle.label) == label
            if is_it and not handle.disabled and self._request is not None:
                self.answer(event, make)
                return True
        return False

    # -- layout ----------------------------------------------------------------------------------

    def _relayout(self) -> None:
        """State line, body shown or folded, and the folder's place, from the phase."""
        if self.state is None:
            return
        step = f"step {self._step}" if self._step is not None else "this episode"
        title = self.TITLE or self.kind
        if self._phase == "pending":
            text = f"**Pending: your decision on the {title} ({step}).**"
        elif self._phase == "answered":
            text = f"✓ {step.capitalize()}: {self._answered}."
        elif self._phase == "content":
            text = f"_{step.capitalize()}: shown for review, no decision asked._"
        else:
            text = f"_Nothing for {step} yet._"
        if self.state.content != text:
            self.state.content = text
        show = self._phase == "pending" or (self._phase == "content" and not self._others_pending)
        if self._body is not None and bool(self._body.visible) != show:
            self._body.visible = show
        if self._folder is not None and self._home_order is not None:
            order = self.pending_order if self._phase == "pending" and self.pending_order is not None \
                else self._home_order
            if float(self._folder.order) != order:
                self._folder.order = order
            for i, (folder, home) in enumerate(self._followers, start=1):
                follow = order + FOLLOWER_STEP * i if order != self._home_order else home
                if float(folder.order) != follow:
                    folder.order = follow
