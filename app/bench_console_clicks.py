"""``novaplan bench console``'s click measurement: click -> core acknowledgement in headless Chromium.

A real viser button on a real ``ConsoleApp`` is clicked by playwright; the page stamps each click
event and the server stamps when ``OperatorSession.decide`` returns; the page/server clock offset is
measured and taken out. The reference is a bare viser button's round trip in the same page.

``visible_ack_ms`` is what the operator sees: from the same click stamp to the moment the page's
DOM shows the acknowledgement (the clicked approve button turns disabled: the server answered,
disabled the panel and viser delivered that to the page), both stamps on the page's clock, taken by
a ``MutationObserver`` in the page.
"""

from __future__ import annotations

import queue
import socket
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from novaplan_core.errors import NovaPlanError

if TYPE_CHECKING:
    from app.bench_console import ConsoleBenchConfig


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])

CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium, driven by playwright."""
CHROMIUM_ARGS = (
    "--headless", "--no-sandbox", "--use-angle=swiftshader", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
)
"""Headless flags under which WebGL works here (software ANGLE) and nothing phones home."""
PAGE_LOAD_TIMEOUT_MS = 90_000
"""The viser client bundle and the first websocket sync of the console's scene, milliseconds."""
CLICK_TIMEOUT_S = 180.0
"""Longest wait for one click to be acknowledged or a button to be re-enabled, seconds: a ceiling that
stops a hung run, not a target (a click slower than this on a loaded machine is still measured)."""


_STAMP_CLICKS = """() => {
  window.__clicks = [];
  document.addEventListener("click", () => window.__clicks.push(performance.timeOrigin + performance.now()), true);
}"""
"""Page-side stamp of every click event (capture phase: before React's handler), ms since the epoch."""
_STAMP_DISABLED = """(name) => {
  window.__disabled = [];
  let was = null;
  const check = () => {
    const button = [...document.querySelectorAll("button")].find((b) => b.textContent.trim() === name);
    // disabled, or gone: an answered panel folds to its state line, which takes the button out
    const now = button ? button.disabled || button.getAttribute("data-disabled") === "true" : true;
    if (now === true && was === false) window.__disabled.push(performance.timeOrigin + performance.now());
    was = now;
  };
  check();
  new MutationObserver(check).observe(document.body, { subtree: true, childList: true, attributes: true });
}"""
"""Page-side stamp of every change of the button labelled ``name`` from enabled to disabled or gone, ms since
the epoch."""


def _clock_offset_ms(page) -> float:
    """Page clock minus server clock (ms), from the midpoints of a few evaluate round trips."""
    offsets = []
    for _ in range(7):
        t0 = time.time()
        page_ms = page.evaluate("() => performance.timeOrigin + performance.now()")
        t1 = time.time()
        offsets.append(page_ms - 1e3 * (t0 + t1) / 2.0)
    return float(statistics.median(offsets))


def _click_series(page, button, acks: queue.Queue[float], cfg: ConsoleBenchConfig, ready: Callable[[], None],
                  disables: bool, visible: list[float] | None = None, label: str = "") -> tuple[list[float], float]:
    """Click ``button`` warmup + timed times: (ms from the page's click stamp to the server's ack, clock offset ms).

    Args:
        ready: Called before each click; makes the server accept the next one.
        disables: The server disables the button on a click: wait for the page to show
            that before the next ``ready``, so no click lands on a stale enabled button.
        visible: With ``disables``, gets each timed click's page-side click -> button shown disabled, ms.
        label: The button's text (for the page-side observer of ``visible``).
    """
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import expect

    page.evaluate(_STAMP_CLICKS)
    page.evaluate(_STAMP_DISABLED, label)
    offset = _clock_offset_ms(page)
    out = []
    for k in range(cfg.warmup_clicks + cfg.clicks):
        ready()
        try:
            expect(button).to_be_enabled(timeout=CLICK_TIMEOUT_S * 1e3)
            button.click(timeout=CLICK_TIMEOUT_S * 1e3)
        except (AssertionError, PlaywrightTimeout) as exc:
            raise NovaPlanError(f"click {k + 1}: the {label or 'timed'} button was not enabled and clickable "
                                f"within {CLICK_TIMEOUT_S:.0f} s ({type(exc).__name__})") from exc
        try:
            t_ack = acks.get(timeout=CLICK_TIMEOUT_S)
        except queue.Empty as exc:
            raise NovaPlanError(f"click {k + 1} was not acknowledged within {CLICK_TIMEOUT_S} s") from exc
        stamps = page.evaluate("() => window.__clicks")
        if not stamps:
            raise NovaPlanError("the page recorded no click event")
        if k >= cfg.warmup_clicks:
            out.append(1e3 * t_ack - (stamps[-1] - offset))
        if disables:  # the page shows the click answered: the button disabled, or folded away with its panel
            page.wait_for_function("(n) => window.__disabled.length > n", arg=k, timeout=CLICK_TIMEOUT_S * 1e3)
            if visible is not None and k >= cfg.warmup_clicks:
                shown = page.evaluate("() => window.__disabled")
                if not shown or shown[-1] < stamps[-1]:
                    raise NovaPlanError(f"click {k + 1}: the page's observer saw no disabled approve button")
                visible.append(shown[-1] - stamps[-1])
    return out, offset


