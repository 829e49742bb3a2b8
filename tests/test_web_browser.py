"""The episode browser page at ``/``, in headless Chromium over the real API on 127.0.0.1.

The runs directory is a fixture with known episodes (``tests.fakes.console_fake``):
the page must list each with its status, show a thumbnail that actually decoded,
link to the console and its replay, and its events download must fetch the log.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from app.api import ApiServer, create_api
from tests.fakes.console_fake import FakeConsole, RunsFixture, write_runs
from tests.helpers import CHROMIUM, CHROMIUM_ARGS, UI_CEILING_MS

TOKEN = "browser-test-token-0123456789"
CONSOLE_URL = "http://127.0.0.1:18080"
PAGE_TIMEOUT_MS = UI_CEILING_MS
"""Ceiling for loading the page, listing the episodes and decoding the thumbnails (an event wait), ms."""
SCREENSHOT = Path("/tmp/episode_browser.png")

pytestmark = [pytest.mark.browser]


@pytest.fixture
def runs(tmp_path: Path) -> RunsFixture:
    return write_runs(tmp_path / "runs")


@pytest.fixture
def api_url(runs: RunsFixture) -> Iterator[str]:
    server = ApiServer(create_api(FakeConsole(CONSOLE_URL), TOKEN, runs.root), host="127.0.0.1", port=0)
    server.start()
    try:
        yield server.url
    finally:
        server.stop()


def test_episode_browser_lists_episodes_with_thumbnails_and_downloads(api_url: str, runs: RunsFixture,
                                                                      tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing")
    from playwright.sync_api import expect, sync_playwright

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = None
        try:
            context = browser.new_context(accept_downloads=True, viewport={"width": 1400, "height": 900})
            page = context.new_page()
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(api_url + "/", timeout=PAGE_TIMEOUT_MS)

            cards = page.locator("li.episode")
            expect(cards).to_have_count(3, timeout=PAGE_TIMEOUT_MS)
            expected = {runs.succeeded: "succeeded", runs.aborted: "aborted", runs.incomplete: "incomplete"}
            for episode_id, status in expected.items():
                card = page.locator(f"li.episode[data-episode-id='{episode_id}']")
                expect(card.locator(".status")).to_have_text(status)
                expect(card.locator(".id")).to_have_text(episode_id)
                expect(card.locator("a.replay")).to_have_attribute("href", f"{CONSOLE_URL}/?replay={episode_id}")
                expect(card.locator("a.console")).to_have_attribute("href", CONSOLE_URL)
            expect(page.locator(f"li.episode[data-episode-id='{runs.succeeded}']")).to_contain_text("block_stacking")
            expect(page.locator(f"li.episode[data-episode-id='{runs.aborted}'] .err")).to_have_text(
                "EpisodeAborted: E-STOP")
            expect(page.locator(f"li.episode[data-episode-id='{runs.incomplete}'] .no-thumb")).to_be_visible()

            # Thumbnails decoded (a broken image has naturalWidth 0): start.png 64 px, grid.png 128 px wide.
            for episode_id, width in ((runs.succeeded, 64), (runs.aborted, 128)):
                thumb = page.locator(f"li.episode[data-episode-id='{episode_id}'] img.thumb")
                expect(thumb).to_be_visible()
                page.wait_for_function("img => img.complete && img.naturalWidth > 0", arg=thumb.element_handle(),
                                       timeout=PAGE_TIMEOUT_MS)
                assert thumb.evaluate("img => img.naturalWidth") == width

            expect(page.locator("#console-link")).to_have_attribute("href", CONSOLE_URL)
            expect(page.locator("#stream-state")).to_have_text("live", timeout=PAGE_TIMEOUT_MS)

            link = page.locator(f"li.episode[data-episode-id='{runs.succeeded}'] a.download-events")
            href = link.get_attribute("href")
            assert href is not None
            response = page.request.get(api_url + href)
            events_file = (runs.root / runs.succeeded / "events.jsonl").read_bytes()
            assert response.status == 200 and response.body() == events_file
            with page.expect_download(timeout=PAGE_TIMEOUT_MS) as info:
                link.click()
            saved = tmp_path / "downloaded_events.jsonl"
            info.value.save_as(saved)
            assert saved.read_bytes() == events_file
            assert info.value.suggested_filename == f"{runs.succeeded}_events.jsonl"
            rrd = page.locator(f"li.episode[data-episode-id='{runs.succeeded}'] a.download-rrd")
            assert rrd.get_attribute("href") == f"/api/episodes/{runs.succeeded}/recording.rrd"
            assert errors == [], errors
        finally:
            if page is not None:
                try:
                    page.screenshot(path=str(SCREENSHOT), full_page=True)
                except Exception as exc:  # a failed screenshot must not hide the test's own failure
                    print(f"screenshot failed: {exc}")
            browser.close()
