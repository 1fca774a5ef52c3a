"""Calibrations over HTTP: the registry's newest first, the shipped default always last, one
whole by run id, an unknown one a 404 with a message; and the loop's status names the
calibration and code its trials use."""

from __future__ import annotations

import time

import pytest
from api_inprocess import api_client
from loop_helpers import make_runtime

from hilctl.api import deps
from hilctl.registry import Registry
from hilctl.virtual_env.calibration_data import DEFAULT_CALIBRATION_ID, default_calibration
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.stimulation import StimCode

API = "/api/v1"


def _measured(run_id: str, created: str, scale: float) -> dict:
    """A calibration as a protocol run stores it: the default's curves scaled (distinguishable)."""
    base = default_calibration().model_dump(mode="json")
    base["run_id"], base["created"], base["rig"] = run_id, created, "sim"
    for point in base["force_frequency"]:
        point["plateau_force_n"] *= scale
    for point in base["recruitment"]:
        point["force_n"] *= scale
    base["recruitment"] = base["recruitment"][:4]
    return base


def _store(data_dir, *calibrations: dict) -> None:
    registry = Registry(data_dir / "registry.sqlite")
    try:
        for c in calibrations:
            registry.put_calibration(c["run_id"], c["created"], c)
    finally:
        registry.close()


def test_without_measurements_the_default_preparations_is_listed(tmp_path):
    with api_client(tmp_path) as c:
        r = c.get(f"{API}/calibrations")
    assert r.status_code == 200, r.text
    [only] = r.json()
    default = default_calibration()
    assert (only["run_id"], only["source"]) == (DEFAULT_CALIBRATION_ID, "default")
    assert only["url"] == f"{API}/calibrations/{DEFAULT_CALIBRATION_ID}"
    assert only["max_rate_pps"] == default.force_frequency[-1].rate_pps
    assert only["max_force_n"] == max(p.plateau_force_n for p in default.force_frequency)
    assert only["twitch_peak_force_n"] == default.twitch.peak_force_n
    assert only["rms_error_n"] == default.model_fit.rms_error_n


def test_the_default_is_shown_whole(tmp_path):
    with api_client(tmp_path) as c:
        r = c.get(f"{API}/calibrations/{DEFAULT_CALIBRATION_ID}")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body.pop("source") == "default"
    assert body == default_calibration().model_dump(mode="json")


@pytest.mark.parametrize("ref", ["no-such-run", "20261217T000000-stimulation_calibration-x",
                                 "%20"])
def test_an_unknown_calibration_is_a_404_with_a_message(tmp_path, ref):
    with api_client(tmp_path) as c:
        r = c.get(f"{API}/calibrations/{ref}")
    assert r.status_code == 404, r.text
    message = r.json()["message"]
    assert message.startswith("no calibration ") and "GET /api/v1/calibrations" in message


def test_stored_calibrations_are_listed_newest_first_before_the_default(tmp_path):
    older = _measured("20261201T090000-stimulation_calibration-aaaa1111",
                      "2026-12-01T09:00:00.000+00:00", 0.5)
    newer = _measured("20261216T090000-stimulation_calibration-bbbb2222",
                      "2026-12-16T09:00:00.000+00:00", 2.0)
    _store(tmp_path, older, newer)
    with api_client(tmp_path) as c:
        listed = c.get(f"{API}/calibrations").json()
        shown = c.get(f"{API}/calibrations/{newer['run_id']}")
        # made while the service runs (hilctl protocol run in its data directory): seen at once
        latest = _measured("20261217T090000-stimulation_calibration-cccc3333",
                           "2026-12-17T09:00:00.000+00:00", 1.5)
        _store(tmp_path, latest)
        relisted = c.get(f"{API}/calibrations").json()
    assert [(x["run_id"], x["source"]) for x in listed] == [
        (newer["run_id"], "registry"), (older["run_id"], "registry"),
        (DEFAULT_CALIBRATION_ID, "default")]
    assert listed[0]["max_force_n"] == pytest.approx(2.0 * listed[2]["max_force_n"])
    assert shown.status_code == 200
    body = shown.json()
    assert body["source"] == "registry" and body["rig"] == "sim"
    assert len(body["recruitment"]) == 4
    assert body["force_frequency"] == newer["force_frequency"]
    assert [x["run_id"] for x in relisted][:2] == [latest["run_id"], newer["run_id"]]


def test_a_stored_calibration_with_the_default_id_replaces_the_shipped_one(tmp_path):
    remade = _measured(DEFAULT_CALIBRATION_ID, "2026-12-18T00:00:00.000+00:00", 1.1)
    _store(tmp_path, remade)
    with api_client(tmp_path) as c:
        listed = c.get(f"{API}/calibrations").json()
        shown = c.get(f"{API}/calibrations/{DEFAULT_CALIBRATION_ID}").json()
    assert [(x["run_id"], x["source"]) for x in listed] == [(DEFAULT_CALIBRATION_ID, "registry")]
    assert shown["source"] == "registry" and shown["rig"] == "sim"


def test_the_loops_status_names_its_stimulation_code_and_calibration():
    stimulation = default_calibration().model_copy(update={"run_id": "bench-run-7"}) \
        .stimulation_map(StimCode.RATE)
    runtime, _ = make_runtime(coupling=CouplingParams(stimulation=stimulation))
    try:
        status = runtime.status()
    finally:
        runtime.close()
    assert status["stimulation"] == {"code": "rate", "calibration_id": "bench-run-7"}


class _LoopUp:
    """The supervisor as a route sees it, with the status a loop last answered."""

    status_error = None
    running_protocol_run = None

    def __init__(self, status: dict) -> None:
        self.status, self.status_at = status, time.monotonic()

    def loop_info(self) -> dict:
        return {"state": "up", "managed": True}


def test_get_status_passes_the_loops_stimulation_on(tmp_path):
    loop = {"state": "inactive", "tick": 7,
            "stimulation": {"code": "recruitment", "calibration_id": DEFAULT_CALIBRATION_ID}}
    with api_client(tmp_path) as c:
        c.app.dependency_overrides[deps.supervisor] = lambda: _LoopUp(loop)
        r = c.get(f"{API}/status")
    assert r.status_code == 200, r.text
    assert r.json()["stimulation"] == loop["stimulation"]


def test_a_stored_calibration_that_no_longer_validates_is_left_out_and_named(tmp_path):
    broken = _measured("frog-broken", "2026-12-17T10:00:00+00:00", 1.0)
    broken["twitch"]["time_to_peak_s"] = -1.0
    _store(tmp_path, broken)
    with api_client(tmp_path) as c:
        listed = c.get(f"{API}/calibrations")
        shown = c.get(f"{API}/calibrations/frog-broken")
    assert listed.status_code == 200
    assert [r["run_id"] for r in listed.json()] == [DEFAULT_CALIBRATION_ID]
    assert shown.status_code == 409
    assert "twitch.time_to_peak_s = -1.0" in shown.json()["message"]
