"""HTTP API over the console's operator session: episodes, decisions, E-STOP, live events, artifacts.

The API and the viser console resolve the same ``OperatorSession``, so both see
the same pending decision. The token holder controls: every state-changing
request carries ``Authorization: Bearer <token>`` (401 when it is missing or
malformed, 403 when it is wrong); anyone who can reach the port may view
(episode listings, artifacts, the event stream). The episode browser page in
``web_assets/`` is served at ``/``; the OpenAPI schema at ``/openapi.json``.

Example:
    api = create_api(console, token, Path("runs"))
    server = ApiServer(api, host="127.0.0.1", port=8081)
    server.start()     # http://127.0.0.1:8081/docs
    ...
    server.stop()
"""

from __future__ import annotations

import asyncio
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Protocol, get_args

import uvicorn
from fastapi import Depends, FastAPI, HTTPException, Query, Request, Security, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, field_validator

import web_assets
from app.api_runs import (
    ARTIFACT_TYPES,
    ArtifactInfo,
    EpisodeInfo,
    RecordingCache,
    RunIndex,
    artifact_file,
    episode_info,
    export_recording,
    list_artifacts,
    read_events,
)
from app.api_stream import EVENT_QUEUE_LEN, DecisionView, EventHub, decision_view
from app.guard import MAX_BODY_BYTES, MAX_WS_CLIENTS, GuardMiddleware, RequestGuard
from novaplan_core.errors import ConfigError, NovaPlanError, PerceptionError
from novaplan_core.supervisor import DECISION_ACTIONS, Decision, OperatorSession

if TYPE_CHECKING:
    from novaplan_core.planning.loop import EpisodeEvent

log = logging.getLogger(__name__)

API_VERSION = "1"
WEB_ASSETS = Path(web_assets.__file__).resolve().parent
WEB_FILES: dict[str, str] = {"index.html": "text/html", "app.js": "text/javascript", "style.css": "text/css",
                             "favicon.ico": "image/x-icon"}
"""The episode browser's files and their media types (nothing else in ``web_assets/`` is served)."""
WS_POLL_S = 1.0
"""How often an idle event-stream handler wakes up to check the client is still there, seconds."""
MIN_TOKEN_LEN = 16
"""Shortest control token accepted, characters."""
VIEW_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
"""Methods that only read; every other request to /api/ needs the token."""
ActionName = Literal["approve", "pick", "rescore", "more", "regenerate", "abort", "execute", "reject", "edit",
                     "force_object", "force_hand", "confirm", "override_success", "override_failure"]

if set(get_args(ActionName)) != {a for actions in DECISION_ACTIONS.values() for a in actions}:
    raise RuntimeError(f"app.api.ActionName {get_args(ActionName)} is out of date with DECISION_ACTIONS")


class ConsoleLike(Protocol):
    """What the API needs from the console (``app.console.ConsoleApp`` is one)."""

    @property
    def session(self) -> OperatorSession: ...

    @property
    def runner(self) -> Any:
        """The episode runner (``episode_id``) once an episode was started, else None."""

    @property
    def episode_running(self) -> bool: ...

    @property
    def url(self) -> str:
        """Address of the viser console."""

    @property
    def status_text(self) -> str: ...

    event_listeners: list[Callable[[EpisodeEvent], None]]
    """Called with every episode event, on the episode thread."""

    def start_episode(self) -> None: ...

    def estop(self) -> None: ...


# -- schemas ----------------------------------------------------------------------------------------


class ApiInfo(BaseModel):
    api_version: str
    console_url: str = Field(description="The viser operator console.")
    current_episode: str | None = Field(description="Episode started by this console, if any.")
    episode_running: bool
    status: str = Field(description="The console's status line (markdown).")


class EpisodeList(BaseModel):
    episodes: list[EpisodeInfo] = Field(description="Newest first.")
    current: str | None = Field(description="Episode of this console, if one was started.")


class ControlResult(BaseModel):
    episode_id: str | None
    message: str


class DecisionBody(BaseModel):
    """An answer to the pending decision."""

    model_config = ConfigDict(extra="forbid")

    action: ActionName = Field(description="One of the pending request's allowed_actions.")
    rollout_id: StrictInt | None = Field(None, ge=0, le=1_000_000,
                                         description="For 'pick' / 'rescore' of a rollout: the grid ID.")
    note: str = Field("", max_length=500, description="Free text recorded in the event log.")
    data: dict[str, Any] = Field(default_factory=dict, description=(
        "The override's details per decision kind: review_proposal edit {proposals: [{action, track_object, "
        "target_object?}], mode?: greedy|strategic}; choose_rollout more {count}; choose_grasp pick "
        "{grasp_index}; review_recovery edit {mode?, contact_px?: [u, v], prompt?, finger?}. "
        "Numbers must be finite (no NaN or Infinity)."))

    @field_validator("data")
    @classmethod
    def _finite(cls, value: dict[str, Any]) -> dict[str, Any]:
        where = _non_finite(value, "data")
        if where is not None:
            raise ValueError(f"{where} is not a finite number; NaN and Infinity are refused")
        return value


