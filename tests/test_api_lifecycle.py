"""The whole trial life cycle over HTTP and WebSocket, against ``hilctl serve --sim``: the real
api process, the real loop, recorder and rig-sim under it (nothing faked).

Waiting is event-based: ``GET /trials/{id}?wait_s=`` returns when the trial has ended (or the
guard time has passed, which fails the test), and WebSocket reads block on the next batch.
"""

from __future__ import annotations

import itertools
import json
import threading
import time

import pytest
from api_harness import Server, loop_available
from websockets.sync.client import connect

from hilctl.recording.trial_log import read_trial_log

pytestmark = pytest.mark.skipif(not loop_available(),
                                reason="needs the real loop: `hilctl loop` is not available yet")
GUARD_S = 120.0  # failure guard for a trial's end; trials here last about a second
PROTOCOL = """
metadata: {name: two_short_trials, version: "1.0", description: lifecycle probe}
defaults: {offset: 0.1, duration_s: 0.5}
steps:
  - kind: set
    values: {gain: [1.0, 2.0]}
    between: [{kind: rest, duration_s: 0.2}]
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("lifecycle"), sim=True) as s:
        yield s


@pytest.fixture
def c(server):
    with server.client(headers=server.auth, timeout=GUARD_S + 10) as client:
        yield client


def _finished(c, trial_id):
    trial = c.get(f"/trials/{trial_id}", params={"wait_s": GUARD_S}).json()
    assert trial["status"] not in ("queued", "running"), trial
    return trial


def test_status_reports_the_loop(c):
    s = c.get("/status").json()
    assert s["state"] in ("inactive", "active")
    assert isinstance(s["tick"], int)
    assert set(s["timing"]["lateness_us"]) >= {"p50", "p99", "p999", "max"}
    assert c.get("/health").json()["loop"] == "connected"


def test_params_change_says_its_tick(c):
    before = c.get("/params").json()
    r = c.patch("/params", json={"gain": 1.5, "offset": 0.08})
    assert r.status_code == 200, r.text
    assert isinstance(r.json()["tick"], int)
    after = c.get("/params").json()["params"]
    assert (after["gain"], after["offset"]) == (1.5, 0.08)
    restore = {k: before["params"][k] for k in ("gain", "offset")}
    assert c.patch("/params", json=restore).status_code == 200


def test_trial_runs_streams_and_finishes_with_metrics(c, server, tmp_path):
    r = c.post("/trials", json={"gain": 2.0, "duration_s": 3.0})
    assert r.status_code == 201, r.text
    created = r.json()
    trial_id = created["id"]
    assert created["status"] == "running" and created["trial_ids"] == [trial_id]

    ws_url = server.url.replace("http", "ws") + "/api/v1/telemetry?rate_hz=200"
    with connect(ws_url, open_timeout=10) as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello["type"] == "hello" and hello["rate_hz"] == 200
        ticks = []
        while len(ticks) < 20:
            batch = json.loads(ws.recv(timeout=10))
            assert batch["type"] == "batch"
            ticks += [row[batch["fields"].index("tick")] for row in batch["ticks"]]
    assert all(b > a for a, b in itertools.pairwise(ticks))  # the trace moves forward
    assert ticks[-1] - ticks[0] >= 10 * (len(ticks) - 1)  # decimated: 2000 Hz / 200 Hz

    status = c.get("/status").json()
    assert status["active_trial"] is None or status["active_trial"]["id"] == trial_id

    trial = _finished(c, trial_id)
    assert trial["status"] == "done", trial
    assert trial["params"]["params"]["gain"] == 2.0
    assert trial["metrics"]["ticks"] > 0
    assert "steady_apex_m" in trial["metrics"]
    assert isinstance(trial["events"], list)

    download = c.get(trial["mcap_url"].removeprefix("/api/v1"))
    assert download.status_code == 200
    (tmp_path / "t.mcap").write_bytes(download.content)
    log = read_trial_log(tmp_path / "t.mcap")
    assert len(log.columns["tick"]) == trial["metrics"]["ticks"]

    listed = c.get("/trials", params={"status": "done"}).json()
    assert trial_id in [t["id"] for t in listed["trials"]]


def test_stop_aborts_a_running_trial(c):
    trial_id = c.post("/trials", json={"duration_s": 60.0}).json()["id"]
    assert c.post("/trials", json={"duration_s": 1.0}).status_code == 409  # one at a time
    r = c.post(f"/trials/{trial_id}/stop")
    assert r.status_code == 200 and isinstance(r.json()["tick"], int)
    assert _finished(c, trial_id)["status"] == "aborted"


def test_estop_faults_the_loop_until_recovered(c):
    trial_id = c.post("/trials", json={"duration_s": 60.0}).json()["id"]
    r = c.post("/estop")
    assert r.status_code == 200 and isinstance(r.json()["tick"], int)
    trial = _finished(c, trial_id)
    assert trial["status"] == "failed"
    assert "estop at tick" in trial["error"]
    assert c.get("/status").json()["state"] == "fault"
    assert c.post("/trials", json={"duration_s": 1.0}).status_code == 409
    assert c.post("/recover").status_code == 200
    assert c.get("/status").json()["state"] == "inactive"


def test_protocol_runs_its_trials_in_order(c):
    assert c.post("/protocols", json={"yaml": PROTOCOL}).status_code == 201
    r = c.post("/trials", json={"protocol": "two_short_trials"})
    assert r.status_code == 201, r.text
    created = r.json()
    assert len(created["trial_ids"]) == 2 and created["protocol_run_id"]
    trials = [_finished(c, t) for t in created["trial_ids"]]
    assert [t["status"] for t in trials] == ["done", "done"]
    assert [t["params"]["params"]["gain"] for t in trials] == [1.0, 2.0]
    assert {t["protocol_run_id"] for t in trials} == {created["protocol_run_id"]}
    assert trials[0]["finished_at"] <= trials[1]["started_at"]


ISOMETRIC = """
metadata: {name: twitch_then_trial, version: "1.0", description: calibration probe}
defaults: {offset: 0.1, duration_s: 0.5}
steps:
  - {kind: twitch, reference: true}
  - {kind: tetanus, rate_pps: 50, train_s: 0.1}
  - {kind: trial}
