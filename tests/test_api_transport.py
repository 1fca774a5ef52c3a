"""Refusals before any route, against a real ``hilctl serve`` (no loop): the token is checked
before a body is read, every transport-level refusal is JSON with a ``message``, a chunked body
over the limit is a 413, and the telemetry socket takes only the service's own origin.

Raw sockets where a client library would not send what is tested (a negative Content-Length, a
forged Host).
"""

from __future__ import annotations

import json
import socket

import pytest
from api_harness import Server

MIB = 1 << 20


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("transport")) as s:
        yield s


def _raw(server, request: bytes) -> tuple[int, dict[str, str], bytes]:
    """Send ``request`` as is; the answer's status, headers and body."""
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(request)
        answer = b""
        while chunk := sock.recv(65536):
            answer += chunk
            if b"\r\n\r\n" in answer and b"upgrade" in answer.lower():
                break  # a WebSocket handshake answered: the socket stays open
    head, _, body = answer.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":")
                                                             for line in lines[1:])}
    return int(lines[0].split()[1]), headers, body


def _refusal(r, status: int) -> str:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/json"
    return r.json()["message"]


@pytest.mark.parametrize("body", [b"{not json", b'{"gain": ', b"\xff\xfe"])
def test_no_token_and_a_malformed_body_is_a_401(server, body):
    with server.client() as c:
        r = c.post("/trials", content=body, headers={"content-type": "application/json"})
        assert _refusal(r, 401) == "missing bearer token"
        r = c.patch("/params", content=body, headers={"content-type": "application/json",
                                                      "Authorization": "Bearer nope"})
        assert _refusal(r, 401) == "wrong bearer token"


def test_with_the_token_a_malformed_body_is_still_a_422(server):
    with server.client(headers=server.auth) as c:
        r = c.post("/trials", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["message"]


def test_a_chunked_body_over_the_limit_is_a_413(server):
    def chunks():
        for _ in range(32):
            yield b" " * (MIB // 16)

    with server.client(headers=server.auth) as c:
        r = c.post("/protocols", content=chunks(), headers={"content-type": "application/json"})
    assert _refusal(r, 413) == f"request body: larger than the limit of {MIB} bytes"


def test_a_chunked_body_under_the_limit_reaches_the_route(server):
    def chunks():
        yield b'{"yaml": '
        yield json.dumps("metadata: {name: x}").encode() + b"}"

    with server.client(headers=server.auth) as c:
        r = c.post("/protocols", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 422  # the whole body reached the protocol check
    assert "metadata.version: required field missing" in r.json()["message"]


@pytest.mark.parametrize("length", [b"-1", b"abc", b"1, 2"])
def test_a_content_length_the_server_cannot_parse_is_a_json_400(server, length):
    status, headers, body = _raw(server, b"POST /api/v1/trials HTTP/1.1\r\nHost: x\r\n"
                                         b"Content-Length: " + length + b"\r\n\r\n{}")
    assert status == 400 and headers["content-type"] == "application/json"
    assert json.loads(body)["message"].startswith("the request is not valid HTTP: ")
    assert headers["x-content-type-options"] == "nosniff"


def _handshake(server, host: str, origin: str | None) -> int:
    request = (f"GET /api/v1/telemetry HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
               f"Sec-WebSocket-Version: 13\r\n"
               + (f"Origin: {origin}\r\n" if origin is not None else "") + "\r\n")
    return _raw(server, request.encode())[0]


@pytest.mark.parametrize(("host", "origin"), [
    ("evil.example", "evil.example"),
    ("evil.example", "http://evil.example"),
    ("evil.example:{port}", "http://evil.example:{port}"),  # DNS rebinding: Host and Origin agree
    ("127.0.0.1:{port}", "http://evil.example"),
    ("127.0.0.1:{port}", "http://127.0.0.1:1"),
    ("127.0.0.1:{port}", "null"),
])
def test_the_telemetry_socket_refuses_an_origin_not_the_services_own(server, host, origin):
    port = server.port
    assert _handshake(server, host.format(port=port), origin.format(port=port)) == 403


@pytest.mark.parametrize("origin", [None, "http://127.0.0.1:{port}", "http://localhost:{port}"])
def test_the_telemetry_socket_accepts_the_services_own_origin(server, origin):
    port = server.port
    given = None if origin is None else origin.format(port=port)
    assert _handshake(server, f"127.0.0.1:{port}", given) == 101
