"""Shared HTTP plumbing of the NovaPlan service adapters: retries, typed errors, job polling.

Every network failure leaves this module as one of the typed errors of
``novaplan_core.errors``, with a message that names the service, the URL (or the
job) and what was expected:

* connection refused / reset / DNS / connect timeout -> ``BackendUnavailable``
  (after ``RetryPolicy.retries`` extra attempts);
* HTTP 5xx -> retried the same way, then ``BackendError`` with the server's detail;
* read/write timeout, or a job past its wait budget -> ``BackendTimeout``;
* a body that is not the JSON object the contract promises -> ``BackendPayloadError``.

Every loop here is bounded: retries by a count, polling by a count and a deadline.

One call, one deadline: ``request`` gives connect, every read and write, and every
retry of one request a single total budget (``timeout_s``, or less when an outer
``call_deadline`` is nearer). httpx's own timeouts are per socket operation, so a
server trickling one byte every few seconds would never trip them; the clients
made by ``deadline_client`` therefore cut every socket operation to what is left of
the deadline in force (``DeadlineTransport``), headers and body alike.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import math
import os
import re
import ssl
import time
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import httpcore
import httpx

from novaplan_core.backends.protocols import ProgressCallback
from novaplan_core.errors import (
    BackendError,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
)

_DETAIL_CHARS = 300
"""Server error texts quoted in exception messages are cut to this many characters."""
_MIN_REQUEST_TIMEOUT_S = 0.2
"""A request issued close to a deadline still gets this long, seconds."""
_SAFE_JOB_ID = re.compile(r"^[A-Za-z0-9_-]{1,128}$")
_DEADLINE: contextvars.ContextVar[float | None] = contextvars.ContextVar("novaplan_http_deadline", default=None)
"""The ``time.monotonic()`` instant the current backend call must be done by (None: no deadline)."""


@contextlib.contextmanager
def call_deadline(budget_s: float | None = None, *, at: float | None = None) -> Iterator[float | None]:
    """Run the block under one total deadline (the nearer of this one and any outer one).

    Every socket operation of a ``deadline_client`` inside the block is cut to what is left,
    so connect + reads + retries together end by the deadline. Yields the deadline in force.

    Args:
        budget_s: seconds from now; None: no new budget.
        at: an absolute ``time.monotonic()`` instant instead of (or besides) ``budget_s``.
    """
    candidates = [d for d in (_DEADLINE.get(), at, None if budget_s is None else time.monotonic() + budget_s)
                  if d is not None]
    deadline = min(candidates) if candidates else None
    token = _DEADLINE.set(deadline)
    try:
        yield deadline
    finally:
        _DEADLINE.reset(token)


def deadline_left() -> float | None:
    """Seconds left before the deadline in force (may be <= 0), None when there is none."""
    deadline = _DEADLINE.get()
    return None if deadline is None else deadline - time.monotonic()


def _cut(timeout: float | None, what: str, errors: Any) -> float | None:
    """``timeout`` cut to the time left before the call deadline; raises ``errors``' timeout when none is left."""
    left = deadline_left()
    if left is None:
        return timeout
    if left <= 0.0:
        error = {"connect": errors.ConnectTimeout, "write": errors.WriteTimeout}.get(what, errors.ReadTimeout)
        raise error(f"call deadline passed before the {what}")
    return left if timeout is None else min(timeout, left)


class _DeadlineStream:
    """A network stream (httpcore's interface) whose every read and write ends by the call deadline."""

    def __init__(self, inner: Any, errors: Any):
        self._inner = inner
        self._errors = errors

    def read(self, max_bytes: int, timeout: float | None = None) -> bytes:
        return self._inner.read(max_bytes, _cut(timeout, "read", self._errors))

    def write(self, buffer: bytes, timeout: float | None = None) -> None:
        self._inner.write(buffer, _cut(timeout, "write", self._errors))

    def close(self) -> None:
        self._inner.close()

    def start_tls(self, ssl_context: ssl.SSLContext, server_hostname: str | None = None,
                  timeout: float | None = None) -> Any:
        inner = self._inner.start_tls(ssl_context, server_hostname, _cut(timeout, "connect", self._errors))
        return _DeadlineStream(inner, self._errors)

    def get_extra_info(self, info: str) -> Any:
        return self._inner.get_extra_info(info)


