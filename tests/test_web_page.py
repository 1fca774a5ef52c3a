"""The operator page in headless Chromium (Debian's chromium, driven by Playwright's Python
package with ``executable_path``; no browser download).

Playwright's waits are event-based (a selector appears); the timeouts are failure guards only.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from api_harness import Server, loop_available

from hilctl.registry import Registry
from hilctl.virtual_env.calibration_data import DEFAULT_CALIBRATION_ID, default_calibration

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


def _store_calibration(data_dir: Path, run_id: str, recruitment_points: int) -> None:
    """A measured calibration in the service's registry, as ``hilctl protocol run`` leaves it."""
    c = default_calibration().model_dump(mode="json")
    c.update(run_id=run_id, created="2026-12-17T09:00:00.000+00:00", rig="sim",
             recruitment=c["recruitment"][:recruitment_points])
    registry = Registry(data_dir / "registry.sqlite")
    try:
        registry.put_calibration(run_id, c["created"], c)
    finally:
        registry.close()


def test_calibration_panel_plots_the_latest_and_the_one_picked(page, tmp_path):
    run_id = "20261217T090000-stimulation_calibration-0a1b2c3d"
    _store_calibration(tmp_path / "data", run_id, recruitment_points=4)
    default = default_calibration()
    with Server(tmp_path / "data") as server:
        page.goto(server.url + "/")
        page.wait_for_selector(f"#calibration[data-calibration-id='{run_id}']", state="attached")
        assert page.text_content("#calibration-id") == run_id
        assert page.get_attribute("#plot-ff", "data-points") == str(len(default.force_frequency))
        assert page.get_attribute("#plot-rec", "data-points") == "4"
        for plot in ("#plot-ff", "#plot-rec"):
            assert page.locator(f"{plot} canvas").count() == 1  # uPlot drew it
        legend = page.text_content("#plot-ff")
        assert "plateau force (N)" in legend and "ripple (%)" in legend
        figures = page.text_content("#calibration-figures")
        assert f"{default.twitch.time_to_peak_s * 1e3:.1f} ms" in figures
        assert f"model fit RMS error{default.model_fit.rms_error_n:.4f} N" in figures
        page.wait_for_selector("#calibration-in-use[data-loop='none']", state="attached")
        assert page.text_content("#calibration-in-use") == "– (no loop)"

        page.select_option("#calibration-select", DEFAULT_CALIBRATION_ID)
        page.wait_for_selector(f"#calibration[data-calibration-id='{DEFAULT_CALIBRATION_ID}']",
                               state="attached")
        assert page.get_attribute("#plot-rec", "data-points") == str(len(default.recruitment))
        assert page.text_content("#calibration-id") == f"{DEFAULT_CALIBRATION_ID} (shipped default)"


@pytest.mark.skipif(not loop_available(),
                    reason="needs the real loop: `hilctl loop` is not available yet")
def test_start_a_trial_see_it_move_and_finish(page, tmp_path):
    measured = "20261217T090000-stimulation_calibration-0a1b2c3d"
    _store_calibration(tmp_path / "data", measured, recruitment_points=4)
    with Server(tmp_path / "data", sim=True) as server:
        page.goto(server.url + "/")
        page.wait_for_selector("#state[data-state='inactive']", timeout=GUARD_MS)
        # the loop's calibration and code are named beside the curves; the latest calibration
        # shown is not the one the simulated rig's loop uses, and the page says so
        in_use = f"#calibration-in-use[data-calibration-id='{DEFAULT_CALIBRATION_ID}']"
        page.wait_for_selector(f"#calibration[data-calibration-id='{measured}']",
                               state="attached")
        page.wait_for_selector(in_use + ".differs", timeout=GUARD_MS)
        assert page.text_content("#calibration-in-use") == (
            f"recruitment code, calibration {DEFAULT_CALIBRATION_ID}")
        page.select_option("#calibration-select", DEFAULT_CALIBRATION_ID)
        page.wait_for_selector(in_use + ":not(.differs)", timeout=GUARD_MS)
        page.fill("#token", server.token)
        page.fill("#duration_s", "12")  # long enough to see the trace move under load
        page.click("#start")
        # CSS selectors only: the page's CSP (rightly) forbids the eval behind wait_for_function
        page.wait_for_selector("#plot-height[data-samples]", timeout=GUARD_MS)
        first = int(page.get_attribute("#plot-height", "data-samples"))
        page.wait_for_selector(f"#plot-height:not([data-samples='{first}'])",
                               timeout=GUARD_MS)  # the live trace moves
        assert int(page.get_attribute("#plot-height", "data-samples")) > first
        ended = "#trials tbody tr:not([data-status='running']):not([data-status='queued'])"
        page.wait_for_selector(ended, timeout=GUARD_MS)
        outcome = page.get_attribute(ended, "data-status")
        assert outcome == "done", (outcome, page.get_attribute(ended + " td", "title"))
        row = page.text_content(ended)
        assert "done" in row and "MCAP" in row


@pytest.mark.skipif(not loop_available(),
                    reason="needs the real loop: `hilctl loop` is not available yet")
def test_a_fault_is_shown_in_the_words_the_loop_gave_it(page, tmp_path):
    with Server(tmp_path / "data", sim=True) as server:
        page.goto(server.url + "/")
        page.wait_for_selector("#state[data-state='inactive']", timeout=GUARD_MS)
        page.fill("#token", server.token)
        page.click("#estop")
        page.wait_for_selector("#faults:not([hidden])", timeout=GUARD_MS)
        shown = page.text_content("#faults")
        assert shown.startswith("fault at tick ") and "estop: the operator's e-stop" in shown
        assert "{" not in shown  # words, not the fault object's JSON
