"""Decision points of the closed loop and the supervisors that resolve them.

The episode runner hands a ``DecisionRequest`` to a ``Supervisor`` at each point
where a human may intervene and blocks until it answers with a ``Decision``.
``AutoSupervisor`` approves the default (headless runs); ``OperatorSession`` is
the UI-free object that the console and the HTTP API resolve from their threads.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from novaplan_core.errors import ConfigError

DecisionKind = Literal["review_proposal", "choose_rollout", "choose_flow", "choose_grasp", "approve_motion",
                       "confirm_verification", "review_recovery"]
DECISION_ACTIONS: dict[str, tuple[str, ...]] = {
    "review_proposal": ("approve", "edit", "abort"),
    "choose_rollout": ("approve", "pick", "rescore", "more", "regenerate", "abort"),
    "choose_flow": ("approve", "force_object", "force_hand", "abort"),
    "choose_grasp": ("approve", "pick", "abort"),
    "approve_motion": ("execute", "reject", "abort"),
    "confirm_verification": ("confirm", "override_success", "override_failure", "abort"),
    "review_recovery": ("approve", "edit", "abort"),
}
"""Allowed ``Decision.action`` values per request kind, in the loop's order within a step:

* ``review_proposal``: the next action(s). ``edit`` carries ``data["proposals"]`` (a list of
  ``{action, track_object, target_object?}``) and optionally ``data["mode"]`` (``greedy`` or
  ``strategic``); the first proposal is executed (greedy) or all seed the beam search (strategic).
* ``choose_rollout``: ``pick`` a grid ID, ``rescore`` one (``rollout_id``; scored again, then asked
  again), ``more`` (``data["count"]`` more candidates added to the grid), ``regenerate`` (a new batch).
* ``choose_flow``: the object/hand switch; ``force_object`` / ``force_hand`` override it.
* ``choose_grasp``: ``pick`` carries ``data["grasp_index"]``, a candidate that passed the filters.
* ``approve_motion``: ``reject`` goes back to the rollout choice with that rollout set aside.
* ``confirm_verification``: the critic's verdict; the overrides set the step's outcome.
* ``review_recovery``: ``edit`` may carry ``data["mode"]`` (``grasp`` | ``non_prehensile``),
  ``data["contact_px"]`` ([u, v], the red star), ``data["prompt"]`` (prompt P) and ``data["finger"]``.
"""


@dataclass(frozen=True)
class Decision:
    """A supervisor's answer."""

    action: str
    """One of ``DECISION_ACTIONS[kind]``."""
    rollout_id: int | None = None
    """For ``pick``: the grid ID chosen. (``reject`` of a motion goes back to the rollout choice.)"""
    note: str = ""
    """Free text recorded in the event log (who decided, why)."""
    data: Mapping[str, Any] = field(default_factory=dict)
    """The override's details, per kind (see ``DECISION_ACTIONS``); JSON-friendly."""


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
    check: Callable[[Decision], None] | None = field(default=None, compare=False, repr=False)
    """Validates an override's ``data`` against what only the loop knows (raises ConfigError)."""

    def validate(self, decision: Decision) -> Decision:
        """Return ``decision`` if it is allowed here, else raise ConfigError naming the choices."""
        allowed = DECISION_ACTIONS[self.kind]
        if decision.action not in allowed:
            raise ConfigError(f"decision {decision.action!r} is not valid for {self.kind}; allowed: {allowed}")
        if not isinstance(decision.data, Mapping):
            raise ConfigError(f"decision data must be a mapping, got {type(decision.data).__name__}")
        if self.kind == "choose_rollout" and decision.action in ("pick", "rescore"):
            ids = self.payload.get("rollout_ids", [])
            if decision.rollout_id not in ids:
                raise ConfigError(f"rollout_id={decision.rollout_id!r} is not a candidate; candidates: {ids}")
        if self.check is not None and decision.action not in ("approve", "abort", "execute", "confirm"):
            self.check(decision)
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
