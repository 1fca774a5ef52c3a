"""The operator page in headless Chromium (Debian's chromium, driven by Playwright's Python
package with ``executable_path``; no browser download).

Playwright's waits are event-based (a selector appears); the timeouts are failure guards only.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from api_harness import Server, loop_available

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip(
    "playwright.sync_api", reason="Playwright's Python package is not installed "
                                  "(pip install playwright; .ci/run installs it)")
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(),
                                reason="Debian's chromium is not installed "
                                       "(apt-get install -y chromium; .ci/run installs it)")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
GUARD_MS = 120_000


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, tmp_path):
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    yield page
    page.screenshot(path=str(tmp_path / "page.png"))
    context.close()
    assert errors == [], errors  # no JavaScript error on the page


def test_page_without_loop_shows_state_and_refusals(page, tmp_path):
    with Server(tmp_path / "data") as server:
        page.goto(server.url + "/")
        page.wait_for_selector("#protocol option[value='gain_set']", state="attached")
        assert page.text_content("#state") == "unavailable"
        page.fill("#token", server.token)
        page.fill("#duration_s", "-1")
        page.click("#start")
        page.wait_for_selector("#message:has-text('422')")
        message = page.text_content("#message")
        assert "body.duration_s = -1: Input should be greater than 0; allowed (0, 3600]" in message


@pytest.mark.skipif(not loop_available(),
                    reason="needs the real loop: `hilctl loop` is not available yet")
def test_start_a_trial_see_it_move_and_finish(page, tmp_path):
    with Server(tmp_path / "data", sim=True) as server:
        page.goto(server.url + "/")
        page.wait_for_selector("#state[data-state='inactive']", timeout=GUARD_MS)
        page.fill("#token", server.token)
        page.fill("#duration_s", "12")  # long enough to see the trace move under load
        page.click("#start")
        # CSS selectors only: the page's CSP (rightly) forbids the eval behind wait_for_function
        page.wait_for_selector("#plot-height[data-samples]", timeout=GUARD_MS)
        first = int(page.get_attribute("#plot-height", "data-samples"))
        page.wait_for_selector(f"#plot-height:not([data-samples='{first}'])",
                               timeout=GUARD_MS)  # the live trace moves
        assert int(page.get_attribute("#plot-height", "data-samples")) > first
        page.wait_for_selector("#trials tr[data-status='done']", timeout=GUARD_MS)
        row = page.text_content("#trials tr[data-status='done']")
        assert "done" in row and "MCAP" in row
