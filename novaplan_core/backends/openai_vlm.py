"""VLM role over any OpenAI-compatible chat-completions server (OpenAI, vLLM, SGLang, Ollama, ...).

Images go as PNG data URLs in ``image_url`` content parts, the reply is requested
as a JSON object (``response_format={"type": "json_object"}`` by default), and the
parsed object is checked against the caller's JSON schema with
``schemas.validate_against`` (so the contract's cross-field rules apply to the
``corl2026-v1`` schemas). A reply that is not JSON or breaks the schema gets one
corrective follow-up turn naming the problem; a second bad reply raises
``BackendPayloadError``.

Configuration falls back to the environment: ``NOVAPLAN_VLM_BASE_URL`` then
``OPENAI_BASE_URL`` (neither: the OpenAI API), ``NOVAPLAN_VLM_MODEL`` (required),
``NOVAPLAN_VLM_API_KEY`` then ``OPENAI_API_KEY`` (neither: the dummy key ``EMPTY``,
which local servers accept).
"""

from __future__ import annotations

import base64
import json
import re
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import openai

from novaplan_core.backends._http import call_deadline, deadline_left, first_env, openai_http_client
from novaplan_core.backends.schemas import validate_against
from novaplan_core.errors import (
    BackendError,
    BackendPayloadError,
    BackendTimeout,
    BackendUnavailable,
    ConfigError,
)

DEFAULT_SYSTEM = (
    "You are the vision-language module of a robot manipulation planner. You look at the camera images "
    "you are given, reason about the scene, and reply with one JSON object only."
)
RESPONSE_FORMATS = ("json_object", "json_schema", "none")
_FENCE = re.compile(r"^\s*```[A-Za-z0-9_-]*\s*\n?(.*?)\n?\s*```\s*$", re.DOTALL)
_THINK = re.compile(r"<think>.*?</think>", re.DOTALL)


@dataclass(frozen=True)
class OpenAIVLMConfig:
    """Resolved settings of one OpenAI-compatible VLM endpoint."""

    model: str
    base_url: str | None
    """Server root including ``/v1`` (``http://127.0.0.1:8000/v1``); None = the OpenAI API."""
    api_key: str = field(default="EMPTY", repr=False)
    timeout_s: float = 60.0
    """Total budget of one ``complete_json`` call, seconds: connect, every read (a trickling server
    is cut off), the retries and the corrective turn together."""
    max_retries: int = 2
    """Retries on connection errors, timeouts, 408/409/429 and 5xx, within ``timeout_s``."""
    retry_backoff_s: float = 0.5
    """Sleep before the first retry, seconds; doubles per retry (never past the deadline)."""
    temperature: float | None = None
    """Sampling temperature; None leaves the server default."""
    max_tokens: int | None = None
    """Reply token cap; None leaves the server default."""
    response_format: str = "json_object"
    """``json_object``, ``json_schema`` (schema-guided decoding, e.g. vLLM) or ``none`` (not sent)."""

    @classmethod
    def resolve(cls, base_url: str | None = None, model: str | None = None, api_key: str | None = None,
                **settings: Any) -> OpenAIVLMConfig:
        """Fill unset values from the environment and check ranges.

        Raises:
            ConfigError: no model given or in ``NOVAPLAN_VLM_MODEL``; timeout <= 0; retries < 0;
                unknown response format.
        """
        model = model or first_env("NOVAPLAN_VLM_MODEL")
        if not model:
            raise ConfigError("no VLM model: pass model= or set NOVAPLAN_VLM_MODEL (e.g. Qwen/Qwen2.5-VL-7B-Instruct)")
        cfg = cls(model=model, base_url=base_url or first_env("NOVAPLAN_VLM_BASE_URL", "OPENAI_BASE_URL"),
                  api_key=api_key or first_env("NOVAPLAN_VLM_API_KEY", "OPENAI_API_KEY") or "EMPTY", **settings)
        if not cfg.timeout_s > 0:
            raise ConfigError(f"VLM timeout_s must be > 0 seconds, got {cfg.timeout_s!r}")
        if cfg.max_retries < 0:
            raise ConfigError(f"VLM max_retries must be >= 0, got {cfg.max_retries!r}")
        if cfg.response_format not in RESPONSE_FORMATS:
            raise ConfigError(f"VLM response_format must be one of {RESPONSE_FORMATS}, got {cfg.response_format!r}")
        return cfg


