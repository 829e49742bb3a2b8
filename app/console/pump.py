"""A single UI thread between the episode thread and the viser scene.

Episode listeners must return at once (they run on the robot's thread), so they
only ``post`` work items here; one worker thread applies them in order. High-rate
redraw requests ("tick") are coalesced with ``mark_dirty`` into at most
``max_redraw_hz`` redraws a second.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class UiPump:
    """Ordered work queue plus a coalesced redraw, served by one daemon thread.

    Args:
        handle: Applies one posted item (called on the worker thread).
        redraw: Redraws what ``mark_dirty`` flagged (called on the worker thread).
        max_redraw_hz: Upper bound on redraws per second.
    """

    def __init__(self, handle: Callable[[Any], None], redraw: Callable[[], None], max_redraw_hz: float = 40.0):
        if max_redraw_hz <= 0:
            raise ValueError(f"max_redraw_hz={max_redraw_hz} must be > 0")
        self._handle = handle
        self._redraw = redraw
        self._period = 1.0 / max_redraw_hz
        self._queue: queue.Queue[Any] = queue.Queue()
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
        """Queue ``item`` for ``handle``; never blocks."""
        self._queue.put_nowait(item)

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
            try:
                item = self._queue.get(timeout=wait) if wait > 0 else self._queue.get_nowait()
            except queue.Empty:
                item = None
            else:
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
