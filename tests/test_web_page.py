"""The operator page in headless Chromium (Debian's chromium, driven by Playwright's Python
package with ``executable_path``; no browser download).

Playwright's waits are event-based (a selector appears); the timeouts are failure guards only.
"""

from __future__ import annotations

import re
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
        # the legend's values: the last point's at rest, the one under the cursor on hover
        ff = default.force_frequency
        values = page.locator("#plot-ff .u-value").all_text_contents()
        assert values == [f"{ff[-1].rate_pps:.1f}", f"{ff[-1].plateau_force_n:.3f}",
                          f"{ff[-1].ripple * 100:.1f}"], values
        box = page.locator("#plot-ff .u-over").bounding_box()
        page.mouse.move(box["x"] + 1, box["y"] + box["height"] / 2)
        page.wait_for_selector(f"#plot-ff .u-value:text-is('{ff[0].rate_pps:.1f}')")
        values = page.locator("#plot-ff .u-value").all_text_contents()
        assert values[1] == f"{ff[0].plateau_force_n:.3f}", values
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
        # the banner says the trial is over, with its outcome and apex (not "running at tick 0")
        page.wait_for_selector("#banner[data-state='idle'] #banner-text:has-text('steady apex')",
                               timeout=GUARD_MS)
        idle = page.text_content("#banner-text")
        trial_id = page.get_attribute(ended, "data-id")
        assert re.fullmatch(rf"Idle: last trial {trial_id[:8]} done after 12\.0 s, steady apex "
                            r"\d+\.\d mm\.", idle), idle


def _not_found(page) -> list[str]:
    """The URLs the page asks for and the service does not have (a 404 in the console)."""
    urls: list[str] = []
    page.on("response", lambda r: urls.append(r.url) if r.status == 404 else None)
    return urls


def _ticks(page, plot: str, axis: str) -> list[str]:
    """The tick labels drawn on a live plot's axis (the page keeps them on the element)."""
    return (page.get_attribute(plot, f"data-{axis}-ticks") or "").split()


@pytest.mark.skipif(not loop_available(),
                    reason="needs the real loop: `hilctl loop` is not available yet")
def test_a_fault_is_shown_in_the_words_the_loop_gave_it(page, tmp_path):
    with Server(tmp_path / "data", sim=True) as server:
        page.goto(server.url + "/")
        page.wait_for_selector("#state[data-state='inactive']", timeout=GUARD_MS)
        page.fill("#token", server.token)
        page.click("#estop")
        page.wait_for_selector("#banner[data-state='fault']", timeout=GUARD_MS)
        shown = page.text_content("#banner-text")
        assert re.search(r"estop: the operator's e-stop[^;]* at tick \d+[.;]", shown), shown
        assert "{" not in shown  # words, not the fault object's JSON


@pytest.mark.skipif(not loop_available(),
                    reason="needs the real loop: `hilctl loop` is not available yet")
def test_the_page_reads_at_a_glance_through_idle_running_fault_and_idle_again(page, tmp_path):
    missing = _not_found(page)
    with Server(tmp_path / "data", sim=True) as server:
        page.goto(server.url + "/")
        page.wait_for_selector("#banner[data-state='idle']", timeout=GUARD_MS)
        assert page.text_content("#banner-text") == "Idle: no trial run yet"
        assert page.is_hidden("#recover") and page.is_hidden("#run-panel")
        # the phase is named bands, not a trace of 0/1/2
        legend = page.text_content("#phase-legend")
        assert all(name in legend for name in ("flight", "stance", "extended flight"))
        # parameters: a unit from the name, four significant digits at most
        page.wait_for_selector("#params input[name='mass_kg']", state="attached")
        row = page.locator("#params tr", has=page.locator("input[name='mass_kg']"))
        assert row.locator("td.unit").text_content() == "kg"
        mass = row.locator("input").input_value()
        assert len(mass.lstrip("0.").replace(".", "")) <= 4, mass

        page.fill("#token", server.token)
        page.fill("#duration_s", "60")  # still running when the E-STOP comes, under any load
        page.click("#start")
        page.wait_for_selector("#banner[data-state='running']", timeout=GUARD_MS)
        page.wait_for_selector("#plot-height:not([data-samples='0'])[data-samples]",
                               timeout=GUARD_MS)
        page.wait_for_selector("#plot-stim[data-x-ticks]", timeout=GUARD_MS)  # drawn with data
        running = page.text_content("#banner-text")
        trial = re.match(r"Running trial ([0-9a-f]{8}): tick \d+, \d+\.\d s", running)
        assert trial, running
        for plot, label in (("#plot-height", "height (m)"), ("#plot-force", "force (N)"),
                            ("#plot-stim", "stimulation u")):
            assert page.get_attribute(plot, "data-y-label") == label
            assert page.get_attribute(plot, "data-x-label") == "time in trial (s)"
        for plot in ("#plot-height", "#plot-force"):  # every tick reads differently
            ticks = _ticks(page, plot, "y")
            assert len(ticks) >= 3 and len(set(ticks)) == len(ticks), (plot, ticks)

        page.click("#estop")
        page.wait_for_selector("#banner[data-state='fault']", timeout=GUARD_MS)
        fault = page.text_content("#banner-text")
        # on a loaded machine the recorder may fall behind first: a fault of its own, named too
        assert fault.startswith("FAULT: ") and fault.endswith(" Press Recover to clear it."), fault
        assert re.search(r"estop: the operator's e-stop[^;]* at tick \d+[.;]", fault), fault
        assert ". Rig safe: stimulation off, VCM held." in fault, fault
        assert page.is_visible("#recover")

        page.click("#recover")
        page.wait_for_selector("#banner[data-state='idle']", timeout=GUARD_MS)
        idle = page.text_content("#banner-text")
        assert re.match(rf"Idle: last trial {trial.group(1)} (aborted|failed) after \d+\.\d s",
                        idle), idle
        assert page.is_hidden("#recover")
        assert page.request.get(server.url + "/favicon.svg").ok
    assert missing == []  # the favicon included


