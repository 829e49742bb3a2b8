"""Schemathesis over the API's whole OpenAPI schema, with and without the token: how many 5xx.

``fuzz_api`` builds the API over a stand-in console (a real ``OperatorSession`` kept
busy with pending decisions, so the decision routes reach their validation) and a
temporary runs directory with one small finished run, then sends every operation
schema-generated requests, valid and malformed, once with the bearer token and once
without. It counts what it sent and the answers >= 500; ``novaplan bench reliability``
reports them as ``api_requests`` / ``api_5xx``, and ``tests/test_api_fuzz.py`` holds
the count at 0.

Needs the dev extra (``schemathesis``, ``hypothesis``); both are imported on call.
"""

from __future__ import annotations

import json
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from novaplan_core.supervisor import Decision, DecisionRequest, OperatorSession

FUZZ_TOKEN = "fuzz-token-0123456789abcdef"
FUZZ_HOST = "testserver"
"""The Host schemathesis' ASGI client sends; the fuzzed API allows it besides the loopback names."""
RUN_ID = "20260101_100000_block_stacking_s3_fuzzzz"


class _Console:
    """The ``ConsoleLike`` the fuzzed API drives: a real session, no episode, E-STOP counted."""

    def __init__(self) -> None:
        self.session = OperatorSession()
        self.runner: Any = None
        self.url = "http://127.0.0.1:8080"
        self.status_text = "fuzzing"
        self.event_listeners: list = []
        self.estops = 0
        self._running = False

    @property
    def episode_running(self) -> bool:
        return self._running

    def start_episode(self) -> None:
        if self.runner is not None:
            raise RuntimeError("this console already ran its episode")
        self.runner = SimpleNamespace(episode_id=RUN_ID)
        self._running = True

    def estop(self) -> None:
        self.estops += 1
        self._running = False


def _requests() -> list[DecisionRequest]:
    """Pending decisions of three kinds, so POST /api/decision meets ids, data and object names."""
    from novaplan_core.planning.decisions import proposal_request
    from novaplan_core.planning.loop_base import scene_body
    from novaplan_core.types import Proposal

    objects = {"red_block", "blue_block"}
    choose = DecisionRequest(kind="choose_rollout", step=1, summary="choose", default=Decision("approve", 1),
                             payload={"rollout_ids": [0, 1, 2, 3]})
    motion = DecisionRequest(kind="approve_motion", step=1, summary="motion", default=Decision("execute"),
                             payload={"safety": {"ok": True}})
    review = proposal_request(1, [Proposal(action="stack red on blue", track_object="red block",
                                           target_object="blue block")], "greedy", sorted(objects),
                              lambda name: scene_body(name) in objects)
    return [choose, motion, review]


class _Rearm:
    """Keeps a decision pending (cycling through ``_requests``) while the fuzzer answers them."""

    def __init__(self, session: OperatorSession):
        self.session = session
        self.requests = _requests()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fuzz-decisions", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i = 0
        while not self._stop.is_set():
            self.session.decide(self.requests[i % len(self.requests)])
            i += 1
            self._stop.wait(0.005)

    def close(self) -> None:
        self._stop.set()
        self.session.abort()
        self._thread.join(timeout=5.0)


def _write_run(root: Path) -> None:
    """One finished run with an image, a trajectory and a summary (what the artifact routes serve)."""
    import numpy as np

    from novaplan_core.episode import EpisodeLog

    log = EpisodeLog(root, RUN_ID)
    log.event("episode_started", 0, episode_id=RUN_ID, task="block_stacking", goal="stack", seed=3)
    log.write_image(1, "start.png", np.zeros((24, 32, 3), np.uint8))
    log.event("decision_made", 1, kind_="choose_rollout", action="approve", rollout_id=1, note="auto")
    log.event("step_done", 1, success=True)
    log.write_json(log.dir / "closed_loop_summary.json", {
        "episode_id": RUN_ID, "success": True, "steps_completed": 1, "steps_total": 1, "executed_steps": 1,
        "error": None, "task": "block_stacking", "seed": 3})
    log.close()


