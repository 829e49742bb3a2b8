"""The API's live event stream: JSON-safe views of episode events, fanned out to bounded client buffers.

Episode events arrive on the robot's thread and may hold images, observations and
trajectories; ``EventHub`` keeps only their small JSON-safe fields and hands one
copy to each WebSocket client's buffer, which drops its oldest messages rather
than grow or block the robot loop.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, Field

from novaplan_core.errors import ConfigError
from novaplan_core.supervisor import DECISION_ACTIONS, DecisionRequest

if TYPE_CHECKING:
    from novaplan_core.planning.loop import EpisodeEvent

EVENT_QUEUE_LEN = 256
"""Messages buffered per event-stream client; the oldest are dropped past this."""
MAX_ARRAY_ITEMS = 64
"""Largest numpy array (elements) forwarded on the event stream; images and trajectories are not."""
MAX_JSON_DEPTH = 6
"""Deepest nesting of dicts, lists and dataclasses forwarded."""


class DecisionView(BaseModel):
    kind: Literal["review_proposal", "choose_rollout", "choose_flow", "choose_grasp", "approve_motion",
                  "confirm_verification", "review_recovery"]
    step: int = Field(description="1-based step index.")
    summary: str
    payload: dict[str, Any] = Field(description="Scores, candidate IDs, safety report, ...")
    allowed_actions: list[str]
    default_action: str = Field(description="What the auto-approving supervisor would answer.")
    default_rollout_id: int | None


_DROP = object()
"""Marks a value with no small JSON form."""


def json_safe(value: Any, depth: int = 0) -> Any:
    """``value`` as plain JSON types, or ``_DROP`` for what has no small JSON form (images, objects).

    Small numeric arrays (joint positions, intrinsics) become lists; non-finite floats become None;
    dataclasses become dicts of their JSON-safe fields; a list with any unsafe item is dropped whole
    (dropping items would shift the indices the reader relies on).
    """
    if depth > MAX_JSON_DEPTH:
        return _DROP
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, np.bool_):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, np.ndarray):
        if value.size > MAX_ARRAY_ITEMS or value.dtype.kind not in "biuf":
            return _DROP
        return json_safe(value.tolist(), depth + 1)
    if isinstance(value, dict):
        out = {str(k): json_safe(v, depth + 1) for k, v in value.items()}
        return {k: v for k, v in out.items() if v is not _DROP}
    if isinstance(value, (list, tuple)):
        items = [json_safe(v, depth + 1) for v in value]
        return _DROP if any(v is _DROP for v in items) else items
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return json_safe({f.name: getattr(value, f.name) for f in dataclasses.fields(value)}, depth)
    return _DROP


def decision_view(request: DecisionRequest) -> DecisionView:
    payload = json_safe(request.payload)
    return DecisionView(
        kind=request.kind, step=request.step, summary=request.summary,
        payload=payload if isinstance(payload, dict) else {},
        allowed_actions=list(DECISION_ACTIONS[request.kind]),
        default_action=request.default.action, default_rollout_id=request.default.rollout_id,
    )


# -- event stream ------------------------------------------------------------------------------------


class _Subscriber:
    """One event-stream client: a bounded buffer filled from any thread, drained on the event loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop, maxlen: int):
        self._loop = loop
        self._items: deque[dict] = deque()
        self._maxlen = maxlen
        self._lock = threading.Lock()
        self._wake = asyncio.Event()
        self.dropped = 0
        self.closed = False

    def put(self, message: dict) -> None:
        with self._lock:
            if len(self._items) >= self._maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(message)
        self._signal()

    def close(self) -> None:
        self.closed = True
        self._signal()

    def _signal(self) -> None:
        try:
            self._loop.call_soon_threadsafe(self._wake.set)
        except RuntimeError:  # the loop is gone: the client is being torn down anyway
            pass

    async def wait(self) -> None:
        await self._wake.wait()

    def drain(self) -> tuple[list[dict], int]:
        """Take what is buffered (event-loop thread only) and how many were dropped since the last drain."""
        self._wake.clear()  # before taking the items, so a put racing this call still wakes the next wait
        with self._lock:
            items, self._items = list(self._items), deque()
            dropped, self.dropped = self.dropped, 0
        return items, dropped


class EventHub:
    """Fans episode events and decision changes out to the event-stream clients."""

    def __init__(self, maxlen: int = EVENT_QUEUE_LEN):
        if maxlen < 1:
            raise ConfigError(f"event queue length {maxlen} must be >= 1")
        self._maxlen = maxlen
        self._subs: set[_Subscriber] = set()
        self._lock = threading.Lock()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._subs)

    def subscribe(self, loop: asyncio.AbstractEventLoop) -> _Subscriber:
        sub = _Subscriber(loop, self._maxlen)
        with self._lock:
            self._subs.add(sub)
        return sub

    def try_subscribe(self, loop: asyncio.AbstractEventLoop, max_clients: int) -> _Subscriber | None:
        """``subscribe``, or None when ``max_clients`` clients are already subscribed."""
        with self._lock:
            if len(self._subs) >= max_clients:
                return None
            sub = _Subscriber(loop, self._maxlen)
            self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: _Subscriber) -> None:
        with self._lock:
            self._subs.discard(sub)

    def publish(self, message: dict) -> None:
        with self._lock:
            subs = list(self._subs)
        for sub in subs:
            sub.put(message)

    def on_event(self, event: EpisodeEvent) -> None:
        """Episode listener (episode thread): forward the event's JSON-safe fields."""
        if event.kind == "tick" or not self.clients:  # ticks come per physics step; the console redraws on them
            return
        data = json_safe(event.data)
        self.publish({"type": "event", "kind": event.kind, "step": int(event.step), "t": time.time(),
                      "data": data if isinstance(data, dict) else {}})

    def on_request(self, request: DecisionRequest | None) -> None:
        """Operator-session listener: a decision became pending (or was resolved: ``pending`` null)."""
        if not self.clients:
            return
        pending = decision_view(request).model_dump() if request is not None else None
        self.publish({"type": "decision", "t": time.time(), "pending": pending})

    def close(self) -> None:
        with self._lock:
            subs = list(self._subs)
        for sub in subs:
            sub.close()
