"""Who may talk to the console's servers: Host and Origin checks, request-body and client caps.

A page on another site can make the operator's browser open a WebSocket to
``127.0.0.1`` (browsers do not apply the same-origin policy to WebSockets), and a DNS
name rebound to 127.0.0.1 makes even plain HTTP requests look same-origin to the
browser. Two checks close both holes, on the API and on viser's WebSocket alike:

* ``Host`` must name the bound interface or a loopback name (``127.0.0.1``,
  ``localhost``, ``::1``) or a name added with ``--allowed-host``: a rebound DNS name
  arrives with its own name in ``Host``.
* ``Origin``, when a browser sends one, must be the console's own (scheme ``http`` or
  ``https``, an allowed host name, one of the console's ports), or one given with
  ``--allowed-origin``. Requests without ``Origin`` (curl, scripts, tests) pass: they
  cannot be made by a foreign page.

``GuardMiddleware`` applies a ``RequestGuard`` to every HTTP request and WebSocket
handshake of an ASGI app and caps request bodies (413); ``app.console.ws_guard``
applies the same guard to viser's WebSocket server.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from typing import Any
from urllib.parse import urlsplit

from novaplan_core.errors import ConfigError

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
"""Host names that always reach the machine itself."""
MAX_BODY_BYTES = 1024 * 1024
"""Largest request body the API reads, bytes (1 MiB: a decision is a few hundred bytes); larger -> 413."""
MAX_WS_CLIENTS = 32
"""Most concurrent WebSocket clients per server (viser's and the API's event stream, each)."""

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def _split_host(value: str) -> tuple[str, int | None] | None:
    """(host name, port) of a ``Host`` header value, None when it does not parse."""
    try:
        parts = urlsplit("//" + value.strip())
        return (parts.hostname or "").lower(), parts.port
    except ValueError:
        return None


class RequestGuard:
    """The Host and Origin policy of one console (its viser server and its API).

    Args:
        bind_host: the interface the servers bind (its name is allowed in ``Host``).
        allowed_origins: extra allowed origins, exactly ``scheme://host[:port]``.
        allowed_hosts: extra allowed ``Host`` names (e.g. the machine's LAN name).
        ports: the console's own ports; more can be added once bound (``add_port``).
            While none is known, an origin on an allowed host matches at any port.
    """

    def __init__(self, bind_host: str = "127.0.0.1", *, allowed_origins: Iterable[str] = (),
                 allowed_hosts: Iterable[str] = (), ports: Iterable[int] = ()):
        hosts = {*LOOPBACK_NAMES, *(h.strip().lower().strip("[]") for h in allowed_hosts)}
        if bind_host not in ("", "0.0.0.0", "::"):
            hosts.add(bind_host.lower().strip("[]"))
        self.hosts = frozenset(h for h in hosts if h)
        origins = set()
        for origin in allowed_origins:
            parts = urlsplit(origin.strip())
            if parts.scheme not in ("http", "https") or not parts.hostname or parts.path not in ("", "/"):
                raise ConfigError(f"--allowed-origin {origin!r} must be scheme://host[:port] with scheme http "
                                  "or https and no path, e.g. http://192.168.1.20:8080")
            origins.add(f"{parts.scheme}://{parts.netloc.lower()}")
        self.origins = frozenset(origins)
        self._ports: set[int] = set(ports)
        self._lock = threading.Lock()

    def add_port(self, port: int) -> None:
        """Count ``port`` as one of the console's own (called once a server is bound)."""
        with self._lock:
            self._ports.add(int(port))

    @property
    def ports(self) -> frozenset[int]:
        with self._lock:
            return frozenset(self._ports)

    def host_error(self, host: str | None) -> str | None:
        """Why a request with this ``Host`` header is refused, or None."""
        if host is None:
            return None  # HTTP/1.0 without Host: not a browser
        parsed = _split_host(host)
        if parsed is None or parsed[0] not in self.hosts:
            return (f"Host {host[:100]!r} is not this console's (DNS rebinding?); allowed host names: "
                    f"{sorted(self.hosts)} (add one with --allowed-host)")
        return None

    def origin_error(self, origin: str | None) -> str | None:
        """Why a request with this ``Origin`` header is refused, or None."""
        if origin is None:
            return None
        try:
            parts = urlsplit(origin.strip())
            port = parts.port or {"http": 80, "https": 443}.get(parts.scheme)
        except ValueError:
            parts, port = None, None
        if parts is not None:
            if f"{parts.scheme}://{parts.netloc.lower()}" in self.origins:
                return None
            ports = self.ports
            if (parts.scheme in ("http", "https") and (parts.hostname or "").lower() in self.hosts
                    and (not ports or port in ports)):
                return None
        return (f"Origin {origin[:100]!r} is not this console's: a page from another site may not drive it; "
                f"allowed: http(s)://{{{', '.join(sorted(self.hosts))}}}:{{{', '.join(map(str, sorted(self.ports)))}}}"
                + (f" and {sorted(self.origins)}" if self.origins else "") + " (add one with --allowed-origin)")

    def error(self, host: str | None, origin: str | None) -> str | None:
        """The first of ``host_error`` and ``origin_error``."""
        return self.host_error(host) or self.origin_error(origin)


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key.lower() == name:
            return value.decode("latin-1")
    return None


async def _send_json(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class GuardMiddleware:
    """ASGI middleware: ``RequestGuard`` on every request and handshake; request bodies capped.

    Args:
        app: the ASGI app to protect.
        guard: the Host/Origin policy.
        max_body_bytes: largest request body read, bytes; larger ones get 413 before the app runs.
    """

    def __init__(self, app: ASGIApp, guard: RequestGuard, max_body_bytes: int = MAX_BODY_BYTES):
        if max_body_bytes < 1:
            raise ConfigError(f"max_body_bytes={max_body_bytes} must be >= 1")
        self.app = app
        self.guard = guard
        self.max_body_bytes = int(max_body_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        bad_host = self.guard.host_error(_header(scope, b"host"))
        why = bad_host or self.guard.origin_error(_header(scope, b"origin"))
        if why is not None:
            if scope["type"] == "websocket":
                await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})  # -> HTTP 403
            else:  # 421 Misdirected Request: this server does not answer for that name
                await _send_json(send, 421 if bad_host else 403, why)
            return
        if scope["type"] == "websocket":
            await self.app(scope, receive, send)
            return
        length = _header(scope, b"content-length")
        if length is not None and (not length.strip().isdigit() or int(length) > self.max_body_bytes):
            await _send_json(send, 413, f"request body of {length[:20]} bytes is over the limit of "
                                        f"{self.max_body_bytes} bytes")
            return
        body = bytearray()
        more = True
        while more:  # bounded: at most max_body_bytes are kept, the rest is refused
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, _replay(b"", message, receive), send)
                return
            body += message.get("body", b"")
            more = bool(message.get("more_body", False))
            if len(body) > self.max_body_bytes:
                await _send_json(send, 413, f"request body is over the limit of {self.max_body_bytes} bytes")
                return
        await self.app(scope, _replay(bytes(body), None, receive), send)


def _replay(body: bytes, first: Message | None, receive: Receive) -> Receive:
    """A ``receive`` that hands out the buffered body (or ``first``) once, then the real one."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return first if first is not None else {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
