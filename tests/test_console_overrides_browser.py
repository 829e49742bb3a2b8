"""Every decision point overridden from a real browser, and a viewer who cannot decide.

One block-stacking step in the console (physics unpaced) driven through headless
Chromium: the controlling page takes control with the console's token, edits the
proposal's action text, forces hand flow, picks the second-best grasp, executes the
motion and marks the verification a failure. The effect is checked in the run
directory's ``events.jsonl``, which the loop writes, not on the page.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import CHROMIUM, CHROMIUM_ARGS, STAGE_CEILING_S, UI_CEILING_MS, UI_CEILING_S, wait_for

VIEWER_WAIT_S = 3.0
"""How long a viewer's click is given to (wrongly) be submitted, seconds."""
VIEWPORT = {"width": 1100, "height": 760}
"""Browser viewport, CSS pixels (the GUI panel needs about 420 of the width)."""
STEP_KINDS = {"review_proposal", "choose_rollout", "choose_flow", "choose_grasp", "approve_motion",
              "confirm_verification"}
"""The decisions of one step, in the loop's order (recovery comes with the next step)."""
EDIT_SUFFIX = " Operator edit: keep the blue block level."

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _console(tmp_path: Path):
    from app.console import ConsoleApp

    return ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=0,
                      runs_root=tmp_path / "runs", autostart=True, realtime_factor=0.0, api_port=None)


def _fill(page, label: str, text: str) -> None:
    """Type ``text`` into the viser GUI field labelled ``label`` (an input or a text area)."""
    row = page.get_by_text(label, exact=True).first.locator("xpath=ancestor::div[2]")
    row.locator("input, textarea").first.fill(text, timeout=UI_CEILING_MS)


def _wait(cond, what: str, app, ceiling_s: float = UI_CEILING_S) -> Any:
    """Wait on an event of the episode or the page (see ``tests.helpers.wait_for``)."""
    return wait_for(cond, what, ceiling_s=ceiling_s, alive=lambda: app.episode_running,
                    status=lambda: app.status_text)


def _pending(app, kinds: set[str]):
    pending = app.session.pending
    return pending if pending is not None and pending.kind in kinds else None


def _events(app) -> list[dict]:
    path = Path(app.runner.log.dir) / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _open(pw, app, browsers: list):
    """A page on the console in a browser of its own (appended to ``browsers``): its own viser client.

    Two pages in one browser share its software-WebGL GPU process, and the second then takes
    several times longer to load; one browser each keeps them apart.
    """
    from playwright.sync_api import expect

    browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    browsers.append(browser)
    # A small viewport: software WebGL renders every frame on the CPU the episode also needs.
    page = browser.new_page(viewport=VIEWPORT)
    page.set_default_timeout(UI_CEILING_MS)
    page.goto(app.url, timeout=UI_CEILING_MS)
    expect(page.get_by_role("button", name="E-STOP")).to_be_visible(timeout=UI_CEILING_MS)
    return page


def _take_control(page, app) -> None:
    _fill(page, "Control token", app.api_token)
    page.get_by_role("button", name="Take control").click(timeout=UI_CEILING_MS)
    _wait(lambda: app.control.controller_id is not None, "the page to become the controller", app)
    page.get_by_text("You control this console.").wait_for(timeout=UI_CEILING_MS)


def _click(page, app, name: str) -> None:
    button = page.get_by_role("button", name=name, exact=True)
    _wait(button.is_enabled, f"'{name}' to be enabled", app)
    button.click(timeout=UI_CEILING_MS)