def _non_finite(value: Any, path: str, depth: int = 0) -> str | None:
    """The path of the first NaN/Infinity in a JSON value (or of nesting past 32 levels), else None."""
    if depth > 32:
        return f"{path} (nested deeper than 32 levels)"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{path} ({value})"
    if isinstance(value, dict):
        for k, v in value.items():
            if (hit := _non_finite(v, f"{path}.{k}", depth + 1)) is not None:
                return hit
    if isinstance(value, list):
        for i, v in enumerate(value):
            if (hit := _non_finite(v, f"{path}[{i}]", depth + 1)) is not None:
                return hit
    return None


def _json_safe_input(value: Any, depth: int = 0) -> Any:
    """A request value echoed in a 422 as strict JSON: non-finite floats as text, long or deep values cut."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if depth > 4:
        return "..."
    if isinstance(value, dict):
        return {str(k)[:100]: _json_safe_input(v, depth + 1) for k, v in list(value.items())[:50]}
    if isinstance(value, list | tuple):
        return [_json_safe_input(v, depth + 1) for v in list(value)[:50]]
    if isinstance(value, str):
        return value[:500]
    if value is None or isinstance(value, bool | int | float):
        return value
    return str(value)[:500]


class DecisionAccepted(BaseModel):
    kind: str
    step: int
    action: str
    rollout_id: int | None
    note: str


class ArtifactList(BaseModel):
    episode_id: str
    artifacts: list[ArtifactInfo]


class ErrorBody(BaseModel):
    detail: str


# -- the application ----------------------------------------------------------------------------------

_ERRORS: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody}, 401: {"model": ErrorBody}, 403: {"model": ErrorBody},
    404: {"model": ErrorBody}, 409: {"model": ErrorBody},
    413: {"model": ErrorBody, "description": "The request body is over the size limit."},
    421: {"model": ErrorBody, "description": "The Host header does not name this console (DNS rebinding)."},
}
_bearer = HTTPBearer(auto_error=False, description="The control token printed by `novaplan console`.")



def _whole_number(value: Any) -> Any:
    """Query integers as digits only: "0.0" or "1e3" are refused (pydantic's lax mode would take them)."""
    if isinstance(value, str) and not value.isdigit():
        raise ValueError(f"expected a whole number (digits only), got {value!r}")
    return value

def create_api(app: ConsoleLike, token: str, runs_root: Path, *, event_queue_len: int = EVENT_QUEUE_LEN,
               guard: RequestGuard | None = None, max_body_bytes: int = MAX_BODY_BYTES,
               max_ws_clients: int = MAX_WS_CLIENTS) -> FastAPI:
    """The HTTP API over ``app``'s operator session and the run directories under ``runs_root``.

    Args:
        app: The console (or any ``ConsoleLike``) whose session and episode the API drives.
        token: Bearer token that state-changing requests must carry (>= 16 characters, no spaces).
        runs_root: Directory of the run directories (``<runs_root>/<episode_id>/events.jsonl``).
        event_queue_len: Messages buffered per event-stream client before the oldest are dropped.
        guard: Host/Origin policy of every request and handshake (``app.guard``); None: loopback
            names only, any port.
        max_body_bytes: Largest request body read, bytes; larger -> 413.
        max_ws_clients: Most concurrent event-stream clients; more are refused (HTTP 403 at the handshake).
    """
    if max_ws_clients < 1:
        raise ConfigError(f"max_ws_clients={max_ws_clients} must be >= 1")
    if len(token) < MIN_TOKEN_LEN or any(c.isspace() for c in token) or not token.isascii():
        raise ConfigError(f"API token must be >= {MIN_TOKEN_LEN} printable ASCII characters without spaces "
                          f"(got {len(token)} characters); e.g. secrets.token_urlsafe(24)")
    hub = EventHub(event_queue_len)
    index = RunIndex(runs_root)
    recordings = RecordingCache(export_recording)
    app.event_listeners.append(hub.on_event)
    app.session.listeners.append(hub.on_request)
    expected = token.encode()

    def auth_error(header: str | None) -> HTTPException | None:
        """Why a request with this Authorization header may not control, or None if it may."""
        if header is None:
            return HTTPException(401, "missing Authorization header: controlling requests need "
                                      "'Authorization: Bearer <token>' (the token `novaplan console` printed)",
                                 headers={"WWW-Authenticate": "Bearer"})
        scheme, _, value = header.strip().partition(" ")
        if scheme.lower() != "bearer" or not value.strip():
            return HTTPException(401, "malformed Authorization header: expected 'Bearer <token>'",
                                 headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(value.strip().encode("utf-8", "replace"), expected):
            return HTTPException(403, "wrong token: without the console's token a client may view but not control")
        return None

    def require_token(request: Request, _c: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]) -> None:
        """Dependency of the controlling routes (it also puts the bearer scheme in the OpenAPI schema)."""
        error = auth_error(request.headers.get("authorization"))
        if error is not None:
            raise error

    def current_id() -> str | None:
        runner = app.runner
        return str(runner.episode_id) if runner is not None else None

    api = FastAPI(
        title="NovaPlan Console API", version=API_VERSION,
        description="Episodes, decisions, E-STOP, live events and artifacts of the NovaPlan operator console. "
                    "State-changing requests need `Authorization: Bearer <token>`; reading needs nothing. "
                    "Live events: WebSocket `/api/events`.",
    )
    api.state.hub = hub
    control = [Depends(require_token)]

    @api.middleware("http")
    async def control_needs_token(request: Request, call_next: Callable[[Request], Any]) -> Any:
        """Check the token before anything else (body parsing included) on every non-reading /api/ request."""
        if request.method not in VIEW_METHODS and request.url.path.startswith("/api/"):
            error = auth_error(request.headers.get("authorization"))
            if error is not None:
                return JSONResponse({"detail": error.detail}, status_code=error.status_code, headers=error.headers)
        return await call_next(request)

    # Outermost (added last): Host/Origin first, then the body cap, then the token check above.
    api.add_middleware(GuardMiddleware, guard=guard or RequestGuard(), max_body_bytes=max_body_bytes)

    @api.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        """FastAPI's 422, with the offending input echoed as strict JSON (a NaN in it made the 422 a 500)."""
        errors = [{k: (_json_safe_input(v) if k in ("input", "ctx") else v) for k, v in e.items()}
                  for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    @api.exception_handler(NovaPlanError)
    async def core_error(_request: Request, exc: NovaPlanError) -> JSONResponse:
        """A core error that escaped a route: 422 for a bad value (config, unknown object), else 409."""
        status = 422 if isinstance(exc, ConfigError | PerceptionError) else 409
        return JSONResponse({"detail": f"{type(exc).__name__}: {exc}"}, status_code=status)

    @api.get("/api/info", tags=["console"])
    def info() -> ApiInfo:
        """The console's address and what it is doing."""
        return ApiInfo(api_version=API_VERSION, console_url=app.url, current_episode=current_id(),
                       episode_running=app.episode_running, status=app.status_text)

    @api.get("/api/episodes", tags=["episodes"])
    def list_episodes(limit: Annotated[int, BeforeValidator(_whole_number), Query(
            ge=1, le=10_000, description="Most episodes returned.")] = 200) -> EpisodeList:
        """The run directories under the runs root with their status, newest first."""
        cur = current_id()
        return EpisodeList(episodes=index.list(cur if app.episode_running else None, limit), current=cur)

    @api.post("/api/episodes", status_code=201, dependencies=control, tags=["episodes"], responses=_ERRORS)
    def start_episode() -> ControlResult:
        """Start the console's episode (409 while one runs, or when this console already ran its one)."""
        if app.episode_running:
            raise HTTPException(409, f"episode {current_id()} is running; stop it first "
                                     "(POST /api/episodes/current/stop)")
        try:
            app.start_episode()
        except (RuntimeError, NovaPlanError) as exc:
            raise HTTPException(409, f"could not start an episode: {exc}") from exc
        return ControlResult(episode_id=current_id(), message="episode started")

    @api.get("/api/episodes/{episode_id}", tags=["episodes"], responses=_ERRORS)
    def get_episode(episode_id: str) -> EpisodeInfo:
        d = index.run_dir(episode_id)
        return episode_info(d, app.episode_running and episode_id == current_id())

    @api.post("/api/episodes/current/stop", dependencies=control, tags=["episodes"], responses=_ERRORS)
    def stop_episode() -> ControlResult:
        """Abort the running episode at its next decision point (the motion under way finishes; see /api/estop)."""
        if not app.episode_running:
            raise HTTPException(409, "no episode is running")
        app.session.abort()
        return ControlResult(episode_id=current_id(), message="episode stops at its next decision point")

    @api.post("/api/estop", dependencies=control, tags=["episodes"], responses=_ERRORS)
    def estop() -> ControlResult:
        """E-STOP: halt the arm now and abort the episode (also when none is running: none will start)."""
        app.estop()
        return ControlResult(episode_id=current_id(), message="E-STOP: arm halted, episode aborted")

    @api.get("/api/decision", tags=["decisions"], response_model=DecisionView,
             responses={204: {"description": "No decision is pending."}})
    def get_decision() -> Any:
        """The pending decision with its data, or 204 when the loop waits for nothing."""
        pending = app.session.pending
        if pending is None:
            return Response(status_code=204)
        return decision_view(pending)

    @api.post("/api/decision", dependencies=control, tags=["decisions"],
              responses={**_ERRORS, 422: {"description": "Not an allowed action or candidate here."}})
    def post_decision(body: DecisionBody) -> DecisionAccepted:
        """Answer the pending decision (409 when none is pending, 422 when the answer is not allowed)."""
        pending = app.session.pending
        if pending is None:
            raise HTTPException(409, "no decision is pending")
        decision = Decision(body.action, body.rollout_id, note=f"api: {body.note}" if body.note else "api",
                            data=body.data)
        try:
            app.session.submit(decision)
        except NovaPlanError as exc:  # ConfigError, or e.g. a PerceptionError for an unknown object name
            if app.session.pending is None:
                raise HTTPException(409, "no decision is pending") from exc
            allowed = body.action in DECISION_ACTIONS[pending.kind]
            field = ("rollout_id" if allowed and pending.kind == "choose_rollout" and body.action in ("pick", "rescore")
                     else "data" if allowed else "action")
            # Shaped like FastAPI's own validation errors, so a client reads one 422 format.
            raise HTTPException(422, [{"loc": ["body", field], "type": "decision_not_allowed",
                                       "msg": f"{exc} (pending: {pending.kind}, step {pending.step})",
                                       "input": _json_safe_input(getattr(body, field))}]) from exc
        return DecisionAccepted(kind=pending.kind, step=pending.step, action=decision.action,
                                rollout_id=decision.rollout_id, note=decision.note)

    @api.get("/api/episodes/{episode_id}/events", tags=["episodes"], responses=_ERRORS)
    def get_events(episode_id: str, since: Annotated[int, BeforeValidator(_whole_number), Query(
            ge=0, le=10**9, description="Skip this many events (the count already read).")] = 0,
    ) -> list[dict[str, Any]]:
        """The episode's event log (``events.jsonl``) as a list, from event number ``since``."""
        return read_events(index.run_dir(episode_id) / "events.jsonl")[since:]

    @api.get("/api/episodes/{episode_id}/artifacts", tags=["artifacts"], responses=_ERRORS)
    def get_artifacts(episode_id: str) -> ArtifactList:
        """The run directory's images, JSON, arrays and videos."""
        return ArtifactList(episode_id=episode_id, artifacts=list_artifacts(index.run_dir(episode_id)))

    @api.get("/api/episodes/{episode_id}/artifacts/{path:path}", tags=["artifacts"], response_class=FileResponse,
             responses={**_ERRORS, 200: {"content": {t: {} for t in sorted(set(ARTIFACT_TYPES.values()))}}})
    def get_artifact(episode_id: str, path: str) -> FileResponse:
        """One file of the run directory (PNG, JSON, JSONL, NPZ, NPY, MP4, RRD)."""
        target = artifact_file(index.run_dir(episode_id), path)
        return FileResponse(target, media_type=ARTIFACT_TYPES[target.suffix.lower()])

    @api.get("/api/episodes/{episode_id}/recording.rrd", tags=["artifacts"], response_class=FileResponse,
             responses={**_ERRORS, 501: {"model": ErrorBody, "description": "The rerun exporter is missing."},
                        200: {"content": {"application/octet-stream": {}}}})
    def get_recording(episode_id: str, request: Request) -> FileResponse:
        """The episode as a rerun recording: anyone may fetch one already built for the current event log;
        building it (once per event-log version, under a per-run lock) needs the token."""
        run_dir = index.run_dir(episode_id)
        out = recordings.fresh(run_dir)
        if out is None:
            error = auth_error(request.headers.get("authorization"))
            if error is not None:
                detail = (f"{error.detail}. The recording of {episode_id} is not built yet (or is older than its "
                          "event log); a token holder's GET builds it, then anyone may download it")
                raise HTTPException(error.status_code, detail, headers=error.headers)
            out = recordings.build(run_dir)
        return FileResponse(out, media_type="application/octet-stream", filename=f"{episode_id}.rrd")

    @api.websocket("/api/events")
    async def events_ws(ws: WebSocket) -> None:
        """Live episode events and decision changes as JSON messages (viewing needs no token)."""
        sub = hub.try_subscribe(asyncio.get_running_loop(), max_ws_clients)
        if sub is None:  # before accept: the client gets HTTP 403, and the server keeps its memory
            log.warning("event stream: refusing a client, %d already connected (max_ws_clients)", max_ws_clients)
            await ws.close(code=1013)
            return
        try:
            await ws.accept()
        except BaseException:
            hub.unsubscribe(sub)
            raise
        receiver = asyncio.ensure_future(ws.receive())
        try:
            pending = app.session.pending
            await ws.send_json({"type": "hello", "api_version": API_VERSION, "episode_id": current_id(),
                                "episode_running": app.episode_running,
                                "pending": decision_view(pending).model_dump() if pending is not None else None})
            while not sub.closed:
                waiter = asyncio.ensure_future(sub.wait())
                done, _ = await asyncio.wait({receiver, waiter}, timeout=WS_POLL_S,
                                             return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                if receiver in done:
                    if receiver.result().get("type") == "websocket.disconnect":
                        break
                    receiver = asyncio.ensure_future(ws.receive())  # what a viewer sends is ignored
                items, dropped = sub.drain()
                if dropped:
                    await ws.send_json({"type": "dropped", "count": dropped})
                for message in items:
                    await ws.send_json(message)
        except (WebSocketDisconnect, RuntimeError):  # the client went away mid-send
            pass
        finally:
            receiver.cancel()
            hub.unsubscribe(sub)

    def _asset(name: str) -> Callable[[], FileResponse]:
        def serve() -> FileResponse:
            return FileResponse(WEB_ASSETS / name, media_type=WEB_FILES[name], headers={"Cache-Control": "no-cache"})
        return serve

    api.add_api_route("/", _asset("index.html"), methods=["GET"], include_in_schema=False)
    for name in WEB_FILES:
        api.add_api_route(f"/{name}", _asset(name), methods=["GET"], include_in_schema=False)
    return api


class ApiServer:
    """Runs an ASGI app with uvicorn on a daemon thread.

    Args:
        app: The FastAPI application (``create_api``).
        host: Interface to bind; 127.0.0.1 keeps the API local.
        port: TCP port; 0 picks a free one (see ``port`` after ``start``).
        startup_timeout_s: How long ``start`` waits for the socket to be bound, seconds.
    """

    def __init__(self, app: FastAPI, *, host: str = "127.0.0.1", port: int = 8081, startup_timeout_s: float = 10.0):
        if not 0 <= port <= 65535:
            raise ConfigError(f"API port {port} is out of range; allowed: 0 (any free port) to 65535")
        self._app = app
        self._host = host
        self._port = port
        self._timeout = startup_timeout_s
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The bound port once started, else the one requested."""
        if self._server is not None and self._server.started and self._server.servers:
            return int(self._server.servers[0].sockets[0].getsockname()[1])
        return self._port

    @property
    def url(self) -> str:
        return f"http://{self._host}:{self.port}"

    def start(self) -> None:
        """Bind and serve; raises ConfigError if the server is not up within ``startup_timeout_s``."""
        if self._server is not None:
            raise RuntimeError("ApiServer.start() was already called")
        config = uvicorn.Config(self._app, host=self._host, port=self._port, log_level="warning",
                                lifespan="off", timeout_graceful_shutdown=2)
        self._server = server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._serve, args=(server,), name="http-api", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self._timeout
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                server.should_exit = True
                raise ConfigError(f"the HTTP API did not start on {self._host}:{self._port} within "
                                  f"{self._timeout:.0f} s (port in use? choose another with --api-port)")
            time.sleep(0.02)

    @staticmethod
    def _serve(server: uvicorn.Server) -> None:
        try:
            server.run()
        except SystemExit:  # uvicorn's way of failing to bind; it logged why, and ``start`` reports it
            pass

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the event streams and shut the server down (idempotent)."""
        hub = getattr(self._app.state, "hub", None)
        if isinstance(hub, EventHub):
            hub.close()
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
            if self._thread.is_alive():
                log.warning("HTTP API thread still running %.0f s after shutdown", timeout_s)
            self._thread = None
