"""The console's one-line answer to "what is the system doing, and what does it wait for?".

``ConsoleStatus`` folds episode events and operator-session requests into a short
markdown text, with a line of per-rollout progress while candidates are being
imagined. It holds no viser state, so it can be read from any thread (the HTTP API
or a test can show the same line the console shows). ``RolloutProgressView`` draws
the same rollout progress into a viser progress bar, on the UI thread.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from novaplan_core.planning.rollout_pool import TERMINAL_STATES
from novaplan_core.supervisor import DecisionRequest

if TYPE_CHECKING:
    from novaplan_core.planning.loop import EpisodeEvent
    from novaplan_core.planning.rollout_pool import RolloutProgress

_ACTIVITY: dict[str, str] = {
    "observation": "Observed the scene; proposing and imagining rollouts...",
    "rollouts_scored": "Rollouts scored.",
    "grounded": "Grounded the chosen rollout; planning the motion...",
    "trajectory_planned": "Motion planned.",
    "tick": "Executing the motion...",
    "executed": "Motion executed; verifying the result...",
}
"""What the system is busy with after each event kind that needs no data to describe."""

_WAITING: dict[str, str] = {
    "review_proposal": "approve the proposed action, edit it or abort",
    "choose_rollout": "approve the top rollout, pick, rescore, ask for more, regenerate or abort",
    "choose_flow": "keep the chosen flow, force object or hand flow, or abort",
    "choose_grasp": "keep the chosen grasp, pick another or abort",
    "approve_motion": "execute the planned motion, reject it or abort",
    "confirm_verification": "confirm the critic's verdict, mark success or failure, or abort",
    "review_recovery": "approve the recovery, edit it (star, finger, prompt, mode) or abort",
}
"""What the operator is asked to do for each decision kind."""

ROLLOUT_GLYPHS: dict[str, str] = {"queued": "·", "running": "▶", "done": "✓", "failed": "✗", "cancelled": "-"}
"""One character per rollout state in the progress line."""


@dataclass(frozen=True)
class BatchProgress:
    """Where the batch of candidate rollouts being imagined is."""

    done: int
    """Rollouts that have arrived."""
    total: int
    """Rollouts in the batch."""
    fraction: float
    """Mean completion of the batch's rollouts, [0, 1]."""
    glyphs: str
    """One ``ROLLOUT_GLYPHS`` character per rollout, in rollout order."""