def _console_clicks(page, cfg: ConsoleBenchConfig, runs_root: Path,
                    visible: list[float] | None = None) -> tuple[list[float], float, float]:
    """Approve clicks on the real console; returns (ack ms per click, clock offset ms, page load s).

    ``visible`` gets each click's page-side click -> acknowledgement shown, ms.
    """
    from app.console import ConsoleApp
    from novaplan_core.supervisor import Decision, DecisionRequest

    app = ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=cfg.seed,
                     runs_root=runs_root, autostart=False, api_port=None)
    acks: queue.Queue[float] = queue.Queue()
    done = threading.Event()
    want = threading.Semaphore(0)

    def episode_side() -> None:  # stands in for EpisodeRunner: one pending choose_rollout per click
        while not done.is_set():
            if not want.acquire(timeout=0.5):
                continue
            request = DecisionRequest(kind="choose_rollout", step=1, summary="benchmark: approve a rollout",
                                      default=Decision("approve"), payload={"rollout_ids": [0, 1]})
            decision = app.session.decide(request)
            acks.put(time.time())
            if decision.action == "abort":
                return

    try:
        app.start()
        t = time.perf_counter()
        page.goto(app.url, timeout=PAGE_LOAD_TIMEOUT_MS)
        approve = page.get_by_role("button", name="Approve top rollout")
        from playwright.sync_api import expect

        expect(page.get_by_role("button", name="E-STOP")).to_be_visible(timeout=PAGE_LOAD_TIMEOUT_MS)
        load_s = time.perf_counter() - t
        # only the controlling browser's clicks decide: take control with the console's token first
        token = page.get_by_text("Control token", exact=True).first.locator("xpath=ancestor::div[2]")
        token.locator("input").first.fill(app.api_token)
        page.get_by_role("button", name="Take control").click()
        expect(page.get_by_text("You control this console.")).to_be_visible(timeout=PAGE_LOAD_TIMEOUT_MS)
        worker = threading.Thread(target=episode_side, name="bench-decisions", daemon=True)
        worker.start()
        acks_ms, offset = _click_series(page, approve, acks, cfg, want.release, disables=True, visible=visible,
                                        label="Approve top rollout")
        return acks_ms, offset, load_s
    finally:
        done.set()
        app.stop()


def _bare_clicks(page, cfg: ConsoleBenchConfig) -> list[float]:
    """The reference: the same clicks on a bare viser server whose button only stamps."""
    import viser
    from playwright.sync_api import expect

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    acks: queue.Queue[float] = queue.Queue()
    try:
        button = server.gui.add_button("Bench button")
        button.on_click(lambda _event: acks.put(time.time()))
        page.goto(f"http://127.0.0.1:{server.get_port()}", timeout=PAGE_LOAD_TIMEOUT_MS)
        target = page.get_by_role("button", name="Bench button")
        expect(target).to_be_visible(timeout=PAGE_LOAD_TIMEOUT_MS)
        return _click_series(page, target, acks, cfg, lambda: None, disables=False)[0]
    finally:
        server.stop()


def measure_clicks(cfg: ConsoleBenchConfig) -> dict:
    """Median click -> acknowledgement on the console, and on a bare viser button, milliseconds."""
    if not CHROMIUM.exists():
        raise NovaPlanError(f"{CHROMIUM} is missing; the click benchmark drives Debian's Chromium (apt install chromium)")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="bench-console-") as tmp, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS))
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            shown: list[float] = []
            console, offset, load_s = _console_clicks(page, cfg, Path(tmp) / "runs", visible=shown)
            page.close()
            page = browser.new_page(viewport={"width": 1600, "height": 1000})
            bare = _bare_clicks(page, cfg)
        finally:
            browser.close()
    ms, ref = statistics.median(console), statistics.median(bare)
    return {"click_ack_ms": round(ms, 1), "click_ack_all_ms": [round(v, 1) for v in console],
            "visible_ack_ms": round(statistics.median(shown), 1), "visible_ack_all_ms": [round(v, 1) for v in shown],
            "reference_bare_button_ms": round(ref, 1), "click_over_bare": round(ms / ref, 2) if ref > 0 else None,
            "clicks": len(console), "console_page_load_s": round(load_s, 1),
            "page_minus_server_clock_ms": round(offset, 2)}