class _DeadlineBackend:
    """A network backend (httpcore's interface) with every connect, read and write cut to the call deadline."""

    def __init__(self, inner: Any, errors: Any):
        self._inner = inner
        self._errors = errors

    def connect_tcp(self, host: str, port: int, timeout: float | None = None, local_address: str | None = None,
                    socket_options: Iterable[Any] | None = None) -> Any:
        inner = self._inner.connect_tcp(host, port, _cut(timeout, "connect", self._errors), local_address,
                                        socket_options)
        return _DeadlineStream(inner, self._errors)

    def connect_unix_socket(self, path: str, timeout: float | None = None,
                            socket_options: Iterable[Any] | None = None) -> Any:
        inner = self._inner.connect_unix_socket(path, _cut(timeout, "connect", self._errors), socket_options)
        return _DeadlineStream(inner, self._errors)

    def sleep(self, seconds: float) -> None:
        self._inner.sleep(seconds)


def _install_deadline(transport: Any, core: Any) -> None:
    """Wrap the network backend of ``transport``'s connection pool (``core``: httpcore or httpcore2).

    httpx has no public hook for the network layer, so this swaps the pool's
    ``_network_backend`` (one private attribute, checked here so an upgrade that moves it
    fails loudly; ``tests/test_backend_deadlines.py`` checks a trickling server is cut off).
    """
    pool = getattr(transport, "_pool", None)
    inner = getattr(pool, "_network_backend", None)
    if not isinstance(inner, core.NetworkBackend):
        raise ConfigError(f"{core.__name__} changed: the call deadline cannot reach the connection pool's network "
                          "backend; pin httpx 0.29 / httpcore 1.0 (httpx2/httpcore2 2.18) or update backends/_http.py")
    pool._network_backend = _DeadlineBackend(inner, core)  # type: ignore[union-attr]


class DeadlineTransport(httpx.HTTPTransport):
    """``httpx.HTTPTransport`` whose connects, reads and writes all end by the ``call_deadline`` in force."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        _install_deadline(self, httpcore)


def deadline_client(**kwargs: Any) -> httpx.Client:
    """An ``httpx.Client`` (``kwargs`` passed on) whose requests end by the ``call_deadline`` in force."""
    return httpx.Client(transport=DeadlineTransport(), **kwargs)


def openai_http_client(**kwargs: Any) -> Any:
    """``deadline_client`` for the ``openai`` package, in the httpx flavour it was built on.

    openai 3.x ships on ``httpx2``/``httpcore2`` (older releases on ``httpx``/``httpcore``).
    """
    try:
        import httpcore2 as core
        import httpx2 as flavour
    except ImportError:  # an openai release on plain httpx
        core, flavour = httpcore, httpx  # type: ignore[misc]
    transport = flavour.HTTPTransport()
    _install_deadline(transport, core)
    return flavour.Client(transport=transport, **kwargs)


@dataclass(frozen=True)
class RetryPolicy:
    """Bounded retry of connection errors and HTTP 5xx answers.

    Attributes:
        retries: extra attempts after the first one (0 = no retry).
        backoff_s: sleep before the first retry, seconds; doubles per retry.
        backoff_max_s: cap of one backoff sleep, seconds.
    """

    retries: int = 2
    backoff_s: float = 0.5
    backoff_max_s: float = 4.0

    def __post_init__(self) -> None:
        if self.retries < 0:
            raise ConfigError(f"retries={self.retries!r} must be >= 0")
        if not (self.backoff_s >= 0.0 and self.backoff_max_s >= self.backoff_s):
            raise ConfigError(
                f"backoff_s={self.backoff_s!r}, backoff_max_s={self.backoff_max_s!r}: need 0 <= backoff_s <= backoff_max_s"
            )

    def delay(self, attempt: int) -> float:
        """Sleep before retry number ``attempt + 1`` (attempt counts from 0), seconds."""
        return min(self.backoff_max_s, self.backoff_s * (2.0**attempt))


@dataclass(frozen=True)
class PollPolicy:
    """Job polling schedule: sleep ``initial_s``, growing ``x growth`` up to ``max_s``.

    Attributes:
        initial_s: first sleep between two status requests, seconds (> 0).
        max_s: largest sleep between two status requests, seconds.
        growth: factor applied to the sleep after each poll (>= 1).
        max_wait_s: total budget from the first poll to a terminal status, seconds.
    """

    initial_s: float = 0.5
    max_s: float = 1.0
    growth: float = 1.5
    max_wait_s: float = 1800.0

    def __post_init__(self) -> None:
        if not (self.initial_s > 0.0 and self.max_s >= self.initial_s):
            raise ConfigError(f"poll_initial_s={self.initial_s!r}, poll_max_s={self.max_s!r}: need 0 < initial <= max")
        if self.growth < 1.0:
            raise ConfigError(f"poll growth={self.growth!r} must be >= 1")
        if not (self.max_wait_s > 0.0 and math.isfinite(self.max_wait_s)):
            raise ConfigError(f"max_wait_s={self.max_wait_s!r} must be a finite number of seconds > 0")

    @property
    def max_polls(self) -> int:
        """Upper bound on status requests: every poll but the last sleeps >= ``initial_s``."""
        return int(math.ceil(self.max_wait_s / self.initial_s)) + 2


class JobServicePolicies:
    """Poll and retry policies from a job-service client's settings (mixed into its dataclass).

    The client has ``poll_initial_s``, ``poll_max_s``, ``max_wait_s``, ``retries`` and
    ``retry_backoff_s`` fields.
    """

    poll_initial_s: float
    poll_max_s: float
    max_wait_s: float
    retries: int
    retry_backoff_s: float

    def _poll_policy(self) -> PollPolicy:
        return PollPolicy(initial_s=self.poll_initial_s, max_s=self.poll_max_s, max_wait_s=self.max_wait_s)

    def _retry_policy(self) -> RetryPolicy:
        return RetryPolicy(retries=self.retries, backoff_s=self.retry_backoff_s,
                           backoff_max_s=max(4.0, self.retry_backoff_s))


def first_env(*names: str) -> str | None:
    """The first of these environment variables that is set and not blank."""
    for name in names:
        value = os.environ.get(name, "").strip()
        if value:
            return value
    return None


def check_timeout(name: str, value: float) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number of seconds > 0."""
    if not (isinstance(value, int | float) and value > 0.0 and math.isfinite(value)):
        raise ConfigError(f"{name}={value!r} must be a finite number of seconds > 0")


