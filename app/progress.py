"""Per-rollout progress of the candidate batches on a text stream (the CLI's stderr).

``RolloutProgressBar`` is an episode listener for ``rollout_progress`` events. On a
terminal it redraws one line in place::

    step 1  rollouts [##########----------] 2/4  ✓✓▶·

(one glyph per rollout: · queued, ▶ running, ✓ done, ✗ failed, - cancelled; the bar is
the batch's mean completion). On anything else (a log file, a pipe) it writes one line
per rollout that finished, failed or was cancelled, so logs stay readable. Streams that
cannot encode the glyphs get ASCII ones. No dependencies beyond the standard library and the core.
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any, TextIO

from novaplan_core.planning.rollout_pool import TERMINAL_STATES

if TYPE_CHECKING:
    from novaplan_core.planning.loop import EpisodeEvent
    from novaplan_core.planning.rollout_pool import RolloutProgress

GLYPHS = {"queued": "·", "running": "▶", "done": "✓", "failed": "✗", "cancelled": "-"}
"""One character per rollout state on streams that can encode them."""
ASCII_GLYPHS = {"queued": ".", "running": ">", "done": "+", "failed": "x", "cancelled": "-"}
"""The same for ASCII-only streams."""
BAR_WIDTH = 20
"""Characters of the batch's completion bar (terminal mode)."""


def _glyphs_for(stream: TextIO) -> dict[str, str]:
    encoding = getattr(stream, "encoding", None)
    if encoding is None:  # an in-memory text stream holds any character
        return GLYPHS
    try:
        "".join(GLYPHS.values()).encode(encoding)
    except (UnicodeEncodeError, LookupError):
        return ASCII_GLYPHS
    return GLYPHS


class RolloutProgressBar:
    """Episode listener that shows where every rollout of the current batch is.

    Args:
        stream: where to write (default ``sys.stderr``).
        tty: redraw in place (True) or one line per finished rollout (False); None asks
            ``stream.isatty()``.
        prefix: text in front of every line (e.g. ``"  ep 1: "``).
        timestamps: start every non-terminal line with ``[HH:MM:SS] `` (as the CLI's own lines).
    """

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None, prefix: str = "",
                 timestamps: bool = False):
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty()) if tty is None and callable(isatty) else bool(tty)
        self.prefix = prefix
        self.timestamps = timestamps
        self.glyphs = _glyphs_for(self.stream)
        self._step = 0
        self._batch: list[RolloutProgress | None] = []
        self._line_open = False

    def __call__(self, event: EpisodeEvent) -> None:
        if event.kind != "rollout_progress":
            if event.kind != "rollout_generated":
                self._close_line()  # anything else the loop reports goes on a line of its own
            return
        self.update(int(event.step), event.data["progress"])

    def update(self, step: int, p: RolloutProgress) -> None:
        """Record ``p`` (rollout ``p.index`` of a batch of ``p.total`` in ``step``) and draw."""
        if step != self._step or len(self._batch) != p.total or (p.state == "queued" and p.index == 0):
            self._close_line()
            self._step, self._batch = step, [None] * p.total
        previous = self._batch[p.index]
        self._batch[p.index] = p
        if self.tty:
            self._redraw()
            if self._all_final():
                self._close_line()
        elif p.state in TERMINAL_STATES and (previous is None or previous.state not in TERMINAL_STATES):
            stamp = time.strftime("[%H:%M:%S] ") if self.timestamps else ""
            self._write(stamp + self.line_for(p) + "\n")

    def line_for(self, p: RolloutProgress) -> str:
        """The log line for a rollout that reached a final state (non-terminal mode)."""
        finished = sum(1 for q in self._batch if q is not None and q.state in TERMINAL_STATES)
        what = {"done": f"done in {p.elapsed_s:.1f} s", "failed": f"FAILED after {p.elapsed_s:.1f} s",
                "cancelled": "cancelled"}[p.state]
        note = f": {p.error}" if p.error else ""
        return (f"{self.prefix}step {self._step}  rollout {p.index + 1}/{p.total} {what}{note}  "
                f"({finished}/{p.total} finished)")

    def status_line(self) -> str:
        """The in-place line (terminal mode): completion bar, rollouts done, one glyph each."""
        n = len(self._batch)
        fractions = [0.0 if q is None else (1.0 if q.state == "done" else q.fraction) for q in self._batch]
        filled = int(round(BAR_WIDTH * sum(fractions) / n)) if n else 0
        done = sum(1 for q in self._batch if q is not None and q.state == "done")
        marks = "".join(self.glyphs[q.state if q is not None else "queued"] for q in self._batch)
        return f"{self.prefix}step {self._step}  rollouts [{'#' * filled}{'-' * (BAR_WIDTH - filled)}] {done}/{n}  {marks}"

    def _all_final(self) -> bool:
        return all(q is not None and q.state in TERMINAL_STATES for q in self._batch)

    def _redraw(self) -> None:
        self._write("\r" + self.status_line() + "\x1b[K")
        self._line_open = True

    def _close_line(self) -> None:
        if self._line_open:
            self._write("\n")
            self._line_open = False

    def _write(self, text: str) -> None:
        stream: Any = self.stream
        stream.write(text)
        stream.flush()
