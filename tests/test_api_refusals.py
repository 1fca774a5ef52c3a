"""Every API refusal is a documented 4xx with a ``message``: non-finite numbers, auth, unknown
paths, rate, body size, a foreign WebSocket origin, and a start the loop would refuse (which
leaves no trial row behind)."""

from __future__ import annotations

import json
import socketserver
import tempfile
import threading
from pathlib import Path

import pytest
from api_inprocess import AUTH, api_client
from pydantic import ValidationError
from starlette.websockets import WebSocketDisconnect

from hilctl.api.settings import Settings

JSON = {**AUTH, "content-type": "application/json"}


@pytest.fixture
def c(tmp_path):
    with api_client(tmp_path) as client:
        yield client


@pytest.mark.parametrize("text", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_a_non_finite_gain_is_a_422_naming_field_value_and_range(c, text):
    r = c.patch("/api/v1/params", content=f'{{"gain": {text}}}', headers=JSON)
    assert r.status_code == 422, r.text
    value = "nan" if text == "NaN" else "-inf" if text.startswith("-") else "inf"
    assert r.json()["message"] == (f"body.gain = {value}: Input should be a finite number; "
                                   "allowed [0, 100]")


@pytest.mark.parametrize("body", ['{"offset": NaN}', '{"overrides": {"f_max_n": Infinity}}',
                                  '{"duration_s": 1e999}'])
def test_non_finite_trial_fields_are_refused_too(c, body):
    r = c.post("/api/v1/trials", content=body, headers=JSON)
    assert r.status_code == 422, r.text
    assert "finite number" in r.json()["message"]


def test_a_non_finite_query_number_is_refused(c):
    r = c.get(f"/api/v1/trials/{'0' * 32}", params={"wait_s": "nan"})
    assert r.status_code == 422 and "wait_s" in r.json()["message"]


def test_a_huge_echoed_value_is_cut_short(c):
    r = c.post("/api/v1/trials", json={"overrides": {"f_max_n": "x" * 100_000}}, headers=AUTH)
    assert r.status_code == 422
    assert len(r.json()["message"]) < 1000 and "(100000 characters)" in r.json()["message"]


@pytest.mark.parametrize(("method", "path", "headers", "status", "message"), [
    ("post", "/api/v1/recover", {}, 401, "missing bearer token"),
    ("post", "/api/v1/recover", {"Authorization": "Bearer nope"}, 401, "wrong bearer token"),
    ("get", f"/api/v1/trials/{'0' * 32}", {}, 404, f"no trial {'0' * 32}"),
    ("get", "/api/v1/protocols/no_such", {}, 404, "no protocol no_such"),
    ("get", "/api/v1/no/such/route", {}, 404, "Not Found"),
])
def test_refusals_carry_a_message_and_keep_detail(c, method, path, headers, status, message):
    r = getattr(c, method)(path, headers=headers)
    assert r.status_code == status
    assert r.json() == {"detail": message, "message": message}


def test_a_body_that_is_not_json_is_a_400_with_a_message(c):
    r = c.patch("/api/v1/params", content=b"{not json", headers=JSON)
    assert r.status_code in (400, 422) and r.json()["message"]


def test_the_rate_limit_answers_429_with_a_message(tmp_path):
    with api_client(tmp_path, rate_limit_per_s=0.001, rate_limit_burst=1) as c:
        c.post("/api/v1/recover", headers=AUTH)
        r = c.post("/api/v1/recover", headers=AUTH)
    assert r.status_code == 429 and r.headers["retry-after"] == "1"
    assert r.json()["message"] == "more than 0.001 mutating calls per second"


def test_a_body_over_the_limit_is_413_with_a_message(tmp_path):
    with api_client(tmp_path, max_body_bytes=4096) as c:
        r = c.post("/api/v1/protocols", json={"yaml": "x" * 5000}, headers=AUTH)
    assert r.status_code == 413
    assert r.json()["message"] == "request body: larger than the limit of 4096 bytes"


@pytest.mark.parametrize("origin", ["http://evil.example", "http://testserver.evil.example",
                                    "null", "http://testserver:9999",
                                    "http://testserver"])  # the Host sent, not the service's
def test_the_telemetry_socket_refuses_a_foreign_origin(c, origin):
    with pytest.raises(WebSocketDisconnect) as info, \
            c.websocket_connect("/api/v1/telemetry", headers={"origin": origin}) as ws:
        ws.receive_json()
    assert info.value.code == 1008


@pytest.mark.parametrize("headers", [{}, {"origin": "http://127.0.0.1:8000"},
                                     {"origin": "http://localhost:8000"}],
                         ids=["none", "same", "localhost"])  # the service binds 127.0.0.1:8000
def test_the_telemetry_socket_accepts_its_own_page_and_scripts(c, headers):
    with c.websocket_connect("/api/v1/telemetry", headers=headers) as ws:
        assert ws.receive_json()["type"] == "hello"


def test_the_telemetry_socket_accepts_a_configured_cors_origin(tmp_path):
    lab = {"origin": "http://lab.example"}
    with api_client(tmp_path, cors_origins=["http://lab.example"]) as c, \
            c.websocket_connect("/api/v1/telemetry", headers=lab) as ws:
        assert ws.receive_json()["type"] == "hello"


# -- a start the loop refuses --------------------------------------------------------------------


class _FaultedLoop(socketserver.StreamRequestHandler):
    """A loop in ``fault``: it reports its status and refuses every start, as the real one does."""

    def handle(self) -> None:
        for line in self.rfile:
            request = json.loads(line)
            if request["op"] == "status":
                answer = {"ok": True, "state": "fault", "tick": 7, "trial": None}
            else:
                answer = {"ok": False, "error": "start_trial: the loop is fault; recover it first"}
            self.wfile.write(json.dumps({"id": request["id"], **answer}).encode() + b"\n")


@pytest.fixture
def faulted_loop():
    socket_path = Path(tempfile.mkdtemp(prefix="hil")) / "loop.sock"  # AF_UNIX paths are short
    server = socketserver.ThreadingUnixStreamServer(str(socket_path), _FaultedLoop)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield socket_path
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize("body", [{"duration_s": 1.0}, {"protocol": "gain_set"}],
                         ids=["trial", "protocol"])
def test_a_start_refused_with_409_writes_no_trial_row(tmp_path, faulted_loop, body):
    with api_client(tmp_path, loop_socket=faulted_loop) as c:
        assert c.get("/api/v1/status").json()["state"] == "fault"
        r = c.post("/api/v1/trials", json=body, headers=AUTH)
        assert r.status_code == 409
        assert r.json()["message"] == "start_trial: the loop is fault; recover it first"
        assert c.get("/api/v1/trials").json()["total"] == 0


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_the_service_settings_refuse_non_finite_numbers(monkeypatch, value):
    monkeypatch.setenv("HILCTL_RATE_LIMIT_PER_S", value)
    with pytest.raises(ValidationError, match="rate_limit_per_s\n  Input should be a finite"):
        Settings()


def test_a_stored_protocol_that_is_not_utf8_is_refused_not_a_500(tmp_path):
    (tmp_path / "protocols").mkdir()
    (tmp_path / "protocols" / "mine.yaml").write_bytes(b"metadata: {name: mine}\n\xff\xfe\n")
    with api_client(tmp_path) as c:
        one = c.get("/api/v1/protocols/mine")
        listed = c.get("/api/v1/protocols")
    assert one.status_code == 422
    assert "(file): not UTF-8 text (byte 0xff at offset 23)" in one.json()["message"]
    assert listed.status_code == 200 and "mine" not in [p["name"] for p in listed.json()]