"""


def test_a_protocol_runs_its_isometric_steps_on_the_loop(c, tmp_path):
    assert c.post("/protocols", json={"yaml": ISOMETRIC}).status_code == 201
    created = c.post("/trials", json={"protocol": "twitch_then_trial"}).json()
    twitch, tetanus, trial = (_finished(c, t) for t in created["trial_ids"])
    assert [twitch["status"], tetanus["status"], trial["status"]] == ["done"] * 3
    assert twitch["params"]["isometric"]["kind"] == "twitch"
    assert 0.2 < twitch["metrics"]["peak_force_n"] < 1.0
    assert twitch["metrics"]["time_to_peak_s"] > 0.0
    assert tetanus["metrics"]["peak_force_n"] > twitch["metrics"]["peak_force_n"]
    path = tmp_path / "twitch.mcap"
    path.write_bytes(c.get(f"/trials/{twitch['id']}/mcap").content)
    log = read_trial_log(path)
    assert log.columns["pulse"].sum() == 1  # one pulse, the VCM held
    assert len(set(log.columns["l_cmd_m"].tolist())) == 1


CALIBRATION = """
metadata: {name: quick_calibration, version: "1.0", description: "a twitch and two sweeps"}
defaults: {pulse_width_ms: 0.2, amplitude_v: 10.0}
steps:
  - {kind: twitch}
  - {kind: force_frequency, rates_pps: [30, 120], train_s: 0.2, rest_s: 0.1}
  - {kind: amplitude, amplitudes_v: [3, 10], rate_pps: 80, train_s: 0.2, rest_s: 0.1}
  - {kind: trial, duration_s: 0.5, offset: 0.1}
"""


def test_a_calibration_run_through_the_service_is_listed_and_used(c, tmp_path):
    """The service's protocol runs leave their calibration too: the page and
    GET /calibrations show it, newest first; the run's trial after the sweeps uses it, and the
    loop goes on with it."""
    stored = c.post("/protocols", json={"yaml": CALIBRATION})
    assert stored.status_code == 201, stored.json()
    created = c.post("/trials", json={"protocol": "quick_calibration"}).json()
    assert "trial_ids" in created, created
    for trial_id in created["trial_ids"]:
        assert _finished(c, trial_id)["status"] == "done"
    # the run saves its calibration once its last step is done (the fit takes a second)
    deadline = time.monotonic() + GUARD_S
    while (newest := c.get("/calibrations").json()[0])["source"] != "registry":
        assert time.monotonic() < deadline, "the run left no calibration"
        threading.Event().wait(0.1)
    shown = c.get(f"/calibrations/{newest['run_id']}").json()
    assert [p["rate_pps"] for p in shown["force_frequency"]] == [30.0, 120.0]
    assert shown["force_frequency"][0]["ripple"] > shown["force_frequency"][1]["ripple"]
    assert shown["model_fit"]["rms_error_n"] >= 0.0
    trial = _finished(c, created["trial_ids"][-1])
    (tmp_path / "after.mcap").write_bytes(c.get(f"/trials/{trial['id']}/mcap").content)
    stimulation = read_trial_log(tmp_path / "after.mcap").metadata["hilctl.loop"]["coupling"][
        "stimulation"]
    assert stimulation["calibration_id"] == newest["run_id"]
    assert c.get("/status").json()["stimulation"]["calibration_id"] == newest["run_id"]


def test_restart_keeps_the_registry(server):
    with server.client() as c:
        before = c.get("/trials", params={"limit": 500}).json()
    server.stop()
    with Server(server.data_dir, sim=True) as again, again.client() as c:
        after = c.get("/trials", params={"limit": 500}).json()
    assert after["total"] == before["total"] > 0
    assert {t["id"]: t["status"] for t in after["trials"]} == \
        {t["id"]: t["status"] for t in before["trials"]}