def test_operator_overrides_every_decision_of_a_step(tmp_path: Path) -> None:
    """Edit the proposal, force hand flow, pick the 2nd-best grasp, execute, mark failure; all logged."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import sync_playwright

    t0 = time.monotonic()
    app = _console(tmp_path)
    done: list[str] = []
    edited_action = picked = None
    with sync_playwright() as pw:
        browsers: list = []
        try:
            app.start()
            page = _open(pw, app, browsers)
            _take_control(page, app)
            while "confirm_verification" not in done:
                request = _wait(lambda: _pending(app, STEP_KINDS), f"the next decision after {done}", app,
                                ceiling_s=STAGE_CEILING_S)
                kind = request.kind
                if kind == "review_proposal":
                    edited_action = request.payload["proposals"][0]["action"] + EDIT_SUFFIX
                    _wait(page.get_by_role("button", name="Submit proposal edit").is_enabled, "the edit button", app)
                    _fill(page, "Proposal action", edited_action)
                    panel = app.panels["review_proposal"]
                    _wait(lambda p=panel, v=edited_action: p.action.value == v, "the edited text on the server", app)
                    _click(page, app, "Submit proposal edit")
                elif kind == "choose_rollout":
                    # No candidate passed the rubric: do what an operator (and the auto supervisor) does.
                    _click(page, app, "Approve top rollout" if request.default.action == "approve" else "Regenerate")
                elif kind == "choose_flow":
                    _click(page, app, "Force hand flow")
                elif kind == "choose_grasp":
                    top = request.payload["top"]
                    if len(top) < 2:
                        pytest.fail(f"only {len(top)} grasp candidate(s) passed the filters; cannot pick the 2nd")
                    picked = int(top[1]["index"])
                    _wait(page.get_by_role("button", name="Pick grasp").is_enabled, "the pick button", app)
                    _fill(page, "Grasp index", str(picked))
                    panel = app.panels["choose_grasp"]
                    _wait(lambda p=panel, k=picked: int(p.index.value) == k, "the grasp index on the server", app)
                    _click(page, app, "Pick grasp")
                elif kind == "approve_motion":
                    _click(page, app, "Execute motion")
                elif kind == "confirm_verification":
                    # The start/current/target strip is shown (the UI thread draws it just before it
                    # enables the buttons) before the verdict is overridden.
                    panel = app.panels["confirm_verification"]
                    _wait(lambda p=panel: p.images.visible, "the start/current/target strip", app)
                    _click(page, app, "Mark failure")
                _wait(lambda r=request: app.session.pending is not r, f"the {kind} answer to be taken", app)
                done.append(kind)

            def verdict_logged() -> bool:
                return any(e["kind"] == "decision_made" and e.get("kind_") == "confirm_verification"
                           for e in _events(app))

            _wait(verdict_logged, "the verification decision in events.jsonl", app)
            events = _events(app)
        finally:
            for browser in browsers:
                browser.close()
            app.stop()
    print(f"\nconsole overrides: {done} in {time.monotonic() - t0:.1f} s")

    proposals = [e for e in events if e["kind"] == "proposal" and e["step"] == 1]
    assert proposals and proposals[0]["action"] == edited_action
    switches = [e for e in events if e["kind"] == "flow_switch"]
    assert switches and switches[-1]["selected_flow"] == "hand" and switches[-1].get("forced_by_operator") is True
    grasps = [e for e in events if e["kind"] == "grasp"]
    assert grasps and grasps[-1]["method"] == "operator" and grasps[-1]["index"] == picked
    verdicts = [e for e in events if e["kind"] == "decision_made" and e.get("kind_") == "confirm_verification"]
    assert verdicts and verdicts[0]["action"] == "override_failure"
    verified = [e for e in events if e["kind"] == "verified" and e["step"] == 1]
    assert verified and verified[0]["success"] is False


def test_viewer_without_the_token_cannot_decide(tmp_path: Path) -> None:
    """A second page without the token clicks a decision button: nothing is submitted."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import sync_playwright

    app = _console(tmp_path)
    with sync_playwright() as pw:
        browsers: list = []
        try:
            app.start()
            controller = _open(pw, app, browsers)
            _take_control(controller, app)
            controller_id = app.control.controller_id
            viewer = _open(pw, app, browsers)
            request = _wait(lambda: _pending(app, {"review_proposal"}), "the proposal review", app,
                            ceiling_s=STAGE_CEILING_S)
            viewer.get_by_text("Viewer — read only.", exact=False).first.wait_for(timeout=UI_CEILING_MS)
            # A viewer types a different action, then approves: neither may reach the session.
            panel = app.panels["review_proposal"]
            before = panel.action.value
            # The viewer's page shows the decision controls disabled (issue 16); force the clicks anyway
            # (what a script in the page could do): the server must still ignore them.
            approve = viewer.get_by_role("button", name="Approve proposal")
            _wait(approve.is_disabled, "'Approve proposal' disabled on the viewer's page", app)
            approve.click(timeout=UI_CEILING_MS, force=True)
            viewer.get_by_role("button", name="Abort", exact=True).click(timeout=UI_CEILING_MS, force=True)
            time.sleep(VIEWER_WAIT_S)
            assert app.session.pending is request, "a viewer's click answered the pending request"
            assert app.control.controller_id == controller_id
            assert panel.action.value == before, "a viewer's typing changed what the controller would submit"
            made = [e for e in _events(app) if e["kind"] == "decision_made"]
            assert made == [], f"decisions were logged from the viewer: {made}"
            # The controller still can: its click is the first decision the loop logs.
            _click(controller, app, "Approve proposal")
            _wait(lambda: any(e["kind"] == "decision_made" for e in _events(app)), "the controller's decision", app)
            made = [e for e in _events(app) if e["kind"] == "decision_made"]
            assert made[0]["kind_"] == "review_proposal" and made[0]["action"] == "approve"
        finally:
            for browser in browsers:
                browser.close()
            app.stop()


