"""A raw-socket HTTP server on 127.0.0.1 that misbehaves on purpose, for backend-fault tests.

Modes (``HostileServer.mode``, switchable while it runs):

* ``"garbage"``: every request gets ``200 application/json`` with a body that is not JSON.
* ``"trickle_body"``: the status line and headers at once (``Content-Length`` 1000), then one
  body byte every ``interval_s`` seconds.
* ``"trickle_headers"``: the status line and headers one byte every ``interval_s`` seconds.
* ``"hang"``: read the request, answer nothing, keep the connection open.
* ``"json"``: ``200`` with ``json_body`` (whatever the path), for scripted happy answers.

Every loop is bounded: a connection lives at most ``lifetime_s``; the server stops on ``close``.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from typing import Any

MODES = ("garbage", "trickle_body", "trickle_headers", "hang", "json")
GARBAGE = b'{"choices": [ this is not json \xff'


class HostileServer:
    """A misbehaving HTTP/1.1 server on a background thread.

    Args:
        mode: one of ``MODES``.
        interval_s: pause between two trickled bytes, seconds.
        lifetime_s: longest time one connection is kept open, seconds.
        json_body: the answer of mode ``"json"``.
    """

    def __init__(self, mode: str = "garbage", *, interval_s: float = 0.2, lifetime_s: float = 30.0,
                 json_body: Any = None) -> None:
        if mode not in MODES:
            raise ValueError(f"mode {mode!r}; expected one of {MODES}")
        self.mode = mode
        self.interval_s = interval_s
        self.lifetime_s = lifetime_s
        self.json_body = json_body if json_body is not None else {}
        self.requests = 0
        """Connections that sent a request."""
        self.trickled = 0
        """Bytes sent one at a time so far, over all connections (a client that hangs up stops them)."""
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(16)
        self._sock.settimeout(0.1)
        self.port = int(self._sock.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._accept, name=f"hostile-http-{self.port}", daemon=True)

    def __enter__(self) -> HostileServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._sock.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, OSError):
                continue
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _read_request(self, conn: socket.socket, until: float) -> bool:
        """Read one request (headers plus a Content-Length body); False if the client went away."""
        data = b""
        conn.settimeout(0.1)
        while b"\r\n\r\n" not in data and time.monotonic() < until and not self._stop.is_set():
            try:
                chunk = conn.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return False
            data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        length = 0
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value.strip() or 0)
        while len(body) < length and time.monotonic() < until and not self._stop.is_set():
            try:
                chunk = conn.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return False
            body += chunk
        return b"\r\n\r\n" in data

    def _trickle(self, conn: socket.socket, payload: bytes, until: float) -> None:
        for i in range(len(payload)):
            if self._stop.is_set() or time.monotonic() > until:
                return
            conn.sendall(payload[i:i + 1])
            with self._lock:
                self.trickled += 1
            self._stop.wait(self.interval_s)

    def _serve(self, conn: socket.socket) -> None:
        until = time.monotonic() + self.lifetime_s
        try:
            with conn:
                if not self._read_request(conn, until):
                    return
                with self._lock:
                    self.requests += 1
                mode = self.mode
                if mode == "garbage":
                    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                                 b"Content-Length: %d\r\nConnection: close\r\n\r\n" % len(GARBAGE) + GARBAGE)
                elif mode == "json":
                    body = json.dumps(self.json_body).encode()
                    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                                 b"Content-Length: %d\r\nConnection: close\r\n\r\n" % len(body) + body)
                elif mode == "trickle_body":
                    conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                                 b"Content-Length: 1000\r\nConnection: close\r\n\r\n")
                    self._trickle(conn, b" " * 1000, until)
                elif mode == "trickle_headers":
                    self._trickle(conn, b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n" + b"X-Pad: " +
                                  b"a" * 4000 + b"\r\n\r\n{}", until)
                else:  # hang
                    self._stop.wait(max(0.0, until - time.monotonic()))
        except OSError:  # the client hung up: that is what a deadline does
            pass