class ConsoleStatus:
    """Thread-safe status line built from episode events and pending decisions."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._step = 0
        self._activity = "Starting the episode..."
        self._pending: DecisionRequest | None = None
        self._note = ""
        self._stopped = False
        self._finished = False
        self._error = ""
        self._batch: list[RolloutProgress | None] = []

    @property
    def step(self) -> int:
        """The 1-based step the episode is in (0 before the first)."""
        with self._lock:
            return self._step

    @property
    def finished(self) -> bool:
        """True once the episode has ended (done, error or E-STOP)."""
        with self._lock:
            return self._finished or self._stopped

    @property
    def rollout_progress(self) -> BatchProgress | None:
        """The batch being imagined, or None when no batch is in progress."""
        with self._lock:
            return self._batch_progress()

    def _batch_progress(self) -> BatchProgress | None:
        batch = self._batch
        if not batch or all(p is not None and p.state in TERMINAL_STATES for p in batch):
            return None
        fractions = [0.0 if p is None else (1.0 if p.state == "done" else p.fraction) for p in batch]
        return BatchProgress(
            done=sum(1 for p in batch if p is not None and p.state == "done"), total=len(batch),
            fraction=sum(fractions) / len(batch),
            glyphs="".join(ROLLOUT_GLYPHS[p.state if p is not None else "queued"] for p in batch),
        )

    def _on_rollout_progress(self, p: RolloutProgress) -> None:
        if len(self._batch) != p.total or (p.state == "queued" and p.index == 0):
            self._batch = [None] * p.total
        self._batch[p.index] = p

    def on_event(self, event: EpisodeEvent) -> None:
        """Fold one episode event into the activity text."""
        with self._lock:
            self._step = max(self._step, int(event.step))
            data = event.data
            if event.kind == "rollout_progress":
                self._on_rollout_progress(data["progress"])
                return
            if event.kind not in ("rollout_generated", "tick"):
                self._batch = []  # any other stage means the batch is over
            if event.kind in _ACTIVITY:
                if event.kind == "tick" and self._activity == _ACTIVITY["tick"]:
                    return
                self._activity = _ACTIVITY[event.kind]
                if event.kind == "trajectory_planned":
                    self._activity += " " + _safety_phrase(data.get("safety"))
            elif event.kind == "rollout_generated":
                self._activity = f"Imagined rollout {int(data.get('index', 0)) + 1} of {data.get('total', '?')}..."
            elif event.kind == "verified":
                verdict = "succeeded" if data.get("success") else "failed"
                reason = str(data.get("reason", "")).strip()
                self._activity = f"Verification: step {verdict}" + (f" ({reason})." if reason else ".")
            elif event.kind == "step_done":
                verdict = "succeeded" if data.get("success") else "failed"
                self._activity = f"Step {event.step} {verdict}; observing again..."
            elif event.kind == "episode_done":
                self._finished = True
                verdict = "succeeded" if data.get("success") else "did not succeed"
                self._activity = (
                    f"Episode finished: {verdict}, {data.get('steps_completed', '?')} step(s) completed."
                    + (f" {self._error}" if self._error else "")
                )
            elif event.kind in ("error", "aborted"):
                self._finished = True
                message = str(data.get("message", "unknown error"))
                if event.kind == "aborted":
                    self._error = f"Aborted: {message.partition(':')[2].strip() or 'by the operator'}"
                else:
                    self._error = f"Error: {message}"
                self._activity = self._error
            self._note = ""

    def on_request(self, request: DecisionRequest | None) -> None:
        """Record the pending decision (``None`` once it is resolved)."""
        with self._lock:
            if self._stopped:
                return
            self._pending = request
            if request is not None:
                self._step = max(self._step, int(request.step))
            else:
                self._activity = "Decision received; working..."

    def on_stop(self, reason: str) -> None:
        """Mark the episode as stopped by the operator (E-STOP)."""
        with self._lock:
            self._stopped = True
            self._pending = None
            self._activity = reason

    def on_episode_end(self, message: str) -> None:
        """Mark the episode thread as ended, unless an event already said how."""
        with self._lock:
            if not (self._finished or self._stopped):
                self._activity = message
            self._finished = True
            self._pending = None

    def set_note(self, note: str) -> None:
        """Show a transient remark under the status (e.g. a refused click)."""
        with self._lock:
            self._note = note

    @property
    def text(self) -> str:
        """Markdown: the step, what the system does, and what it waits for."""
        with self._lock:
            head = f"**Step {self._step}**" if self._step else "**Not started**"
            if self._stopped:
                body = f"**E-STOP** - {self._activity}"
            elif self._pending is not None:
                what = _WAITING.get(self._pending.kind, self._pending.kind)
                body = f"**Waiting for you:** {what}.  \n{self._pending.summary}"
                advice = _default_advice(self._pending)
                if advice:
                    body += f"  \n{advice}"
            else:
                body = self._activity
                batch = self._batch_progress()
                if batch is not None:
                    body += f"  \nRollouts {batch.done}/{batch.total} {batch.glyphs}"
            note = f"  \n_{self._note}_" if self._note else ""
            return f"{head} - {body}{note}"


def _safety_phrase(safety: object) -> str:
    """'Safety check passed.' or the violations, from a SafetyReport-like object or dict."""
    if safety is None:
        return ""
    ok = safety.get("ok") if isinstance(safety, dict) else getattr(safety, "ok", None)
    violations = safety.get("violations", []) if isinstance(safety, dict) else getattr(safety, "violations", [])
    if ok:
        return "Safety check passed."
    listed = "; ".join(str(v) for v in list(violations or [])[:3])
    return f"Safety check FAILED: {listed or 'no details'}."


def _default_advice(request: DecisionRequest) -> str:
    """Return a warning when the request's default is not the obvious "go ahead", else ""."""
    if request.kind == "choose_rollout" and request.default.action != "approve":
        return f"No candidate passed the rubric; the default is to {request.default.action}."
    if request.kind == "approve_motion" and request.default.action != "execute":
        return f"The safety check failed; the default is to {request.default.action}."
    return ""


class RolloutProgressView:
    """A viser progress bar showing ``ConsoleStatus.rollout_progress`` (hidden between batches).

    Args:
        gui: a viser ``GuiApi`` (``server.gui``).
        status: the status the bar follows.
        order: viser order of the bar (e.g. just after the status markdown's).
    """

    def __init__(self, gui: Any, status: ConsoleStatus, order: float | None = None):
        self._status = status
        self.bar = gui.add_progress_bar(0.0, visible=False, animated=True, order=order)

    def refresh(self) -> None:
        """Match the bar to the status (call on the UI thread)."""
        batch = self._status.rollout_progress
        visible = batch is not None
        if self.bar.visible != visible:
            self.bar.visible = visible
        if batch is not None:
            value = round(100.0 * min(1.0, max(0.0, batch.fraction)), 1)
            if self.bar.value != value:
                self.bar.value = value
