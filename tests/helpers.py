"""Shared builders for tests (a scene, a world, a clean rollout)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig, PlannerConfig
from novaplan_core.sim.video_model import FlawRates, SimVideoModel
from novaplan_core.sim.world import SimWorld
from novaplan_core.types import Proposal

CLEAN = FlawRates.none()


LEAN_ROLLOUTS = 2
"""L for the browser and end-to-end tests: two rollouts per proposal instead of the default 4.
Every decision, panel and view is the same with fewer rollouts, and imagining and scoring them is
most of what those tests spend; the default L is exercised by the planning tests and benchmarks."""
LEAN_CFG = NovaPlanConfig(planner=PlannerConfig(rollouts_per_proposal=LEAN_ROLLOUTS))

CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium, driven by playwright in the browser tests."""
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
"""Headless flags under which WebGL works here (software ANGLE) and nothing phones home."""

STAGE_CEILING_S = 1800.0
"""Ceiling for one pipeline stage an end-to-end test waits on (imagining and scoring a batch,
grounding, a watched motion), seconds. Not a speed target: the tests wait on events and this
only stops a hung run; it is generous so that a loaded 2-core machine cannot fail them."""
UI_CEILING_S = 600.0
"""Ceiling for a click or a typed value to reach the server, or a page element to change, seconds."""
UI_CEILING_MS = int(UI_CEILING_S * 1000)
"""The same ceiling for Playwright's ``timeout=`` arguments, milliseconds."""

T = TypeVar("T")


def wait_for(cond: Callable[[], T], what: str, *, ceiling_s: float = STAGE_CEILING_S,
             alive: Callable[[], bool] | None = None, status: Callable[[], Any] | None = None,
             poll_s: float = 0.1) -> T:
    """Poll ``cond`` until it returns a truthy value and return it.

    Fails the test naming ``what`` when ``alive`` reports the run over first, or at
    ``ceiling_s``; ``status`` (e.g. the console's status line) is quoted in the message.
    """
    deadline = time.monotonic() + ceiling_s
    while True:
        value = cond()
        if value:
            return value
        said = f"; status: {status()}" if status is not None else ""
        if alive is not None and not alive():
            value = cond()
            if value:
                return value
            pytest.fail(f"the run ended while waiting for {what}{said}")
        if time.monotonic() > deadline:
            pytest.fail(f"waited {ceiling_s:.0f} s for {what} and it did not happen{said}")
        time.sleep(poll_s)


def not_over(app: Any) -> bool:
    """A console's episode is not over: not started yet (the test takes control first) or still running."""
    return app.runner is None or app.episode_running


def stacking_proposal(obj: str = "blue", target: str = "red") -> Proposal:
    return Proposal(
        action=f"Reach to the {obj} block, grasp it from the top, lift it, move it above the {target} block, "
               f"center it, and lower until seated.",
        track_object=f"{obj} block", target_object=f"{target} block",
    )


def truth_motion_cam(sidecar: dict, T_world_cam: np.ndarray) -> np.ndarray:
    """(T, 3) true object centre per frame in the camera frame."""
    P = np.asarray(sidecar["object_positions_world"])
    Pc = (np.linalg.inv(T_world_cam) @ np.c_[P, np.ones(len(P))].T).T[:, :3]
    return Pc


def world_and_video(seed: int = 0, flaws: FlawRates = CLEAN) -> tuple[SimWorld, SimVideoModel]:
    world = SimWorld(seed)
    return world, SimVideoModel(world, flaws)


def water_plant_layout(task_seed: int) -> tuple[Any, Any]:
    """(world, observation) of the water_plant layout for ``task_seed``, reset as an episode resets it.

    Callers cache it per module (``functools.cache``), so no two files share a world.
    """
    from novaplan_core.sim.tasks import make_task, world_for

    task = make_task("water_plant", task_seed)
    world = world_for(task, task_seed, None)
    world.reset(task_seed, layout=task.layout())
    return world, world.observe()
