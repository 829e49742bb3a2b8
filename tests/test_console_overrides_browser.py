"""Every decision point overridden from a real browser, and a viewer who cannot decide.

One block-stacking step in the console (physics unpaced) driven through headless
Chromium: the controlling page takes control with the console's token, edits the
proposal's action text, forces hand flow, picks a grasp other than the proposed one by
clicking its wireframe's knob in the 3D view, executes the motion and marks the verification
a failure. The effect is checked in the run directory's ``events.jsonl``, which the loop
writes, not on the page. On the way, the page shows what the step is: the clicked grasp
highlighted with the panel's "Selected" line on it, the calibrated hand (raw, scaled,
calibrated meshes and the calibration line) on the forced hand-flow step, drawn in the canvas,
at verification the camera cloud of the post-motion observation, and at step 2's observation
none of step 1's overlays and texts. Screenshots of the grasp pick and the hand view go to
``$NOVAPLAN_SCREENSHOTS`` when set.
"""

from __future__ import annotations

import io
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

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

VIEWER_WAIT_S = 3.0
"""How long a viewer's click is given to (wrongly) be submitted, seconds."""
VIEWPORT = {"width": 1100, "height": 760}
"""Browser viewport, CSS pixels (the GUI panel needs about 420 of the width)."""
STEP_KINDS = {"review_proposal", "choose_rollout", "choose_flow", "choose_grasp", "approve_motion",
              "confirm_verification"}
"""The decisions of one step, in the loop's order (recovery comes with the next step)."""
EDIT_SUFFIX = " Operator edit: keep the blue block level."
AIM_DISTANCE_M = 0.2
"""How far from a grasp knob the page's camera is put to click it, metres (the 5 mm knob spans ~20 px)."""
HAND_DISTANCE_M = 0.45
"""How far from the calibrated hand's centre the page's camera is put to look at it, metres."""
CLEARANCE_M = 0.015
"""Least distance from another knob to the line of sight to the clicked one, metres."""

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _console(tmp_path: Path):
    from app.console import ConsoleApp

    return ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=0, cfg=LEAN_CFG,
                      runs_root=tmp_path / "runs", autostart=True, realtime_factor=0.0, api_port=None)


def _fill(page, label: str, text: str) -> None:
    """Type ``text`` into the viser GUI field labelled ``label`` (an input or a text area)."""
    row = page.get_by_text(label, exact=True).first.locator("xpath=ancestor::div[2]")
    row.locator("input, textarea").first.fill(text, timeout=UI_CEILING_MS)