def join_url(base_url: str, path: str) -> str:
    """``base_url`` (no trailing slash needed) + ``/path``."""
    return base_url.rstrip("/") + "/" + path.lstrip("/")


def server_detail(response: httpx.Response) -> str:
    """The server's own words about an error: JSON ``detail``/``error``, else the text, cut short."""
    text = response.text
    try:
        body = json.loads(text)
    except ValueError:
        body = None
    if isinstance(body, dict):
        for key in ("detail", "error"):
            if body.get(key) not in (None, ""):
                value = body[key]
                text = value if isinstance(value, str) else json.dumps(value)
                break
    text = " ".join(text.split())
    return text if len(text) <= _DETAIL_CHARS else text[:_DETAIL_CHARS] + "..."


def request(
    http: httpx.Client,
    method: str,
    url: str,
    *,
    service: str,
    retry: RetryPolicy,
    timeout_s: float,
    deadline: float | None = None,
    **kwargs: Any,
) -> httpx.Response:
    """One HTTP request with bounded retries; returns any answer below 500.

    Args:
        http: the client to send with.
        method: ``"GET"`` or ``"POST"``.
        url: absolute URL.
        service: service name for error messages (e.g. ``"novaplan video"``).
        retry: how often and how long to retry connection errors and 5xx answers.
        timeout_s: total budget of this request, seconds: connect, reads, writes and every retry
            (cut to what is left before ``deadline`` or an outer ``call_deadline``). Give ``http``
            a ``deadline_client`` so a server trickling bytes is cut off too.
        deadline: optional ``time.monotonic()`` instant after which nothing more is tried.
        **kwargs: passed to ``httpx.Client.request`` (``json=...`` etc.).

    Returns:
        The response, status < 500 (4xx answers are the caller's to interpret).

    Raises:
        BackendUnavailable: the server could not be reached on any attempt.
        BackendTimeout: an attempt timed out reading the answer, or the deadline passed.
        BackendError: the server answered 5xx on every attempt.
    """
    attempts = retry.retries + 1
    failure = ""
    last_5xx: httpx.Response | None = None
    start = time.monotonic()
    total = start + timeout_s
    if deadline is not None:
        total = min(total, max(deadline, start + _MIN_REQUEST_TIMEOUT_S))
    with call_deadline(at=total) as in_force:
        end = total if in_force is None else in_force
        for attempt in range(attempts):
            left = end - time.monotonic()
            if left <= 0.0:
                raise BackendTimeout(f"{service}: gave up on {method} {url} after {time.monotonic() - start:.1f} s: "
                                     f"the call's deadline passed ({failure or 'no answer yet'})")
            try:
                response = http.request(method, url, timeout=left, **kwargs)
            except httpx.ConnectTimeout as exc:
                failure, last_5xx = f"connect timeout after {time.monotonic() - start:.1f} s ({exc})", None
            except httpx.TimeoutException as exc:
                raise BackendTimeout(
                    f"{service}: {method} {url} did not answer within {time.monotonic() - start:.1f} s "
                    f"(one deadline for connect, reads and retries: {timeout_s:g} s; {type(exc).__name__})"
                ) from exc
            except httpx.TransportError as exc:
                failure, last_5xx = f"{type(exc).__name__}: {exc}", None
            else:
                if response.status_code < 500:
                    return response
                failure, last_5xx = f"HTTP {response.status_code}: {server_detail(response)}", response
            if attempt + 1 < attempts:
                time.sleep(min(retry.delay(attempt), max(0.0, end - time.monotonic())))
    if last_5xx is not None:
        raise BackendError(f"{service}: {method} {url} failed after {attempts} attempt(s): {failure}")
    raise BackendUnavailable(f"{service}: cannot reach {url} after {attempts} attempt(s): {failure}")


