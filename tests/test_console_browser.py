"""End to end through a real browser: the operator approves every decision of a step, the arm moves.

Starts the console on a free local port with the block-stacking episode, drives
headless Chromium with Playwright (the page takes control with the console's token,
then approves the proposal, the top rollout, the flow, the grasp, the motion and the
verdict), and checks the effect on the live simulated world (joint positions), not
just on the page.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import CHROMIUM, CHROMIUM_ARGS

SCREENSHOT = Path("/tmp/console.png")
PAGE_LOAD_TIMEOUT_MS = 60_000
"""The viser client bundle and first websocket sync, milliseconds."""
DECISION_TIMEOUT_S = 240.0
"""Imagining and scoring rollouts (incl. regenerations), or grounding and planning, on CPU, seconds."""
MOTION_TIMEOUT_S = 120.0
"""From "Execute motion" to a visible arm motion, seconds."""
MIN_JOINT_CHANGE_RAD = 0.05
"""Largest joint change that counts as "the arm moved", radians."""

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _arm_q(app) -> np.ndarray:
    world = app.world
    with world.lock:
        return world.data.qpos[world.scene.arm_qpos_adr].copy()


def _block_positions(app) -> dict[str, np.ndarray]:
    return {name: app.world.block_pose(name)[0] for name in app.world.scene.info.block_names}


def _wait_enabled(button, app, deadline: float) -> None:
    """Wait until ``button`` is enabled (until ``deadline``, monotonic seconds).

    Fails early, with the console's status line, if the episode ends first.
    """
    while time.monotonic() < deadline:
        if button.is_enabled():
            return
        if not app.episode_running:
            pytest.fail(f"the episode ended before the button was enabled; status: {app.status_text}")
        time.sleep(0.25)
    pytest.fail(f"button still disabled at the deadline; status: {app.status_text}")


def _approve_until(page, app, kind: str, deadline: float) -> None:
    """Approve every pending request (proposal, flow, grasp) up to one of ``kind``."""
    approvals = {"review_proposal": "Approve proposal", "choose_flow": "Keep flow", "choose_grasp": "Keep grasp"}
    while time.monotonic() < deadline:
        pending = app.session.pending
        if pending is not None and pending.kind == kind:
            return
        if pending is not None and pending.kind in approvals:
            button = page.get_by_role("button", name=approvals[pending.kind], exact=True)
            _wait_enabled(button, app, deadline)
            button.click()
            while app.session.pending is pending and time.monotonic() < deadline:
                time.sleep(0.1)
            continue
        if not app.episode_running:
            pytest.fail(f"the episode ended before {kind} was asked; status: {app.status_text}")
        time.sleep(0.25)
    pytest.fail(f"no {kind} request before the deadline; status: {app.status_text}")


def test_operator_approves_and_arm_moves(tmp_path: Path) -> None:
    """Approve every decision of the first step in the browser; the simulated arm must move."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import expect, sync_playwright

    from app.console import ConsoleApp

    t0 = time.monotonic()
    app = ConsoleApp(
        host="127.0.0.1",
        port=_free_port(),
        task_name="block_stacking",
        seed=0,
        runs_root=tmp_path / "runs",
        autostart=True,
    )
    browser = page = None
    with sync_playwright() as pw:
        try:
            app.start()
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(app.url, timeout=PAGE_LOAD_TIMEOUT_MS)

            estop = page.get_by_role("button", name="E-STOP")
            expect(estop).to_be_visible(timeout=PAGE_LOAD_TIMEOUT_MS)
            expect(estop).to_be_enabled()
            page.get_by_text("Control token", exact=True).first.locator("xpath=ancestor::div[2]").locator(
                "input").first.fill(app.api_token)
            page.get_by_role("button", name="Take control").click()
            expect(page.get_by_text("You control this console.")).to_be_visible(timeout=30_000)

            approve = page.get_by_role("button", name="Approve top rollout")
            regenerate = page.get_by_role("button", name="Regenerate")
            choose_deadline = time.monotonic() + DECISION_TIMEOUT_S
            while True:
                _approve_until(page, app, "choose_rollout", choose_deadline)
                _wait_enabled(approve, app, choose_deadline)
                pending = app.session.pending
                if pending is None or pending.kind != "choose_rollout":
                    pytest.fail(f"'Approve top rollout' enabled but the session waits for {pending!r}")
                if pending.default.action == "approve":
                    break
                # No candidate passed the rubric: do what an operator (and the auto supervisor) does.
                regenerate.click()
                expect(approve).to_be_disabled(timeout=10_000)
            q_before = _arm_q(app)
            blocks_before = _block_positions(app)

            # The grid of rollouts is on the page as a decoded image, not a placeholder.
            grid = page.locator("img[src^='blob:']").first
            expect(grid).to_be_visible(timeout=30_000)
            grid_width = grid.evaluate("img => img.naturalWidth")
            if grid_width < 64:
                pytest.fail(f"the rollout grid image is only {grid_width} px wide")
            approve.click()

            execute = page.get_by_role("button", name="Execute motion")
            _approve_until(page, app, "approve_motion", time.monotonic() + DECISION_TIMEOUT_S)
            _wait_enabled(execute, app, time.monotonic() + DECISION_TIMEOUT_S)
            if app.session.pending is None or app.session.pending.kind != "approve_motion":
                pytest.fail(f"'Execute motion' enabled but the session waits for {app.session.pending!r}")
            expect(approve).to_be_disabled()
            execute.click()

            deadline = time.monotonic() + MOTION_TIMEOUT_S
            moved = 0.0
            while time.monotonic() < deadline:
                moved = float(np.max(np.abs(_arm_q(app) - q_before)))
                if moved > MIN_JOINT_CHANGE_RAD:
                    break
                time.sleep(0.2)
            blocks_after = _block_positions(app)
            shift = max(float(np.linalg.norm(blocks_after[n] - blocks_before[n])) for n in blocks_before)
            print(
                f"\nconsole e2e: arm moved {moved:.3f} rad, largest block shift {shift * 1000:.1f} mm, "
                f"{time.monotonic() - t0:.1f} s; status: {app.status_text!r}"
            )
            assert moved > MIN_JOINT_CHANGE_RAD, (
                f"arm joints changed by at most {moved:.4f} rad within {MOTION_TIMEOUT_S} s; status: {app.status_text}"
            )
            assert page.locator("img").count() > 0

            confirm = page.get_by_role("button", name="Confirm verdict")
            _wait_enabled(confirm, app, time.monotonic() + MOTION_TIMEOUT_S)
            confirm.click()
            assert app.runner is not None
            events_path = Path(app.runner.log.dir) / "events.jsonl"
            deadline = time.monotonic() + 30.0
            confirmed: list[dict] = []
            while not confirmed and time.monotonic() < deadline:
                confirmed = [e for e in map(json.loads, events_path.read_text().splitlines())
                             if e["kind"] == "decision_made" and e.get("kind_") == "confirm_verification"]
                time.sleep(0.2)
            assert confirmed and confirmed[0]["action"] == "confirm", "the verdict confirmation was not logged"
        finally:
            if page is not None:
                try:
                    page.screenshot(path=str(SCREENSHOT))
                except Exception as exc:  # a failed screenshot must not hide the test's own failure
                    print(f"screenshot failed: {exc}")
            if browser is not None:
                browser.close()
            app.stop()