#: ``GET /status``'s ``protocol_run`` as docs/reference/http-api.md#protocol-runs gives it: a run
#: resting between its trials.
RESTING_RUN = {
    "id": "20261221T205839Z-gain_set-2a89a194", "protocol": "gain_set",
    "protocol_hash": "2a89a194" + "0" * 56, "status": "running",
    "created_at": "2026-12-21T20:58:39.412+00:00", "finished_at": None, "error": None,
    "trial_ids": ["653f89a1" + "0" * 24],
    "progress": {"state": "rest", "step": 4, "n_steps": 9, "step_index": 3, "kind": "rest",
                 "label": "recover", "steps_done": 3, "trial_id": None,
                 "rest_remaining_s": 8.5, "elapsed_s": 41.2, "remaining_s": 95.3,
                 "eta": "2026-12-21T21:00:56.000+00:00", "planned_total_s": 136.5,
                 "message": ""},
}


def test_the_protocol_run_panel_shows_the_step_the_rest_and_stops_the_run(page, tmp_path):
    """The panel against the documented payloads: the service's ``/status`` with the run that
    docs/reference/http-api.md describes added, and the documented answer of the stop."""
    import json

    stops: list[tuple[str, str | None]] = []

    def status(route):
        body = route.fetch().json()
        body["protocol_run"] = RESTING_RUN if not stops else {
            **RESTING_RUN, "status": "aborted", "error": "stopped by the operator",
            "progress": {**RESTING_RUN["progress"], "state": "aborted", "remaining_s": 0,
                         "rest_remaining_s": None, "eta": None,
                         "message": "stopped by the operator"}}
        route.fulfill(json=body)

    def stop(route):
        stops.append((route.request.url, route.request.headers.get("authorization")))
        route.fulfill(status=200, content_type="application/json", body=json.dumps({
            "ok": True, "tick": None, "stopped_trial_id": None,
            "protocol_run_id": RESTING_RUN["id"], "dropped_trial_ids": ["a" * 32] * 5,
            "message": f"stopped protocol run {RESTING_RUN['id']} at step 4 of 9: "
                       "5 queued trials dropped"}))

    with Server(tmp_path / "data") as server:
        page.route("**/api/v1/status", status)
        page.route("**/api/v1/protocol-runs/*/stop", stop)
        page.goto(server.url + "/")
        page.wait_for_selector("#run-panel[data-state='running']", timeout=GUARD_MS)
        assert page.text_content("#run-id") == f"{RESTING_RUN['id']} (running)"
        assert page.text_content("#run-step") == 'gain_set: step 4 of 9, rest "recover"'
        assert page.text_content("#run-detail") == (
            "rest: 9 s left; 1 min 35 s to go, done at 21:00:56 UTC")
        assert page.get_attribute("#run-bar", "max") == "136.5"
        assert page.is_enabled("#run-stop")

        page.fill("#token", server.token)
        page.click("#run-stop")
        page.wait_for_selector("#run-panel[data-state='aborted']", timeout=GUARD_MS)
        assert stops == [(f"{server.api}/protocol-runs/{RESTING_RUN['id']}/stop",
                          f"Bearer {server.token}")]  # one call, the run's one id
        assert page.text_content("#message").startswith(
            f"stopped protocol run {RESTING_RUN['id']} at step 4 of 9")
        assert page.text_content("#run-detail").startswith("aborted; 0 s to go")
        assert page.is_disabled("#run-stop")
        page.unroute_all(behavior="ignoreErrors")  # the page polls on after the service stops


def test_a_reports_figures_keep_their_aspect_in_the_browser(page, tmp_path):
    """Every figure of ``hilctl report`` drawn at its own width-to-height ratio, also beside a
    taller one in the same row (where a flex row stretched it)."""
    from hilctl.cli import main
    from hilctl.offline.trials import run_offline, write_offline_log
    from hilctl.virtual_env.params import ModelParams, Trial

    trial = Trial(params=ModelParams(gain=2.0, offset=0.1), initial_height_m=1.2, duration_s=4.0)
    path = tmp_path / "trial.mcap"
    write_offline_log(path, trial, run_offline(trial).series, "simulate")
    assert main(["report", str(path)]) == 0
    page.goto(path.with_suffix(".html").as_uri())
    shapes = page.eval_on_selector_all(
        "img", "imgs => imgs.map(i => [i.naturalWidth, i.naturalHeight, i.width, i.height])")
    assert len(shapes) >= 5
    for natural_w, natural_h, shown_w, shown_h in shapes:
        assert shown_w > 0 and abs(shown_h / shown_w - natural_h / natural_w) < 0.02, shapes
