"""Decision points of the closed loop and the supervisors that resolve them.

The episode runner hands a ``DecisionRequest`` to a ``Supervisor`` at each point
where a human may intervene and blocks until it answers with a ``Decision``.
``AutoSupervisor`` approves the default (headless runs); ``OperatorSession`` is
the UI-free object that the console and the HTTP API resolve from their threads.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

from novaplan_core.errors import ConfigError

DecisionKind = Literal["choose_rollout", "approve_motion"]
DECISION_ACTIONS: dict[str, tuple[str, ...]] = {
    "choose_rollout": ("approve", "pick", "regenerate", "abort"),
    "approve_motion": ("execute", "reject", "abort"),
}
"""Allowed ``Decision.action`` values per request kind."""


@dataclass(frozen=True)
class Decision:
    """A supervisor's answer."""

    action: str
    """One of ``DECISION_ACTIONS[kind]``."""
    rollout_id: int | None = None
    """For ``pick``: the grid ID chosen. (``reject`` of a motion goes back to the rollout choice.)"""
    note: str = ""
    """Free text recorded in the event log (who decided, why)."""


@dataclass(frozen=True)
class DecisionRequest:
    """What the loop waits for, with the data needed to judge it."""

    kind: DecisionKind
    step: int
    """1-based step index."""
    summary: str
    """One line for the status bar, e.g. 'choose a rollout for: ...'."""
    default: Decision
    """What the AutoSupervisor answers."""
    payload: dict = field(default_factory=dict)
    """JSON-friendly details: scores, safety report, ..."""

    def validate(self, decision: Decision) -> Decision:
        """Return ``decision`` if it is allowed here, else raise ConfigError naming the choices."""
        allowed = DECISION_ACTIONS[self.kind]
        if decision.action not in allowed:
            raise ConfigError(f"decision {decision.action!r} is not valid for {self.kind}; allowed: {allowed}")
        if decision.action == "pick":
            ids = self.payload.get("rollout_ids", [])
            if decision.rollout_id not in ids:
                raise ConfigError(f"rollout_id={decision.rollout_id!r} is not a candidate; candidates: {ids}")
        return decision


class Supervisor(Protocol):
    """Resolves decision requests; may block."""

    def decide(self, request: DecisionRequest) -> Decision: ...


class AutoSupervisor:
    """Approves every default: the top-ranked rollout, execute when the safety check passed."""

    def decide(self, request: DecisionRequest) -> Decision:
        return request.default


class OperatorSession:
    """A pending-decision mailbox shared by UI threads and the episode thread.

    ``decide`` (episode thread) publishes the request and waits; ``submit`` (UI
    thread) answers it. ``abort`` answers any pending and future request with
    ``abort``. Listeners are called with the request when one becomes pending and
    with ``None`` when it is resolved.
    """

    def __init__(self, auto_approve: bool = False):
        self._cond = threading.Condition()
        self._pending: DecisionRequest | None = None
        self._answer: Decision | None = None
        self._aborted = False
        self.auto_approve = auto_approve
        self.listeners: list[Callable[[DecisionRequest | None], None]] = []

    @property
    def pending(self) -> DecisionRequest | None:
        with self._cond:
            return self._pending

    def decide(self, request: DecisionRequest) -> Decision:
        with self._cond:
            if self._aborted:
                return Decision("abort", note="session aborted")
            if self.auto_approve:
                return request.default
            self._pending, self._answer = request, None
        self._notify(request)
        with self._cond:
            while self._answer is None and not self._aborted:
                self._cond.wait(timeout=0.5)
                if self.auto_approve and self._answer is None:
                    self._answer = request.default
            answer = self._answer if self._answer is not None else Decision("abort", note="session aborted")
            self._pending = None
        self._notify(None)
        return answer

    def submit(self, decision: Decision) -> Decision:
        """Answer the pending request; raises ConfigError if none is pending or it is invalid."""
        with self._cond:
            if self._pending is None:
                raise ConfigError("no decision is pending")
            self._answer = self._pending.validate(decision)
            self._cond.notify_all()
            return self._answer

    def abort(self) -> None:
        with self._cond:
            self._aborted = True
            self._cond.notify_all()

    def set_auto_approve(self, value: bool) -> None:
        with self._cond:
            self.auto_approve = value
            self._cond.notify_all()

    def _notify(self, request: DecisionRequest | None) -> None:
        for cb in list(self.listeners):
            try:
                cb(request)
            except Exception:  # a broken viewer must not stall the robot loop
                pass