def png_data_url(image: np.ndarray) -> str:
    """``data:image/png;base64,...`` of an (H, W, 3) uint8 RGB image (lossless).

    Raises:
        ConfigError: the array is not (H, W, 3) uint8 with H, W >= 1.
    """
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
        raise ConfigError(f"VLM images must be (H, W, 3) uint8 RGB, got shape {arr.shape} dtype {arr.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr[:, :, ::-1]))
    if not ok:
        raise ConfigError(f"PNG encoding failed for an image of shape {arr.shape}")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def parse_json_reply(text: str | None) -> Any:
    """The JSON value in a model reply: plain, in a Markdown fence, or after a ``<think>`` block.

    Raises:
        BackendPayloadError: empty reply or no parseable JSON in it.
    """
    if text is None or not text.strip():
        raise BackendPayloadError("the reply is empty; expected one JSON object")
    body = _THINK.sub("", text).strip()
    fenced = _FENCE.match(body)
    if fenced:
        body = fenced.group(1).strip()
    try:
        return json.loads(body)
    except json.JSONDecodeError as first:
        start, end = body.find("{"), body.rfind("}")
        if 0 <= start < end:
            try:
                return json.loads(body[start:end + 1])
            except json.JSONDecodeError:
                pass
        raise BackendPayloadError(f"the reply is not valid JSON ({first.msg} at line {first.lineno} "
                                  f"column {first.colno}); it began {text[:120]!r}") from None


def _public_schema(schema: dict) -> dict:
    """The schema without our private ``x-`` keys, for the prompt and for guided decoding."""
    return {k: v for k, v in schema.items() if not k.startswith("x-")}


class OpenAICompatibleVLM:
    """VLM protocol over ``/chat/completions`` of an OpenAI-compatible server.

    Args:
        base_url: server root with ``/v1``; default from the environment (module docstring).
        model: model id as the server names it; default ``NOVAPLAN_VLM_MODEL``.
        api_key: bearer key; default from the environment, else ``EMPTY``.
        timeout_s: total budget of one ``complete_json`` call (connect, reads, retries), seconds.
        max_retries: retries of connection errors, timeouts and 408/409/429/5xx answers.
        temperature, max_tokens, response_format: see ``OpenAIVLMConfig``.
    """

    name = "openai"

    def __init__(self, base_url: str | None = None, model: str | None = None, api_key: str | None = None,
                 timeout_s: float = 60, max_retries: int = 2, *, temperature: float | None = None,
                 max_tokens: int | None = None, response_format: str = "json_object"):
        self.config = OpenAIVLMConfig.resolve(base_url, model, api_key, timeout_s=float(timeout_s),
                                              max_retries=int(max_retries), temperature=temperature,
                                              max_tokens=max_tokens, response_format=response_format)
        # Retries are ours (``_chat``), so that they stay inside the call's one deadline.
        self._client = openai.OpenAI(base_url=self.config.base_url, api_key=self.config.api_key,
                                     timeout=self.config.timeout_s, max_retries=0,
                                     http_client=openai_http_client(timeout=self.config.timeout_s))
        self.url = str(self._client.base_url).rstrip("/")

    def __repr__(self) -> str:
        return f"OpenAICompatibleVLM(model={self.config.model!r}, url={self.url!r})"

    def complete_json(self, prompt: str, images: list[np.ndarray], schema: dict, *,
                      system: str | None = None) -> dict:
        """Ask the model about ``images`` and return its JSON answer, validated against ``schema``.

        Args:
            prompt: the task text.
            images: (H, W, 3) uint8 RGB arrays, sent in order after the text.
            schema: a JSON-schema dict (see ``schemas.schema_for``), also shown to the model.
            system: system message; default ``DEFAULT_SYSTEM``.

        Returns:
            The parsed JSON object.

        Raises:
            BackendPayloadError: two replies in a row were not valid JSON or broke the schema.
            BackendTimeout, BackendUnavailable, BackendError: transport and HTTP failures.
            ConfigError: an image is not (H, W, 3) uint8.
        """
        public = _public_schema(schema)
        text = (f"{prompt}\n\nReply with exactly one JSON object and nothing else (no prose, no Markdown). "
                f"It must satisfy this JSON schema:\n{json.dumps(public, separators=(',', ':'))}")
        content: list[dict] = [{"type": "text", "text": text}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(im)}} for im in images]
        messages: list[dict] = [{"role": "system", "content": system or DEFAULT_SYSTEM},
                                {"role": "user", "content": content}]
        with call_deadline(self.config.timeout_s):
            return self._complete(messages, public, schema)

    def _complete(self, messages: list[dict], public: dict, schema: dict) -> dict:
        """The ask-check-correct loop of ``complete_json`` (under its deadline)."""
        for attempt in range(2):
            reply, finish = self._chat(messages, public)
            try:
                obj = parse_json_reply(reply)
                return validate_against(obj, schema)
            except BackendPayloadError as exc:
                problem = str(exc)
                if finish == "length":
                    problem += " (the reply was cut off at the token limit; max_tokens may be too small)"
                if attempt == 1:
                    raise BackendPayloadError(
                        f"VLM {self.config.model!r} at {self.url} gave no usable JSON after one corrective "
                        f"retry: {problem}") from None
            messages += [{"role": "assistant", "content": reply or ""},
                         {"role": "user", "content": (
                             f"That reply cannot be used: {problem}. Answer the same request again with only "
                             "one JSON object that satisfies the schema, no other text.")}]
        raise BackendError("unreachable")  # pragma: no cover  (the loop returns or raises)

    def _chat(self, messages: list[dict], schema: dict) -> tuple[str | None, str | None]:
        """One completion: (message content, finish_reason); openai errors mapped to ours."""
        cfg = self.config
        kwargs: dict[str, Any] = {}
        if cfg.response_format == "json_object":
            kwargs["response_format"] = {"type": "json_object"}
        elif cfg.response_format == "json_schema":
            name = re.sub(r"[^A-Za-z0-9_-]", "_", str(schema.get("title", "reply")))[:64]
            kwargs["response_format"] = {"type": "json_schema",
                                         "json_schema": {"name": name, "schema": schema, "strict": False}}
        if cfg.temperature is not None:
            kwargs["temperature"] = cfg.temperature
        if cfg.max_tokens is not None:
            kwargs["max_tokens"] = cfg.max_tokens
        what = f"VLM {cfg.model!r} at {self.url}"
        for attempt in range(cfg.max_retries + 1):
            left = deadline_left()
            try:
                if left is not None and left <= 0.0:
                    raise BackendTimeout(f"{what} did not answer within {cfg.timeout_s:g} s (one deadline for "
                                         f"connect, reads and {attempt + 1} attempt(s))")
                timeout = left if left is not None else cfg.timeout_s
                resp = self._client.chat.completions.create(model=cfg.model, messages=messages,  # type: ignore[arg-type]
                                                            timeout=timeout, **kwargs)
            except openai.OpenAIError as exc:
                left = deadline_left()
                if (attempt < cfg.max_retries and _retriable(exc) and (left is None or left > 0.0)):
                    time.sleep(min(cfg.retry_backoff_s * 2.0**attempt, max(0.0, left or 0.0)))
                    continue
                raise map_openai_error(exc, what, cfg.model, cfg.timeout_s, attempt) from exc
            except (ValueError, TypeError) as exc:  # a 200 whose body is not JSON (or not UTF-8)
                raise BackendPayloadError(f"{what} answered HTTP 200 with a body that is not a JSON chat "
                                          f"completion ({type(exc).__name__}: {str(exc)[:120]})") from exc
            return _first_choice(resp, what)
        raise BackendError("unreachable")  # pragma: no cover  (the loop returns or raises)