def json_object(response: httpx.Response, *, service: str, what: str) -> dict[str, Any]:
    """The body of ``response`` as a JSON object.

    Args:
        response: a response already known to be the success answer.
        service: service name for error messages.
        what: which answer this is, e.g. ``"GET http://.../status/<id>"``.

    Raises:
        BackendPayloadError: the body is not JSON, or not a JSON object.
    """
    try:
        body = response.json()
    except ValueError as exc:
        snippet = " ".join(response.text[:120].split())
        raise BackendPayloadError(f"{service}: {what} is not JSON (expected a JSON object; got {snippet!r})") from exc
    if not isinstance(body, dict):
        raise BackendPayloadError(f"{service}: {what} is a JSON {type(body).__name__}, expected a JSON object")
    return body


def require_job_id(body: dict[str, Any], *, service: str, url: str) -> str:
    """The ``job_id`` field of a submit answer, checked to be usable in a URL path.

    Raises:
        BackendPayloadError: ``job_id`` is missing, not a string, or has characters outside [A-Za-z0-9_-].
    """
    job_id = body.get("job_id")
    if not isinstance(job_id, str) or not _SAFE_JOB_ID.match(job_id):
        raise BackendPayloadError(
            f"{service}: POST {url} answered job_id={job_id!r}; expected a string of 1-128 characters [A-Za-z0-9_-]"
        )
    return job_id


def report(progress: ProgressCallback | None, stage: str, fraction: float) -> None:
    """Call ``progress(stage, fraction)`` if a callback was given (fraction clipped to [0, 1])."""
    if progress is not None:
        progress(stage, min(1.0, max(0.0, fraction)))


def poll_job(
    fetch_status: Callable[[float], dict[str, Any]],
    *,
    service: str,
    job: str,
    running: Collection[str],
    policy: PollPolicy,
    progress: ProgressCallback | None = None,
    progress_span: tuple[float, float] = (0.05, 0.85),
) -> dict[str, Any]:
    """Poll a job until it is ``completed`` (returned) or ``failed`` (raised).

    Args:
        fetch_status: ``fetch_status(deadline)`` -> the status record (a dict with ``"status"``);
            it must itself raise for unknown jobs; ``deadline`` is a ``time.monotonic()`` instant
            (the wait budget plus one ``policy.max_s``, so the poll due at the budget's end is made).
        service: service name for error messages.
        job: job id (or URL) for error messages.
        running: status values meaning "not done yet" (e.g. queued, processing).
        policy: sleep schedule and total wait budget.
        progress: optional callback; gets ``(status, fraction)`` after every poll.
        progress_span: fractions reported at the start and at the end of the wait budget.

    Returns:
        The final status record, whose ``status`` is ``"completed"``.

    Raises:
        BackendError: the job failed (the message quotes the server's ``error``).
        BackendPayloadError: a status value outside ``running`` + completed/failed.
        BackendTimeout: the job was still running after ``policy.max_wait_s``.
    """
    start = time.monotonic()
    deadline = start + policy.max_wait_s
    pause = policy.initial_s
    status: Any = None
    lo, hi = progress_span
    for _ in range(policy.max_polls):
        record = fetch_status(deadline + policy.max_s)
        status = record.get("status")
        if status == "completed":
            report(progress, "completed", hi)
            return record
        if status == "failed":
            error = record.get("error") or "the server gave no error message"
            raise BackendError(f"{service}: job {job} failed on the server: {error}")
        if status not in running:
            expected = ", ".join(sorted({*running, "completed", "failed"}))
            raise BackendPayloadError(f"{service}: job {job} has status {status!r}; expected one of {expected}")
        elapsed = time.monotonic() - start
        report(progress, str(status), lo + (hi - lo) * elapsed / policy.max_wait_s)
        left = deadline - time.monotonic()
        if left <= 0.0:
            break
        time.sleep(min(pause, left))
        pause = min(policy.max_s, pause * policy.growth)
    raise BackendTimeout(
        f"{service}: job {job} still {status!r} after {time.monotonic() - start:.1f} s (max_wait_s={policy.max_wait_s})"
    )