def test_moving_the_star_in_the_browser_moves_the_imagined_push(tmp_path: Path) -> None:
    """misplace@1 runs autonomously; at the recovery the operator moves the star 6 px and submits the edit.

    The recovery's rollouts are conditioned on the observation with the star where the operator put
    it (read back from the proposal the loop imagined), and the simulated video model's push goes
    along the line through that point.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import sync_playwright

    from app.console import ConsoleApp
    from novaplan_core.sim.injection import parse_injections
    from novaplan_core.sim.star_reader import find_star

    app = ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=2,
                     runs_root=tmp_path / "runs", autostart=False, realtime_factor=0.0, api_port=None,
                     injections=parse_injections(["misplace@1"]))
    imagined: list = []

    def listen(ev) -> None:
        if ev.kind == "recovery_proposed" and ev.data["plan"].mode == "non_prehensile":
            app.session.set_auto_approve(False)  # runs before the request: the recovery waits for the page
        if ev.kind == "rollouts_scored" and ev.step == 2:
            imagined.append(ev.data["proposal"])

    app.event_listeners.append(listen)
    moved = None
    with sync_playwright() as pw:
        browsers: list = []
        try:
            app.session.set_auto_approve(True)
            app.start()
            page = _open(pw, app, browsers)
            _take_control(page, app)
            app.start_episode()
            request = _wait(lambda: _pending(app, {"review_recovery"}), "the push recovery", app,
                            ceiling_s=2 * STAGE_CEILING_S)
            u, v = request.payload["contact_px"]
            moved = (float(round(u)), float(round(v)) + 6.0)
            _wait(page.get_by_role("button", name="Submit recovery edit").is_enabled, "the edit button", app)
            panel: Any = app.panels["review_recovery"]  # a RecoveryPanel: its u / v inputs
            _fill(page, "Contact u", str(int(moved[0])))
            _fill(page, "Contact v", str(int(moved[1])))
            _wait(lambda: (float(panel.u.value), float(panel.v.value)) == moved, "the moved star on the server", app)
            _click(page, app, "Submit recovery edit")
            _wait(lambda: app.session.pending is not request, "the recovery edit to be taken", app)
            app.session.set_auto_approve(True)
            _wait(lambda: imagined, "the recovery's rollouts", app, ceiling_s=STAGE_CEILING_S)
            app.estop()
            events = _events(app)
        finally:
            for browser in browsers:
                browser.close()
            app.stop()
    made = [e for e in events if e["kind"] == "decision_made" and e.get("kind_") == "review_recovery"]
    assert made and made[0]["action"] == "edit" and made[0]["data"]["contact_px"] == list(moved)
    push = imagined[0]
    assert push.mode == "non_prehensile" and push.contact_px == moved
    star = find_star(push.first_frame)  # the conditioning image the video model read
    assert star is not None and abs(star[0] - moved[0]) < 1.0 and abs(star[1] - moved[1]) < 1.0
