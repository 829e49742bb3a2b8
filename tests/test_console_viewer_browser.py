"""The rollout viewer and the grasp wireframes driven from a real browser (1600x1000).

One block-stacking step in the console (physics unpaced) through headless Chromium: the
controlling page opens the rollout viewer, plays the candidates on the shared scrubber,
rescores a candidate that is not the top one and sees the acknowledgement and its new
score while the Rollout ID field keeps that candidate, picks it from the viewer, then
selects another grasp by its index and sees the panel's "Selected" line follow before
*Use grasp* sends it. Effects are checked in the run directory's ``events.jsonl``.
Screenshots of the viewer and the grasp view go to ``$NOVAPLAN_SCREENSHOTS`` when set.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Any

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

VIEWPORT: Any = {"width": 1600, "height": 1000}
"""Browser viewport, CSS pixels: the size the issue was reported at."""

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond, what: str, app, ceiling_s: float = UI_CEILING_S) -> Any:
    return wait_for(cond, what, ceiling_s=ceiling_s, alive=lambda: not_over(app),
                    status=lambda: app.status_text)


def _pending(app, kind: str):
    pending = app.session.pending
    return pending if pending is not None and pending.kind == kind else None


def _events(app) -> list[dict]:
    path = Path(app.runner.log.dir) / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _decisions(app, kind: str) -> list[dict]:
    return [e for e in _events(app) if e["kind"] == "decision_made" and e["kind_"] == kind]


def _click(page, app, name: str) -> None:
    button = page.get_by_role("button", name=name, exact=True).last
    _wait(button.is_enabled, f"'{name}' to be enabled", app)
    button.click(timeout=UI_CEILING_MS)


def _fill(page, label: str, text: str) -> None:
    row = page.get_by_text(label, exact=True).first.locator("xpath=ancestor::div[2]")
    row.locator("input, textarea").first.fill(text, timeout=UI_CEILING_MS)


def _shot(page, name: str) -> None:
    out = os.environ.get("NOVAPLAN_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(out) / name))


def test_rollout_viewer_rescore_pick_and_a_grasp_the_panel_follows(tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import sync_playwright

    from app.console import ConsoleApp

    app = ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=0, cfg=LEAN_CFG,
                     runs_root=tmp_path / "runs", autostart=True, realtime_factor=0.0, api_port=None)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            app.start()
            page = browser.new_page(viewport=VIEWPORT)
            page.set_default_timeout(UI_CEILING_MS)
            page.goto(app.url, timeout=UI_CEILING_MS)
            page.get_by_role("button", name="E-STOP").wait_for(timeout=UI_CEILING_MS)
            _fill(page, "Control token", app.api_token)
            page.get_by_role("button", name="Take control").click(timeout=UI_CEILING_MS)
            page.get_by_text("You control this console.").wait_for(timeout=UI_CEILING_MS)

            _wait(lambda: _pending(app, "review_proposal"), "the proposal review", app, ceiling_s=STAGE_CEILING_S)
            _click(page, app, "Approve proposal")

            request = _wait(lambda: _pending(app, "choose_rollout"), "the rollout choice", app,
                            ceiling_s=STAGE_CEILING_S)
            ranked = sorted(request.payload["scores"], key=lambda s: -float(s["score"]))
            assert len(ranked) >= 2, f"need two candidates to pick a non-top one, got {ranked}"
            other = int(ranked[1]["rollout_id"])
            _click(page, app, "Open rollout viewer")
            page.get_by_text("Grid at full resolution", exact=False).wait_for(timeout=UI_CEILING_MS)
            viewer = app._viewer
            assert viewer is not None
            frames = viewer.frame_count()
            assert frames > 1, "the viewer has no recorded videos"
            assert len(viewer.frames) == len(ranked), f"videos for {sorted(viewer.frames)} of {len(ranked)}"
            page.get_by_text("Play", exact=True).last.click(timeout=UI_CEILING_MS)

            def _advanced() -> bool:
                opened = list(viewer._clients.values())
                return bool(opened) and opened[0].frame is not None and int(opened[0].frame.value) > 0

            _wait(_advanced, "Play to advance the shared frame scrubber", app)
            page.get_by_text("Play", exact=True).last.click(timeout=UI_CEILING_MS)  # stop: the rows hold still
            _wait(lambda: not list(viewer._clients.values())[0].play.value, "Play to stop", app)
            _shot(page, "rollout_viewer.png")

            _click(page, app, f"Rescore rollout {other}")
            page.get_by_text(f"Rescore of rollout {other} requested", exact=False).first.wait_for(
                timeout=UI_CEILING_MS)
            page.get_by_text(f"Rescored rollout {other}:", exact=False).first.wait_for(timeout=UI_CEILING_MS)
            again = _wait(lambda: (p := _pending(app, "choose_rollout")) is not None and p is not request and p,
                          "the rollout choice after the rescore", app, ceiling_s=STAGE_CEILING_S)
            panel: Any = app.panels["choose_rollout"]
            _wait(lambda: str(panel.rollout.value) == str(other), "the Rollout ID to keep the rescored one", app)
            assert str(panel.rollout.value) == str(other), "the Rollout ID field jumped back after the rescore"
            assert again.step == request.step
            assert [d["action"] for d in _decisions(app, "choose_rollout")] == ["rescore"]
            page.get_by_text("Grid at full resolution", exact=False).wait_for(timeout=UI_CEILING_MS)
            _click(page, app, f"Pick rollout {other}")
            _wait(lambda: len(_decisions(app, "choose_rollout")) == 2, "the pick from the viewer", app)
            made = _decisions(app, "choose_rollout")
            assert made[-1]["action"] == "pick" and made[-1]["rollout_id"] == other

            _wait(lambda: _pending(app, "choose_flow"), "the flow choice", app, ceiling_s=STAGE_CEILING_S)
            _click(page, app, "Keep flow")
            grasp = _wait(lambda: _pending(app, "choose_grasp"), "the grasp choice", app, ceiling_s=STAGE_CEILING_S)
            top = grasp.payload["top"]
            assert len(top) >= 2, f"only {len(top)} kept grasp(s)"
            second = int(top[1]["index"])
            assert viewer._clients == {}, "the rollout viewer stayed open over the grasp view"
            gview = app._grasp_view
            assert gview is not None and gview.drawn()["kept"] >= 2
            page.get_by_text("S_total of the drawn grasps", exact=False).wait_for(timeout=UI_CEILING_MS)
            _fill(page, "Grasp index", str(second))
            # the panel's line: "**Selected (what Use grasp sends):** index k, score s, rank r"
            page.get_by_text("what Use grasp sends", exact=False).first.wait_for(timeout=UI_CEILING_MS)
            page.get_by_text(f"index {second}, score", exact=False).first.wait_for(timeout=UI_CEILING_MS)
            assert f"index {second}, score" in app.panels["choose_grasp"].info.content  # type: ignore[attr-defined]
            _wait(lambda: gview.selected == second, "the 3D highlight to follow", app)
            _shot(page, "grasp_view.png")
            _click(page, app, f"Use grasp {second}")
            _wait(lambda: _decisions(app, "choose_grasp"), "the grasp decision", app)
            made = _decisions(app, "choose_grasp")
            assert made[-1]["action"] == "pick" and made[-1]["data"] == {"grasp_index": second}
        finally:
            browser.close()
            app.stop()