def _retriable(exc: Exception) -> bool:
    """Connection errors, timeouts and 408/409/429/5xx answers are worth another attempt."""
    if isinstance(exc, openai.APIConnectionError):  # APITimeoutError is one
        return True
    return isinstance(exc, openai.APIStatusError) and (exc.status_code in (408, 409, 429) or exc.status_code >= 500)


def _first_choice(resp: Any, what: str) -> tuple[str | None, str | None]:
    """(content, finish_reason) of a chat completion; ``BackendPayloadError`` when it has none."""
    choices = getattr(resp, "choices", None)
    if not isinstance(choices, list) or not choices:
        raise BackendPayloadError(f"{what} answered without choices; expected choices[0].message.content")
    message = getattr(choices[0], "message", None)
    content = getattr(message, "content", None)
    finish = getattr(choices[0], "finish_reason", None)
    if message is None or not (content is None or isinstance(content, str)):
        raise BackendPayloadError(f"{what}: choices[0].message.content is {type(content).__name__}; expected a string")
    return content, finish if isinstance(finish, str) else None


def _server_message(exc: openai.APIStatusError) -> str:
    body = exc.body
    if isinstance(body, dict):
        inner = body.get("error", body)
        msg = inner.get("message") if isinstance(inner, dict) else inner
        if msg is None and isinstance(body.get("detail"), str | list):
            msg = body["detail"]
        if msg is not None:
            return str(msg)[:300]
    return (exc.message or "")[:300]


def map_openai_error(exc: Exception, what: str, model: str | None, timeout_s: float, retries: int) -> BackendError:
    """Our error type for an ``openai`` exception raised while talking to ``what`` (a URL/model label)."""
    if isinstance(exc, openai.APITimeoutError):
        return BackendTimeout(f"{what} did not answer within {timeout_s:g} s (one deadline for connect, reads "
                              f"and {retries + 1} attempt(s))")
    if isinstance(exc, openai.APIConnectionError):
        return BackendUnavailable(f"{what} is unreachable after {retries + 1} attempts: "
                                  f"{exc.__cause__ or exc}; is the server running at that URL?")
    if isinstance(exc, openai.APIStatusError):
        code, msg = exc.status_code, _server_message(exc)
        if code == 401:
            return BackendError(f"{what} rejected the request (HTTP 401: {msg}); check the API key")
        if code == 403:
            return BackendError(f"{what} refused access (HTTP 403: {msg}); check the API key's permissions")
        if code == 404:
            return BackendError(f"{what}: HTTP 404 ({msg}); check that the server serves model {model!r} "
                                "and that the base URL ends with /v1")
        if code == 429:
            return BackendError(f"{what} is rate-limiting (HTTP 429 after {retries} retries): {msg}")
        if code >= 500:
            return BackendError(f"{what} failed with HTTP {code} after {retries} retries: {msg}")
        return BackendError(f"{what} rejected the request with HTTP {code}: {msg}")
    return BackendError(f"{what}: unexpected client error {type(exc).__name__}: {exc}")
