"""Invalid input gets 422 naming the field, the value and the allowed range; nothing runs.

Against a real ``hilctl serve`` without a loop: requests are validated before any command is
sent, so a valid request here is answered 503 (no loop), an invalid one 422.
"""

from __future__ import annotations

import pytest
from api_harness import Server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("validation")) as s:
        yield s


@pytest.fixture
def c(server):
    with server.client(headers=server.auth) as client:
        yield client


def _refused(r, *parts):
    assert r.status_code == 422, r.text
    body = r.json()
    for part in parts:
        assert part in body["message"], body["message"]
    assert isinstance(body["detail"], list) and all("loc" in d for d in body["detail"])
    return body


@pytest.mark.parametrize(("body", "expected"), [
    ({"gain": -1.0}, "body.gain = -1.0: Input should be greater than or equal to 0; "
                     "allowed [0, 100]"),
    ({"offset": 1.5}, "body.offset = 1.5: Input should be less than or equal to 1; "
                      "allowed [0, 1]"),
    ({"duration_s": 0}, "body.duration_s = 0: Input should be greater than 0; allowed (0, 3600]"),
    ({"initial_height_m": "high"}, "body.initial_height_m = 'high': Input should be a valid "
                                   "number"),
    ({"overrides": {"f_max_n": -2}}, "body.overrides.f_max_n = -2: Input should be greater "
                                     "than 0; allowed (0, 100000]"),
    ({"overrides": {"no_such": 1}}, "body.overrides.no_such = 1: Extra inputs are not "
                                    "permitted"),
    ({"delay_ms": 0.3}, "delay_ms = 0.3: must be a whole number of ticks"),
    ({"initial_height_m": 0.5}, "initial_height_m = 0.5: must be above landing_height_m"),
    ({"gain": 1.0, "protocol": "gain_set"}, "give either a protocol or trial fields"),
    ({"protocol": "no_such_protocol"}, "no protocol 'no_such_protocol'; known: "),
    ({"protocol": "../etc/passwd"}, "body.protocol = '../etc/passwd': String should match "
                                    "pattern"),
    ({"gain": 1.0, "overrides": {"gain": 2.0}}, "gain is a field of its own"),
    ({"overrides": {"offset": 0.2}}, "body.overrides.offset = 0.2: offset is a field of its own: "
                                     "give it as body.offset, not as an override"),
    ({"overrides": {"dt_s": 0.01}}, "body.overrides.dt_s = 0.01: the tick period is fixed per "
                                    "rig (0.5 ms), not a parameter; it cannot be overridden"),
    ({"gain": True}, "body.gain = True: Input should be a valid number; allowed [0, 100]"),
    ({"duration_s": "2"}, "body.duration_s = '2': Input should be a valid number; "
                          "allowed (0, 3600]"),
    ({"overrides": {"f_max_n": "2"}}, "body.overrides.f_max_n = '2': Input should be a valid "
                                      "number; allowed (0, 100000]"),
    ({"overrides": {"f_max_n": False}}, "body.overrides.f_max_n = False: Input should be a "
                                        "valid number"),
    ({"colour": "red"}, "body.colour = 'red': Extra inputs are not permitted"),
])
def test_trial_request_errors(c, body, expected):
    _refused(c.post("/trials", json=body), expected)


def test_error_keeps_fastapi_detail_shape(c):
    body = _refused(c.post("/trials", json={"gain": -1.0}))
    (item,) = body["detail"]
    assert item["loc"] == ["body", "gain"]
    assert item["type"] == "greater_than_equal"
    assert item["input"] == -1.0
    assert item["message"] == body["message"]


def test_every_problem_is_listed(c):
    body = _refused(c.post("/trials", json={"gain": -1.0, "offset": 2.0}),
                    "body.gain = -1.0", "body.offset = 2.0")
    assert len(body["detail"]) == 2


def test_valid_trial_reaches_the_loop_client(c):
    r = c.post("/trials", json={"gain": 2.0, "duration_s": 1.0})
    assert r.status_code == 503
    assert "loop not reachable" in r.json()["message"]
    assert c.get("/trials").json()["total"] == 0  # nothing was recorded for it


@pytest.mark.parametrize(("body", "expected"), [
    ({"offset": 2.0}, "body.offset = 2.0: Input should be less than or equal to 1; "
                      "allowed [0, 1]"),
    ({"delay_ms": 0.7}, "delay_ms = 0.7: must be a whole number of ticks"),
    ({"landing_height_m": 0.9}, "body.landing_height_m = 0.9: Extra inputs are not permitted"),
    ({"force_max_n": 0}, "body.force_max_n = 0: Input should be greater than 0; "
                         "allowed (0, 1000]"),
    ({"bogus": 1}, "body.bogus = 1: Extra inputs are not permitted"),
    ({}, "give at least one parameter to change"),
    ({"gain": True}, "body.gain = True: Input should be a valid number; allowed [0, 100]"),
    ({"gain": "2"}, "body.gain = '2': Input should be a valid number; allowed [0, 100]"),
    ({"allowed_overruns": "5"}, "body.allowed_overruns = '5': Input should be a valid integer"),
    ({"dt_s": 0.0005}, "body.dt_s = 0.0005: the tick period is fixed per rig (0.5 ms), not a "
                       "parameter; it cannot be overridden"),
])
def test_params_patch_errors(c, body, expected):
    _refused(c.patch("/params", json=body), expected)


@pytest.mark.parametrize(("method", "path", "body"), [
    ("patch", "/params", {"dt_s": 0.0005}), ("post", "/trials", {"overrides": {"dt_s": 0.01}})])
def test_the_tick_period_is_refused_once_and_only_for_why(c, method, path, body):
    detail = _refused(c.request(method, path, json=body), "fixed per rig")["detail"]
    assert [d["type"] for d in detail] == ["fixed_per_rig"]


def test_malformed_json(c):
    r = c.post("/trials", content=b"{gain: 1", headers={"Content-Type": "application/json"})
    _refused(r, "JSON decode error")


@pytest.mark.parametrize(("path", "expected"), [
    ("/trials?limit=0", "query.limit = '0': Input should be greater than or equal to 1"),
    ("/trials?limit=501", "query.limit = '501': Input should be less than or equal to 500"),
    ("/trials?status=finished", "query.status = 'finished': Input should be 'queued', "
                                "'running', 'done', 'failed' or 'aborted'"),
    ("/trials?since=yesterday", "query.since = 'yesterday'"),
    ("/trials/not-a-trial-id", "path.trial_id = 'not-a-trial-id': String should match pattern"),
    ("/protocols/..etc", "path.name = '..etc': String should match pattern"),
])
def test_query_and_path_errors(server, path, expected):
    with server.client() as c:
        _refused(c.get(path), expected)


def test_encoded_slashes_reach_no_route(server):
    with server.client() as c:
        assert c.get("/protocols/..%2F..%2Fetc%2Fpasswd").status_code == 404
        assert c.get("/trials/..%2F..%2Fregistry.sqlite/mcap").status_code == 404


def test_unknown_trial_is_404(server):
    with server.client() as c:
        r = c.get("/trials/" + "a" * 32)
    assert r.status_code == 404
    assert r.json()["detail"] == f"no trial {'a' * 32}"
