"""A stand-in for the operator console behind ``app.api.ConsoleLike``, and run directories with known content.

``FakeConsole`` holds a real ``OperatorSession`` (so decisions go through the
core's validation) but no world: ``start_episode`` only records that an episode
"runs". ``PendingDecision`` publishes a request on the session from a thread, as
the episode runner does, and keeps the answer. ``write_runs`` lays out run
directories with ``novaplan_core.episode.EpisodeLog``, the writer the loop uses.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from novaplan_core.episode import EpisodeLog
from novaplan_core.supervisor import Decision, DecisionRequest, OperatorSession

SESSION_WAIT_S = 5.0
"""Longest wait for the session to publish or resolve a request, seconds."""


class FakeConsole:
    """What the API drives: a session, an episode flag, the console's URL, E-STOP."""

    def __init__(self, url: str = "http://127.0.0.1:18080"):
        self.session = OperatorSession()
        self.runner: Any = None
        self.url = url
        self.status_text = "idle"
        self.event_listeners: list = []
        self.estops = 0
        self._running = False

    @property
    def episode_running(self) -> bool:
        return self._running

    def start_episode(self) -> None:
        if self.runner is not None:
            raise RuntimeError("this console already ran its episode; start a new console for another")
        self.runner = SimpleNamespace(episode_id="fake_episode_s0")
        self._running = True

    def estop(self) -> None:
        self.estops += 1
        self.session.abort()
        self._running = False

    def emit(self, event: Any) -> None:
        """Send an episode event to the listeners, as the episode thread does."""
        for cb in list(self.event_listeners):
            cb(event)


def choose_request(step: int = 1, ids: tuple[int, ...] = (0, 1, 2, 3), default_id: int = 1) -> DecisionRequest:
    return DecisionRequest(
        kind="choose_rollout", step=step, summary=f"step {step}: choose a rollout",
        default=Decision("approve", default_id, note="auto: top score"),
        payload={"rollout_ids": list(ids), "scores": [{"rollout_id": i, "score": 0.5 + 0.1 * i} for i in ids],
                 "action": "stack blue on red"},
    )


class PendingDecision:
    """Publishes ``request`` on ``session`` from a thread (like the episode runner) and keeps the answer."""

    def __init__(self, session: OperatorSession, request: DecisionRequest):
        self.session = session
        self.request = request
        self.answer: Decision | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + SESSION_WAIT_S
        while session.pending is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the session did not publish the request within {SESSION_WAIT_S} s")
            time.sleep(0.005)

    def _run(self) -> None:
        self.answer = self.session.decide(self.request)

    def wait(self) -> Decision:
        self._thread.join(timeout=SESSION_WAIT_S)
        if self.answer is None:
            raise TimeoutError(f"the request was not answered within {SESSION_WAIT_S} s")
        return self.answer


@dataclass(frozen=True)
class RunsFixture:
    root: Path
    succeeded: str
    """Finished, successful, with step_001/start.png and grid.png."""
    aborted: str
    """Aborted at its first decision (summary written), grid.png only."""
    incomplete: str
    """Still being written (or killed): no summary, no images, a torn last line."""
    start_png: bytes
    """Bytes of the successful episode's step_001/start.png."""


def _image(seed: int, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)


def write_runs(root: Path) -> RunsFixture:
    """Three run directories under ``root`` with the statuses the API must report, oldest first."""
    ok = EpisodeLog(root, "20260101_100000_block_stacking_s3_aaaaaa")
    ok.event("episode_started", 0, episode_id=ok.episode_id, task="block_stacking", goal="stack", seed=3)
    ok.write_image(1, "start.png", _image(1))
    ok.write_image(1, "grid.png", _image(2, 96, 128))
    ok.event("decision_made", 1, kind_="choose_rollout", action="approve", rollout_id=2, note="auto")
    ok.event("step_done", 1, success=True)
    ok.event("step_done", 2, success=True)
    Ts = np.tile(np.eye(4), (3, 1, 1))
    np.savez(ok.step_dir(1) / "trajectory.npz", times=np.array([0.0, 0.5, 1.0]), q=np.zeros((3, 7)),
             qd=np.zeros((3, 7)), gripper=np.full(3, 0.04), Ts_world_tcp=Ts, waypoints_world_tcp=Ts[:2])
    ok.write_json(ok.dir / "closed_loop_summary.json", {
        "episode_id": ok.episode_id, "success": True, "steps_completed": 2, "steps_total": 2,
        "executed_steps": 2, "error": None, "task": "block_stacking", "seed": 3})
    ok.close()

    ab = EpisodeLog(root, "20260101_110000_block_stacking_s4_bbbbbb")
    ab.event("episode_started", 0, episode_id=ab.episode_id, task="block_stacking", goal="stack", seed=4)
    ab.write_image(1, "grid.png", _image(3, 96, 128))
    ab.event("aborted", 1, message="EpisodeAborted: E-STOP")
    ab.write_json(ab.dir / "closed_loop_summary.json", {
        "episode_id": ab.episode_id, "success": False, "steps_completed": 0, "steps_total": 2,
        "executed_steps": 0, "error": "EpisodeAborted: E-STOP", "task": "block_stacking", "seed": 4})
    ab.close()

    inc = EpisodeLog(root, "20260101_120000_pyramid_s5_cccccc")
    inc.event("episode_started", 0, episode_id=inc.episode_id, task="pyramid", goal="build", seed=5)
    inc.event("proposal", 1, action="move")
    inc.close()
    with open(inc.dir / "events.jsonl", "a", encoding="utf-8") as fh:
        fh.write('{"t": 1.0, "kind": "rollouts_sc')  # torn: the writer was killed mid-line

    return RunsFixture(root=root, succeeded=ok.episode_id, aborted=ab.episode_id, incomplete=inc.episode_id,
                       start_png=(ok.dir / "step_001" / "start.png").read_bytes())
