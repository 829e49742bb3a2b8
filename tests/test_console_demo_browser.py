"""The push demo as a demoer runs it, in a real browser at 1600x1000.

One console (block_stacking, seed 0, ``--inject misplace@1``, physics unpaced) driven by
headless Chromium. First every decision of step 1 is answered from the page, and at each one
the pending panel's folder must be open and in view without scrolling, the finished ones
folded. Then, at the push recovery, the star is moved by clicking the misplaced block in the
3D view, *Approve* is clicked (not *Submit recovery edit*), and the executed recovery's
``contact_px`` in ``step_NNN/recovery/attempt_NNN/recovery.json`` must be what the panel's
fields showed. Every wait is on an event (a pending decision of a kind, a page element) with
a generous ceiling, and names what it waited for.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import CHROMIUM, CHROMIUM_ARGS, LEAN_CFG, STAGE_CEILING_S, UI_CEILING_MS, UI_CEILING_S, wait_for

VIEWPORT = {"width": 1600, "height": 1000}
"""The demoer's browser window, CSS pixels."""
STEP_KINDS = ("review_proposal", "choose_rollout", "choose_flow", "choose_grasp", "approve_motion",
              "confirm_verification")
"""The decisions of one step, in the loop's order."""
APPROVE = {"review_proposal": "Approve proposal", "choose_rollout": "Approve top rollout", "choose_flow": "Keep flow",
           "choose_grasp": "Keep grasp", "approve_motion": "Execute motion", "confirm_verification": "Confirm verdict",
           "review_recovery": "Approve recovery"}
"""Each panel's approve button, unedited."""
TITLES = {"review_proposal": "proposal", "choose_rollout": "rollout choice", "choose_flow": "flow",
          "choose_grasp": "grasp", "approve_motion": "motion", "confirm_verification": "verification",
          "review_recovery": "recovery"}
"""How each panel's state line names its decision ("Pending: your decision on the ...")."""
IN_VIEW_JS = """(el) => {
  const r = el.getBoundingClientRect();
  const x = r.left + r.width / 2, y = r.top + r.height / 2;
  if (r.width === 0 || r.height === 0 || x < 0 || y < 0 || x > window.innerWidth || y > window.innerHeight)
    return false;
  const hit = document.elementFromPoint(x, y);
  return hit !== null && (hit === el || el.contains(hit) || hit.contains(el));
}"""
"""True when the element's centre is inside the window and nothing (no scroll clip) covers it."""

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Demo:
    """The console, its page, and the waits the tests share."""

    def __init__(self, app: Any, page: Any, shots: Path):
        self.app, self.page, self.shots = app, page, shots
        self.step1_done: list[str] = []

    def wait(self, cond, what: str, ceiling_s: float = UI_CEILING_S) -> Any:
        return wait_for(cond, what, ceiling_s=ceiling_s, alive=lambda: self.app.episode_running,
                        status=lambda: self.app.status_text, poll_s=0.25)

    def pending(self, kinds) -> Any:
        pending = self.app.session.pending
        return pending if pending is not None and pending.kind in kinds else None

    def button(self, name: str) -> Any:
        return self.page.get_by_role("button", name=name, exact=True)

    def in_view(self, locator) -> bool:
        try:
            return locator.count() > 0 and bool(locator.first.evaluate(IN_VIEW_JS))
        except Exception:  # re-rendered between count and evaluate: look again
            return False

    def events(self) -> list[dict]:
        path = Path(self.app.runner.log.dir) / "events.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import expect, sync_playwright

    from app.console import ConsoleApp
    from novaplan_core.sim.injection import parse_injections

    root = tmp_path_factory.mktemp("demo")
    app = ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=0, cfg=LEAN_CFG,
                     runs_root=root / "runs", autostart=False, realtime_factor=0.0, api_port=None,
                     injections=parse_injections(["misplace@1"]))

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            app.start()
            page = browser.new_page(viewport=VIEWPORT)
            page.set_default_timeout(UI_CEILING_MS)
            page.goto(app.url, timeout=UI_CEILING_MS)
            expect(page.get_by_role("button", name="E-STOP")).to_be_visible(timeout=UI_CEILING_MS)
            row = page.get_by_text("Control token", exact=True).first.locator("xpath=ancestor::div[2]")
            row.locator("input, textarea").first.fill(app.api_token, timeout=UI_CEILING_MS)
            page.get_by_role("button", name="Take control").click(timeout=UI_CEILING_MS)
            page.get_by_text("You control this console.").wait_for(timeout=UI_CEILING_MS)
            app.start_episode()
            shots = root / "shots"
            shots.mkdir()
            print(f"\nscreenshots in {shots}")
            yield Demo(app, page, shots)
        finally:
            browser.close()
            app.stop()