@dataclass
class FuzzReport:
    """What one fuzzing pass sent and got back."""

    api_requests: int = 0
    api_5xx: int = 0
    by_status: dict[int, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    """'<status> <method> <path>' of the first 5xx answers (at most 20)."""
    unsatisfiable: list[str] = field(default_factory=list)
    """(operation, mode, token) passes that had nothing to generate (e.g. no input to malform)."""

    def to_json(self) -> dict:
        return {"api_requests": self.api_requests, "api_5xx": self.api_5xx,
                "by_status": {str(k): v for k, v in sorted(self.by_status.items())}, "failures": self.failures,
                "unsatisfiable": len(self.unsatisfiable)}


def _malformable(operation: Any) -> bool:
    """True if the operation takes a body or a query/header parameter, or a path parameter that is not a
    free-form string: something a malformed request can break (else negative generation has nothing to do)."""
    raw = operation.definition.raw
    if raw.get("requestBody"):
        return True
    for param in raw.get("parameters", []):
        if param.get("in") != "path" or param.get("schema", {}).get("type") != "string":
            return True
    return False


def _sender(report: FuzzReport, headers: dict | None, method: str) -> Any:
    """One hypothesis test body: send the case, count its answer."""

    def send(case: Any) -> None:
        response = case.call(headers=headers)
        report.api_requests += 1
        status = int(response.status_code)
        report.by_status[status] = report.by_status.get(status, 0) + 1
        if status >= 500:
            report.api_5xx += 1
            if len(report.failures) < 20:
                report.failures.append(f"{status} {method} {case.formatted_path} "
                                       f"{json.dumps(case.body, default=str)[:200]}")

    return send


def fuzz_api(examples: int = 20, *, seed: int = 0, with_token: tuple[bool, ...] = (True, False),
             runs_root: Path | None = None) -> FuzzReport:
    """Send ``examples`` schema-generated requests per operation, generation mode (valid, malformed) and
    token setting; count the answers >= 500.

    Args:
        examples: requests per (operation, mode, token) triple (hypothesis ``max_examples``).
        seed: hypothesis seed, so a pass can be repeated.
        with_token: which token settings to run (True: the bearer token on every request).
        runs_root: runs directory to serve (None: a temporary one with one finished run).

    Returns:
        The counts; ``api_5xx == 0`` is the pass mark.
    """
    import schemathesis
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hypothesis_seed
    from hypothesis import strategies as st
    from hypothesis.errors import Unsatisfiable
    from schemathesis import GenerationMode
    from schemathesis.core.result import Err

    from app.api import create_api
    from app.guard import RequestGuard

    report = FuzzReport()
    with tempfile.TemporaryDirectory(prefix="novaplan-fuzz-") as tmp:
        root = runs_root
        if root is None:
            root = Path(tmp) / "runs"
            _write_run(root)
        console = _Console()
        api = create_api(console, FUZZ_TOKEN, root, guard=RequestGuard(allowed_hosts=(FUZZ_HOST,)))
        schema = schemathesis.openapi.from_asgi("/openapi.json", api)
        rearm = _Rearm(console.session)
        try:
            for result in schema.get_all_operations():
                if isinstance(result, Err):  # the schema itself is broken: a failure of its own kind
                    report.failures.append(f"invalid operation in the OpenAPI schema: {result.err()}")
                    report.api_5xx += 1
                    continue
                operation = result.ok()
                method, path = operation.method.upper(), operation.path
                modes = [GenerationMode.POSITIVE]
                if _malformable(operation):
                    modes.append(GenerationMode.NEGATIVE)
                for mode in modes:
                    strategies = [operation.as_strategy(generation_mode=mode)]
                    if "{episode_id}" in path:
                        strategies.append(operation.as_strategy(generation_mode=mode,
                                                                path_parameters={"episode_id": RUN_ID}))
                    for token in with_token:
                        headers = {"Authorization": f"Bearer {FUZZ_TOKEN}"} if token else None
                        sender = _sender(report, headers, method)
                        run = hypothesis_seed(seed)(settings(
                            max_examples=examples, deadline=None, suppress_health_check=list(HealthCheck),
                            database=None)(given(case=st.one_of(strategies))(sender)))
                        try:
                            run()
                        except Unsatisfiable:  # nothing to malform (no parameters or only free strings)
                            report.unsatisfiable.append(f"{method} {path} {mode.value}")
        finally:
            rearm.close()
    return report
