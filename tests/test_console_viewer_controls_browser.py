"""Two browsers on one console with a pending decision (no episode): the viewer's controls are
greyed out with a line saying why while E-STOP stays live, and the controller answers with Alt+A.

A thread stands in for the episode (it asks ``OperatorSession.decide`` a ``choose_rollout``
question, as the click benchmark does), so the pages load without rendering a whole step.
"""

from __future__ import annotations

import socket
import threading
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import CHROMIUM, CHROMIUM_ARGS, UI_CEILING_MS, UI_CEILING_S, wait_for

VIEWPORT: Any = {"width": 1600, "height": 1000}

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _open(pw, app, browsers: list):
    browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    browsers.append(browser)
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(UI_CEILING_MS)
    page.goto(app.url, timeout=UI_CEILING_MS)
    page.get_by_role("button", name="E-STOP").wait_for(timeout=UI_CEILING_MS)
    return page


def test_viewer_sees_disabled_controls_and_the_controller_approves_by_keyboard(tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import expect, sync_playwright

    from app.console import ConsoleApp
    from novaplan_core.supervisor import Decision, DecisionRequest

    app = ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=0,
                     runs_root=tmp_path / "runs", autostart=False, api_port=None)
    answers: list[Decision] = []

    def episode_side() -> None:
        request = DecisionRequest(kind="choose_rollout", step=1, summary="test: approve a rollout",
                                  default=Decision("approve", rollout_id=1),
                                  payload={"rollout_ids": [0, 1, 2]})
        answers.append(app.session.decide(request))

    with sync_playwright() as pw:
        browsers: list = []
        try:
            app.start()
            controller = _open(pw, app, browsers)
            row = controller.get_by_text("Control token", exact=True).first.locator("xpath=ancestor::div[2]")
            row.locator("input").first.fill(app.api_token)
            controller.get_by_role("button", name="Take control").click()
            controller.get_by_text("You control this console.").wait_for()
            viewer = _open(pw, app, browsers)
            worker = threading.Thread(target=episode_side, daemon=True)
            worker.start()
            mine = controller.get_by_role("button", name="Approve top rollout")
            expect(mine).to_be_enabled(timeout=UI_CEILING_MS)
            theirs = viewer.get_by_role("button", name="Approve top rollout")
            expect(theirs).to_be_disabled(timeout=UI_CEILING_MS)
            expect(viewer.get_by_role("button", name="Regenerate")).to_be_disabled(timeout=UI_CEILING_MS)
            viewer.get_by_text("decision controls are greyed out in this browser", exact=False).first.wait_for()
            expect(viewer.get_by_role("button", name="E-STOP")).to_be_enabled(timeout=UI_CEILING_MS)
            controller.get_by_text("Alt+A", exact=False).first.wait_for()
            assert app.session.pending is not None and answers == []
            controller.mouse.click(600, 500)  # focus the page (the 3D view), not a text field
            controller.keyboard.press("Alt+A")
            wait_for(lambda: answers, "Alt+A to answer the pending rollout choice", ceiling_s=UI_CEILING_S)
            assert (answers[0].action, answers[0].rollout_id) == ("approve", None)
            assert answers[0].note == "console: approve top rollout"
            worker.join(timeout=UI_CEILING_S)
        finally:
            for browser in browsers:
                browser.close()
            app.stop()