def test_the_pending_folder_is_open_and_in_view_at_each_decision_of_a_step(demo: Demo) -> None:
    """Step 1 answered from the page: each pending panel is in view, the one answered before it folded."""
    app, page = demo.app, demo.page
    previous: str | None = None
    while "confirm_verification" not in demo.step1_done:
        request = demo.wait(lambda: demo.pending(set(STEP_KINDS)), f"the next decision of step 1 after "
                            f"{demo.step1_done}", ceiling_s=STAGE_CEILING_S)
        kind = request.kind
        state = page.get_by_text(f"Pending: your decision on the {TITLES[kind]}", exact=False)
        demo.wait(lambda s=state: demo.in_view(s), f"the {kind} folder's 'Pending' line in view")
        approve = demo.button(APPROVE[kind])
        demo.wait(lambda b=approve: demo.in_view(b), f"'{APPROVE[kind]}' in view (the {kind} folder open)")
        assert app.panels[kind].body_visible
        if previous is not None:
            demo.wait(lambda p=previous: not demo.button(APPROVE[p]).is_visible(),
                      f"the answered {previous} panel to fold")
            assert not app.panels[previous].body_visible
        page.screenshot(path=str(demo.shots / f"step1_{kind}.png"))
        name = APPROVE[kind] if kind != "choose_rollout" or request.default.action == "approve" else "Regenerate"
        demo.wait(demo.button(name).is_enabled, f"'{name}' to be enabled")
        demo.button(name).click(timeout=UI_CEILING_MS)
        demo.wait(lambda r=request: app.session.pending is not r, f"the {kind} answer to be taken")
        demo.step1_done.append(kind)
        previous = kind if name == APPROVE[kind] else None
    made = [e for e in demo.events() if e["kind"] == "decision_made" and e["step"] == 1]
    assert {e["kind_"] for e in made} >= set(STEP_KINDS)


def _blue_block_centre(app, object_name: str) -> np.ndarray:
    names = [n for n in app.world.scene.info.block_names if n.split("_")[0] in object_name]
    if not names:
        pytest.fail(f"no block of {object_name!r} among {app.world.scene.info.block_names}")
    return app.world.block_pose(names[0])[0]


def _screen_point(app, page, p_world: np.ndarray) -> tuple[float, float]:
    """Page coordinates (CSS px) where the controlling client's 3D view shows world point ``p_world``."""
    import viser.transforms as vtf

    client = next(c for c in app.server.get_clients().values() if c.client_id == app.control.controller_id)
    cam = client.camera
    R = vtf.SO3(np.asarray(cam.wxyz)).as_matrix()  # OpenCV camera frame -> world
    p_cam = R.T @ (np.asarray(p_world) - np.asarray(cam.position))
    canvases = page.locator("canvas")
    boxes = [canvases.nth(i).bounding_box() for i in range(canvases.count())]
    box = max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])
    f = 0.5 * box["height"] / np.tan(0.5 * float(cam.fov))
    x = box["x"] + 0.5 * box["width"] + f * p_cam[0] / p_cam[2]
    y = box["y"] + 0.5 * box["height"] + f * p_cam[1] / p_cam[2]
    return float(x), float(y)


