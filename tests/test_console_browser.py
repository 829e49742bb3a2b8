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

from tests.helpers import (
    CHROMIUM,
    CHROMIUM_ARGS,
    LEAN_CFG,
    STAGE_CEILING_S,
    UI_CEILING_MS,
    UI_CEILING_S,
    not_over,
    wait_for,
)

SCREENSHOT = Path("/tmp/console.png")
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


def _wait_enabled(button, app, what: str, ceiling_s: float = STAGE_CEILING_S) -> None:
    """Wait until ``button`` is enabled; fails naming ``what``, early if the episode ends first."""
    wait_for(button.is_enabled, f"{what} to be enabled", ceiling_s=ceiling_s,
             alive=lambda: not_over(app), status=lambda: app.status_text, poll_s=0.25)


def _approve_until(page, app, kind: str) -> None:
    """Approve every pending request (proposal, flow, grasp) up to one of ``kind``."""
    approvals = {"review_proposal": "Approve proposal", "choose_flow": "Keep flow", "choose_grasp": "Keep grasp"}

    def step() -> bool:
        pending = app.session.pending
        if pending is not None and pending.kind == kind:
            return True
        if pending is not None and pending.kind in approvals:
            button = page.get_by_role("button", name=approvals[pending.kind], exact=True)
            _wait_enabled(button, app, f"'{approvals[pending.kind]}'", ceiling_s=UI_CEILING_S)
            button.click()
            wait_for(lambda: app.session.pending is not pending, f"the {pending.kind} approval to be taken",
                     ceiling_s=UI_CEILING_S, status=lambda: app.status_text)
        return False

    wait_for(step, f"a {kind} request", ceiling_s=STAGE_CEILING_S, alive=lambda: not_over(app),
             status=lambda: app.status_text, poll_s=0.25)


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
        cfg=LEAN_CFG,
        runs_root=tmp_path / "runs",
        autostart=True,
    )
    browser = page = None
    with sync_playwright() as pw:
        try:
            app.start()
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            page.set_default_timeout(UI_CEILING_MS)
            page.goto(app.url, timeout=UI_CEILING_MS)

            estop = page.get_by_role("button", name="E-STOP")
            expect(estop).to_be_visible(timeout=UI_CEILING_MS)
            expect(estop).to_be_enabled()
            page.get_by_text("Control token", exact=True).first.locator("xpath=ancestor::div[2]").locator(
                "input").first.fill(app.api_token)
            page.get_by_role("button", name="Take control").click()
            expect(page.get_by_text("You control this console.")).to_be_visible(timeout=UI_CEILING_MS)

            approve = page.get_by_role("button", name="Approve top rollout")
            regenerate = page.get_by_role("button", name="Regenerate")
            while True:
                _approve_until(page, app, "choose_rollout")
                _wait_enabled(approve, app, "'Approve top rollout'")
                pending = app.session.pending
                if pending is None or pending.kind != "choose_rollout":
                    pytest.fail(f"'Approve top rollout' enabled but the session waits for {pending!r}")
                if pending.default.action == "approve":
                    break
                # No candidate passed the rubric: do what an operator (and the auto supervisor) does.
                regenerate.click()
                # The answered panel folds (its buttons leave the page): wait on the session instead.
                def taken(request: object = pending) -> bool:
                    return app.session.pending is not request

                wait_for(taken, "the regenerate answer to be taken", ceiling_s=UI_CEILING_S,
                         status=lambda: app.status_text)
            q_before = _arm_q(app)
            blocks_before = _block_positions(app)

            # The grid of rollouts is on the page as a decoded image, not a placeholder.
            grid = page.locator("img[src^='blob:']").first
            expect(grid).to_be_visible(timeout=UI_CEILING_MS)
            grid_width = grid.evaluate("img => img.naturalWidth")
            if grid_width < 64:
                pytest.fail(f"the rollout grid image is only {grid_width} px wide")
            approve.click()

            execute = page.get_by_role("button", name="Execute motion")
            _approve_until(page, app, "approve_motion")
            _wait_enabled(execute, app, "'Execute motion'")
            if app.session.pending is None or app.session.pending.kind != "approve_motion":
                pytest.fail(f"'Execute motion' enabled but the session waits for {app.session.pending!r}")
            expect(approve).to_be_hidden()  # the answered rollout choice folds: its buttons leave the page
            execute.click()

            wait_for(lambda: float(np.max(np.abs(_arm_q(app) - q_before))) > MIN_JOINT_CHANGE_RAD,
                     "the arm to move after 'Execute motion'", ceiling_s=STAGE_CEILING_S,
                     status=lambda: app.status_text, poll_s=0.2)
            moved = float(np.max(np.abs(_arm_q(app) - q_before)))
            blocks_after = _block_positions(app)
            shift = max(float(np.linalg.norm(blocks_after[n] - blocks_before[n])) for n in blocks_before)
            print(
                f"\nconsole e2e: arm moved {moved:.3f} rad, largest block shift {shift * 1000:.1f} mm, "
                f"{time.monotonic() - t0:.1f} s; status: {app.status_text!r}"
            )
            assert moved > MIN_JOINT_CHANGE_RAD, f"arm joints changed by at most {moved:.4f} rad"
            assert page.locator("img").count() > 0

            confirm = page.get_by_role("button", name="Confirm verdict")
            _wait_enabled(confirm, app, "'Confirm verdict'")
            confirm.click()
            assert app.runner is not None
            events_path = Path(app.runner.log.dir) / "events.jsonl"

            def confirmations() -> list[dict]:
                return [e for e in map(json.loads, events_path.read_text().splitlines())
                        if e["kind"] == "decision_made" and e.get("kind_") == "confirm_verification"]

            confirmed = wait_for(confirmations, "the verdict confirmation in events.jsonl", ceiling_s=UI_CEILING_S,
                                 poll_s=0.2)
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
