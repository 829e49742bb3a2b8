"""A single UI thread between the episode thread and the viser scene.

Episode listeners must return at once (they run on the robot's thread), so they
only ``post`` work items here; one worker thread applies them in order. High-rate
redraw requests ("tick") are coalesced with ``mark_dirty`` into at most
``max_redraw_hz`` redraws a second. The queue is bounded (``max_items``): when a
stalled UI lets it fill, the oldest item of a droppable kind (an event view or a
refresh, which a later redraw supersedes) goes first, so memory stays bounded and a
decision request is the last thing lost.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

UI_QUEUE_LEN = 1024
"""Most work items waiting for the console's UI thread; past this the oldest droppable one is dropped."""
DROPPABLE = frozenset({"event", "refresh", "candidate"})
"""Item kinds (an item is ``(kind, value)``) that a later redraw makes up for."""


class UiPump:
    """Ordered work queue plus a coalesced redraw, served by one daemon thread.

    Args:
        handle: Applies one posted item (called on the worker thread).
        redraw: Redraws what ``mark_dirty`` flagged (called on the worker thread).
        max_redraw_hz: Upper bound on redraws per second.
        max_items: Most items waiting; past this the oldest droppable one is dropped (``dropped``).
    """

    def __init__(self, handle: Callable[[Any], None], redraw: Callable[[], None], max_redraw_hz: float = 40.0,
                 max_items: int = UI_QUEUE_LEN):
        if max_redraw_hz <= 0:
            raise ValueError(f"max_redraw_hz={max_redraw_hz} must be > 0")
        if max_items < 1:
            raise ValueError(f"max_items={max_items} must be >= 1")
        self._handle = handle
        self._redraw = redraw
        self._period = 1.0 / max_redraw_hz
        self._items: deque[Any] = deque()
        self._max_items = int(max_items)
        self._cond = threading.Condition()
        self.dropped = 0
        """Items dropped because the queue was full."""
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_redraw = 0.0

    def start(self) -> None:
        """Start the worker thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="console-ui", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the worker after the item it is applying; pending items are dropped."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            self._thread = None

    def post(self, item: Any) -> None:
        """Queue ``item`` for ``handle``; never blocks, never holds more than ``max_items``."""
        with self._cond:
            if len(self._items) >= self._max_items:
                victim = next((i for i, it in enumerate(self._items) if _kind(it) in DROPPABLE), 0)
                del self._items[victim]
                self.dropped += 1
                if self.dropped in (1, 10, 100) or self.dropped % 1000 == 0:
                    log.warning("console UI queue full (%d items): %d dropped so far", self._max_items, self.dropped)
                self._dirty.set()  # a redraw makes up for what was dropped
            self._items.append(item)
            self._cond.notify()

    @property
    def pending(self) -> int:
        """Items waiting."""
        with self._cond:
            return len(self._items)

    def _get(self, timeout: float) -> tuple[bool, Any]:
        """(True, the oldest item), or (False, None) after ``timeout`` seconds without one."""
        with self._cond:
            if not self._items and timeout > 0:
                self._cond.wait(timeout)
            if not self._items:
                return False, None
            return True, self._items.popleft()

    def mark_dirty(self) -> None:
        """Ask for a redraw; many calls between two redraws cost one redraw."""
        self._dirty.set()

    def _loop(self) -> None:
        while not self._stop.is_set():
            # wait only for what is left of the redraw period when a redraw is due, so redraws keep
            # their rate instead of costing a full period plus the redraw time each
            wait = self._period
            if self._dirty.is_set():
                wait = max(0.0, self._period - (time.monotonic() - self._last_redraw))
            got, item = self._get(wait)
            if got:
                self._safely(self._handle, item)
            now = time.monotonic()
            if self._dirty.is_set() and now - self._last_redraw >= self._period:
                self._dirty.clear()
                self._last_redraw = now
                self._safely(self._redraw)

    @staticmethod
    def _safely(fn: Callable[..., None], *args: Any) -> None:
        # A display failure must not stop the console from showing later events.
        try:
            fn(*args)
        except Exception:
            log.exception("console UI update failed")


def _kind(item: Any) -> Any:
    return item[0] if isinstance(item, tuple) and item else None