def _wait(cond, what: str, app, ceiling_s: float = UI_CEILING_S) -> Any:
    """Wait on an event of the episode or the page (see ``tests.helpers.wait_for``)."""
    return wait_for(cond, what, ceiling_s=ceiling_s, alive=lambda: not_over(app),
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


class _Camera:
    """The controlling page's 3D camera: aimed from the server, with the page's own reports of it."""

    def __init__(self, app):
        self.client = next(c for c in app.server.get_clients().values() if c.client_id == app.control.controller_id)
        self.reports: list[np.ndarray] = []
        self.client.camera.on_update(lambda cam: self.reports.append(np.array(cam.position, np.float64)))

    def aim(self, app, page, target: np.ndarray, direction: np.ndarray, distance_m: float) -> None:
        """Look at ``target`` (3,) from ``distance_m`` along ``direction``, world frame; return once the page
        reports that pose (it has then also taken every scene message sent before) and has drawn it.

        Software WebGL on a busy machine draws a frame in a second or more; a click before the view is
        drawn at the new pose is cast from the old one, so the canvas must have changed and settled.
        """
        before = _canvas_rgb(page)
        position = np.asarray(target, np.float64) + distance_m * direction / np.linalg.norm(direction)
        seen = len(self.reports)
        self.client.camera.position = position
        self.client.camera.look_at = np.asarray(target, np.float64)
        _wait(lambda: any(np.allclose(p, position, atol=1e-3) for p in self.reports[seen:]),
              "the page to report the camera aimed", app)
        last = [before]

        def drawn_and_settled() -> bool:
            now = _canvas_rgb(page)
            settled = np.array_equal(now, last[0]) and not np.array_equal(now, before)
            last[0] = now
            return settled

        _wait(drawn_and_settled, "the page to draw the aimed view", app)

    def screen_point(self, page, p_world: np.ndarray) -> tuple[float, float]:
        """Page coordinates (CSS px) where the page's 3D view shows world point ``p_world`` (3,)."""
        import viser.transforms as vtf

        cam = self.client.camera
        R = vtf.SO3(np.asarray(cam.wxyz)).as_matrix()  # OpenCV camera frame -> world
        p_cam = R.T @ (np.asarray(p_world, np.float64) - np.asarray(cam.position))
        box = _canvas_box(page)
        f = 0.5 * box["height"] / np.tan(0.5 * float(cam.fov))
        return (float(box["x"] + 0.5 * box["width"] + f * p_cam[0] / p_cam[2]),
                float(box["y"] + 0.5 * box["height"] + f * p_cam[1] / p_cam[2]))


def _canvas_box(page) -> dict:
    canvases = page.locator("canvas")
    boxes = [canvases.nth(i).bounding_box() for i in range(canvases.count())]
    return max((b for b in boxes if b), key=lambda b: b["width"] * b["height"])


def _canvas_rgb(page) -> np.ndarray:
    """(H, W, 3) uint8 screenshot of the page's 3D view."""
    from PIL import Image

    box = _canvas_box(page)
    png = page.screenshot(clip={k: box[k] for k in ("x", "y", "width", "height")})
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _shot(page, name: str) -> None:
    out = os.environ.get("NOVAPLAN_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(out) / name))


def _clear_knob(indices: np.ndarray, centres: np.ndarray, selected: int | None,
                blocks: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """A kept candidate other than ``selected`` whose knob no other knob nor block hides from some direction.

    Args:
        indices, centres: ``GraspView.knobs()``.
        blocks: (M, 3) block centres, world frame, metres (each taken as a 4.5 cm ball).

    Returns (candidate index, knob centre (3,), unit view direction from the knob towards the camera (3,)).
    """
    directions = [np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
                  for e in np.radians([60.0, 40.0, 80.0]) for a in np.radians(np.arange(-90.0, 271.0, 45.0))]
    far_from_selected = [k for k in range(len(indices)) if selected is None or indices[k] != selected]
    for k in far_from_selected:
        for d in directions:
            others = np.delete(centres, k, axis=0) - centres[k]
            along = others @ d
            off_line = np.linalg.norm(others - along[:, None] * d, axis=1)
            to_blocks = blocks - centres[k]
            b_along = np.clip(to_blocks @ d, 0.0, AIM_DISTANCE_M)
            b_off = np.linalg.norm(to_blocks - b_along[:, None] * d, axis=1)
            if (np.all((along <= 0.0) | (along >= AIM_DISTANCE_M) | (off_line > CLEARANCE_M))
                    and np.all(b_off > 0.045)):
                return int(indices[k]), centres[k], d
    pytest.fail(f"no kept grasp knob of {len(indices)} can be seen unhidden")


def _pick_grasp_by_clicking_it(page, app, camera: _Camera) -> int:
    """Click a kept grasp's knob in the 3D view; the highlight and the panel's text follow. Returns its index."""
    from app.console.grasp_view import SELECTED_MAGENTA, SELECTED_THICKNESS_M, WIRE_THICKNESS_M, wireframes_world

    view: Any = app._grasp_view
    panel: Any = app.panels["choose_grasp"]
    _wait(lambda: view.drawn()["kept"] >= 2 and panel._chosen is not None, "the kept grasps drawn", app)
    proposed = view.selected
    indices, centres = view.knobs()
    blocks = np.array([app.world.block_pose(n)[0] for n in app.world.scene.info.block_names])
    index, centre, direction = _clear_knob(indices, centres, proposed, blocks)
    camera.aim(app, page, centre, direction, AIM_DISTANCE_M)
    _wait(lambda: page.get_by_role("button", name="Pick grasp").is_enabled(), "the pick button", app)
    x, y = camera.screen_point(page, centre)
    page.mouse.move(x, y)
    page.mouse.click(x, y)
    _wait(lambda: int(panel.index.value) == index, f"grasp {index} selected by the click at ({x:.0f}, {y:.0f})", app)
    # the page's panel says what Use grasp sends: the clicked candidate
    page.get_by_text(f"index {index}, score", exact=False).first.wait_for(timeout=UI_CEILING_MS)
    assert "Use grasp sends" in panel.info.content and f"index {index}, score" in panel.info.content
    page.get_by_role("button", name=f"Use grasp {index}").wait_for(timeout=UI_CEILING_MS)
    # the highlight moved to it: the thick magenta wireframe at the clicked candidate's pose
    chosen = view._chosen
    assert view.selected == index and index != proposed and chosen is not None
    assert chosen.thickness == SELECTED_THICKNESS_M > WIRE_THICKNESS_M
    assert tuple(np.asarray(chosen.colors).reshape(-1, 3)[0]) == SELECTED_MAGENTA
    np.testing.assert_allclose(np.asarray(chosen.points, np.float64),
                               wireframes_world(view.candidate_pose(index), view._wire), atol=1e-3)

    def magenta_at_the_knob() -> int:  # the highlight's stem and palm bar pass through the knob (page centre)
        rgb = _canvas_rgb(page).astype(np.int64)
        h, w = rgb.shape[:2]
        win = rgb[h // 2 - 40:h // 2 + 40, w // 2 - 40:w // 2 + 40]
        return int(np.count_nonzero((win[..., 0] > 150) & (win[..., 2] > 150) & (win[..., 1] < 90)))

    _wait(lambda: magenta_at_the_knob() >= 30, "the magenta highlight drawn at the clicked knob", app)
    _shot(page, "grasp_clicked.png")
    return index


def _check_hand_view(page, app, camera: _Camera) -> None:
    """The forced hand-flow step's calibrated hand: three named meshes, the calibration line, pixels."""
    hand_view: Any = app._hand_view
    _wait(lambda: hand_view.frame is not None and len(hand_view._handles) == 3, "the hand layers drawn", app)
    handles = hand_view._handles
    assert {h.name for h in handles.values()} == {"/hand/raw", "/hand/scaled", "/hand/calibrated"}
    tree = app.server.scene._handle_from_node_name  # viser's scene tree, by node name
    assert all(tree.get(h.name) is h for h in handles.values()), sorted(tree)
    hand = hand_view._hand
    scale = float(hand.s_start)
    offset_cm = 100 * float(np.linalg.norm(hand.delta_t_start + hand.drift_weight(hand_view.frame) * hand.d_err))
    assert np.isfinite(scale) and scale > 0.0 and np.isfinite(offset_cm)
    line = page.get_by_text("Calibration: scale factor", exact=False).first
    line.wait_for(timeout=UI_CEILING_MS)
    text = line.inner_text()
    assert f"scale factor {scale:.2f}" in text and f"offset {offset_cm:.1f} cm" in text, text
    raw, scaled = (np.ptp(np.asarray(handles[k].vertices, np.float64), axis=0).max() for k in ("raw", "scaled"))
    assert abs(raw * scale - scaled) < 1e-3 * max(raw, 1e-6) + 1e-4, (raw, scaled, scale)  # scaled = s_start x raw

    verts = np.asarray(handles["calibrated"].vertices, np.float64)
    centre = verts.mean(axis=0)
    camera.aim(app, page, centre, np.array([0.6, -0.3, 0.75]), HAND_DISTANCE_M)
    corners = np.array([camera.screen_point(page, v) for v in verts])
    box = _canvas_box(page)
    u0, v0 = np.floor(corners.min(axis=0) - [box["x"], box["y"]]).astype(int)
    u1, v1 = np.ceil(corners.max(axis=0) - [box["x"], box["y"]]).astype(int)
    shown = _canvas_rgb(page)
    for h in handles.values():
        h.visible = False

    def changed_by_hiding() -> int:
        now = _canvas_rgb(page)
        diff = np.abs(now.astype(np.int64) - shown.astype(np.int64)).max(axis=2)[max(v0, 0):v1, max(u0, 0):u1]
        return int(np.count_nonzero(diff > 40))

    _wait(lambda: changed_by_hiding() >= 200, "the canvas to change where the hand was once its layers are hidden",
          app)
    for h in handles.values():
        h.visible = True
    _wait(lambda: changed_by_hiding() < 200, "the hand layers drawn again", app)
    page.get_by_text("Hand flow, step", exact=False).first.scroll_into_view_if_needed(timeout=UI_CEILING_MS)
    _shot(page, "hand_view.png")


def _check_step_1_cleared_at_step_2(page, app) -> None:
    """Step 2's observation clears step 1's path, grasp, hand, grid, flow, safety line and verdict."""
    verification: Any = app.panels["confirm_verification"]
    _wait(lambda: verification._step == 2, "step 2's observation on the page's panels", app)
    page.get_by_text("No rollouts for step 2 yet", exact=False).first.wait_for(timeout=UI_CEILING_MS)
    scene: Any = app._scene
    tree = app.server.scene._handle_from_node_name
    gone = ["/grounding/tcp_path", "/grounding/tcp_axes", "/grasps/chosen", "/grasps/kept", "/hand/raw",
            "/hand/scaled", "/hand/calibrated"]
    assert [n for n in gone if n in tree] == [], "step 1's 3D overlays are still drawn at step 2"
    assert scene._path is None and app._grasp_view.selected is None
    assert not app._hand_view.folder.visible and app._hand_view.frame is None
    assert not app.panels["approve_motion"].safety.visible, "step 1's safety line is still shown"
    assert verification.verdict.content == "_No verification yet._" and not verification.images.visible
    assert app.panels["choose_flow"].info.content == "_No flow choice yet._"
    assert app.panels["choose_grasp"].info.content == "_No grasp choice yet._"
    assert not scene.cloud_stale


def test_operator_overrides_every_decision_of_a_step(tmp_path: Path) -> None:
    """Edit the proposal, force hand flow, click a grasp in 3D, execute, mark failure; all logged.

    The 3D view is checked at each stage: the clicked grasp highlighted, the calibrated hand, the
    post-motion cloud at verification, and step 1's state cleared at step 2's observation.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import sync_playwright

    t0 = time.monotonic()
    app = _console(tmp_path)
    done: list[str] = []
    edited_action = picked = None
    blue_before = np.full(3, np.nan)  # the blue block before the motion, world frame, metres
    with sync_playwright() as pw:
        browsers: list = []
        try:
            app.start()
            page = _open(pw, app, browsers)
            _take_control(page, app)
            camera = _Camera(app)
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
                        pytest.fail(f"only {len(top)} grasp candidate(s) passed the filters; cannot pick another")
                    picked = _pick_grasp_by_clicking_it(page, app, camera)
                    _click(page, app, "Pick grasp")
                elif kind == "approve_motion":
                    _check_hand_view(page, app, camera)
                    blue_before = app.world.block_pose("block_blue")[0]
                    _click(page, app, "Execute motion")
                elif kind == "confirm_verification":
                    # The start/current/target strip is shown (the UI thread draws it just before it
                    # enables the buttons) before the verdict is overridden.
                    panel = app.panels["confirm_verification"]
                    _wait(lambda p=panel: p.images.visible, "the start/current/target strip", app)
                    # the 3D cloud is the post-motion observation's, not the greyed pre-motion one
                    scene: Any = app._scene
                    _wait(lambda s=scene: not s.cloud_stale, "the post-motion camera cloud", app)
                    assert scene._stale_label is None
                    blue_after = app.world.block_pose("block_blue")[0]
                    if np.linalg.norm(blue_after[:2] - blue_before[:2]) > 0.04:  # the block left its place
                        pts = np.asarray(scene._cloud.points, np.float64)
                        on_old_top = (np.all(np.abs(pts[:, :2] - blue_before[:2]) < 0.02, axis=1)
                                      & (np.abs(pts[:, 2] - blue_before[2] - 0.025) < 0.01))
                        assert not on_old_top.any(), "the cloud still has the block where it stood before"
                    _click(page, app, "Mark failure")
                _wait(lambda r=request: app.session.pending is not r, f"the {kind} answer to be taken", app)
                done.append(kind)

            def verdict_logged() -> bool:
                return any(e["kind"] == "decision_made" and e.get("kind_") == "confirm_verification"
                           for e in _events(app))

            _wait(verdict_logged, "the verification decision in events.jsonl", app)
            _check_step_1_cleared_at_step_2(page, app)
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
