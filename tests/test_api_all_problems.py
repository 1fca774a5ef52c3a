"""A body with a field error still gets its cross-field checks: one 422 lists every problem.

FastAPI refuses a body at its first field error before the route runs, so the model-level checks
(a delay that is no whole number of ticks, a start below the landing height, a protocol given with
trial fields) used to be reported only once the field errors were fixed. In-process, without a
loop: the parameters judged against are the defaults (landing_height_m 0.99, dt 0.5 ms).
"""

from __future__ import annotations

import pytest
from api_inprocess import AUTH, api_client

OFFSET = "body.offset = 1.5: Input should be less than or equal to 1; allowed [0, 1]"
DELAY = "delay_ms = 0.3: must be a whole number of ticks (a multiple of dt = 0.5 ms), in [0, 1000]"
START = ("initial_height_m = 0.5: must be above landing_height_m = 0.99 (the hopper starts in "
         "flight)")
BOTH = "give either a protocol or trial fields, not both"


@pytest.fixture(scope="module")
def c(tmp_path_factory):
    with api_client(tmp_path_factory.mktemp("problems")) as client:
        client.headers.update(AUTH)
        yield client


def _problems(r) -> list[str]:
    assert r.status_code == 422, r.text
    body = r.json()
    lines = [d["message"] for d in body["detail"]]
    assert body["message"] == "\n".join(lines)
    assert all({"type", "loc", "msg", "message"} <= set(d) for d in body["detail"])
    return lines


def test_a_field_error_does_not_hide_a_cross_field_one(c):
    assert _problems(c.post("/api/v1/trials", json={"offset": 1.5, "delay_ms": 0.3})) == [
        OFFSET, DELAY]


def test_fields_overrides_and_the_start_are_all_judged(c):
    lines = _problems(c.post("/api/v1/trials", json={
        "gain": -1.0, "initial_height_m": 0.5,
        "overrides": {"f_max_n": -2, "collapse_height_m": 0.995}}))
    assert lines == [
        "body.gain = -1.0: Input should be greater than or equal to 0; allowed [0, 100]",
        "body.overrides.f_max_n = -2: Input should be greater than 0; allowed (0, 100000]",
        "collapse_height_m = 0.995: must be below landing_height_m = 0.99",
        START]


def test_each_field_given_twice_is_named(c):
    lines = _problems(c.post("/api/v1/trials", json={
        "gain": 1.0, "offset": 0.2, "duration_s": -1, "overrides": {"gain": 2.0, "offset": 0.3}}))
    assert lines == [
        "body.duration_s = -1: Input should be greater than 0; allowed (0, 3600]",
        "body.overrides.gain = 2.0: gain is a field of its own: give it once; allowed [0, 100]",
        "body.overrides.offset = 0.3: offset is a field of its own: give it once; allowed [0, 1]"]


def test_a_protocol_with_a_bad_field_says_both(c):
    lines = _problems(c.post("/api/v1/trials", json={"protocol": "gain_set", "gain": -1.0}))
    assert lines == [
        "body.gain = -1.0: Input should be greater than or equal to 0; allowed [0, 100]",
        f"body.protocol = 'gain_set': {BOTH}"]


def test_an_unknown_protocol_is_reported_beside_an_unknown_field(c):
    lines = _problems(c.post("/api/v1/trials", json={"protocol": "no_such", "colour": "red"}))
    assert lines[0] == "body.colour = 'red': Extra inputs are not permitted"
    assert lines[1].startswith("body.protocol = 'no_such': no protocol 'no_such'; known: ")
    assert len(lines) == 2


def test_a_params_patch_reports_its_limits_and_its_model_checks_together(c):
    lines = _problems(c.patch("/api/v1/params", json={
        "offset": 1.5, "force_max_n": 0, "delay_ms": 0.3}))
    assert lines == [
        OFFSET, "body.force_max_n = 0: Input should be greater than 0; allowed (0, 1000]", DELAY]


def test_a_body_that_is_not_json_keeps_its_one_error(c):
    r = c.post("/api/v1/trials", content=b"{gain: 1",
               headers={"Content-Type": "application/json"})
    (line,) = _problems(r)
    assert "JSON decode error" in line


def test_a_valid_body_still_reaches_the_loop(c):
    r = c.post("/api/v1/trials", json={"offset": 0.5, "delay_ms": 0.5})
    assert r.status_code == 503, r.text
    assert c.get("/api/v1/trials").json()["total"] == 0
