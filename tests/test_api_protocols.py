"""Protocols over HTTP: the shipped library read-only, the operator's own validated CRUD."""

from __future__ import annotations

import pytest
from api_harness import Server

SMALL = """
metadata: {name: two_gains, version: "1.0", description: two short trials}
defaults: {offset: 0.1, duration_s: 1.0}
steps:
  - kind: set
    values: {gain: [1.0, 2.0]}
    between: [{kind: rest, duration_s: 0.5}]
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("protocols")) as s:
        yield s


@pytest.fixture
def c(server):
    with server.client(headers=server.auth) as client:
        yield client


def test_library_is_listed_and_read_only(c):
    listed = {p["name"]: p for p in c.get("/protocols").json()}
    assert {"gain_set", "offset_set", "fatigue_monitor"} <= set(listed)
    gain = listed["gain_set"]
    assert gain["source"] == "library" and gain["trials"] == 5
    detail = c.get("/protocols/gain_set").json()
    assert detail["protocol"]["metadata"]["name"] == "gain_set"
    assert "gain: [1.0, 2.0, 4.0, 6.0, 8.0]" in detail["yaml"]
    assert c.delete("/protocols/gain_set").status_code == 409
    r = c.put("/protocols/gain_set", json={"yaml": detail["yaml"]})
    assert r.status_code == 409 and "shipped protocol" in r.json()["detail"]
    assert c.post("/protocols", json={"yaml": detail["yaml"]}).status_code == 409


def test_create_read_update_delete(c, server):
    r = c.post("/protocols", json={"yaml": SMALL})
    assert r.status_code == 201, r.text
    created = r.json()
    assert (created["name"], created["source"], created["trials"]) == ("two_gains", "user", 2)
    assert created["total_duration_s"] == pytest.approx(2.5)
    assert len(created["steps"]) == 3
    assert (server.data_dir / "protocols" / "two_gains.yaml").read_text() == SMALL
    assert c.post("/protocols", json={"yaml": SMALL}).status_code == 409

    updated = SMALL.replace('version: "1.0"', 'version: "1.1"')
    r = c.put("/protocols/two_gains", json={"yaml": updated})
    assert r.status_code == 200 and r.json()["version"] == "1.1"
    assert c.get("/protocols/two_gains").json()["sha256"] != created["sha256"]

    assert c.delete("/protocols/two_gains").status_code == 204
    assert c.get("/protocols/two_gains").status_code == 404
    assert c.delete("/protocols/two_gains").status_code == 404


@pytest.mark.parametrize(("text", "expected"), [
    (SMALL.replace("[1.0, 2.0]", "[1.0, -2.0]"),
     "steps[0].values.gain[1]"),
    (SMALL.replace("kind: set", "kind: sett"), "steps[0]"),
    ("just text", "must be a mapping with metadata and steps"),
    ("metadata: [", "not valid YAML"),
    (SMALL.replace("duration_s: 1.0", "duration_s: 7200"), "duration_s"),
])
def test_invalid_protocols_are_refused_with_their_paths(c, server, text, expected):
    r = c.post("/protocols", json={"yaml": text})
    assert r.status_code == 422, r.text
    assert expected in r.json()["message"]
    assert not list((server.data_dir / "protocols").glob("*.yaml"))


def test_put_name_must_match_the_file(c):
    c.post("/protocols", json={"yaml": SMALL.replace("two_gains", "renamed")})
    r = c.put("/protocols/renamed", json={"yaml": SMALL})
    assert r.status_code == 422
    assert "metadata.name: must be 'renamed' (the name in the URL), got 'two_gains'" in \
        r.json()["message"]
    assert c.delete("/protocols/renamed").status_code == 204
