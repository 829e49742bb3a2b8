"""Streaming the console's episode live to rerun (``novaplan console --rerun SINK``).

The console's episode events reach a ``recording.LiveRerunStreamer`` through
``ConsoleApp.event_listeners``; the streamer starts following the run's event log (for the
decisions as text) as soon as the episode exists. SINK is ``spawn`` (start a rerun viewer), a
viewer's gRPC URL (``rerun+http://127.0.0.1:9876/proxy``) or a path ending in ``.rrd``.
"""

from __future__ import annotations

from typing import Any

from app.recording import LiveRerunStreamer
from novaplan_core.errors import ConfigError

RERUN_URL_PREFIXES = ("rerun://", "rerun+http://", "rerun+https://")
"""Scheme prefixes of a rerun viewer's gRPC endpoint."""


def sink_kwargs(sink: str) -> dict[str, Any]:
    """``LiveRerunStreamer`` keyword for a ``--rerun`` value.

    Raises:
        ConfigError: anything but ``spawn``, a rerun URL or a ``.rrd`` path.
    """
    if sink == "spawn":
        return {"spawn": True}
    if sink.startswith(RERUN_URL_PREFIXES):
        return {"url": sink}
    if sink.endswith(".rrd"):
        return {"path": sink}
    raise ConfigError(f"--rerun {sink!r}: give 'spawn', a viewer URL starting with one of {RERUN_URL_PREFIXES}, "
                      "or a file path ending in .rrd")


class ConsoleRerunStream:
    """Feeds one console's episode events to a live rerun stream; ``close`` completes it.

    Args:
        app: the ``ConsoleApp`` (its ``world``, ``runner`` and ``event_listeners`` are used).
        sink: see ``sink_kwargs``.
    """

    def __init__(self, app: Any, sink: str):
        self.app = app
        self.streamer = LiveRerunStreamer(world=app.world, **sink_kwargs(sink))
        self._following = False
        app.event_listeners.append(self)

    def __call__(self, event: Any) -> None:
        runner = self.app.runner
        if not self._following and runner is not None:
            self.streamer.follow(runner.log.dir)
            self._following = True
        self.streamer(event)

    def close(self) -> None:
        """Stop listening and flush the stream (idempotent)."""
        if self in self.app.event_listeners:
            self.app.event_listeners.remove(self)
        self.streamer.close()


__all__ = ["RERUN_URL_PREFIXES", "ConsoleRerunStream", "sink_kwargs"]