def test_approve_sends_the_star_moved_by_a_click_in_3d(demo: Demo) -> None:
    """At the push recovery: click the blue block in 3D, approve; recovery.json has the star the panel showed."""
    app, page = demo.app, demo.page
    from novaplan_core.errors import ConfigError

    def the_recovery() -> Any:
        """The pending recovery; any other decision on the way (if step 1 was not finished) gets its default."""
        pending = app.session.pending
        if pending is None or pending.kind == "review_recovery":
            return pending
        try:
            app.session.submit(pending.default)
        except ConfigError:  # answered in between
            pass
        return None

    request = demo.wait(the_recovery, "the push recovery", ceiling_s=2 * STAGE_CEILING_S)
    if request.payload["mode"] != "non_prehensile":
        pytest.fail(f"the recovery is a {request.payload['mode']!r}, not the push this demo shows")
    panel: Any = app.panels["review_recovery"]
    original = [float(c) for c in request.payload["contact_px"]]
    demo.wait(lambda: demo.in_view(page.get_by_text("Pending: your decision on the recovery", exact=False)),
              "the recovery folder's 'Pending' line in view")
    demo.wait(lambda: demo.in_view(demo.button("Approve recovery")), "'Approve recovery' in view")
    assert panel.crop.visible and panel.image.visible, "the zoomed contact and the full view are not both shown"
    assert panel._marker is not None, "the contact is not marked in 3D"
    page.screenshot(path=str(demo.shots / "recovery_pending.png"))

    # Click the block's centre as the page's 3D view shows it: the click's ray hits its visible face.
    x, y = _screen_point(app, page, _blue_block_centre(app, str(request.payload["object"])))
    panel.clicked_px = None
    page.mouse.click(x, y)

    def clicked() -> list[float] | None:  # both fields hold the click's pixel (they update one after the other)
        uv = [float(panel.u.value), float(panel.v.value)]
        return uv if panel.clicked_px is not None and uv == list(panel.clicked_px) else None

    moved = demo.wait(clicked, f"the u and v fields to take the pixel of the click at ({x:.0f}, {y:.0f})")

    def shown() -> list[float] | None:  # the u / v the page's fields show
        values = []
        for label in ("Contact u", "Contact v"):
            row = page.get_by_text(label, exact=True).first.locator("xpath=ancestor::div[2]")
            values.append(row.locator("input").first.input_value())
        try:
            return [float(v) for v in values]
        except ValueError:
            return None

    demo.wait(lambda: shown() == moved, f"the page's u/v fields to show {moved}")
    approve = demo.button("Approve edited recovery")
    demo.wait(lambda: demo.in_view(approve), "'Approve edited recovery' in view")
    page.screenshot(path=str(demo.shots / "recovery_edited.png"))
    full_view = page.get_by_text("Full view (white box", exact=False).first
    full_view.scroll_into_view_if_needed(timeout=UI_CEILING_MS)
    page.screenshot(path=str(demo.shots / "recovery_full_view.png"))
    approve.click(timeout=UI_CEILING_MS)
    demo.wait(lambda: app.session.pending is not request, "the recovery answer to be taken")

    path = (Path(app.runner.log.dir) / f"step_{request.step:03d}" / "recovery"
            / f"attempt_{int(request.payload['attempt']):03d}" / "recovery.json")
    demo.wait(path.exists, f"{path}")
    record = json.loads(path.read_text())
    made = [e for e in demo.events() if e["kind"] == "decision_made" and e.get("kind_") == "review_recovery"]
    app.estop()
    print(f"\nstar: planner {original} -> clicked {moved}; recovery.json contact_px {record['contact_px']}")
    assert record["contact_px"] == moved and moved != original
    assert made and made[-1]["action"] == "edit" and made[-1]["data"]["contact_px"] == moved
    assert "approved with the operator's edits" in made[-1]["note"]
