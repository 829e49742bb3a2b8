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
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any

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
        timeout_s: per-attempt timeout, seconds (cut to what is left before ``deadline``).
        deadline: optional ``time.monotonic()`` instant after which nothing more is tried.
        **kwargs: passed to ``httpx.Client.request`` (``json=...`` etc.).

    Returns:
        The response, status < 500 (4xx answers are the caller's to interpret).

    Raises:
        BackendUnavailable: the server could not be reached on any attempt.
        BackendTimeout: an attempt timed out reading the answer, or ``deadline`` passed.
        BackendError: the server answered 5xx on every attempt.
    """
    attempts = retry.retries + 1
    failure = ""
    last_5xx: httpx.Response | None = None
    for attempt in range(attempts):
        timeout = timeout_s
        if deadline is not None:
            left = deadline - time.monotonic()
            if left <= 0.0:
                raise BackendTimeout(f"{service}: gave up on {method} {url}: wait budget used up ({failure or 'no answer yet'})")
            timeout = max(_MIN_REQUEST_TIMEOUT_S, min(timeout_s, left))
        try:
            response = http.request(method, url, timeout=timeout, **kwargs)
        except httpx.ConnectTimeout as exc:
            failure, last_5xx = f"connect timeout after {timeout:.1f} s ({exc})", None
        except httpx.TimeoutException as exc:
            raise BackendTimeout(
                f"{service}: {method} {url} did not answer within {timeout:.1f} s ({type(exc).__name__})"
            ) from exc
        except httpx.TransportError as exc:
            failure, last_5xx = f"{type(exc).__name__}: {exc}", None
        else:
            if response.status_code < 500:
                return response
            failure, last_5xx = f"HTTP {response.status_code}: {server_detail(response)}", response
        if attempt + 1 < attempts:
            pause = retry.delay(attempt)
            if deadline is not None:
                pause = min(pause, max(0.0, deadline - time.monotonic()))
            time.sleep(pause)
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
