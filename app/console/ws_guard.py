"""viser's server behind the console's ``RequestGuard`` (Host, Origin) and a cap on its WebSocket clients.

A foreign page could open viser's WebSocket from the operator's browser and press
E-STOP or pick the Replay run, and any ``Host`` was served (DNS rebinding). viser 1.1
has no handshake hook: ``WebsockServer.start`` calls ``websockets.asyncio.server.serve``
with its own ``process_request`` closure (the static-file server). Rather than fork
viser, ``guarded_viser_server`` constructs the ``ViserServer`` while the name
``websockets`` inside ``viser.infra._infra`` (only there, only during the constructor,
under a lock) is an overlay whose ``asyncio.server.serve`` wraps viser's arguments:

* ``process_request`` first runs the guard on every request (the page's HTTP requests
  and the WebSocket handshake), answering 421 (foreign Host) or 403 (foreign Origin) and
  503 when ``max_clients`` WebSockets are already open; otherwise viser's own runs;
* the connection handler counts live clients.

The server is up before the constructor returns (viser waits for the bind), so the
overlay is gone by then; everything else viser does is untouched. A viser upgrade that
renames this path makes ``guarded_viser_server`` raise instead of serving unguarded
(``tests/test_console_guard.py`` checks the refusals against the real server).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Awaitable, Callable
from typing import Any

import viser
import viser.infra._infra as viser_infra
import websockets.asyncio.server

from app.guard import MAX_WS_CLIENTS, RequestGuard
from novaplan_core.errors import ConfigError

log = logging.getLogger(__name__)

_PATCH_LOCK = threading.Lock()
"""Serialises the constructors that swap ``viser.infra._infra.websockets``."""


class _Overlay:
    """``base`` with some attributes replaced; every other attribute is ``base``'s."""

    def __init__(self, base: Any, **attrs: Any):
        self._base = base
        self.__dict__.update(attrs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._base, name)


class ClientCounter:
    """Live WebSocket clients of one server (read by the handshake check)."""

    def __init__(self, max_clients: int):
        if max_clients < 1:
            raise ConfigError(f"max_clients={max_clients} must be >= 1")
        self.max_clients = int(max_clients)
        self._live = 0
        self.refused = 0
        """Handshakes refused because the server was full."""
        self.installed = False
        """True once viser's server was started through the guarded ``serve``."""
        self._lock = threading.Lock()

    @property
    def live(self) -> int:
        with self._lock:
            return self._live

    def full(self) -> bool:
        with self._lock:
            if self._live >= self.max_clients:
                self.refused += 1
                return True
            return False

    def wrap(self, handler: Callable[[Any], Awaitable[None]]) -> Callable[[Any], Awaitable[None]]:
        async def counted(connection: Any) -> None:
            with self._lock:
                self._live += 1
            try:
                await handler(connection)
            finally:
                with self._lock:
                    self._live -= 1

        return counted


def _guarded_serve(guard: RequestGuard, counter: ClientCounter) -> Callable[..., Any]:
    real_serve = websockets.asyncio.server.serve

    def serve(handler: Callable[[Any], Awaitable[None]], *args: Any, process_request: Any = None,
              **kwargs: Any) -> Any:
        def check(connection: Any, request: Any) -> Any:
            headers = request.headers
            bad_host = guard.host_error(headers.get("Host"))
            why = bad_host or guard.origin_error(headers.get("Origin"))
            if why is not None:
                log.warning("viser: refused %s %s: %s", request.path[:80], headers.get("Origin"), why)
                return connection.respond(421 if bad_host else 403, why + "\n")
            if headers.get("Upgrade", "").lower() == "websocket" and counter.full():
                log.warning("viser: refused a WebSocket client, %d connected (max_clients)", counter.max_clients)
                return connection.respond(503, f"this console already has {counter.max_clients} viewers; "
                                               "close one or raise --max-clients\n")
            return process_request(connection, request) if process_request is not None else None

        counter.installed = True
        return real_serve(counter.wrap(handler), *args, process_request=check, **kwargs)

    return serve


def guarded_viser_server(guard: RequestGuard, *, max_clients: int = MAX_WS_CLIENTS,
                         **viser_kwargs: Any) -> tuple[viser.ViserServer, ClientCounter]:
    """A ``viser.ViserServer(**viser_kwargs)`` whose every request passes ``guard``, at most ``max_clients``
    WebSockets at a time; returns it with its client counter. The bound port is added to ``guard``."""
    if getattr(viser_infra, "websockets", None) is not websockets:
        raise ConfigError("viser changed: viser.infra._infra no longer imports websockets; the console cannot "
                          "guard its WebSocket (update app/console/ws_guard.py for this viser version)")
    counter = ClientCounter(max_clients)
    overlay = _Overlay(websockets, asyncio=_Overlay(
        websockets.asyncio, server=_Overlay(websockets.asyncio.server, serve=_guarded_serve(guard, counter))))
    with _PATCH_LOCK:
        viser_infra.websockets = overlay  # type: ignore[assignment]
        try:
            server = viser.ViserServer(**viser_kwargs)
        finally:
            viser_infra.websockets = websockets
    if not counter.installed:
        server.stop()
        raise ConfigError("viser changed: its server did not start through websockets.asyncio.server.serve, so "
                          "the console cannot guard its WebSocket (update app/console/ws_guard.py)")
    guard.add_port(server.get_port())
    return server, counter
