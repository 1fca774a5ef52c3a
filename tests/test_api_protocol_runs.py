"""Protocol runs through ``hilctl serve --sim`` (the real api, loop, recorder and rig-sim): one
id everywhere, their progress, and one call that stops a run with its running trial.

Waiting is on events (``GET /trials/{id}?wait_s=``) or, for another process's state, by polling
the API (``wait_until``).
"""

from __future__ import annotations

import json
import re

import pytest
from api_harness import Server, loop_available
from proc_helpers import wait_until

from hilctl.api.models import RUN_ID_PATTERN
from hilctl.recording.trial_log import read_trial_log
from hilctl.virtual_env.params import ModelParams

pytestmark = pytest.mark.skipif(not loop_available(), reason="needs the real loop")
GUARD_S = 120.0
SHORT = """
metadata: {name: two_short, version: "1.0", description: one id everywhere}
defaults: {offset: 0.1, duration_s: 0.3}
steps:
  - kind: set
    values: {gain: [1.0, 2.0]}
    between: [{kind: rest, duration_s: 0.1, label: breathe}]
"""
REST_THEN_TRIAL = """
metadata: {name: long_rest, version: "1.0", description: a rest to stop in}
defaults: {offset: 0.1, duration_s: 0.3}
steps:
  - {kind: trial}
  - {kind: rest, duration_s: 600, label: recover}
  - {kind: trial, duration_s: 60}
"""
LONG_TRIALS = """
metadata: {name: long_trials, version: "1.0", description: a trial to stop in}
defaults: {offset: 0.1, duration_s: 60}
steps:
  - kind: set
    values: {gain: [1.0, 2.0, 3.0]}
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # a loaded shared machine can keep the loop from answering a command within the default 2 s
    with Server(tmp_path_factory.mktemp("protocol_runs"), sim=True,
                env={"HILCTL_LOOP_TIMEOUT_S": "15"}) as s:
        with s.client(headers=s.auth) as c:
            for text in (SHORT, REST_THEN_TRIAL, LONG_TRIALS):
                assert c.post("/protocols", json={"yaml": text}).status_code == 201
        yield s


@pytest.fixture
def c(server):
    with server.client(headers=server.auth, timeout=GUARD_S + 10) as client:
        yield client


def _ended(c, trial_id):
    trial = c.get(f"/trials/{trial_id}", params={"wait_s": GUARD_S}).json()
    assert trial["status"] not in ("queued", "running"), trial
    return trial


def _run(c, run_id):
    r = c.get(f"/protocol-runs/{run_id}")
    assert r.status_code == 200, r.text
    return r.json()


def _progress_is(c, run_id, state):
    def reached():
        progress = _run(c, run_id)["progress"]
        return progress is not None and progress["state"] == state
    wait_until(reached, f"protocol run {run_id} in state {state}")
    return _run(c, run_id)


def _run_ended(c, run_id):
    wait_until(lambda: _run(c, run_id)["status"] not in ("queued", "running"),
               f"protocol run {run_id} to end")
    return _run(c, run_id)


def test_a_protocol_run_has_one_id_everywhere(c, server, tmp_path):
    created = c.post("/trials", json={"protocol": "two_short"}).json()
    run_id, ids = created["protocol_run_id"], created["trial_ids"]
    assert re.match(RUN_ID_PATTERN, run_id) and "-two_short-" in run_id
    ended = [_ended(c, t) for t in ids]
    assert [t["status"] for t in ended] == ["done", "done"], [t["error"] for t in ended]
    journal = server.data_dir / "protocol_runs" / run_id / "journal.jsonl"
    assert json.loads(journal.read_text().splitlines()[0])["run_id"] == run_id
    listed = c.get("/trials", params={"protocol_run_id": run_id}).json()
    assert listed["total"] == 2 and {t["id"] for t in listed["trials"]} == set(ids)
    (tmp_path / "t.mcap").write_bytes(c.get(f"/trials/{ids[1]}/mcap").content)
    provenance = read_trial_log(tmp_path / "t.mcap").metadata["hilctl.protocol"]
    assert (provenance["run_id"], provenance["step_index"]) == (run_id, 2)
    run = _run_ended(c, run_id)
    assert (run["id"], run["status"], run["trial_ids"]) == (run_id, "done", ids)
    progress = run["progress"]
    assert progress["state"] == "finished"
    assert (progress["step"], progress["n_steps"], progress["steps_done"]) == (3, 3, 3)
    assert progress["remaining_s"] == 0 and progress["eta"] is None


def test_status_counters_are_the_last_trials(c):
    trial_id = c.post("/trials", json={"duration_s": 0.3}).json()["id"]
    _ended(c, trial_id)
    wait_until(lambda: (c.get("/status").json()["last_trial"] or {}).get("id") == trial_id,
               "the loop to report the trial as its last")
    status = c.get("/status").json()
    last = status["last_trial"]
    assert (status["timing"]["overruns"], status["timing"]["ring_drops"]) == (
        last["overruns"], last["ring_drops"])


def test_one_call_stops_a_run_in_its_rest(c):
    created = c.post("/trials", json={"protocol": "long_rest"}).json()
    run_id, (first, last) = created["protocol_run_id"], created["trial_ids"]
    run = _progress_is(c, run_id, "rest")
    progress = run["progress"]
    assert (progress["step"], progress["n_steps"], progress["kind"]) == (2, 3, "rest")
    assert progress["label"] == "recover" and progress["trial_id"] is None
    assert 0 < progress["rest_remaining_s"] <= 600
    assert 600 < progress["remaining_s"] <= 660.3 and progress["eta"] is not None
    assert c.get("/status").json()["protocol_run"]["id"] == run_id

    r = c.post(f"/protocol-runs/{run_id}/stop")
    assert r.status_code == 200, r.text
    stopped = r.json()
    assert (stopped["stopped_trial_id"], stopped["dropped_trial_ids"]) == (None, [last])
    assert stopped["protocol_run_id"] == run_id
    assert f"stopped protocol run {run_id} at step 2 of 3" in stopped["message"]
    run = _run_ended(c, run_id)
    assert (run["status"], run["progress"]["state"]) == ("aborted", "aborted")
    assert run["progress"]["remaining_s"] == 0
    assert _ended(c, first)["status"] == "done"
    assert _ended(c, last)["error"] == "stopped before it started"
    again = c.post(f"/protocol-runs/{run_id}/stop")
    assert again.status_code == 409 and "aborted, not running" in again.json()["message"]


@pytest.mark.parametrize("stop", ["/protocol-runs/{run_id}/stop", "/trials/{trial_id}/stop"],
                         ids=["by-run", "by-trial"])
def test_one_call_stops_a_run_and_its_running_trial_at_once(c, stop):
    created = c.post("/trials", json={"protocol": "long_trials"}).json()
    run_id, ids = created["protocol_run_id"], created["trial_ids"]
    run = _progress_is(c, run_id, "trial")
    assert run["progress"]["trial_id"] == ids[0]
    wait_until(lambda: c.get(f"/trials/{ids[0]}").json()["status"] == "running",
               "the first trial to run")

    r = c.post(stop.format(run_id=run_id, trial_id=ids[0]))
    assert r.status_code == 200, r.text
    stopped = r.json()
    assert stopped["stopped_trial_id"] == ids[0] and isinstance(stopped["tick"], int)
    assert (stopped["protocol_run_id"], stopped["dropped_trial_ids"]) == (run_id, ids[1:])
    assert "2 queued trials dropped" in stopped["message"]
    assert [_ended(c, t)["status"] for t in ids] == ["aborted"] * 3
    assert _ended(c, ids[0])["metrics"]["ticks"] < 60 * 2000  # stopped, not run to its end
    assert _run_ended(c, run_id)["status"] == "aborted"
    assert c.get("/status").json()["protocol_run"] is None


def test_an_override_is_for_its_trial_only(c):
    default = ModelParams().f_max_n
    override = c.post("/trials", json={"duration_s": 0.3, "overrides": {"f_max_n": 2.0}})
    assert override.status_code == 201, override.text
    assert _ended(c, override.json()["id"])["params"]["params"]["f_max_n"] == 2.0
    plain = c.post("/trials", json={"duration_s": 0.3})
    assert plain.status_code == 201, plain.text
    assert _ended(c, plain.json()["id"])["params"]["params"]["f_max_n"] == default
    assert c.get("/params").json()["params"]["f_max_n"] == default


def test_serve_says_how_its_start_trial_ended(tmp_path):
    with Server(tmp_path / "data", sim=True, env={"HILCTL_START_TRIAL_S": "0.5",
                                                  "HILCTL_LOOP_TIMEOUT_S": "15"}) as s:
        said = lambda: [line for line in s.stdout if "hilctl serve: start trial" in line]  # noqa: E731
        wait_until(said, "serve to say how its start trial ended")
        with s.client() as c:
            trial = c.get("/trials").json()["trials"][0]
    line = said()[0].strip()
    assert line.startswith(f"hilctl serve: start trial {trial['id']} {trial['status']}: "
                           f"{trial['metrics']['ticks']} ticks"), line
    if trial["status"] == "failed":  # under heavy load the rig may fault: said in words
        assert line.endswith(f"; fault: {trial['error']}"), line
